"""A session's recordings opened for capture: the face video, the depth frames, the Kinect's colour
stream, and the map from each depth frame to the face frame nearest in time."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from hcap.camera import Camera, Rig
from hcap.errors import InputError
from hcap.io import open_depth, open_frames

log = logging.getLogger(__name__)


@dataclass
class Streams:
    """The opened recordings of a session; ``n``: the depth frames captured."""

    face: object
    depth: object
    kinect_color: object | None
    n: int


def open_streams(sess, max_frames: int | None) -> Streams:
    """The session's streams, each with a known frame rate (or timestamps).

    Raises:
        InputError: a stream whose frame rate is unknown, naming it.
    """
    face_src = open_frames(sess.face_video, fps=sess.face_fps, timestamps=sess.face_timestamps)
    depth_src = open_depth(sess.depth, scale_m=sess.depth_scale_m, fps=sess.kinect_fps, timestamps=sess.kinect_timestamps)
    if face_src.fps is None and face_src.timestamps is None:
        raise InputError(sess.face_video, "frame rate unknown: give [face] fps or timestamps in session.toml")
    kinect_color = None
    if sess.kinect_color is not None and sess.sync_offset_s is None:
        kinect_color = open_frames(sess.kinect_color, fps=sess.kinect_fps, timestamps=sess.kinect_timestamps)
    if depth_src.fps is None and depth_src.timestamps is None:
        if kinect_color is not None and kinect_color.fps:
            depth_src.fps = kinect_color.fps
        else:
            raise InputError(sess.depth, "frame rate unknown: give [kinect] fps or timestamps in session.toml")
    n = len(depth_src) if max_frames is None else min(len(depth_src), int(max_frames))
    return Streams(face_src, depth_src, kinect_color, n)


def source_size(src) -> tuple[int, int]:
    """(width, height) of a frame source's images."""
    if hasattr(src, "size"):
        return tuple(src.size)
    img = src.read(0)
    return (img.shape[1], img.shape[0])


def fit_rig_to_images(rig: Rig, color_size: tuple[int, int], depth_size: tuple[int, int], source: str) -> Rig:
    """The rig with its cameras rescaled to the recordings' sizes (views taken at another resolution
    of the same sensor, e.g. a Kinect's 640x480 colour/IR against its 320x240 depth)."""

    def fit(cam: Camera, size, what):
        if tuple(cam.size) == tuple(size):
            return cam
        ar_cam, ar_img = cam.size[0] / cam.size[1], size[0] / size[1]
        if abs(ar_cam - ar_img) > 0.01:
            raise InputError(source, f"the {what} camera was calibrated at {cam.size[0]}x{cam.size[1]} but the "
                                     f"recording is {size[0]}x{size[1]} (another aspect ratio)")
        log.info("%s camera: calibrated at %dx%d, recording %dx%d: intrinsics rescaled", what, *cam.size, *size)
        return cam.scaled(tuple(size))

    return Rig(fit(rig.color, color_size, "colour"), fit(rig.depth, depth_size, "depth"), rig.depth_from_color,
               rig.stereo_rms_px, rig.extra)




def face_frame_index(t_kinect: np.ndarray, clock, face_source) -> np.ndarray:
    """Index (F,) of the face frame nearest in time to each Kinect time (−1 outside the recording)."""
    t_face = np.asarray(clock.b_to_a(np.asarray(t_kinect, dtype=np.float64)))
    n = len(face_source)
    if face_source.timestamps is not None:
        ts = np.asarray(face_source.timestamps[:n])
        j = np.clip(np.searchsorted(ts, t_face), 1, n - 1)
        idx = np.where(np.abs(ts[j - 1] - t_face) <= np.abs(ts[j] - t_face), j - 1, j)
        period = np.median(np.diff(ts)) if n > 1 else 1.0
        inside = (t_face >= ts[0] - period / 2) & (t_face <= ts[-1] + period / 2)
    else:
        fps = face_source.fps
        idx = np.round(t_face * fps).astype(np.int64)
        inside = (idx >= 0) & (idx < n)
    return np.where(inside, idx, -1).astype(np.int64)


@dataclass
class KnownClock:
    """A clock map given in ``session.toml`` (``t_kinect = rate · t_face + offset_s``)."""

    offset_s: float
    rate: float = 1.0

    def b_to_a(self, t_b):
        return (np.asarray(t_b, dtype=np.float64) - self.offset_s) / self.rate
