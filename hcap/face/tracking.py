"""Landmark tracking through video: the one tracker of hcap (``hcap capture``, ``hcap landmarks track``, library users).

Per frame, :meth:`LandmarkTracker.update` takes the grey (or colour) image and an optional *hint*,
where the face should be (a box ``(x, y, w, h)`` or expected points (K, 2), e.g. the mean face
projected from the depth camera's head centre), and returns a :class:`TrackResult`: points,
box, score, whether the face is lost and why.

1. **Track**: the cascade runs in the box the detector would give the previous frame's shape (the
   box convention measured at the last detection, else the model's), starting from the mean shape
   placed by the previous shape's similarity (position, scale, roll): the head's motion carries
   over from frame to frame, the expression does not, so an error of one frame (a mouth read open)
   is not inherited by the next.  No face detector runs while the face is tracked.
2. **Check** (:meth:`LandmarkTracker.check`): the shape must be plausible (similarity-aligned
   residual to the mean shape ``<= max_residual``), inside the image, at least ``MIN_BOX_PX`` wide,
   show grey-level contrast ``>= min_contrast``, and, with a hint, lie within ``hint_max_offset``
   face sizes of it at a size within ``hint_max_scale`` of it.
3. **Re-detect** when the check fails (or every ``redetect_every`` frames): with a hint, the face
   detector runs in the hint's region grown ``roi_search`` times, on a copy scaled so the face is
   ``roi_face_px`` wide, and the hint box itself is tried last; without a hint (and with
   ``detect_without_hint``) the whole image is searched and the face nearest the last one is taken.
4. **Smooth** (``smoothing``): a One Euro filter (Casiez et al. 2012) on the shape's similarity
   (position, scale, rotation) and, apart, on its non-rigid part in the mean-shape frame: still
   faces stop jittering, fast motion passes with little lag (the cutoff rises with speed).  The
   next frame is placed by the raw shape (the filter never feeds the cascade).

Example:
    >>> from hcap.face.landmarks import LandmarkDetector      # doctest: +SKIP
    >>> tracker = LandmarkTracker(LandmarkDetector("default"))  # doctest: +SKIP
    >>> r = tracker.update(frame)                             # doctest: +SKIP
    >>> r.points.shape, r.lost, r.reason                      # doctest: +SKIP
    ((68, 2), False, '')
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np

from hcap.errors import InputError
from hcap.face.face_detect import BoxConvention, box_from_landmarks, box_relative_to_landmarks
from hcap.face.landmarks import MIN_BOX_PX, apply_similarity, similarity_to, to_gray_u8  # noqa: F401  (similarity_to: also this module's name)


@dataclasses.dataclass
class TrackResult:
    """One frame of :class:`LandmarkTracker`.

    ``points`` (L, 2) 0-based pixels (smoothed when smoothing is on) or None when lost;
    ``raw_points`` the cascade's own output; ``box`` (4,) the box the cascade ran in; ``score``
    in [0, 1], ``1 - residual / max_residual`` (0 when lost); ``lost`` and ``reason`` (``""``,
    ``"no face found"``, ``"implausible shape"``, ``"left the image"``, ``"too small"``,
    ``"low contrast"``, ``"away from the hint"``); ``redetected`` when the detector ran this frame.
    """

    points: np.ndarray | None
    raw_points: np.ndarray | None
    box: np.ndarray | None
    score: float
    lost: bool
    reason: str
    redetected: bool
    residual: float


class OneEuroFilter:
    """One Euro filter (Casiez, Roussel & Vogel, CHI 2012) of arrays, one sample a frame.

    Cutoff ``min_cutoff + beta * |speed|`` (cycles a frame), speed low-passed at ``d_cutoff``.

    >>> f = OneEuroFilter(min_cutoff=0.05, beta=0.0)
    >>> [round(float(f(np.array(v))), 3) for v in (0.0, 1.0, 1.0)]
    [0.0, 0.239, 0.421]
    """

    def __init__(self, min_cutoff: float, beta: float, d_cutoff: float = 0.2):
        self.min_cutoff, self.beta, self.d_cutoff = min_cutoff, beta, d_cutoff
        self.reset()

    def reset(self) -> None:
        self._x = self._dx = None

    @staticmethod
    def _alpha(cutoff):
        tau = 1.0 / (2 * math.pi * cutoff)
        return 1.0 / (1.0 + tau)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, np.float64)
        if self._x is None:
            self._x, self._dx = x.copy(), np.zeros_like(x)
            return x.copy()
        a_d = self._alpha(self.d_cutoff)
        self._dx = a_d * (x - self._x) + (1 - a_d) * self._dx
        a = self._alpha(self.min_cutoff + self.beta * np.abs(self._dx))
        self._x = a * x + (1 - a) * self._x
        return self._x.copy()


class ShapeSmoother:
    """One Euro smoothing of a shape's similarity and, apart, of its non-rigid part (mean-shape frame).

    ``rigid`` and ``local`` are the (min_cutoff, beta) of the two filters; speeds are in pixels
    (similarity: translation, and scale/rotation times the face size) and mean-shape units times
    the face size for the non-rigid part, so the settings do not depend on the face's size.
    """

    def __init__(self, mean_shape: np.ndarray, rigid=(0.08, 0.4), local=(0.03, 0.05)):
        self.mean_c = np.asarray(mean_shape, np.float64) - np.asarray(mean_shape, np.float64).mean(0)
        self.size = float(np.sqrt((self.mean_c ** 2).sum(1).mean()))
        self.rigid = OneEuroFilter(*rigid)
        self.local = OneEuroFilter(*local)

    def reset(self) -> None:
        self.rigid.reset()
        self.local.reset()

    def __call__(self, pts: np.ndarray) -> np.ndarray:
        s = similarity_to(self.mean_c, pts)
        scale = math.hypot(s[0], s[1])
        # the non-rigid part: the shape brought back to the mean's frame, in face-size pixels
        a, b = s[0] / scale ** 2, -s[1] / scale ** 2
        d = pts - s[2:]
        local = np.stack([a * d[:, 0] - b * d[:, 1], b * d[:, 0] + a * d[:, 1]], axis=1)
        face_px = scale * self.size
        local_f = self.local(local * face_px) / face_px
        # similarity in pixels: (a, b) times the face size so rotation/scale speeds read as pixels
        sf = self.rigid(np.r_[s[:2] * self.size, s[2:]])
        sf[:2] /= self.size
        return apply_similarity(sf, local_f)


class LandmarkTracker:
    """Follows one face through frames (see the module docstring for the steps).

    Args:
        detector: a :class:`hcap.face.landmarks.LandmarkDetector`.
        max_residual: shape-plausibility limit (relative RMS to the similarity-aligned mean
            shape).  Annotated 300-W faces: median 0.14, 99.9th percentile 0.35; random points ~1.
            0.45 flags only shapes no face has; capture uses 0.25 (its hint catches the rest).
        min_contrast: grey-level standard deviation the landmarks' region must show (a cascade
            started on a blank wall keeps a plausible shape); 0 disables.  Capture: 8.
        hint_max_offset, hint_max_scale: with a hint, the shape's centre must lie within
            ``hint_max_offset`` hint sizes of the hint's and its size within this factor of the
            hint's.  Capture: 0.35 and 1.4.
        redetect_every: also re-detect every this many frames (0: only when lost).
        roi_search: with a hint, the face detector searches the hint grown this many times (0: the
            hint box alone is tried).
        roi_face_px: ... on a copy scaled so the face is this wide (0: full resolution).
        detect_without_hint: search the whole image when lost and no hint is given (capture: False;
            it always has a hint when it re-detects).
        track_box: ``"detection"`` tracks with the box convention measured on the face at its last
            detection, ``"model"`` with the model's stored convention (capture's behaviour).
        smoothing: One Euro smoothing of the output (:class:`ShapeSmoother`); the cascade is
            still placed by the raw shape.  ``hcap landmarks track``: on; capture: off.
        smooth_rigid, smooth_local: (min_cutoff, beta) of the two filters, cycles a frame.
            Measured on the real talking-face video's first 1200 frames, its raw track (jitter
            1.18 %; figures in % of the eye distance, lag of the mouth opening behind MediaPipe
            Face Mesh's in frames): local (0.03, 0.05) jitter 0.21, mouth lag 0.8, 0.93 behind
            the raw points (median); (0.05, 0.05) 0.28, 0.7, 0.85; (0.05, 0.2) 0.35, 0.4, 0.78.
            Each brings the track closer to MediaPipe's points (1.21-1.23 % against the raw
            track's 1.30 %, inner 51 points, each point's mean offset removed): it removes noise,
            not motion.
        track_start: where each tracked frame's cascade starts.  ``"aligned"`` (default): the
            mean shape under the previous shape's similarity (position, size and roll);
            ``"mean"``: the mean shape in the tracking box, as a detection does (capture's; the
            same figures on the talking-face video, upright faces); ``"previous"``: the previous
            shape itself, which inherits its errors: on that video it drifts to 4.7 % from
            MediaPipe's points against 1.2 %, its mouth opening correlates 0.35 with MediaPipe's
            against 0.92 (on the simulated long-focus face 8.7 % inter-ocular against 5.9 %).
        flip_average: also run the cascade on the mirrored frame and average (one onnxruntime
            call, ~2x the cascade's time): raw jitter 1.18 -> 0.85 %, smoothed 0.21 -> 0.15 %.
    """

    def __init__(self, detector, max_residual: float = 0.45, min_contrast: float = 0.0, hint_max_offset: float = 0.35,
                 hint_max_scale: float = 1.4, redetect_every: int = 0, roi_search: float = 3.0, roi_face_px: float = 96.0,
                 detect_without_hint: bool = True, track_box: str = "detection", smoothing: bool = True,
                 smooth_rigid: tuple = (0.08, 0.4), smooth_local: tuple = (0.03, 0.05), track_start: str = "aligned",
                 flip_average: bool = False):
        if track_box not in ("detection", "model"):
            raise ValueError(f"track_box must be 'detection' or 'model', not {track_box!r}")
        if track_start not in ("aligned", "mean", "previous"):
            raise ValueError(f"track_start must be 'aligned', 'mean' or 'previous', not {track_start!r}")
        self.detector = detector
        self.max_residual = max_residual
        self.min_contrast = min_contrast
        self.hint_max_offset, self.hint_max_scale = hint_max_offset, hint_max_scale
        self.redetect_every = redetect_every
        self.roi_search, self.roi_face_px = roi_search, roi_face_px
        self.detect_without_hint = detect_without_hint
        self.track_box = track_box
        self.smoothing = smoothing
        self.track_start, self.flip_average = track_start, bool(flip_average)
        self._smoother = ShapeSmoother(detector.mean_shape, smooth_rigid, smooth_local)
        self.reset()

    def reset(self) -> None:
        """Forget the face (the next frame re-detects)."""
        self._points: np.ndarray | None = None
        self._conv: BoxConvention | None = None
        self._since_detect = 0
        self._smoother.reset()

    def state(self) -> dict:
        """What a resumed run needs (npz-friendly arrays): the last raw shape (L, 2) and the
        tracking box convention ``[offset_x, offset_y, scale]``, NaN where there is none."""
        n = self.detector.n_points
        conv = np.full(3, np.nan) if self._conv is None else np.array([*self._conv.offset, self._conv.scale])
        return {"points": np.full((n, 2), np.nan) if self._points is None else np.asarray(self._points, np.float64),
                "track_conv": conv, "since_detect": np.array(self._since_detect)}

    def set_state(self, state: dict) -> None:
        """Resume from :meth:`state` (the smoother restarts)."""
        pts, conv = np.asarray(state["points"], np.float64), np.asarray(state["track_conv"], np.float64)
        self._points = pts if np.all(np.isfinite(pts)) else None
        self._conv = BoxConvention(offset=(float(conv[0]), float(conv[1])), scale=float(conv[2])) \
            if np.all(np.isfinite(conv)) else None
        self._since_detect = int(state.get("since_detect", 0))
        self._smoother.reset()

    # ------------------------------------------------------------------------------- pieces
    def tracking_box(self, points: np.ndarray) -> np.ndarray:
        """The box (4,) float32 the cascade tracks ``points`` in."""
        if self._conv is not None:
            return box_from_landmarks(points, self._conv).astype(np.float32)
        return self.detector.box_from_points(points).astype(np.float32)

    def check(self, pts: np.ndarray | None, gray: np.ndarray, hint_pts: np.ndarray | None = None) -> tuple[str, float]:
        """(reason, residual): ``""`` when ``pts`` is a face worth keeping, else why not."""
        if pts is None or not np.all(np.isfinite(pts)):
            return "no face found", float("nan")
        res = float(self.detector.shape_residual(np.asarray(pts)[None])[0])
        h, w = gray.shape
        if res > self.max_residual:
            return "implausible shape", res
        if not (np.all(pts >= 0) and np.all(pts[:, 0] < w) and np.all(pts[:, 1] < h)):
            return "left the image", res
        if self.detector.box_from_points(pts)[2] < MIN_BOX_PX:
            return "too small", res
        if self.min_contrast > 0:
            x0, y0 = np.floor(pts.min(0)).astype(int)
            x1, y1 = np.ceil(pts.max(0)).astype(int) + 1
            if float(gray[y0:y1, x0:x1].std()) < self.min_contrast:
                return "low contrast", res
        if hint_pts is not None:
            size = max(float(np.ptp(pts[:, 0])), float(np.ptp(pts[:, 1])), 1.0)
            want = max(float(np.ptp(hint_pts[:, 0])), float(np.ptp(hint_pts[:, 1])), 1.0)
            if (float(np.linalg.norm(pts.mean(0) - hint_pts.mean(0))) > self.hint_max_offset * want
                    or not 1.0 / self.hint_max_scale <= size / want <= self.hint_max_scale):
                return "away from the hint", res
        return "", res

    def _fit(self, gray, box, init=None):
        """The cascade in ``box``: from the mean shape placed in it (``init`` None: a new face, or
        ``track_start="mean"``), or tracking from ``init`` (L, 2), the previous shape, as
        ``track_start`` says."""
        box = np.asarray(box, np.float32)[None]
        if init is not None and self.track_start == "mean":
            init = None
        if init is not None:
            init = np.asarray(init, np.float64)
            if self.track_start == "aligned":   # the mean shape under the previous shape's similarity
                init = apply_similarity(similarity_to(self._smoother.mean_c, init), self._smoother.mean_c)
            init = init[None]
        try:
            return self.detector.fit(gray, box, init=init, flip_average=self.flip_average)[0]
        except InputError:
            return None   # the box left the image or became too small

    def boxes_in_roi(self, gray: np.ndarray, roi: np.ndarray) -> list[np.ndarray]:
        """Face boxes (at most one) the model's face detector finds in ``roi`` grown ``roi_search`` times, nearest its centre."""
        find = getattr(self.detector, "detect_faces", None)
        if find is None or self.roi_search <= 0:
            return []
        h, w = gray.shape
        c = roi[:2] + roi[2:] / 2
        half = roi[2:] * self.roi_search / 2
        x0, y0 = np.maximum(0, np.floor(c - half)).astype(int)
        x1, y1 = np.minimum([w, h], np.ceil(c + half)).astype(int)
        if x1 - x0 < 24 or y1 - y0 < 24:
            return []
        crop = gray[y0:y1, x0:x1]
        scale = min(1.0, self.roi_face_px / max(float(roi[2]), 1.0)) if self.roi_face_px > 0 else 1.0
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

    def _hint(self, hint):
        """(hint points (K, 2) or None, hint box (4,) or None) from a box (4,) or points (K, 2)."""
        if hint is None:
            return None, None
        h = np.asarray(hint, np.float64)
        if h.shape == (4,):   # a box: its corners stand for the face's extent
            x, y, w, hh = h
            return np.array([[x, y], [x + w, y], [x, y + hh], [x + w, y + hh]]), h.astype(np.float32)
        if h.ndim == 2 and h.shape[1] == 2:
            return h, self.detector.box_from_points(h).astype(np.float32)
        raise ValueError(f"hint must be a box (4,) or points (K, 2), got {h.shape}")

    # ------------------------------------------------------------------------------- per frame
    def update(self, image, hint=None, frame: int | None = None) -> TrackResult:
        """Track one frame; ``hint``: where the face should be, a box (4,) or points (K, 2), or None.

        ``frame``: the frame's index; with it the periodic re-detection runs on frames
        ``frame % redetect_every == 0`` (capture's schedule), without it every ``redetect_every``
        frames since the last detection.
        """
        gray = to_gray_u8(image)
        hint_pts, hint_box = self._hint(hint)
        if frame is not None:
            periodic = self.redetect_every > 0 and frame % self.redetect_every == 0
        else:
            periodic = self.redetect_every > 0 and self._since_detect >= self.redetect_every
        reason, res, box, pts = "no face found", float("nan"), None, None
        if self._points is not None and not periodic:
            box = self.tracking_box(self._points)
            pts = self._fit(gray, box, self._points)
            reason, res = self.check(pts, gray, hint_pts)
            if not reason:
                return self._keep(pts, box, res, redetected=False)
        self._since_detect = 0
        candidates: list[np.ndarray] = []
        if hint_box is not None:
            candidates = self.boxes_in_roi(gray, hint_box) + [hint_box]
        elif self.detect_without_hint:
            found = self.detector.detect_faces(gray)
            if len(found) and self._points is not None:   # the face nearest the last one first
                c = self._points.mean(axis=0)
                found = found[np.argsort(np.linalg.norm(found[:, :2] + found[:, 2:] / 2 - c, axis=1), kind="stable")]
            candidates = [b.astype(np.float32) for b in found[:3]]
        for k, box in enumerate(candidates):
            pts = self._fit(gray, box)
            reason, res = self.check(pts, gray, hint_pts)
            if not reason:
                detected = hint_box is None or k < len(candidates) - 1   # a detector's box, not the hint itself
                self._conv = self._measured_convention(box, pts) if detected and self.track_box == "detection" else None
                return self._keep(pts, box, res, redetected=True)
        self._points = None
        self._smoother.reset()
        return TrackResult(None, pts, box, 0.0, True, reason, True, res)

    def _measured_convention(self, box, pts) -> BoxConvention:
        off, sc = box_relative_to_landmarks(np.asarray(box, np.float64), pts)
        return BoxConvention(offset=(float(off[0]), float(off[1])), scale=float(sc))

    def _keep(self, pts, box, res, redetected: bool) -> TrackResult:
        self._points = pts
        self._since_detect += 1
        out = self._smoother(pts) if self.smoothing else pts
        score = float(max(0.0, 1.0 - res / self.max_residual))
        return TrackResult(out.astype(np.float32), pts, np.asarray(box, np.float32), score, False, "", redetected, res)


def landmark_jitter(points: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """Frame-to-frame jitter (P,) of a landmark track (T, L, 2) of 68-point shapes, as fractions of the inter-ocular distance.

    For each consecutive pair of valid frames: the least-squares similarity taking frame t onto
    frame t + 1 is removed (head motion), and the mean remaining point motion is divided by the
    inter-ocular distance (outer eye corners, points 37 and 46) of frame t.  Its median is the
    usual figure; a still, perfect track scores 0.

    >>> rng = np.random.default_rng(0); base = rng.uniform(0, 100, (68, 2))
    >>> moving = np.stack([base + [k, 0] for k in range(5)])     # pure translation
    >>> float(landmark_jitter(moving).max()) < 1e-12
    True
    """
    pts = np.asarray(points, np.float64)
    ok = np.all(np.isfinite(pts), axis=(1, 2)) if valid is None else np.asarray(valid, bool)
    out = []
    for t in range(len(pts) - 1):
        if not (ok[t] and ok[t + 1]):
            continue
        a, b = pts[t], pts[t + 1]
        s = similarity_to(a, b)
        moved = apply_similarity(s, a - a.mean(0))
        iod = float(np.linalg.norm(a[36] - a[45]))
        out.append(float(np.linalg.norm(b - moved, axis=1).mean()) / max(iod, 1e-9))
    return np.asarray(out)
