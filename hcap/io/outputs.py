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
from hcap.io.run_dir import LOCK_NAME, MANIFEST_NAME, RunLock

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


BACKUP_NAME = ".hcap-backup"


class OutputGuard:
    """Leave a failed run's outputs as the run found them: what it made is removed, what it replaced
    is put back.

    ``paths`` are the run's output files and folders.  On entry every existing output file, and
    every file under an existing output folder, is snapshotted by a hard link in a hidden
    ``.hcap-backup`` folder beside it (no copy: hcap writes every output atomically, by a rename
    over the old file, so the link keeps the old content).  When the block raises, each file the
    run replaced or deleted is restored from its link, files and folders the run made are deleted
    (all but ``keep``: the names of a resumable state, e.g. ``.state``), and a folder the run made
    is removed when nothing is left in it.  On success the snapshot is dropped.  A kept folder
    holding nothing but its manifest (``run.json``: no progress) is removed too.  A snapshot left
    by a killed run (a kill skips the rollback) is dropped by the next run into the folder.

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
        self.keep = set(keep) | {BACKUP_NAME, LOCK_NAME}
        self._before: dict[Path, set[str] | bool] = {}
        self._saved: dict[Path, Path] = {}      # output file -> its hard-link snapshot
        self._backups: list[Path] = []

    def __enter__(self) -> "OutputGuard":
        for p in self.paths:
            if p.is_dir() and not p.is_symlink():
                self._before[p] = set(_tree(p, self.keep))
                self._snapshot(p, sorted(self._before[p]), p / BACKUP_NAME)
            else:
                self._before[p] = p.exists() or p.is_symlink()
                if p.is_file() and not p.is_symlink():
                    self._snapshot(p.parent, [p.name], p.parent / f".{p.name}{BACKUP_NAME}")
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is not None:
            self.rollback()
        self._drop_snapshots()
        return False

    def _snapshot(self, root: Path, names: list[str], backup: Path) -> None:
        shutil.rmtree(backup, ignore_errors=True)      # (a killed run's snapshot)
        self._backups.append(backup)
        for name in names:
            src = root / name
            if not src.is_file() or src.is_symlink():
                continue
            dst = backup / name
            try:
                dst.parent.mkdir(parents=True, exist_ok=True)
                os.link(src, dst)
            except OSError:          # (no hard links on this file system: that file is not restorable)
                continue
            self._saved[src] = dst

    def _drop_snapshots(self) -> None:
        for b in self._backups:
            shutil.rmtree(b, ignore_errors=True)
        self._backups.clear()
        self._saved.clear()

    def rollback(self) -> None:
        """Remove what was created since entry and put back what was replaced (never raises: the
        run's own error is what matters)."""
        for src, dst in self._saved.items():
            try:
                if not _same_file(src, dst):
                    src.parent.mkdir(parents=True, exist_ok=True)
                    os.replace(dst, src)
            except OSError:
                pass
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
        """Delete what is under ``folder`` now and was not at entry (deepest first), but ``keep``."""
        if not folder.is_dir():
            return
        for name in set(os.listdir(folder)) - {n.split("/")[0] for n in before}:
            q = folder / name
            if name in self.keep and not _only_manifest(q):
                continue
            if q.is_dir() and not q.is_symlink():
                shutil.rmtree(q, ignore_errors=True)
            else:
                q.unlink(missing_ok=True)
        for rel in sorted(set(_tree(folder, self.keep)) - before, key=lambda r: -r.count("/")):
            q = folder / rel
            if q.is_dir() and not q.is_symlink():
                if not any(q.iterdir()):
                    q.rmdir()
            else:
                q.unlink(missing_ok=True)


def _tree(folder: Path, skip: set[str]) -> Iterator[str]:
    """The paths under ``folder`` relative to it ("a", "a/b"), not descending into the ``skip`` names
    at its top (the resumable state, the snapshot) nor into symlinked folders."""
    for dirpath, dirnames, filenames in os.walk(folder):
        rel = os.path.relpath(dirpath, folder)
        if rel == ".":
            dirnames[:] = [d for d in dirnames if d not in skip]
            filenames = [f for f in filenames if f not in skip]
        prefix = "" if rel == "." else rel + "/"
        for name in dirnames + filenames:
            yield prefix + name


def _same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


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
