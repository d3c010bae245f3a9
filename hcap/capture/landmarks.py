"""The 68 landmarks through the face video, guided by where the depth camera puts the head: the one
landmark tracker (:class:`hcap.face.tracking.LandmarkTracker`) with capture's settings.

Each frame the shape is tracked from the previous frame's; when it is lost (or on a periodic
re-detection) the face detector searches the region where the mean face, placed at the depth head
centre and turned as the body's head, projects into the colour camera.  A shape is kept only while it
looks like a face where the depth says the head is.
"""

from __future__ import annotations

from hcap.capture.config import LandmarkTrackConfig
from hcap.face.tracking import LandmarkTracker


def head_guided_tracker(detector, config: LandmarkTrackConfig) -> LandmarkTracker:
    """The landmark tracker capture runs: re-detection only where the depth head projects (a hint is
    always given), each frame's cascade started from the mean shape in the box the model's detector
    would give the previous frame's shape (a detection without the detector: no drift), no smoothing
    (the face fit and its temporal term smooth)."""
    c = config
    return LandmarkTracker(detector, max_residual=c.max_residual, min_contrast=c.min_face_contrast,
                           hint_max_offset=c.max_offset, hint_max_scale=c.max_scale, redetect_every=c.redetect_every,
                           roi_search=c.roi_search, roi_face_px=c.roi_face_px, detect_without_hint=False,
                           track_box="model", track_start="mean", smoothing=False)
