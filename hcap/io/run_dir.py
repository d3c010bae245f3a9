"""A long run's output folder: one run at a time (a lock), and its resumable state's lifecycle.

``hcap capture`` and ``hcap body track`` write into a folder ``OUT`` for minutes.  Two runs into
one folder would overwrite and delete each other's checkpoints, so a run holds ``OUT/.hcap.lock``
(:class:`RunLock`): a second run is refused with a line naming the folder and the process that
holds it.  The lock is a ``flock`` on that file, which the kernel drops when its process ends
however it ends (SIGKILL too), so a lock left by a dead run is taken over, never waited on.

The resumable state (``OUT/.state``: :class:`StateDir`) holds a manifest (``run.json``: the
inputs' fingerprint, :mod:`hcap.io.fingerprint`) and compressed npz checkpoints.  It is removed
once the run has written its outputs, unless the user keeps it (``--keep-state``); a damaged or
foreign state is warned about and cleared, never a reason to stop.

Example:
    >>> import tempfile
    >>> out = Path(tempfile.mkdtemp())
    >>> from concurrent.futures import ThreadPoolExecutor
    >>> def second_run():
    ...     try:
    ...         RunLock(out).acquire()
    ...     except RunLockedError as exc:
    ...         return "refused: " + exc.problem.split(";")[0]
    >>> with RunLock(out):
    ...     print(ThreadPoolExecutor(1).submit(second_run).result())
    refused: another hcap run (process ...) is writing into this folder
"""

from __future__ import annotations

import contextlib
import fcntl
import functools
import inspect
import json
import logging
import os
import shutil
import socket
import threading
import time
from pathlib import Path
from typing import Any

from hcap.errors import InputError
from hcap.io.atomic import write_text_atomic
from hcap.io.fingerprint import fingerprint_mismatch

log = logging.getLogger("hcap.io.run_dir")

LOCK_NAME = ".hcap.lock"
STATE_NAME = ".state"
MANIFEST_NAME = "run.json"
MANIFEST_FORMAT = "hcap.state"


class RunLockedError(InputError):
    """Another live run holds the output folder's lock."""


_HELD: dict[tuple[str, int, int], list[int]] = {}   # (folder, process, thread) -> [fd, depth] of the locks held here


class RunLock:
    """An exclusive lock on the output folder ``out`` (made if missing) for the life of one run.

    Use it as a context manager or call :meth:`acquire` / :meth:`release`.  The lock file records
    the holder's pid, host and start time (for the refusal message); it is removed on release.
    The lock is re-entrant within one thread: the CLI holds it around a command and the library
    function the command calls (:func:`hcap.capture.capture`, :func:`hcap.body.track.track_folder`)
    takes it again, so a library caller is protected as well; another thread or process is refused.
    """

    def __init__(self, out: str | os.PathLike):
        self.out = Path(out)
        self.path = self.out / LOCK_NAME
        self._fd: int | None = None
        self._made = False

    def _key(self) -> tuple[str, int, int]:
        return os.path.realpath(self.out), os.getpid(), threading.get_ident()

    def acquire(self) -> "RunLock":
        self._made = not self.out.exists()
        self.out.mkdir(parents=True, exist_ok=True)
        held = _HELD.get(self._key())
        if held is not None:            # this thread holds it already (the CLI around the library call)
            held[1] += 1
            self._fd = held[0]
            return self
        for _ in range(10):   # (another run may remove the file between our open and our flock)
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = _read_holder(fd)
                os.close(fd)
                raise RunLockedError(self.out, f"another hcap run ({holder}) is writing into this folder; "
                                               "wait for it to end or give another --out") from None
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if not same:              # locked a file the previous holder had just removed: again
                os.close(fd)
                continue
            os.ftruncate(fd, 0)
            os.write(fd, json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                                     "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")}).encode())
            self._fd = fd
            _HELD[self._key()] = [fd, 1]
            return self
        raise RunLockedError(self.out, "the lock file keeps being replaced by other runs")

    def release(self) -> None:
        if self._fd is None:
            return
        held = _HELD.get(self._key())
        if held is not None:
            held[1] -= 1
            if held[1] > 0:
                self._fd = None
                return
            del _HELD[self._key()]
        try:
            self.path.unlink(missing_ok=True)
        except OSError:
            pass
        os.close(self._fd)   # (closing drops the flock)
        self._fd = None
        if self._made:        # (a folder the lock made and nothing else used: gone again)
            with contextlib.suppress(OSError):
                self.out.rmdir()

    @property
    def held(self) -> bool:
        return self._fd is not None

    def __enter__(self) -> "RunLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def holds_run_lock(argument: str):
    """Decorate a library function that writes into the folder given as its ``argument``: it runs
    holding that folder's :class:`RunLock` (re-entrant, so the CLI's own lock around it is shared)."""
    def decorate(func):
        signature = inspect.signature(func)

        @functools.wraps(func)
        def run(*args, **kwargs):
            out = signature.bind(*args, **kwargs).arguments[argument]
            with RunLock(out):
                return func(*args, **kwargs)
        return run
    return decorate


