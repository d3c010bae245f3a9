"""``expressions.csv`` as Epic's Live Link Face app writes it.

Live Link Face (iOS) exports a take as a CSV with one row per frame::

    Timecode,BlendShapeCount,EyeBlinkLeft,EyeLookDownLeft,...,TongueOut,HeadYaw,HeadPitch,HeadRoll,
    LeftEyeYaw,LeftEyePitch,LeftEyeRoll,RightEyeYaw,RightEyePitch,RightEyeRoll
    00:00:00:00.000,61,0.0123,...

* ``Timecode`` is ``HH:MM:SS:FF.mmm``: hours, minutes, seconds, the frame within the second at the
  take's frame rate, and the sub-frame part in thousandths;
* ``BlendShapeCount`` is 61: the 52 ARKit blendshapes plus 9 rotations (head, left eye, right eye);
* the 52 blendshapes follow ARKit's ``ARFaceAnchor.BlendShapeLocation`` order as the app streams
  them (note JawRight before JawLeft and MouthRight before MouthLeft), names in PascalCase, values
  in [0, 1];
* then HeadYaw, HeadPitch, HeadRoll and the two eyes' Yaw, Pitch, Roll, in radians.

The column order was taken from open importers of the app's files (Blender, Unreal, Dart/Flutter
and Python readers agree on it).  hcap estimates no eye rotation: those six columns are 0.
"""

from __future__ import annotations

import io
import math
import os

import numpy as np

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


def live_link_timecode(t_s: float, fps: float) -> str:
    """``HH:MM:SS:FF.mmm`` of time ``t_s`` (seconds) at frame rate ``fps``.

    Example:
        >>> live_link_timecode(0.0, 30), live_link_timecode(3661.5, 30), live_link_timecode(1 / 60, 30)
        ('00:00:00:00.000', '01:01:01:15.000', '00:00:00:00.500')
    """
    frames_total = t_s * fps
    whole = math.floor(frames_total + 1e-9)
    sub = frames_total - whole
    per_s = max(1, int(round(fps)))
    ff = whole % per_s
    secs = whole // per_s
    h, rem = divmod(int(secs), 3600)
    m, s = divmod(rem, 60)
    ms = min(999, int(round(max(sub, 0.0) * 1000)))
    return f"{h:02d}:{m:02d}:{s:02d}:{int(ff):02d}.{ms:03d}"


def arkit_to_live_link(name: str) -> str:
    """ARKit's camelCase name -> the app's PascalCase column (``jawOpen`` -> ``JawOpen``)."""
    return name[:1].upper() + name[1:]


def head_yaw_pitch_roll(face_rotation: np.ndarray) -> np.ndarray:
    """(F, 3) yaw, pitch, roll in radians of face rotations (F, 3, 3) (face model -> camera, hcap's
    camera convention), as ARKit reports a head relative to the camera: yaw about the head's up
    axis, pitch about its right axis, roll about its forward axis (Y-X-Z order)."""
    from scipy.spatial.transform import Rotation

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
        fps: the frame rate the timecode counts frames in.
    """
    from hcap.io.atomic import write_text_atomic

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
        buf.write(",".join([live_link_timecode(float(times_s[f]), fps), str(BLENDSHAPE_COUNT)] + vals + rots) + "\n")
    write_text_atomic(path, buf.getvalue())


def read_expressions_csv(path: str | os.PathLike) -> tuple[list[str], np.ndarray, list[str]]:
    """Read a Live Link Face CSV: (timecodes, values (F, 61) after BlendShapeCount, column names)."""
    import csv

    from hcap.errors import InputError

    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    if not rows or rows[0][:2] != ["Timecode", "BlendShapeCount"]:
        raise InputError(path, "not a Live Link Face CSV (first columns must be Timecode, BlendShapeCount)")
    names = rows[0][2:]
    vals = np.array([[float(v) for v in r[2:]] for r in rows[1:]], dtype=np.float64)
    return [r[0] for r in rows[1:]], vals.reshape(-1, len(names)), names
