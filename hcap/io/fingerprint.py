"""Resume keyed on content: fingerprints of a run's inputs, and field-by-field checks of a checkpoint.

A run resumes only when what it read is what the earlier run read.  :func:`file_fingerprint` records
a file's name, size, modification time and a BLAKE2b hash of all its bytes; :func:`run_fingerprint`
puts those of every input beside the settings and the code's version (:func:`code_version`).
:func:`fingerprint_mismatch` says what differs, comparing files by content (size and hash; a file
copied with a new modification time but the same bytes still resumes).

Frames a run has not read yet may change (a broken frame replaced after a failed run): give them as
``lazy`` inputs, whose hashes are recorded as the run reads them (:meth:`FrameHashes.add`) and
compared only for the frames the checkpoint covers.

:func:`check_arrays` validates a checkpoint's arrays field by field (shape, kind, finiteness,
range) against a spec (:class:`Field`), so a damaged or doctored checkpoint (NaN poses, a pass
index of 99) is found and the run starts afresh instead of writing a wrong result.

Example:
    >>> import numpy as np
    >>> spec = {"q": Field(shape=(None, 3), finite=True), "pass_index": Field(shape=(), kind="i", low=0, high=4)}
    >>> check_arrays({"q": np.zeros((5, 3)), "pass_index": np.array(2)}, spec) is None
    True
    >>> check_arrays({"q": np.zeros((5, 3)), "pass_index": np.array(99)}, spec)
    'pass_index is 99, outside [0, 4]'
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

import hcap

_CHUNK = 1 << 20


def hash_file(path: str | os.PathLike) -> str:
    """BLAKE2b (128-bit) hex digest of all bytes of ``path``."""
    h = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as f:
        while chunk := f.read(_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def file_fingerprint(path: str | os.PathLike) -> dict[str, Any]:
    """``{"name", "size", "mtime_ns", "blake2b"}`` of a file (a folder: of its files, sorted by name)."""
    p = Path(path)
    if p.is_dir():
        files = sorted(q for q in p.iterdir() if q.is_file())
        h = hashlib.blake2b(digest_size=16)
        for q in files:
            h.update(f"{q.name}\0{hash_file(q)}\0".encode())
        return {"name": p.name, "size": sum(q.stat().st_size for q in files), "mtime_ns": 0,
                "blake2b": h.hexdigest()}
    st = p.stat()
    return {"name": p.name, "size": int(st.st_size), "mtime_ns": int(st.st_mtime_ns), "blake2b": hash_file(p)}


@functools.lru_cache(maxsize=4)
def code_version(exclude: tuple[str, ...] = ()) -> str:
    """hcap's version and a hash of its Python sources and shipped assets (models, priors): a checkpoint
    from other code or other default models is not resumed.  ``exclude``: top-level subpackages of
    hcap left out (code that cannot change the outputs in question)."""
    root = Path(hcap.__file__).parent
    h = hashlib.blake2b(digest_size=8)
    for p in sorted([*root.rglob("*.py"), *(q for q in (root / "assets").rglob("*") if q.is_file())]):
        if p.relative_to(root).parts[0] in exclude:
            continue
        h.update(p.relative_to(root).as_posix().encode())
        h.update(p.read_bytes())
    return f"{hcap.__version__}+{h.hexdigest()}"


def settings_digest(settings: Any) -> str:
    """A short hash of JSON-able ``settings`` (dataclasses are turned into dicts)."""
    if dataclasses.is_dataclass(settings) and not isinstance(settings, type):
        settings = dataclasses.asdict(settings)
    text = json.dumps(settings, sort_keys=True, default=str)
    return hashlib.blake2b(text.encode(), digest_size=16).hexdigest()


def run_fingerprint(inputs: Mapping[str, str | os.PathLike | None], settings: Any,
                    lazy: Mapping[str, Iterable[str | os.PathLike]] | None = None) -> dict[str, Any]:
    """The fingerprint of a run: each named input file's :func:`file_fingerprint`, the names of the
    ``lazy`` inputs' files (their hashes come with the frames read: :class:`FrameHashes`), the
    settings' digest and :func:`code_version`."""
    return {
        "code": code_version(),
        "settings": settings_digest(settings),
        "inputs": {k: (None if v is None else file_fingerprint(v)) for k, v in sorted(inputs.items())},
        "lazy": {k: [Path(f).name for f in files] for k, files in sorted((lazy or {}).items())},
    }


