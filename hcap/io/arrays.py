"""Reading numpy files with errors that name the file: the one place for ``np.load`` of inputs.

Models and results are npz/npy without pickle (``allow_pickle=False``): a file that needs pickle is
refused, as is a missing key.  Writing is in :mod:`hcap.io.atomic` (:func:`save_npz_atomic`).
"""

from __future__ import annotations

import os
import zipfile
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from hcap.errors import InputError


def read_npz(path: str | os.PathLike, what: str = "an .npz file", required: Iterable[str] = ()) -> dict[str, np.ndarray]:
    """All arrays of the npz ``path`` as a dict; InputError (naming the file and ``what`` it should be)
    when it is missing, unreadable, needs pickle, or lacks one of the ``required`` keys.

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
    try:
        with np.load(p, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:   # not a zip, truncated, object arrays (pickle)
        raise InputError(p, f"not a readable .npz ({what}): {exc}") from None
    missing = [k for k in required if k not in arrays]
    if missing:
        raise InputError(p, f"not {what}: missing {', '.join(missing)}")
    return arrays


def read_npy(path: str | os.PathLike, what: str = "an .npy array") -> np.ndarray:
    """The array of the npy ``path``; InputError naming the file when it is missing or unreadable."""
    p = Path(path)
    if not p.is_file():
        raise InputError(p, f"file not found (expected {what})")
    try:
        a = np.load(p, allow_pickle=False)
    except (OSError, ValueError, EOFError) as exc:
        raise InputError(p, f"not a readable .npy ({what}): {exc}") from None
    if not isinstance(a, np.ndarray):   # np.load opens an .npz archive as well
        a.close()
        raise InputError(p, f"not a readable .npy ({what}): an .npz archive of {len(a.files)} arrays")
    return a
