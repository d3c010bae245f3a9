"""Face boxes for the landmark regressor: OpenCV's Haar cascade, and the box convention.

A landmark regressor only works with the boxes it was trained on: it starts from the mean shape
placed in the box, so a detector that puts its box 10 % lower or larger than the training
detector's shifts every estimate.  Training and runtime therefore use the same detector, with the
same parameters, and the model stores the convention (:class:`BoxConvention`): which detector, its
parameters, and where its box lies relative to the landmarks (measured on the training set), so a
box can also be derived from landmarks (training faces the detector missed; tracking).

Boxes are ``(x, y, w, h)`` in 0-based pixels, float.

Example:
    >>> import numpy as np
    >>> conv = BoxConvention(offset=(0.0, 0.1), scale=1.2)
    >>> pts = np.array([[10.0, 10.0], [30.0, 10.0], [20.0, 30.0]])
    >>> box_from_landmarks(pts, conv).round(2).tolist()
    [8.0, 10.4, 24.0, 24.0]
"""

from __future__ import annotations

import dataclasses
import importlib.util
import logging
import os
import threading
from pathlib import Path

import cv2
import numpy as np

# Haar parameters.  scale_factor 1.1 and min_neighbors 5 are OpenCV's documented defaults for the
# frontal-face cascade: fewer neighbours gives more false boxes, a larger factor misses scales.
# min_size 40 px: below that the 68 points are less than 2 px apart and the regressor cannot work.
HAAR_CASCADE = "haarcascade_frontalface_default.xml"
# dlib's HOG + linear SVM frontal-face detector (dlib.get_frontal_face_detector(); built into the
# dlib-bin wheel, no model file).  Its boxes sit closer to the landmarks than Haar's (box scale
# spread across 300-W faces: see docs/landmarks.md), which is what a regressor starting from the
# mean shape in the box needs.  min_size filters its boxes as for Haar.
DLIB_HOG = "dlib-hog:frontal_face_detector"


@dataclasses.dataclass(frozen=True)
class BoxConvention:
    """Where a detector puts its square box relative to the landmarks.

    The box side is ``scale`` times the landmark size (the square root of the area of the
    landmarks' bounding box), and the box centre is the centre of the landmarks' bounding box plus
    ``offset`` times the box side.  Measured on the training faces (medians), stored in the model.
    """

    detector: str = "opencv-haar:" + HAAR_CASCADE
    scale_factor: float = 1.1
    min_neighbors: int = 5
    min_size: int = 40
    offset: tuple[float, float] = (0.0, 0.0)
    scale: float = 1.0
    # dlib HOG only: times the image is doubled before the search (0: faces from ~80 px; each
    # doubling halves that and costs ~3.5x the time).
    upsample: int = 0

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "BoxConvention":
        d = dict(d)
        d["offset"] = tuple(float(v) for v in d.get("offset", (0.0, 0.0)))
        return cls(**d)

    @property
    def kind(self) -> str:
        """``"opencv-haar"`` or ``"dlib-hog"``: the part of ``detector`` before the colon."""
        return self.detector.split(":", 1)[0]


# Smallest face box kept when the HOG search upsamples (DlibHogFaceDetector.retry_upsample): a face
# 20 px between the outer eye corners has a HOG box of ~45 px; one doubling finds boxes from ~40 px.
SMALL_FACE_PX = 36.0

# The upsampled search also runs when every face found is narrower than this: HOG's 80 px window at
# its limit places boxes worse than the doubled image does (LFPW test faces shrunk to 32 px between
# the outer eye corners, boxes ~73 px: NME 8.41 % -> 5.02 % on 100 faces with a 100 px rule).  90 px
# leaves faces scaled to 96 px (capture's ROI search) to one pass.
RETRY_BELOW_PX = 90.0
# SVM score threshold of the upsampled pass (dlib's adjust_threshold; the first pass keeps dlib's 0).
# Small faces score lower: of the 224 LFPW test faces shrunk to 32 px between the outer eye corners,
# 8 had no box scoring above 0, 6 of them one above -0.2 (found 96.4 -> 98.7 %).  The highest-scoring
# box on any depth image or Kinect object frame in the shared data scores -0.42 in this pass.
RETRY_THRESHOLD = -0.2

HOG_CONVENTION = BoxConvention(detector=DLIB_HOG, scale_factor=0.0, min_neighbors=0, min_size=40)


