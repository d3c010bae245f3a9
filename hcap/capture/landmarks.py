"""The 68 landmarks through the face video, checked against where the depth camera puts the head.

Each frame the shape is tracked from the previous frame's; when it is lost (or on a periodic
re-detection) the model's face detector searches the region where the mean face, placed at the depth
head centre and turned as the body's head, projects into the colour camera, and the landmarks are fitted
from the box found there (or from that region's own box).  A shape is kept only while it looks like a
face where the depth says the head is (:func:`landmarks_ok`).
"""

from __future__ import annotations

import cv2
import numpy as np

from hcap.capture.config import LandmarkTrackConfig
from hcap.errors import InputError
from hcap.face.face_detect import BoxConvention, box_from_landmarks, box_relative_to_landmarks
from hcap.face.landmarks import MIN_BOX_PX


class HeadGuidedLandmarks:
    """The landmark tracking state of a take: the last shape and the box convention measured on this
    face at its last detection (offset x, offset y, scale; NaN: the model's own)."""

    def __init__(self, detector, config: LandmarkTrackConfig):
        self.detector = detector
        self.config = config
        self.previous: np.ndarray | None = None
        self.box_convention = np.full(3, np.nan)

    def restore(self, landmarks: np.ndarray, ok: bool, box_convention: np.ndarray) -> None:
        """Go on from a finished frame's saved state (a resumed run)."""
        self.box_convention = box_convention
        self.previous = landmarks if ok else None

    def step(self, gray: np.ndarray, expected: np.ndarray | None, k: int) -> tuple[np.ndarray | None, bool, bool]:
        """The landmarks (68, 2) of frame ``k`` (None when lost), whether they are kept, and whether the
        face was re-detected.  ``expected``: the mean face's projection at the depth head (None: unknown)."""
        cfg, det = self.config, self.detector
        pts, ok, redetected = None, False, False
        periodic = cfg.redetect_every > 0 and k % cfg.redetect_every == 0
        if self.previous is not None and not periodic:
            box = tracking_box(det, self.previous, self.box_convention)
            cand = fit_landmarks(det, gray, box, self.previous)
            ok = landmarks_ok(det, cand, gray, expected, cfg)
            pts = cand if ok else None
        if not ok and expected is not None:
            roi = det.box_from_points(expected).astype(np.float32)
            # The model's own face detector inside the ROI gives boxes of its training convention; the
            # ROI box itself (the convention applied to the projected mean face) is the fallback.
            found = boxes_in_roi(det, gray, roi, cfg)
            for box in found + [roi]:
                cand = fit_landmarks(det, gray, box, None)
                ok = landmarks_ok(det, cand, gray, expected, cfg)
                if ok:
                    break
            pts = cand if ok else None
            redetected = True
            # Track with boxes placed as the detector placed this one (the convention measured on this
            # face), or the model's stored convention after a fallback.
            self.box_convention = np.full(3, np.nan)
            if ok and found and box is found[0]:
                off, sc = box_relative_to_landmarks(box, pts)
                self.box_convention = np.array([off[0], off[1], sc])
        self.previous = pts
        return pts, ok, redetected


def fit_landmarks(detector, gray: np.ndarray, box: np.ndarray, init) -> np.ndarray | None:
    """The cascade's landmarks (68, 2) in ``box`` (from ``init`` when given); None when the box left
    the image or became too small (the face is lost)."""
    try:
        return detector.fit(gray, box[None], init=None if init is None else np.asarray(init)[None])[0]
    except InputError:
        return None


def tracking_box(detector, pts: np.ndarray, conv: np.ndarray) -> np.ndarray:
    """The box (4,) to track ``pts`` with: by the convention measured at the last detection, else
    the model's own."""
    if np.all(np.isfinite(conv)):
        return box_from_landmarks(pts, BoxConvention(offset=(float(conv[0]), float(conv[1])), scale=float(conv[2]))).astype(np.float32)
    return detector.box_from_points(pts).astype(np.float32)


def boxes_in_roi(detector, gray: np.ndarray, roi: np.ndarray, cfg: LandmarkTrackConfig) -> list[np.ndarray]:
    """Face boxes (at most one) the detector's own face detector finds in the ROI grown by
    ``cfg.roi_search``, nearest the ROI's centre first; [] when it has none or finds none."""
    find = getattr(detector, "detect_faces", None)
    if find is None or cfg.roi_search <= 0:
        return []
    h, w = gray.shape
    c = roi[:2] + roi[2:] / 2
    half = roi[2:] * cfg.roi_search / 2
    x0, y0 = np.maximum(0, np.floor(c - half)).astype(int)
    x1, y1 = np.minimum([w, h], np.ceil(c + half)).astype(int)
    if x1 - x0 < 24 or y1 - y0 < 24:
        return []
    crop = gray[y0:y1, x0:x1]
    # The face's size is known from the ROI: search a copy scaled so the face is ~cfg.roi_face_px
    # wide (a face detector's cost grows with the pixels it scans).
    scale = min(1.0, cfg.roi_face_px / max(float(roi[2]), 1.0)) if cfg.roi_face_px > 0 else 1.0
    if scale < 1.0:
        crop = cv2.resize(crop, (max(24, round(crop.shape[1] * scale)), max(24, round(crop.shape[0] * scale))),
                          interpolation=cv2.INTER_AREA)
        scale = crop.shape[1] / (x1 - x0)
    boxes = np.asarray(find(np.ascontiguousarray(crop)), dtype=np.float32).reshape(-1, 4)
    if len(boxes) == 0:
        return []
    boxes /= scale
    boxes[:, :2] += [x0, y0]
    d = np.linalg.norm(boxes[:, :2] + boxes[:, 2:] / 2 - c, axis=1)
    return [boxes[int(np.argmin(d))]]


def landmarks_ok(detector, pts, gray: np.ndarray, expected, cfg: LandmarkTrackConfig) -> bool:
    """Whether ``pts`` are a face's landmarks where the depth head says the face is: a face-like
    shape inside the image, large enough, over a region with contrast, and (given ``expected``, the
    mean face at the depth head) near it at about its size."""
    if pts is None or not np.all(np.isfinite(pts)):
        return False
    res = float(detector.shape_residual(np.asarray(pts)[None])[0])
    box = detector.box_from_points(pts)
    h, w = gray.shape
    inside = bool(np.all(pts >= 0) and np.all(pts[:, 0] < w) and np.all(pts[:, 1] < h))
    ok = res <= cfg.max_residual and inside and box[2] >= MIN_BOX_PX
    if ok:
        # A cascade started from the previous shape keeps a plausible shape even on an empty image
        # (it barely moves): the face's region must show some contrast.
        x0, y0 = np.floor(pts.min(0)).astype(int)
        x1, y1 = np.ceil(pts.max(0)).astype(int) + 1
        ok = float(gray[y0:y1, x0:x1].std()) >= cfg.min_face_contrast
    if ok and expected is not None:
        size = max(float(np.ptp(pts[:, 0])), float(np.ptp(pts[:, 1])), 1.0)
        want = max(float(np.ptp(expected[:, 0])), float(np.ptp(expected[:, 1])), 1.0)
        ok = (float(np.linalg.norm(pts.mean(0) - expected.mean(0))) <= cfg.max_offset * want
              and 1.0 / cfg.max_scale <= size / want <= cfg.max_scale)
    return ok
