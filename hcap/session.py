"""A capture session on disk: ``session.toml`` says what is where.

::

    [session]
    format = "hcap.session"
    version = 1

    [face]                      # the long-focus colour camera
    video = "face.avi"          # a video file or a folder of images
    fps = 30.0                  # optional: overrides the video's declared rate
    timestamps = "face.csv"     # optional: per-frame times (seconds)

    [kinect]                    # the depth camera
    color = "kinect_color.avi"  # its colour (or IR) stream, for the flash sync
    depth = "depth"             # folder of uint16 depth PNGs
    fps = 30.0
    depth_scale_m = 0.001       # metres per depth unit (millimetre PNGs)
    timestamps = "kinect.csv"   # optional

    [calibration]               # either chessboard pairs ...
    color = "calib/color"       # folder (or list) of the colour camera's views
    depth = "calib/kinect"      # the Kinect's views, paired by sorted file name
    board = "9x6"               # inner corners
    square_m = 0.025
    depth_intrinsics = "k.json" # optional: known depth-camera intrinsics
    # rig = "rig.json"          # ... or a ready calibration (then the pairs are not needed)

    [sync]                      # optional: a known clock map instead of flashes
    # offset_s = -0.4           # t_kinect = rate * t_face + offset_s
    # rate = 1.0

Relative paths are relative to the folder of ``session.toml``.  Any path can be overridden (the
``hcap capture`` flags do), and a missing file is an :class:`~hcap.errors.InputError` naming it.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hcap.config import read_toml
from hcap.errors import InputError
from hcap.io.frames import IMAGE_SUFFIXES

SESSION_FORMAT = "hcap.session"
SESSION_VERSION = 1

_KNOWN = {
    "session": {"format", "version", "name"},
    "face": {"video", "fps", "timestamps"},
    "kinect": {"color", "depth", "fps", "depth_scale_m", "timestamps", "depth_timestamps"},
    "calibration": {"color", "depth", "board", "square_m", "depth_intrinsics", "rig"},
    "sync": {"offset_s", "rate"},
}


@dataclass
class Session:
    """Where a session's recordings are (absolute paths) and what is known about them."""

    root: Path
    face_video: Path
    kinect_color: Path | None
    depth: Path
    face_fps: float | None = None
    kinect_fps: float | None = None
    depth_scale_m: float = 0.001
    face_timestamps: Path | None = None
    kinect_timestamps: Path | None = None
    calib_color: list[Path] = field(default_factory=list)
    calib_depth: list[Path] = field(default_factory=list)
    board: tuple[int, int] = (9, 6)
    square_m: float = 0.025
    depth_intrinsics: Path | None = None
    rig: Path | None = None
    sync_offset_s: float | None = None
    sync_rate: float = 1.0

    def check(self) -> "Session":
        """Raise :class:`InputError` for the first missing input."""
        for p, what in ((self.face_video, "face video"), (self.depth, "depth folder")):
            if not p.exists():
                raise InputError(p, f"{what} not found")
        if not self.depth.is_dir():
            raise InputError(self.depth, "the depth recording must be a folder of depth images, not a file")
        if self.sync_offset_s is None and (self.kinect_color is None or not self.kinect_color.exists()):
            raise InputError(self.kinect_color or self.root / "session.toml",
                             "the Kinect colour/IR stream (for the flash sync) not found; give it or [sync] offset_s")
        if self.rig is not None:
            if not self.rig.is_file():
                raise InputError(self.rig, "rig file not found")
        else:
            if not self.calib_color or not self.calib_depth:
                raise InputError(self.root / "session.toml", "no calibration: give [calibration] color + depth views or rig")
            for p in self.calib_color + self.calib_depth:
                if not p.exists():
                    raise InputError(p, "calibration view not found")
        for p in (self.face_timestamps, self.kinect_timestamps, self.depth_intrinsics):
            if p is not None and not p.is_file():
                raise InputError(p, "file not found")
        return self


def _paths(value: Any, root: Path, source: Path, key: str) -> list[Path]:
    """A folder of images, one file, or a list of files -> sorted list of paths."""
    if isinstance(value, str) and value.strip():
        p = (root / value).resolve()
        if p.is_dir():
            return sorted(q for q in p.iterdir() if q.suffix.lower() in IMAGE_SUFFIXES)
        return [p]
    if isinstance(value, list) and value and all(isinstance(v, str) and v.strip() for v in value):
        return [(root / v).resolve() for v in value]
    raise InputError(source, f"[calibration] {key} must be a folder, a file or a list of files")


def parse_board(text: str, source: str) -> tuple[int, int]:
    """``"9x6"`` -> (9, 6).

    >>> parse_board("9x6", "session.toml")
    (9, 6)
    """
    try:
        a, b = str(text).lower().split("x")
        cols, rows = int(a), int(b)
    except ValueError:
        raise InputError(source, f"board must look like '9x6' (inner corners), got {_short(text)}") from None
    if cols < 2 or rows < 2 or cols > 100 or rows > 100:
        raise InputError(source, f"board must have 2 to 100 inner corners a side, got {cols}x{rows}")
    return cols, rows


