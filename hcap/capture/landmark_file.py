"""Landmarks from a file instead of capture's detector: for users with their own face tracker.

The file is the points JSON that ``hcap landmarks detect`` writes (0-based pixels, 68 points a face),
with one entry per face-camera frame it has points for::

    {"coordinates": "0-based pixels", "n_points": 68,
     "images": [{"frame": 0, "faces": [{"points": [[x, y], ... 68]}]}, ...]}

``frame`` is the 0-based index in the face video (or image folder); an entry without it is the
frame of its position in the list.  The first face of an entry is used; a frame with no entry, or
with ``"faces": []``, has no landmarks (flagged lost and interpolated, as a detector's miss is).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import NamedTuple

import numpy as np

from hcap.errors import InputError
from hcap.io.atomic import write_text_atomic

N_POINTS = 68


def read_landmark_track(path, n_frames: int) -> np.ndarray:
    """(n_frames, 68, 2) float64 landmarks per face frame from a points JSON (NaN where it has none).

    Raises:
        InputError: a missing or unreadable file, a malformed entry, points that are not 68 finite
            pairs, a frame index outside the face stream, or a frame given twice (each names the file).
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(p, "landmark file not found")
    try:
        doc = json.loads(p.read_text())
    except (ValueError, UnicodeDecodeError) as exc:
        raise InputError(p, f"not a points JSON ({exc})") from None
    entries = doc.get("images") if isinstance(doc, dict) else None
    if not isinstance(entries, list):
        raise InputError(p, "no 'images' list (the layout of hcap landmarks detect's points JSON)")
    out = np.full((n_frames, N_POINTS, 2), np.nan)
    seen = set()
    for i, e in enumerate(entries):
        if not isinstance(e, dict):
            raise InputError(p, f"entry {i} is not an object")
        k = e.get("frame", i)
        if not isinstance(k, int) or not 0 <= k < n_frames:
            raise InputError(p, f"entry {i}: frame {k!r} is not a frame of the face stream (0..{n_frames - 1})")
        if k in seen:
            raise InputError(p, f"entry {i}: frame {k} is given twice")
        seen.add(k)
        faces = e.get("faces", [])
        if not faces:
            continue
        try:
            pts = np.asarray(faces[0]["points"], dtype=np.float64)
        except (KeyError, TypeError, ValueError, IndexError):
            raise InputError(p, f"entry {i} (frame {k}): its first face has no 'points' list") from None
        if pts.shape != (N_POINTS, 2) or not np.all(np.isfinite(pts)):
            raise InputError(p, f"entry {i} (frame {k}): need {N_POINTS} finite [x, y] points, got shape {list(pts.shape)}")
        out[k] = pts
    return out


def write_landmark_track(path, landmarks: np.ndarray, source: str = "") -> None:
    """Write (F, 68, 2) landmarks (NaN rows: none) as a points JSON :func:`read_landmark_track` reads."""
    images = []
    for k, pts in enumerate(np.asarray(landmarks, dtype=np.float64)):
        faces = [] if not np.all(np.isfinite(pts)) else [{"points": np.round(pts, 3).tolist()}]
        images.append({"frame": k, "faces": faces})
    doc = {"coordinates": "0-based pixels", "n_points": N_POINTS, "source": source, "images": images}
    write_text_atomic(path, json.dumps(doc) + "\n")


class FileFrame(NamedTuple):
    """One frame's landmarks from the file: ``points`` (68, 2) or None, ``lost``, ``redetected`` (False)."""

    points: np.ndarray | None
    lost: bool
    redetected: bool = False


class FileLandmarks:
    """Capture's landmark step (the interface of :class:`hcap.face.tracking.LandmarkTracker` that
    capture uses: ``update``, ``state``, ``set_state``) reading a file's points: depth frame ``frame``
    gets the points of its face frame ``face_index[frame]``."""

    def __init__(self, landmarks: np.ndarray, face_index: np.ndarray):
        self.landmarks = landmarks
        self.face_index = np.asarray(face_index)
        self._state = {"points": np.full((N_POINTS, 2), np.nan), "track_conv": np.full(3, np.nan)}

    @classmethod
    def read(cls, path, n_face_frames: int, face_index: np.ndarray) -> "FileLandmarks":
        return cls(read_landmark_track(path, n_face_frames), face_index)

    def state(self) -> dict:
        return dict(self._state)

    def set_state(self, state: dict) -> None:
        """Nothing to go on from (every frame is read); kept so a resumed run can hand its state over."""
        self._state = {**self._state, **state}

    def update(self, gray=None, hint=None, frame: int = 0) -> FileFrame:
        """The file's landmarks of depth frame ``frame`` (lost where the file has none)."""
        fi = int(self.face_index[frame])
        pts = self.landmarks[fi] if 0 <= fi < len(self.landmarks) else None
        if pts is None or not np.all(np.isfinite(pts)):
            return FileFrame(None, True)
        self._state["points"] = pts.copy()
        return FileFrame(pts.copy(), False)
