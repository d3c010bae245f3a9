"""``expressions.csv`` as Epic's Live Link Face app writes it.

Live Link Face (iOS) exports a take as a CSV with one row per frame::

    Timecode,BlendShapeCount,EyeBlinkLeft,EyeLookDownLeft,...,TongueOut,HeadYaw,HeadPitch,HeadRoll,
    LeftEyeYaw,LeftEyePitch,LeftEyeRoll,RightEyeYaw,RightEyePitch,RightEyeRoll
    00:00:00:00.000,61,0.0123,...

* ``Timecode`` is ``HH:MM:SS:FF.fff``: hours, minutes, seconds, then the frame within the second
  counted at 60 a second (ARKit's face tracking rate; 00-59) whatever the take's own rate, with its
  fraction in thousandths of a frame.  Epic's importer (Unreal's LiveLinkFaceImporter) reads
  ``FF.fff`` as one number of frames: ``t = 3600 h + 60 m + s + FF.fff / 60`` (its newer version
  takes 30 instead of 60 when no frame number in the file exceeds 30, i.e. for takes under half a
  second); a 30 fps take therefore counts 00, 02, 04, ... 58.  :data:`TIMECODE_FRAMES_PER_SECOND`;
* ``BlendShapeCount`` is 61: the 52 ARKit blendshapes plus 9 rotations (head, left eye, right eye);
* the 52 blendshapes follow ARKit's ``ARFaceAnchor.BlendShapeLocation`` order as the app streams
  them (note JawRight before JawLeft and MouthRight before MouthLeft), names in PascalCase, values
  in [0, 1];
* then HeadYaw, HeadPitch, HeadRoll and the two eyes' Yaw, Pitch, Roll, in radians.

The column order was taken from open importers of the app's files (Blender, Unreal, Dart/Flutter
and Python readers agree on it).  hcap estimates no eye rotation: those six columns are 0.

The file cannot state its rate without breaking the app's layout, so :func:`write_expressions_csv`
writes it beside the CSV in ``expressions.json`` (the take's frame rate, the timecode's 60 counts a
second, the frame count and the start time).
"""

from __future__ import annotations

import csv
import io
import json
import os
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from hcap.errors import InputError
from hcap.io.atomic import write_text_atomic

#: The 52 blendshape columns, in Live Link Face's order.
LIVE_LINK_BLENDSHAPES = (
    "EyeBlinkLeft", "EyeLookDownLeft", "EyeLookInLeft", "EyeLookOutLeft", "EyeLookUpLeft", "EyeSquintLeft",
    "EyeWideLeft", "EyeBlinkRight", "EyeLookDownRight", "EyeLookInRight", "EyeLookOutRight", "EyeLookUpRight",
    "EyeSquintRight", "EyeWideRight", "JawForward", "JawRight", "JawLeft", "JawOpen", "MouthClose", "MouthFunnel",
    "MouthPucker", "MouthRight", "MouthLeft", "MouthSmileLeft", "MouthSmileRight", "MouthFrownLeft",
    "MouthFrownRight", "MouthDimpleLeft", "MouthDimpleRight", "MouthStretchLeft", "MouthStretchRight",
    "MouthRollLower", "MouthRollUpper", "MouthShrugLower", "MouthShrugUpper", "MouthPressLeft", "MouthPressRight",
    "MouthLowerDownLeft", "MouthLowerDownRight", "MouthUpperUpLeft", "MouthUpperUpRight", "BrowDownLeft",
    "BrowDownRight", "BrowInnerUp", "BrowOuterUpLeft", "BrowOuterUpRight", "CheekPuff", "CheekSquintLeft",
    "CheekSquintRight", "NoseSneerLeft", "NoseSneerRight", "TongueOut",
)
ROTATION_COLUMNS = ("HeadYaw", "HeadPitch", "HeadRoll", "LeftEyeYaw", "LeftEyePitch", "LeftEyeRoll",
                    "RightEyeYaw", "RightEyePitch", "RightEyeRoll")
HEADER = ("Timecode", "BlendShapeCount") + LIVE_LINK_BLENDSHAPES + ROTATION_COLUMNS
BLENDSHAPE_COUNT = len(LIVE_LINK_BLENDSHAPES) + len(ROTATION_COLUMNS)  # 61, as the app writes
#: Live Link Face's timecode counts frames at this rate, whatever the take's (ARKit's 60 Hz).
TIMECODE_FRAMES_PER_SECOND = 60


