"""Reading numpy files with errors that name the file: the one place for ``np.load`` of inputs.

Models and results are npz/npy without pickle (``allow_pickle=False``): a file that needs pickle is
refused, as is a missing key.  An npz's members are read lazily (only those asked for, the
``required`` ones at once) and each within a size limit, so a file with a huge unused member costs
nothing and a lying header cannot make hcap allocate what the file does not hold.  A damaged
member (a broken compressed stream, a truncated array) is an :class:`~hcap.errors.InputError`
naming the file and the member.  Writing is in :mod:`hcap.io.atomic` (:func:`save_npz_atomic`).
"""

from __future__ import annotations

import os
import zipfile
import zlib
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path

import numpy as np

from hcap.errors import InputError

#: The largest npz member (uncompressed bytes) read by default: ~30x the largest shipped asset's.
MAX_MEMBER_BYTES = 512 * 1024 * 1024

_DAMAGE = (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error, KeyError, RuntimeError, NotImplementedError)


class NpzArrays(Mapping):
    """The arrays of one npz file, read from it on first access (then kept).

    A read-only mapping of member name -> array; ``dict(arrays)`` reads them all.  Made by
    :func:`read_npz`, which has already checked every member's header (no pickle, within the size
    limit), so an access fails only on damaged data, with an :class:`InputError` naming the file.
    """

    def __init__(self, path: Path, what: str, headers: dict[str, tuple], max_bytes: int):
        self.path, self.what, self._headers, self.max_bytes = path, what, headers, max_bytes
        self._cache: dict[str, np.ndarray] = {}

    def __getitem__(self, key: str) -> np.ndarray:
        if key in self._cache:
            return self._cache[key]
        if key not in self._headers:
            raise KeyError(key)
        try:
            with zipfile.ZipFile(self.path) as zf, zf.open(self._headers[key][0]) as f:
                a = np.lib.format.read_array(f, allow_pickle=False)
        except _DAMAGE as exc:
            raise InputError(self.path, f"damaged member '{key}' ({self.what}): {type(exc).__name__}: {_short(exc)}") from None
        self._cache[key] = a
        return a

    def __iter__(self) -> Iterator[str]:
        return iter(self._headers)

    def __len__(self) -> int:
        return len(self._headers)

    def __contains__(self, key) -> bool:
        return key in self._headers

    def nbytes(self, key: str) -> int:
        """The size of member ``key``'s array (from its header, without reading it)."""
        return self._headers[key][1]


def _short(exc: BaseException, limit: int = 160) -> str:
    s = str(exc).splitlines()[0] if str(exc) else ""
    return s if len(s) <= limit else s[:limit] + "..."


def _member_header(zf: zipfile.ZipFile, info: zipfile.ZipInfo, max_bytes: int, source: Path, what: str) -> int:
    """The array size in bytes of an npz member, after checking its npy header (no pickle, sizes)."""
    key = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
    if info.file_size > max_bytes:
        raise InputError(source, f"member '{key}' is {info.file_size / 2**20:.0f} MiB, over the "
                                 f"{max_bytes / 2**20:.0f} MiB limit for {what}")
    with zf.open(info) as f:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(f)
        elif version == (2, 0):
            shape, _, dtype = np.lib.format.read_array_header_2_0(f)
        else:
            shape, _, dtype = np.lib.format._read_array_header(f, version)
    if dtype.hasobject:
        raise InputError(source, f"not a readable .npz ({what}): member '{key}' holds Python objects "
                                 "(Object arrays cannot be loaded when allow_pickle=False)")
    nbytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize if shape else dtype.itemsize
    if nbytes > info.file_size:
        raise InputError(source, f"damaged member '{key}' ({what}): its header declares {nbytes} bytes, "
                                 f"the member holds {info.file_size}")
    return nbytes


def read_npz(path: str | os.PathLike, what: str = "an .npz file", required: Iterable[str] = (),
             max_bytes: int = MAX_MEMBER_BYTES) -> NpzArrays:
    """The arrays of the npz ``path`` as a lazy mapping (:class:`NpzArrays`); InputError (naming the file
    and ``what`` it should be) when it is missing, unreadable, needs pickle, has a member over
    ``max_bytes`` or a damaged ``required`` member, or lacks one of the ``required`` keys.

    Example:
        >>> import tempfile
        >>> p = Path(tempfile.mkdtemp()) / "a.npz"; np.savez(p, x=np.arange(3))
        >>> read_npz(p, "a test file", required=["x"])["x"].tolist()
        [0, 1, 2]
        >>> read_npz(p, "a pose prior", required=["mean"])
        Traceback (most recent call last):
        ...
        hcap.errors.InputError: ...a.npz: not a pose prior: missing mean
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(p, f"file not found (expected {what})")
    headers: dict[str, tuple] = {}
    try:
        with zipfile.ZipFile(p) as zf:
            for info in zf.infolist():
                if info.is_dir():
                    continue
                key = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
                headers[key] = (info.filename, _member_header(zf, info, max_bytes, p, what))
    except InputError:
        raise
    except _DAMAGE as exc:   # not a zip, truncated, a broken stream, a bad npy header
        raise InputError(p, f"not a readable .npz ({what}): {type(exc).__name__}: {_short(exc)}") from None
    arrays = NpzArrays(p, what, headers, max_bytes)
    missing = [k for k in required if k not in arrays]
    if missing:
        raise InputError(p, f"not {what}: missing {', '.join(missing)}")
    for k in required:
        arrays[k]     # read now: damage in a required member is found here, not at some later use
    return arrays


def read_npy(path: str | os.PathLike, what: str = "an .npy array", max_bytes: int = 4 * MAX_MEMBER_BYTES) -> np.ndarray:
    """The array of the npy ``path``; InputError naming the file when it is missing, unreadable, needs
    pickle or is larger than ``max_bytes``."""
    p = Path(path)
    if not p.is_file():
        raise InputError(p, f"file not found (expected {what})")
    if zipfile.is_zipfile(p):   # np.load opens an .npz archive as well
        with zipfile.ZipFile(p) as zf:
            n = len(zf.namelist())
        raise InputError(p, f"not a readable .npy ({what}): an .npz archive of {n} arrays")
    if p.stat().st_size > max_bytes:
        raise InputError(p, f"{p.stat().st_size / 2**20:.0f} MiB, over the {max_bytes / 2**20:.0f} MiB limit for {what}")
    try:
        a = np.load(p, allow_pickle=False)
    except _DAMAGE as exc:
        raise InputError(p, f"not a readable .npy ({what}): {_short(exc)}") from None
    if not isinstance(a, np.ndarray):
        raise InputError(p, f"not a readable .npy ({what})")
    return a