def fingerprint_mismatch(saved: Mapping[str, Any], current: Mapping[str, Any]) -> str | None:
    """Why a saved run fingerprint does not match the current one (None: it matches)."""
    if saved.get("code") != current.get("code"):
        return "it was made by another version of hcap"
    if saved.get("settings") != current.get("settings"):
        return "the settings differ"
    s_in, c_in = saved.get("inputs") or {}, current.get("inputs") or {}
    for key in sorted(set(s_in) | set(c_in)):
        a, b = s_in.get(key), c_in.get(key)
        if (a is None) != (b is None):
            return f"input '{key}' was {'added' if a is None else 'removed'}"
        if a is not None and not _same_content(a, b):
            return f"input '{key}' ({b.get('name')}) has changed"
    s_lazy, c_lazy = saved.get("lazy") or {}, current.get("lazy") or {}
    if sorted(s_lazy) != sorted(c_lazy):
        return "the inputs differ"
    for key in s_lazy:
        if list(s_lazy[key]) != list(c_lazy[key]):
            return f"the files of '{key}' differ ({len(s_lazy[key])} then, {len(c_lazy[key])} now, or other names)"
    return None


def _same_content(a: Mapping[str, Any], b: Mapping[str, Any]) -> bool:
    return isinstance(a, Mapping) and a.get("size") == b.get("size") and a.get("blake2b") == b.get("blake2b")


class FrameHashes:
    """The content hashes of the frames a run has read, in order (a checkpoint stores :attr:`digests`).

    :meth:`first_changed` compares saved digests with the files as they are now: the first frame
    whose bytes differ (or that is gone), or None when every saved frame is unchanged.
    """

    def __init__(self, digests: Iterable[str] = ()):
        self.digests = [str(d) for d in digests]

    def add(self, path: str | os.PathLike) -> str:
        d = hash_file(path)
        self.digests.append(d)
        return d

    def as_array(self) -> np.ndarray:
        return np.array(self.digests, dtype="<U32")

    @staticmethod
    def first_changed(saved: Iterable[str], files: list[str | os.PathLike]) -> int | None:
        saved = [str(d) for d in saved]
        if len(saved) > len(files):
            return len(files)
        for k, (d, f) in enumerate(zip(saved, files)):
            try:
                if hash_file(f) != d:
                    return k
            except OSError:
                return k
        return None


@dataclasses.dataclass(frozen=True)
class Field:
    """What a checkpoint array must be: ``shape`` (None entries: any length; a name: the same length
    as every other field naming it), ``kind`` (numpy kind letters accepted: "f" float, "i" integer,
    "b" bool, "U" text; "fi" either), ``finite`` (no NaN or infinity), ``low``/``high`` (inclusive
    bounds on every element), ``optional``."""

    shape: tuple | None = None
    kind: str = "f"
    finite: bool = True
    low: float | None = None
    high: float | None = None
    optional: bool = False


def check_arrays(arrays: Mapping[str, np.ndarray], spec: Mapping[str, Field]) -> str | None:
    """Why ``arrays`` do not meet ``spec`` (the first problem, naming the field), or None."""
    sizes: dict[str, int] = {}
    for name, f in spec.items():
        if name not in arrays:
            if f.optional:
                continue
            return f"{name} is missing"
        a = np.asarray(arrays[name])
        kinds = "iu" if "i" in f.kind else ""
        kinds += f.kind.replace("i", "")
        if a.dtype.kind not in kinds and not (a.dtype.kind == "b" and "i" in f.kind and a.size == 0):
            return f"{name} has type {a.dtype}, not {_kind_name(f.kind)}"
        if f.shape is not None:
            if a.ndim != len(f.shape):
                return f"{name} has {a.ndim} dimensions, not {len(f.shape)}"
            for axis, (want, got) in enumerate(zip(f.shape, a.shape)):
                if isinstance(want, str):
                    if sizes.setdefault(want, got) != got:
                        return f"{name} has {got} along axis {axis}, not {sizes[want]} ({want})"
                elif want is not None and want != got:
                    return f"{name} has shape {list(a.shape)}, not {list(_show(f.shape))}"
        if a.dtype.kind in "fc" and f.finite and a.size and not np.all(np.isfinite(a)):
            return f"{name} holds NaN or infinity"
        if a.size and a.dtype.kind in "fiub" and (f.low is not None or f.high is not None):
            lo, hi = (float(np.nanmin(a)), float(np.nanmax(a))) if a.dtype.kind == "f" else (float(a.min()), float(a.max()))
            if (f.low is not None and lo < f.low) or (f.high is not None and hi > f.high):
                bad = lo if f.low is not None and lo < f.low else hi
                shown = int(bad) if a.dtype.kind in "iub" else bad
                return f"{name} is {shown}, outside [{_num(f.low, '-inf')}, {_num(f.high, 'inf')}]"
    return None


def _kind_name(kind: str) -> str:
    names = {"f": "float", "i": "integer", "b": "bool", "U": "text"}
    return " or ".join(names.get(k, k) for k in kind)


def _show(shape: tuple) -> list:
    return ["*" if s is None else s for s in shape]


def _num(v: float | None, unbounded: str) -> str:
    if v is None:
        return unbounded
    return str(int(v)) if float(v).is_integer() else str(v)