def load_session(path: str | os.PathLike, **overrides: Any) -> Session:
    """Read ``session.toml`` (``path`` is the file or its folder); ``overrides`` replace fields
    (``face_video=...``, ``rig=...``; None values are ignored).

    Raises:
        InputError: a missing or malformed file, an unknown key, or a missing recording.
    """
    p = Path(path)
    toml = p / "session.toml" if p.is_dir() else p
    if not toml.is_file():
        raise InputError(toml, "session file not found (a session folder holds session.toml)")
    root = toml.parent.resolve()
    d = read_toml(toml)
    for table, keys in d.items():
        if table not in _KNOWN:
            raise InputError(toml, f"unknown table [{table}] (known: {', '.join(sorted(_KNOWN))})")
        if not isinstance(keys, dict):
            raise InputError(toml, f"'{table}' must be a table")
        bad = sorted(set(keys) - _KNOWN[table])
        if bad:
            raise InputError(toml, f"unknown key '{bad[0]}' in [{table}] (known: {', '.join(sorted(_KNOWN[table]))})")
    s = d.get("session", {})
    fmt = _value(s, "format", "session", toml, str, SESSION_FORMAT)
    if fmt != SESSION_FORMAT:
        raise InputError(toml, f"[session] format: not an hcap session (format {_short(fmt)})")
    version = _value(s, "version", "session", toml, int, SESSION_VERSION)
    if version < 1:
        raise InputError(toml, f"[session] version must be a whole number >= 1, got {version}")
    if version > SESSION_VERSION:
        raise InputError(toml, f"session version {version} is newer than this hcap reads ({SESSION_VERSION})")
    _value(s, "name", "session", toml, str, None)
    face, kin, cal, syn = (d.get(k, {}) for k in ("face", "kinect", "calibration", "sync"))
    if "video" not in face:
        raise InputError(toml, "[face] needs 'video'")
    if "depth" not in kin:
        raise InputError(toml, "[kinect] needs 'depth' (a folder of uint16 depth images)")

    def rel(table, key):
        v = _value(d.get(table, {}), key, table, toml, str, None)
        return None if v is None else (root / v).resolve()

    def num(table, key, default=None, positive=True):
        return _value(d.get(table, {}), key, table, toml, float, default, positive=positive)

    board = cal.get("board", "9x6")
    if not isinstance(board, str):
        raise InputError(toml, f"[calibration] board must be a string such as \"9x6\", got a {_type_name(board)}")
    sess = Session(
        root=root,
        face_video=rel("face", "video"),
        kinect_color=rel("kinect", "color"),
        depth=rel("kinect", "depth"),
        face_fps=num("face", "fps"),
        kinect_fps=num("kinect", "fps"),
        depth_scale_m=num("kinect", "depth_scale_m", 0.001),
        face_timestamps=rel("face", "timestamps"),
        kinect_timestamps=rel("kinect", "timestamps"),
        calib_color=_paths(cal["color"], root, toml, "color") if "color" in cal else [],
        calib_depth=_paths(cal["depth"], root, toml, "depth") if "depth" in cal else [],
        board=parse_board(board, str(toml)),
        square_m=num("calibration", "square_m", 0.025),
        depth_intrinsics=rel("calibration", "depth_intrinsics"),
        rig=rel("calibration", "rig"),
        sync_offset_s=num("sync", "offset_s", positive=False),
        sync_rate=num("sync", "rate", 1.0),
    )
    rel("kinect", "depth_timestamps")
    for k, v in overrides.items():
        if v is None:
            continue
        if not hasattr(sess, k):
            raise TypeError(f"unknown session field {k!r}")
        if k in ("calib_color", "calib_depth"):
            v = [Path(x).resolve() for x in v]
        elif isinstance(v, (str, os.PathLike)) and k not in ("board",):
            v = Path(v).resolve()
        setattr(sess, k, v)
    return sess.check()


def _type_name(v: Any) -> str:
    return {bool: "boolean", int: "whole number", float: "number", str: "string", list: "list",
            dict: "table"}.get(type(v), type(v).__name__)


def _short(v: Any, limit: int = 40) -> str:
    r = repr(v)
    return r if len(r) <= limit else r[:limit] + "..."


def _value(table: dict, key: str, name: str, source: Path, kind: type, default: Any, positive: bool = False) -> Any:
    """``table[key]`` checked to be of ``kind`` (str, int or float: an int is taken as a float;
    ``positive``: > 0, and a float must be finite), else ``default``; InputError naming the key."""
    if key not in table:
        return default
    v = table[key]
    where = f"[{name}] {key}"
    if kind is float:
        ok = isinstance(v, (int, float)) and not isinstance(v, bool)
        want = "a number"
    elif kind is int:
        ok = isinstance(v, int) and not isinstance(v, bool)
        want = "a whole number"
    else:
        ok = isinstance(v, kind)
        want = "a string" if kind is str else kind.__name__
    if not ok:
        raise InputError(source, f"{where} must be {want}, got a {_type_name(v)}")
    if kind is float:
        v = float(v)
        if not math.isfinite(v):
            raise InputError(source, f"{where} must be a finite number, got {v}")
    if positive and not v > 0:
        raise InputError(source, f"{where} must be positive, got {v}")
    if kind is str and not v.strip():
        raise InputError(source, f"{where} is empty")
    return v