def landmark_extent(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre of the bounding box of ``points`` (L, 2) and its size (sqrt of the area)."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    w, h = np.maximum(hi - lo, 1e-6)
    return (lo + hi) / 2.0, float(np.sqrt(w * h))


def box_from_landmarks(points: np.ndarray, conv: BoxConvention) -> np.ndarray:
    """The box ``conv``'s detector would have put around a face with landmarks ``points`` (L, 2)."""
    centre, size = landmark_extent(np.asarray(points, dtype=np.float64))
    side = conv.scale * size
    cx, cy = centre + np.asarray(conv.offset) * side
    return np.array([cx - side / 2, cy - side / 2, side, side])


def convert_box(box: np.ndarray, src: BoxConvention, dst: BoxConvention) -> np.ndarray:
    """The box (4,) detector ``dst`` would give the face that detector ``src`` boxed as ``box``.

    Through the landmarks' extent both conventions describe: src's box -> landmark centre and size
    -> dst's box.  Used to run a model on a fallback detector's boxes.

    >>> a, b = BoxConvention(offset=(0.0, -0.1), scale=1.2), BoxConvention(offset=(0.0, 0.1), scale=1.0)
    >>> convert_box(np.array([0.0, 0.0, 120.0, 120.0]), a, b).round(2).tolist()
    [10.0, 32.0, 100.0, 100.0]
    """
    x, y, w, h = np.asarray(box, dtype=np.float64)
    side = np.sqrt(w * h)
    size = side / src.scale
    centre = np.array([x + w / 2, y + h / 2]) - np.asarray(src.offset) * side
    new = dst.scale * size
    cx, cy = centre + np.asarray(dst.offset) * new
    return np.array([cx - new / 2, cy - new / 2, new, new])


def box_relative_to_landmarks(box: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, float]:
    """(offset, scale) of ``box`` relative to ``points``, as in :class:`BoxConvention`."""
    centre, size = landmark_extent(points)
    x, y, w, h = box
    side = float(np.sqrt(w * h))
    offset = (np.array([x + w / 2, y + h / 2]) - centre) / side
    return offset, side / size


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two ``(x, y, w, h)`` boxes.

    >>> iou(np.array([0, 0, 10, 10]), np.array([5, 0, 10, 10]))
    0.3333333333333333
    """
    x0, y0 = max(a[0], b[0]), max(a[1], b[1])
    x1, y1 = min(a[0] + a[2], b[0] + b[2]), min(a[1] + a[3], b[1] + b[3])
    inter = max(0.0, x1 - x0) * max(0.0, y1 - y0)
    union = a[2] * a[3] + b[2] * b[3] - inter
    return float(inter / union) if union > 0 else 0.0


def match_detection(boxes: np.ndarray, points: np.ndarray, conv: BoxConvention | None = None) -> int | None:
    """Index of the detection in ``boxes`` (K, 4) that belongs to the face with landmarks ``points``.

    A detection belongs to the face when it contains the landmarks' centre and its side is within a
    factor 2 of the landmark size; among those the best IoU with the box the convention predicts
    wins (with no convention yet: with the landmarks' bounding box).  None when nothing fits.
    """
    if len(boxes) == 0:
        return None
    centre, size = landmark_extent(points)
    ref = box_from_landmarks(points, conv) if conv is not None else np.array(
        [centre[0] - size / 2, centre[1] - size / 2, size, size])
    best, best_iou = None, 0.0
    for k, (x, y, w, h) in enumerate(boxes):
        if not (x <= centre[0] <= x + w and y <= centre[1] <= y + h):
            continue
        side = np.sqrt(w * h)
        if not (0.5 * size <= side <= 2.0 * size * (conv.scale if conv else 1.0)):
            continue
        v = iou(np.asarray(boxes[k], float), ref)
        if v > best_iou:
            best, best_iou = k, v
    return best


_local = threading.local()


def _cascade(name: str):
    # One classifier per thread: a CascadeClassifier must not run detectMultiScale from two threads.
    cache = _local.__dict__.setdefault("cascades", {})
    if name not in cache:
        cache[name] = _load_cascade(name)
    return cache[name]


def _load_cascade(name: str):
    path = Path(cv2.data.haarcascades) / name
    clf = cv2.CascadeClassifier(os.fspath(path))
    if clf.empty():  # pragma: no cover - the cascade ships inside opencv-python
        raise RuntimeError(f"{path}: OpenCV could not load the Haar cascade")
    return clf


# Haar boxes whose pixels are more than this fraction flat (no grey-level step to a neighbour) are
# dropped: depth maps shown as grey and bare floors are smooth where photographed faces are not
# (histogram equalisation then turns their slow ramps into face-like blobs).  Measured in
# docs/landmarks.md: real faces below ~0.3, the false boxes on depth images above 0.6.
MAX_FLAT_FRACTION = 0.5


def flat_fraction(gray: np.ndarray, box) -> float:
    """Fraction of the pixels in ``box`` (x, y, w, h) of ``gray`` equal to both their right and lower neighbours."""
    x, y, w, h = (int(round(v)) for v in box)
    crop = gray[max(y, 0):max(y + h, 0), max(x, 0):max(x + w, 0)].astype(np.int16)
    if crop.shape[0] < 2 or crop.shape[1] < 2:
        return 1.0
    flat = (crop[:-1, :-1] == crop[1:, :-1]) & (crop[:-1, :-1] == crop[:-1, 1:])
    return float(flat.mean())


class HaarFaceDetector:
    """OpenCV's frontal-face Haar cascade with the parameters of a :class:`BoxConvention`.

    ``detect(gray)`` returns boxes (K, 4) ``(x, y, w, h)`` float64, largest first.
    """

    def __init__(self, conv: BoxConvention | None = None, max_flat_fraction: float = MAX_FLAT_FRACTION):
        self.conv = conv or BoxConvention()
        self.max_flat_fraction = max_flat_fraction
        name = self.conv.detector.split(":", 1)[-1]
        self._name = name
        _cascade(name)  # fail early if the cascade cannot be loaded

    def detect(self, gray: np.ndarray) -> np.ndarray:
        """Boxes (K, 4) largest first (:meth:`detect_scored` without the scores)."""
        return self.detect_scored(gray)[0]

    def detect_scored(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Boxes (K, 4) largest first and their scores (K,): the number of neighbouring raw detections merged."""
        if gray.ndim != 2 or gray.dtype != np.uint8:
            raise ValueError(f"expected a (H, W) uint8 image, got {gray.shape} {gray.dtype}")
        # Histogram equalisation as in OpenCV's face-detection sample: the cascade was trained on
        # equalised crops, and it makes detection less sensitive to exposure.
        eq = cv2.equalizeHist(gray)
        found, counts = _cascade(self._name).detectMultiScale2(eq, scaleFactor=self.conv.scale_factor,
                                                              minNeighbors=self.conv.min_neighbors,
                                                              minSize=(self.conv.min_size, self.conv.min_size))
        boxes = np.asarray(found, dtype=np.float64).reshape(-1, 4)
        scores = np.asarray(counts, dtype=np.float64).reshape(-1)
        if self.max_flat_fraction < 1.0 and len(boxes):
            keep = np.array([flat_fraction(gray, b) <= self.max_flat_fraction for b in boxes], bool)
            boxes, scores = boxes[keep], scores[keep]
        order = np.argsort(-(boxes[:, 2] * boxes[:, 3]), kind="stable")
        return boxes[order], scores[order]


def dlib_available() -> bool:
    """Whether dlib (the ``dlib-bin`` wheel) can be imported."""
    return importlib.util.find_spec("dlib") is not None


class DlibHogFaceDetector:
    """dlib's HOG frontal-face detector with the parameters of a :class:`BoxConvention`.

    ``detect(gray)`` returns boxes (K, 4) ``(x, y, w, h)`` float64, largest first; dlib's
    rectangles are inclusive (``right - left + 1`` pixels wide).  No histogram equalisation: the
    HOG features are contrast-normalised already.  One detector object per thread (dlib's
    detector object is not documented as thread-safe).
    """

    def __init__(self, conv: BoxConvention | None = None, retry_upsample: bool = True,
                 max_upsample_pixels: int = 4 * 1280 * 720, min_size: float | None = None,
                 retry_below_px: float = RETRY_BELOW_PX, retry_threshold: float = RETRY_THRESHOLD):
        import dlib  # noqa: F401  - optional at run time (Haar fallback, dlib_available); fail early when missing

        self.conv = conv or HOG_CONVENTION
        self.retry_upsample = retry_upsample
        self.retry_below_px = float(retry_below_px)
        self.retry_threshold = float(retry_threshold)
        self.max_upsample_pixels = max_upsample_pixels
        # with the upsampling retry, boxes down to SMALL_FACE_PX (20 px between the eyes) are kept
        self.min_size = float(min_size if min_size is not None else (SMALL_FACE_PX if retry_upsample else self.conv.min_size))
        _hog()

    def detect(self, gray: np.ndarray) -> np.ndarray:
        return self.detect_scored(gray)[0]

    def detect_scored(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Boxes (K, 4) largest first and their SVM scores (K,) (dlib's detection confidence; > 0 = a face).

        The search runs at ``conv.upsample`` doublings; when it finds nothing and ``retry_upsample``
        is set, once more with one doubling more (dlib's own remedy for small faces: faces from ~40
        px instead of ~80 px, at ~3.5x the cost, paid only on images without a larger face), as long
        as the doubled image stays within ``max_upsample_pixels``, keeping boxes that score above
        ``retry_threshold`` (small faces score lower; ``RETRY_THRESHOLD``).
        """
        if gray.ndim != 2 or gray.dtype != np.uint8:
            raise ValueError(f"expected a (H, W) uint8 image, got {gray.shape} {gray.dtype}")
        img = np.ascontiguousarray(gray)
        up = int(self.conv.upsample)
        rects, scores, _ = _hog().run(img, up, 0.0)
        near_limit = all(r.width() < self.retry_below_px * 2 ** up for r in rects)   # (also: nothing found)
        if near_limit and self.retry_upsample and gray.size * 4 ** (up + 1) <= self.max_upsample_pixels:
            more, more_scores, _ = _hog().run(img, up + 1, self.retry_threshold)
            if len(more):
                rects, scores = more, more_scores
        boxes = np.array([[r.left(), r.top(), r.right() - r.left() + 1, r.bottom() - r.top() + 1] for r in rects],
                         dtype=np.float64).reshape(-1, 4)
        scores = np.asarray(scores, np.float64).reshape(-1)
        keep = np.sqrt(boxes[:, 2] * boxes[:, 3]) >= self.min_size
        boxes, scores = boxes[keep], scores[keep]
        order = np.argsort(-(boxes[:, 2] * boxes[:, 3]), kind="stable")
        return boxes[order], scores[order]


def _hog():
    if not hasattr(_local, "hog"):
        import dlib  # optional at run time: without it the landmark model falls back to Haar

        _local.hog = dlib.get_frontal_face_detector()
    return _local.hog


class FallbackFaceDetector:
    """A primary detector, and a fallback for images where it finds nothing.

    The fallback's boxes are converted to the primary's convention (:func:`convert_box`), so the
    model always sees boxes of the kind it was trained on (the fallback's are noisier, but a face
    is better than none).  ``detect(gray)`` -> (K, 4) float64, largest first.
    """

    def __init__(self, primary, fallback):
        self.primary, self.fallback = primary, fallback
        self.conv = primary.conv

    def detect(self, gray: np.ndarray) -> np.ndarray:
        return self.detect_scored(gray)[0]

    def detect_scored(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Boxes (K, 4) and scores (K,): the primary's, or where it finds nothing the fallback's (converted)."""
        boxes, scores = self.primary.detect_scored(gray) if self.primary is not None else (np.zeros((0, 4)), np.zeros(0))
        if len(boxes) or self.fallback is None:
            return boxes, scores
        found, scores = self.fallback.detect_scored(gray)
        return np.array([convert_box(b, self.fallback.conv, self.conv) for b in found]).reshape(-1, 4), scores


def make_face_detector(conv: BoxConvention, fallback: BoxConvention | None = None):
    """The detector of a model's box convention, with the fallback convention's detector behind it.

    A ``dlib-hog`` convention without dlib installed runs the fallback alone (boxes converted to
    the primary convention; less accurate: a warning says so); without a fallback that is an error.
    """
    if conv.kind == "opencv-haar":
        primary = HaarFaceDetector(conv)
    elif conv.kind == "dlib-hog":
        if dlib_available():
            primary = DlibHogFaceDetector(conv)
        elif fallback is not None:
            logging.getLogger(__name__).warning(
                "dlib is not installed (pip install dlib-bin): the model's HOG face detector is replaced by its "
                "fallback %s, with converted boxes (less accurate landmarks)", fallback.detector)
            primary = None
        else:
            raise RuntimeError("the landmark model expects dlib's HOG face detector: pip install dlib-bin")
    else:
        raise ValueError(f"unknown face detector {conv.detector!r}")
    if fallback is None:
        return primary
    fb = make_face_detector(fallback)
    if primary is None:
        return _Converted(fb, conv)
    return FallbackFaceDetector(primary, fb)


class _Converted:
    """A detector whose boxes are converted to another convention."""

    def __init__(self, det, conv: BoxConvention):
        self.det, self.conv = det, conv

    def detect(self, gray: np.ndarray) -> np.ndarray:
        return self.detect_scored(gray)[0]

    def detect_scored(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        found, scores = self.det.detect_scored(gray)
        return np.array([convert_box(b, self.det.conv, self.conv) for b in found]).reshape(-1, 4), scores
