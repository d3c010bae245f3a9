"""Output preflight: every command checks that its outputs can be written before it works.

A command names its outputs (``--out`` a file or a folder, ``--plot``, ``--overlay``, ``--report``)
and :func:`check_outputs` raises :class:`~hcap.errors.InputError` naming the first one that cannot
be written: an existing path of the wrong kind (a file where a folder is wanted, or the reverse), a
path under a file, or a folder that refuses a new file (read-only, no permission, a read-only file
system).  The check writes nothing: it probes the nearest existing folder with a temporary file
and removes it, so a refused run leaves every path as it found it.

:class:`OutputGuard` then keeps a failed run from leaving half its outputs: what the run created
is removed when it ends with an exception, except the resumable state it names
(:mod:`hcap.io.run_dir`).

Example:
    >>> import tempfile
    >>> d = Path(tempfile.mkdtemp())
    >>> (d / "a.json").write_text("{}")
    2
    >>> check_outputs(files={"--out": d / "out.json"}, dirs={"--overlay": d / "overlays"})
    >>> check_outputs(dirs={"--out": d / "a.json"})
    Traceback (most recent call last):
    ...
    hcap.errors.InputError: --out ...a.json: is a file; a folder is wanted here
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import tempfile
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path

from hcap.errors import InputError
from hcap.io.run_dir import MANIFEST_NAME, RunLock

PathLike = str | os.PathLike


def _nearest_existing(path: Path) -> Path:
    """``path`` or its nearest ancestor that exists (lexically: ``..`` parts are resolved first)."""
    p = Path(os.path.abspath(path))
    while not p.exists() and not p.is_symlink():
        if p.parent == p:
            break
        p = p.parent
    return p


def _probe_folder(folder: Path) -> str | None:
    """Why a new file cannot be made in ``folder`` (None: it can): a temporary file is made and removed."""
    try:
        fd, tmp = tempfile.mkstemp(prefix=".hcap-probe-", dir=folder)
    except OSError as exc:
        return _reason(exc)
    os.close(fd)
    try:
        os.unlink(tmp)
    except OSError:
        pass
    return None


def _reason(exc: OSError) -> str:
    if exc.errno == errno.EROFS:
        return "is on a read-only file system"
    if exc.errno in (errno.EACCES, errno.EPERM):
        return "cannot be written (permission denied)"
    if exc.errno == errno.ENOSPC:
        return "has no space left"
    return f"cannot be written ({exc.strerror or exc})"


def _label(flag: str, path: Path) -> str:
    return f"{flag} {os.fspath(path)}" if flag else os.fspath(path)


def check_output_file(path: PathLike, flag: str = "--out") -> Path:
    """Raise :class:`InputError` (naming ``flag`` and ``path``) unless a file can be written at ``path``.

    An existing file is fine (it is replaced atomically); a folder, a path under a file or a
    folder that refuses new files is not.  Missing parent folders are fine when the nearest
    existing one takes new entries (the writer makes them).  Returns ``path`` as a :class:`Path`.
    """
    p = Path(path)
    label = _label(flag, p)
    if os.fspath(path) == "":
        raise InputError(flag or "output", "an empty path")
    if p.is_dir():
        raise InputError(label, "is a folder; a file is wanted here")
    if p.exists() and not p.is_file():
        raise InputError(label, "exists and is not a regular file")
    where = _nearest_existing(p.parent)
    if not where.is_dir():
        raise InputError(label, f"{os.fspath(where)} is a file, so nothing can be written under it")
    why = _probe_folder(where)
    if why is not None:
        raise InputError(label, f"its folder {os.fspath(where)} {why}")
    return p


def check_output_dir(path: PathLike, flag: str = "--out") -> Path:
    """Raise :class:`InputError` unless ``path`` is (or can be made as) a folder taking new files."""
    p = Path(path)
    label = _label(flag, p)
    if os.fspath(path) == "":
        raise InputError(flag or "output", "an empty path")
    if p.exists() and not p.is_dir():
        raise InputError(label, "is a file; a folder is wanted here")
    where = _nearest_existing(p)
    if not where.is_dir():
        raise InputError(label, f"{os.fspath(where)} is a file, so no folder can be made under it")
    why = _probe_folder(where)
    if why is not None:
        raise InputError(label, why if where == Path(os.path.abspath(p)) else f"its folder {os.fspath(where)} {why}")
    return p


def check_outputs(files: Mapping[str, PathLike | None] | None = None,
                  dirs: Mapping[str, PathLike | None] | None = None) -> None:
    """Check every output a command will write, before it works: ``files`` and ``dirs`` map a flag
    (``"--out"``) to its path (None: not given).  Two outputs at one path are refused too."""
    seen: dict[str, str] = {}
    for kind, group in (("file", files or {}), ("dir", dirs or {})):
        for flag, path in group.items():
            if path is None:
                continue
            (check_output_file if kind == "file" else check_output_dir)(path, flag)
            key = os.path.abspath(os.fspath(path))
            if key in seen:
                raise InputError(f"{flag} {os.fspath(path)}", f"is also {seen[key]}; give them different paths")
            seen[key] = flag


class OutputGuard:
    """Remove what a failed run created among its outputs, so that ``--out`` is left as it was found.

    ``paths`` are the run's output files and folders.  On entry each is recorded (did it exist;
    for a folder, its entries); when the block raises, new files are deleted, a new folder's new
    entries are deleted (all but ``keep``: the names of a resumable state, e.g. ``.state``), and a
    folder the run made is removed when nothing is left in it.  Files the run replaced are not
    restored: commands check their inputs before they write, and write each output atomically.
    A kept folder holding nothing but its manifest (``run.json``: no progress) is removed too.

    Example:
        >>> import tempfile
        >>> out = Path(tempfile.mkdtemp()) / "run"
        >>> try:
        ...     with OutputGuard([out]):
        ...         out.mkdir(); _ = (out / "half.json").write_text("{")
        ...         raise RuntimeError("stopped")
        ... except RuntimeError:
        ...     pass
        >>> out.exists()
        False
    """

    def __init__(self, paths: Iterable[PathLike | None], keep: Iterable[str] = ()):
        self.paths = [Path(p) for p in paths if p is not None]
        self.keep = set(keep)
        self._before: dict[Path, set[str] | None | bool] = {}

    def __enter__(self) -> "OutputGuard":
        for p in self.paths:
            if p.is_dir():
                self._before[p] = set(os.listdir(p))
            else:
                self._before[p] = p.exists() or p.is_symlink()
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is not None:
            self.rollback()
        return False

    def rollback(self) -> None:
        """Delete what was created since entry (never raises: the run's own error is what matters)."""
        for p, before in self._before.items():
            try:
                if isinstance(before, set):          # a folder that was there: its new entries
                    self._remove_new_entries(p, before)
                elif before is False and p.is_dir():  # a folder the run made
                    self._remove_new_entries(p, set())
                    if not any(p.iterdir()):
                        p.rmdir()
                elif before is False and (p.exists() or p.is_symlink()):
                    p.unlink()
            except OSError:
                pass

    def _remove_new_entries(self, folder: Path, before: set[str]) -> None:
        if not folder.is_dir():
            return
        for name in set(os.listdir(folder)) - before:
            q = folder / name
            if name in self.keep and not _only_manifest(q):
                continue
            if q.is_dir() and not q.is_symlink():
                shutil.rmtree(q, ignore_errors=True)
            else:
                q.unlink(missing_ok=True)


def _only_manifest(path: Path) -> bool:
    """A kept state folder with no progress in it: empty, or only its manifest."""
    return path.is_dir() and set(os.listdir(path)) <= {MANIFEST_NAME}


@contextlib.contextmanager
def writing_outputs(files: Mapping[str, PathLike | None] | None = None,
                    dirs: Mapping[str, PathLike | None] | None = None,
                    keep: Iterable[str] = (), lock: PathLike | None = None) -> Iterator[None]:
    """A command's outputs for the length of its work: :func:`check_outputs` first, then (``lock``: an
    output folder) :class:`~hcap.io.run_dir.RunLock` on it, and :class:`OutputGuard` over all of them,
    so that a failed run leaves them as it found them (but for the resumable state named in ``keep``).

    Example:
        >>> import tempfile
        >>> out = Path(tempfile.mkdtemp()) / "track"
        >>> with writing_outputs(dirs={"--out": out}, lock=out):
        ...     _ = (out / "joints.npy").write_bytes(b"")
        >>> sorted(p.name for p in out.iterdir())
        ['joints.npy']
    """
    check_outputs(files, dirs)
    paths = [Path(p) for g in (files or {}, dirs or {}) for p in g.values() if p is not None]
    run_lock = None
    made = False
    if lock is not None:
        made = not Path(lock).exists()
        run_lock = RunLock(lock).acquire()   # (refused: nothing of the other run's is touched)
    try:
        with OutputGuard(paths, keep):
            yield
    except BaseException:
        if run_lock is not None:
            run_lock.release()
            with contextlib.suppress(OSError):
                if made and not any(Path(lock).iterdir()):
                    Path(lock).rmdir()
        raise
    else:
        if run_lock is not None:
            run_lock.release()