def live_link_timecode(t_s: float) -> str:
    """``HH:MM:SS:FF.fff`` of time ``t_s`` (seconds) as Live Link Face writes it: FF counts 60ths of a
    second, ``.fff`` the thousandths of that 60th.

    Example:
        >>> live_link_timecode(0.0), live_link_timecode(3661.5), live_link_timecode(1 / 30), live_link_timecode(0.1 / 60)
        ('00:00:00:00.000', '01:01:01:30.000', '00:00:00:02.000', '00:00:00:00.100')
    """
    ticks = round(float(t_s) * TIMECODE_FRAMES_PER_SECOND * 1000)  # thousandths of a 60th
    secs, rem = divmod(int(ticks), TIMECODE_FRAMES_PER_SECOND * 1000)
    ff, frac = divmod(rem, 1000)
    h, r = divmod(secs, 3600)
    m, s = divmod(r, 60)
    return f"{h:02d}:{m:02d}:{s:02d}:{ff:02d}.{frac:03d}"


def timecode_seconds(timecode: str) -> float:
    """Seconds of a Live Link Face timecode, read as Epic's importer reads it (``FF.fff`` / 60).

    Example:
        >>> timecode_seconds("00:00:01:30.000"), timecode_seconds("01:01:01:02.500")
        (1.5, 3661.0416666666665)
    """
    h, m, s, ff = timecode.split(":")
    return 3600 * int(h) + 60 * int(m) + int(s) + float(ff) / TIMECODE_FRAMES_PER_SECOND


def arkit_to_live_link(name: str) -> str:
    """ARKit's camelCase name -> the app's PascalCase column (``jawOpen`` -> ``JawOpen``)."""
    return name[:1].upper() + name[1:]


def head_yaw_pitch_roll(face_rotation: np.ndarray) -> np.ndarray:
    """(F, 3) yaw, pitch, roll in radians of face rotations (F, 3, 3) (face model -> camera, hcap's
    camera convention), as ARKit reports a head relative to the camera: yaw about the head's up
    axis, pitch about its right axis, roll about its forward axis (Y-X-Z order)."""
    C = np.diag([1.0, -1.0, -1.0])  # camera convention <-> ARKit's Y up, Z towards the viewer
    R = C @ np.asarray(face_rotation, dtype=np.float64) @ C
    return Rotation.from_matrix(R).as_euler("YXZ")


def write_expressions_csv(path: str | os.PathLike, times_s: np.ndarray, blendshapes: np.ndarray,
                          names: list[str], face_rotation: np.ndarray | None, fps: float) -> None:
    """Write ``expressions.csv`` (one row a frame) atomically.

    Args:
        times_s: (F,) seconds from the start of the take.
        blendshapes: (F, N) weights in [0, 1] under ``names`` (ARKit camelCase; unknown names are
            skipped, missing ARKit names are written as 0).
        face_rotation: (F, 3, 3) the head's rotation in the face camera (for HeadYaw/Pitch/Roll), or None.
        fps: the take's frame rate (written to ``expressions.json`` beside the CSV; the timecode
            itself counts 60ths of a second as the app's does).
    """
    F = len(times_s)
    bs = np.clip(np.asarray(blendshapes, dtype=np.float64).reshape(F, -1), 0.0, 1.0)
    col = {arkit_to_live_link(n): i for i, n in enumerate(names)}
    idx = [col.get(n, -1) for n in LIVE_LINK_BLENDSHAPES]
    ypr = head_yaw_pitch_roll(face_rotation) if face_rotation is not None else np.zeros((F, 3))
    buf = io.StringIO()
    buf.write(",".join(HEADER) + "\n")
    for f in range(F):
        vals = [f"{bs[f, i]:.8f}" if i >= 0 else "0.00000000" for i in idx]
        rots = [f"{v:.8f}" for v in ypr[f]] + ["0.00000000"] * 6
        buf.write(",".join([live_link_timecode(float(times_s[f])), str(BLENDSHAPE_COUNT)] + vals + rots) + "\n")
    write_text_atomic(path, buf.getvalue())
    meta = {"format": "Live Link Face CSV", "csv": os.path.basename(path), "frame_rate_hz": float(fps),
            "timecode": "HH:MM:SS:FF.fff, FF in 60ths of a second, fff thousandths of a 60th",
            "timecode_frames_per_second": TIMECODE_FRAMES_PER_SECOND, "frames": int(F),
            "start_s": float(times_s[0]) if F else 0.0, "blendshape_units": "weight in [0, 1]",
            "rotation_units": "radians"}
    write_text_atomic(Path(path).with_suffix(".json"), json.dumps(meta, indent=2) + "\n")


def read_expressions_csv(path: str | os.PathLike) -> tuple[list[str], np.ndarray, list[str]]:
    """Read a Live Link Face CSV: (timecodes, values (F, 61) after BlendShapeCount, column names)."""
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    if not rows or rows[0][:2] != ["Timecode", "BlendShapeCount"]:
        raise InputError(path, "not a Live Link Face CSV (first columns must be Timecode, BlendShapeCount)")
    names = rows[0][2:]
    vals = np.array([[float(v) for v in r[2:]] for r in rows[1:]], dtype=np.float64)
    return [r[0] for r in rows[1:]], vals.reshape(-1, len(names)), names