def _read_holder(fd: int) -> str:
    try:
        d = json.loads(os.pread(fd, 4096, 0).decode() or "{}")
        return f"process {int(d['pid'])} on {str(d.get('host', '?'))[:64]}, since {str(d.get('started', '?'))[:32]}"
    except (OSError, ValueError, KeyError, TypeError):
        return "process unknown"


class StateDir:
    """``OUT/.state``: a run's resumable state.

    :meth:`open` reads the manifest and compares it with the current run's ``fingerprint`` (a JSON
    object, :func:`hcap.io.fingerprint.run_fingerprint`); on any difference or damage it warns with
    the reason and clears the folder, so the run starts afresh.  :meth:`finish` removes the folder
    after success unless ``keep``.
    """

    def __init__(self, out: str | os.PathLike, name: str = STATE_NAME):
        self.path = Path(out) / name
        self.manifest_path = self.path / MANIFEST_NAME

    def read_manifest(self) -> dict[str, Any] | None:
        """The manifest, or None when there is none; raises ValueError when it is damaged."""
        if not self.manifest_path.is_file():
            return None
        try:
            d = json.loads(self.manifest_path.read_text())
        except (OSError, UnicodeDecodeError, ValueError) as exc:
            raise ValueError(f"its manifest cannot be read ({type(exc).__name__})") from None
        if not isinstance(d, dict) or d.get("format") != MANIFEST_FORMAT or not isinstance(d.get("fingerprint"), dict):
            raise ValueError("its manifest is not an hcap state manifest")
        return d

    def open(self, fingerprint: dict[str, Any], resume: bool = True, compare=None) -> bool:
        """Prepare the state for a run with ``fingerprint``: True when the earlier state can be resumed.

        ``compare(saved, current) -> str | None`` says why a saved fingerprint does not match (default:
        :func:`hcap.io.fingerprint.fingerprint_mismatch`).  Otherwise (no state, ``resume`` False, a
        mismatch, a damaged manifest) the folder is emptied (with a warning saying why when there was
        something to resume) and the new manifest is written.
        """
        compare = compare or fingerprint_mismatch
        why = None
        if resume and self.path.is_dir():
            try:
                saved = self.read_manifest()
            except ValueError as exc:
                saved, why = None, str(exc)
            if saved is not None:
                why = compare(saved["fingerprint"], fingerprint)
                if why is None:
                    return True
            elif why is None and any(self.path.iterdir()):
                why = "it has no manifest"
        if why is not None:
            log.warning("%s: not resuming (%s); starting afresh", self.path, why)
        self.clear()
        self.write_manifest(fingerprint)
        return False

    def write_manifest(self, fingerprint: dict[str, Any]) -> None:
        self.path.mkdir(parents=True, exist_ok=True)
        write_text_atomic(self.manifest_path, json.dumps({"format": MANIFEST_FORMAT, "version": 1,
                                                          "fingerprint": fingerprint}, sort_keys=True) + "\n")

    def clear(self) -> None:
        """Remove everything in the state folder (and the folder)."""
        if self.path.is_symlink() or self.path.is_file():
            self.path.unlink()
        elif self.path.is_dir():
            shutil.rmtree(self.path)

    def finish(self, keep: bool = False) -> None:
        """After a successful run: remove the state unless ``keep`` (then it is left for inspection)."""
        if not keep:
            self.clear()

    def file(self, name: str) -> Path:
        return self.path / name
