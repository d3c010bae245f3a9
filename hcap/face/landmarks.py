"""2D facial landmarks: the exported LBF cascade run by onnxruntime, with face detection and tracking.

:class:`LandmarkDetector` loads an ONNX cascade (``"default"`` is the shipped 68-point iBUG model,
``hcap/assets/landmarks68.onnx``), detects faces with the detector the model was trained with
(its box convention is in the model's metadata) and returns 0-based pixel landmarks.
:class:`hcap.face.tracking.LandmarkTracker` (``hcap.face.LandmarkTracker``) follows one face
through a video.  The metric functions (:func:`nme`, :func:`ced`,
:func:`auc`) follow the 300-W protocol.

Example:
    >>> import numpy as np
    >>> gt = np.zeros((1, 68, 2)); gt[0, 36:42, 0] = 0.0; gt[0, 42:48, 0] = 100.0
    >>> pred = gt + np.array([3.0, 4.0])        # every point 5 px off
    >>> float(nme(pred, gt, "interpupil")[0])   # 5 / 100
    0.05
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
import onnx
import onnxruntime as ort

from hcap.errors import InputError
from hcap.face.face_detect import BoxConvention, box_from_landmarks, dlib_available, make_face_detector

log = logging.getLogger(__name__)

DEFAULT_MODEL = Path(__file__).resolve().parents[1] / "assets" / "landmarks68.onnx"

# Smallest face box the cascade is run on: below ~16 px the pool points of neighbouring landmarks
# fall on the same pixels and the result is noise, not landmarks.
MIN_BOX_PX = 16.0

# 0-based mirror permutation of the iBUG 68-point markup: point k of a mirrored face is point
# FLIP_68[k] of the original (jaw, brows, nose, eyes, outer and inner lips swap left/right).
FLIP_68 = np.array(
    list(range(16, -1, -1)) + list(range(26, 16, -1)) + [27, 28, 29, 30] + [35, 34, 33, 32, 31]
    + [45, 44, 43, 42, 47, 46, 39, 38, 37, 36, 41, 40]
    + [54, 53, 52, 51, 50, 49, 48, 59, 58, 57, 56, 55] + [64, 63, 62, 61, 60, 67, 66, 65])
BATCH_CHUNK = 32
# Faces in boxes narrower than this are fitted on an upscaled crop (LandmarkDetector.small_face_px).
# Off (0) by default: measured on 80 LFPW test faces shrunk to 32 / 20 px between the outer eye
# corners, upscaling to 96 px gave 8.62 / 5.60 % NME against 8.94 / 5.44 % without: no clear gain.
SMALL_FIT_PX = 0.0
# Faces in boxes narrower than this are fitted flip-averaged by default (LandmarkDetector.flip_below_px):
# their detection (HOG's upsampled pass) costs ~30 ms, the mirrored run ~0.3 ms.  LFPW test faces
# shrunk to 32 px between the outer eye corners (boxes ~53 px): NME 5.15 -> 4.87 %.
FLIP_BELOW_PX = 100.0
# Shift (box widths) of the extra start shapes of LandmarkDetector(n_starts > 1): the mean shape
# moved this far in n_starts - 1 directions.  LFPW test, flip-averaged, one re-start: 0.03 gave
# 4.58 %; 0.02 and 0.04 within 0.03 % of it.
START_SHIFT = 0.03
# The 300-W annotations' horizontal offset (``params.annotation_offset_x``, px) scales with the face:
# it was measured on training faces whose boxes have this harmonic-mean width (the shipped model's
# 2012 training faces, boxes from their landmarks by the HOG convention), so a box w px wide has
# an offset of annotation_offset_x * w / ANNOTATION_OFFSET_BOX_PX.  Flip-averaging with the fixed
# offset moved small faces' points (32 px between the eyes: NME 5.15 -> 5.90 %; scaled: 4.87 %).
# A model's metadata may state its own width (``params.annotation_offset_box_px``).
ANNOTATION_OFFSET_BOX_PX = 184.5


# --------------------------------------------------------------------------- metrics

def normaliser(gt: np.ndarray, kind: str = "interpupil") -> np.ndarray:
    """Per-face normalising distance (N,) for 68-point shapes ``gt`` (N, 68, 2).

    ``interpupil``: distance of the eye centres (means of points 37-42 and 43-48, 1-based);
    ``interocular``: distance of the outer eye corners (points 37 and 46, 1-based).
    """
    gt = np.asarray(gt, dtype=np.float64)
    if gt.ndim != 3 or gt.shape[1:] != (68, 2):
        raise ValueError(f"expected (N, 68, 2) shapes, got {gt.shape}")
    if kind == "interpupil":
        return np.linalg.norm(gt[:, 36:42].mean(axis=1) - gt[:, 42:48].mean(axis=1), axis=-1)
    if kind == "interocular":
        return np.linalg.norm(gt[:, 36] - gt[:, 45], axis=-1)
    raise ValueError(f"unknown normalisation {kind!r} (interpupil or interocular)")


def nme(pred: np.ndarray, gt: np.ndarray, kind: str = "interpupil") -> np.ndarray:
    """Normalised mean error per face (N,): mean point distance / :func:`normaliser` (a fraction)."""
    pred, gt = np.asarray(pred, np.float64), np.asarray(gt, np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"pred {pred.shape} and gt {gt.shape} differ")
    return np.linalg.norm(pred - gt, axis=-1).mean(axis=1) / normaliser(gt, kind)


def ced(errors: np.ndarray, max_error: float = 0.08, n: int = 801) -> tuple[np.ndarray, np.ndarray]:
    """Cumulative error distribution: thresholds (n,) in [0, max_error] and the share of faces below each.

    Faces without a result count as failures: pass their error as ``inf``.
    """
    thresholds = np.linspace(0.0, max_error, n)
    e = np.sort(np.asarray(errors, np.float64))
    return thresholds, np.searchsorted(e, thresholds, side="right") / max(len(e), 1)


def auc(errors: np.ndarray, max_error: float = 0.08) -> float:
    """Area under the CED curve up to ``max_error``, divided by ``max_error`` (1 = perfect).

    >>> round(auc(np.array([0.0, 0.04, np.inf])), 3)
    0.5
    """
    t, c = ced(errors, max_error)
    return float(np.trapezoid(c, t) / max_error)


# --------------------------------------------------------------------------- images and boxes

def to_gray_u8(image, source: str = "image") -> np.ndarray:
    """A (H, W) uint8 grayscale image from a path or array.

    Arrays may be (H, W), (H, W, 1), (H, W, 3) BGR or (H, W, 4) BGRA (OpenCV order), uint8,
    uint16 (scaled by 1/257), or float in [0, 1].  Anything else is an :class:`InputError`.
    """
    if isinstance(image, (str, os.PathLike)):
        path = Path(image)
        if not path.is_file():
            raise InputError(path, "image not found")
        # Grey decoding straight from the file (JPEG: its luma channel), as the training images
        # were read (training.cli.load_training_set); decoding to BGR and converting differs by
        # +-1 grey level, which costs the cascade 0.07 % NME.  ANYDEPTH keeps 16-bit files 16-bit.
        arr = cv2.imread(os.fspath(path), cv2.IMREAD_GRAYSCALE | cv2.IMREAD_ANYDEPTH)
        if arr is None:
            raise InputError(path, "cannot decode the image (not an image file, or corrupt)")
        source, image = os.fspath(path), arr
    arr = np.asarray(image)
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[:, :, 0]
    if arr.ndim not in (2, 3) or (arr.ndim == 3 and arr.shape[2] not in (3, 4)) or arr.size == 0:
        raise InputError(source, f"expected a (H, W), (H, W, 3) or (H, W, 4) image, got shape {arr.shape}")
    if arr.dtype == np.uint16:
        arr = (arr.astype(np.uint32) * 255 + 32767) // 65535
        arr = arr.astype(np.uint8)
    elif arr.dtype.kind == "f":
        if not np.isfinite(arr).all():
            raise InputError(source, "image has NaN or infinite values")
        scale = 255.0 if arr.max() <= 1.0 else 1.0
        arr = np.clip(np.rint(arr * scale), 0, 255).astype(np.uint8)
    elif arr.dtype != np.uint8:
        raise InputError(source, f"unsupported pixel type {arr.dtype} (uint8, uint16 or float)")
    if arr.ndim == 3:
        arr = cv2.cvtColor(np.ascontiguousarray(arr), cv2.COLOR_BGR2GRAY if arr.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    return np.ascontiguousarray(arr)


def check_boxes(boxes, image_shape: tuple[int, int], source: str = "boxes") -> np.ndarray:
    """Boxes (B, 4) float32 ``(x, y, w, h)``, checked: finite, at least MIN_BOX_PX, overlapping the image."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4) if np.size(boxes) else np.zeros((0, 4))
    if not np.isfinite(b).all():
        raise InputError(source, "box coordinates must be finite numbers")
    h, w = image_shape
    for k, (x, y, bw, bh) in enumerate(b):
        if bw < MIN_BOX_PX or bh < MIN_BOX_PX:
            raise InputError(source, f"face box {k} is {bw:.0f}x{bh:.0f} px: smaller than the {MIN_BOX_PX:.0f} px the regressor needs")
        if x >= w or y >= h or x + bw <= 0 or y + bh <= 0:
            raise InputError(source, f"face box {k} ({x:.0f}, {y:.0f}, {bw:.0f}, {bh:.0f}) lies outside the {w}x{h} image")
    return b.astype(np.float32)


@dataclasses.dataclass
class Faces:
    """Landmarks of the faces in one image: boxes (B, 4), points (B, L, 2), 0-based pixels, and the
    detector's scores (B,) (dlib HOG: the SVM margin, > 0 for a face, ~0.5-3 on 300-W; the Haar
    fallback: the number of merged raw detections, >= its min_neighbors)."""

    boxes: np.ndarray
    points: np.ndarray
    scores: np.ndarray | None = None

    def __post_init__(self):
        if self.scores is None:
            self.scores = np.full(len(self.boxes), np.nan)

    def __len__(self) -> int:
        return len(self.boxes)


# --------------------------------------------------------------------------- the detector

def read_model_metadata(path: str | os.PathLike) -> dict:
    """The ``hcap_lbf`` metadata of an exported cascade (mean shape, box convention, figures)."""
    p = Path(path)
    try:
        m = onnx.load(os.fspath(p), load_external_data=False)
    except Exception as exc:  # onnx raises DecodeError, OSError, ...
        raise InputError(p, f"cannot read ONNX model ({exc.__class__.__name__})") from None
    props = {q.key: q.value for q in m.metadata_props}
    if "hcap_lbf" not in props:
        raise InputError(p, "not an hcap landmark model (no 'hcap_lbf' metadata)")
    try:
        meta = json.loads(props["hcap_lbf"])
    except ValueError as exc:
        raise InputError(p, f"its 'hcap_lbf' metadata is not JSON ({type(exc).__name__} at char {getattr(exc, 'pos', '?')})") from None
    if not isinstance(meta, dict):
        raise InputError(p, "its 'hcap_lbf' metadata is not a JSON object")
    try:
        mean = np.asarray(meta["mean_shape"], dtype=np.float64)
    except KeyError:
        raise InputError(p, "its 'hcap_lbf' metadata has no mean_shape") from None
    except (TypeError, ValueError):
        raise InputError(p, "its 'hcap_lbf' mean_shape is not an array of numbers") from None
    if mean.ndim != 2 or mean.shape[1] != 2 or len(mean) < 3 or not np.all(np.isfinite(mean)):
        raise InputError(p, f"its 'hcap_lbf' mean_shape must be (L, 2) finite points, got shape {list(mean.shape)}")
    return meta


class LandmarkDetector:
    """Face detection + 2D landmarks with an exported LBF cascade in onnxruntime.

    Args:
        model: ``"default"`` (the shipped 68-point model) or the path of an exported ``.onnx``.
        threads: onnxruntime intra-op threads (1 is fastest per face on a loaded machine; batches
            gain from more).
        detector: face detector with ``detect(gray) -> (K, 4)``; default: the model's own, from
            its box convention (the default model: dlib's HOG detector, with OpenCV's Haar cascade
            where HOG finds nothing or dlib is missing, its boxes converted to the HOG convention:
            :func:`hcap.face.face_detect.make_face_detector`).
        flip_average: also run the cascade on the mirrored face and average the two (68-point
            models): twice the cost, lower error (the model was trained on mirrored faces too).
        haar_fallback: where the HOG detector finds no face, try the model's fallback detector
            (OpenCV's Haar cascade, boxes converted); off by default (false faces on textured
            scenes); always used when dlib is missing.
        small_face_px: boxes narrower than this are fitted on a bilinear upscale of the face to
            this width (:meth:`_fit_upscaled`); 0 disables.
        flip_below_px: faces in boxes narrower than this are fitted flip-averaged even when
            ``flip_average`` is off (``FLIP_BELOW_PX``: small faces gain most, and their detection
            dwarfs the cost); 0 disables, as does an explicit ``flip_average`` in :meth:`fit`.
        n_starts: start shapes per new face, averaged: the mean shape and ``n_starts - 1``
            copies shifted by ``START_SHIFT`` of the box around it (one onnxruntime call).
        restarts: after the first pass, run again this many times from the mean shape under the
            previous pass's similarity (the detector's box placed the first start; the face's own
            position, size and roll place the next).  Test-time accuracy for offline use: LFPW test
            NME 5.29 % plain, 4.96 % flip-averaged, 4.58 % flip-averaged with ``n_starts=5,
            restarts=1`` (20 cascade runs a face, ~10x the time; docs/landmarks.md).

    Example:
        >>> import numpy as np
        >>> det = LandmarkDetector("default")                 # doctest: +SKIP
        >>> faces = det.detect(np.zeros((240, 320), np.uint8))  # doctest: +SKIP
        >>> len(faces)                                          # doctest: +SKIP
        0
    """

    def __init__(self, model: str | os.PathLike = "default", threads: int = 1, detector=None, flip_average: bool = False,
                 small_face_px: float = SMALL_FIT_PX, haar_fallback: bool = False, flip_below_px: float = FLIP_BELOW_PX,
                 n_starts: int = 1, restarts: int = 0):
        path = DEFAULT_MODEL if str(model) == "default" else Path(model)
        if not Path(path).is_file():
            raise InputError(path, "landmark model not found" + (
                " (the default model is built by scripts/build_landmarks_default.py)" if str(model) == "default" else ""))
        self.path = Path(path)
        self.metadata = read_model_metadata(path)
        self.mean_shape = np.asarray(self.metadata["mean_shape"], dtype=np.float32)
        self.n_points = self.mean_shape.shape[0]
        try:
            self.convention = BoxConvention.from_dict(self.metadata.get("box_convention", {}))
            fb = self.metadata.get("fallback_box_convention")
            self.fallback_convention = BoxConvention.from_dict(fb) if fb else None
        except (TypeError, ValueError, AttributeError) as exc:
            raise InputError(path, f"its 'hcap_lbf' box convention is malformed ({type(exc).__name__})") from None
        # The annotations' horizontal offset the model was trained to keep under mirroring
        # (training.lbf.LBFRegressor annotation_offset_x): the mirror of x is W - 1 - x + 2c.
        params = self.metadata.get("params") or {}
        self.annotation_offset_x = float(params.get("annotation_offset_x", 0.0))
        self.annotation_offset_box_px = float(params.get("annotation_offset_box_px", ANNOTATION_OFFSET_BOX_PX))
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = int(threads)
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        try:
            self.session = ort.InferenceSession(os.fspath(path), opts, providers=["CPUExecutionProvider"])
        except Exception as exc:
            raise InputError(path, f"onnxruntime cannot load the model ({exc.__class__.__name__})") from None
        # The Haar fallback runs only when asked (or when dlib is missing): it boxes textures of
        # object scenes as faces (2 of the 3 Kinect object frames in shared; HOG with its
        # upsampling pass finds none), and HOG's upsampling pass finds the small faces it used to.

        fb = self.fallback_convention if (haar_fallback or not dlib_available()) else None
        self.detector = detector if detector is not None else make_face_detector(self.convention, fb)
        if flip_average and self.n_points != 68:
            raise InputError(path, "flip_average needs a 68-point model (the iBUG mirror permutation)")
        self.flip_average = flip_average
        self.small_face_px = float(small_face_px)
        self.flip_below_px = float(flip_below_px) if self.n_points == 68 else 0.0
        if int(n_starts) < 1 or int(restarts) < 0:
            raise ValueError(f"n_starts must be >= 1 and restarts >= 0, got {n_starts} and {restarts}")
        self.n_starts, self.restarts = int(n_starts), int(restarts)

    # ----------------------------------------------------------------------------------------
    def detect_faces(self, image) -> np.ndarray:
        """Face boxes (K, 4) found by the model's detector, largest first."""
        return self.detector.detect(to_gray_u8(image))

    def run(self, images: np.ndarray, boxes: np.ndarray, image_index: np.ndarray, init: np.ndarray | None = None,
            flip_average: bool | None = None) -> np.ndarray:
        """The raw cascade: images (N, H, W) uint8, boxes (B, 4), image_index (B,), init (B, L, 2) -> (B, L, 2).

        ``flip_average``: also run on the mirrored images and average (None: the detector's
        setting); both runs go through one onnxruntime call.  Inputs must already be checked
        (:meth:`fit` does that); an empty batch returns (0, L, 2).
        """
        b = len(boxes)
        if b == 0:
            return np.zeros((0, self.n_points, 2), np.float32)
        flip = self.flip_average if flip_average is None else bool(flip_average)
        if flip and self.n_points != 68:
            raise InputError(self.path, "flip averaging needs a 68-point model (the iBUG mirror permutation)")
        start_mean = init is None
        if init is None:
            init = np.broadcast_to(self.mean_shape, (b, self.n_points, 2))
        images = np.ascontiguousarray(images, dtype=np.uint8)
        if images.size * (1 + flip) >= 2 ** 31:  # the graph indexes the flat pixels in int32 (export.onnx_cascade)
            raise InputError("images", f"{images.shape} holds {images.size} pixels: a call takes fewer than "
                                       f"2^31{' with its mirror' if flip else ''} (split the batch)")
        boxes = np.ascontiguousarray(boxes, dtype=np.float32)
        image_index = np.ascontiguousarray(image_index, dtype=np.int64)
        init = np.ascontiguousarray(init, dtype=np.float32)
        if not flip:
            return self._run_chunks(images, boxes, image_index, init)
        m_boxes, m_init = self._mirrored_inputs(images.shape[2], boxes, init, start_mean)
        both = self._run_chunks(np.concatenate([images, images[:, :, ::-1]]), np.concatenate([boxes, m_boxes]),
                                np.concatenate([image_index, image_index + len(images)]), np.concatenate([init, m_init]))
        pts, m_pts = both[:b], both[b:]
        back = m_pts[:, FLIP_68].copy()
        back[..., 0] = (images.shape[2] - 1 + 2.0 * self.annotation_offset(boxes[:, 2])[:, None]) - back[..., 0]
        return (pts + back) / 2

    def annotation_offset(self, box_width) -> np.ndarray:
        """The annotations' horizontal offset (px) on faces in boxes ``box_width`` (B,) px wide (it scales with the face)."""
        return self.annotation_offset_x * np.asarray(box_width, np.float64) / self.annotation_offset_box_px

    def _mirrored_inputs(self, w_img: int, boxes: np.ndarray, init: np.ndarray, start_mean: bool):
        """(boxes, init) of the same faces in the image mirrored left-right."""
        # mirrored: x -> W - 1 - x maps pixel centres; a box covering pixels x .. x + w - 1 then
        # covers W - x - w .. W - x - 1; moved by twice the detector's horizontal offset, as the
        # detector would box the mirrored face (as in training, training.lbf.LBFRegressor.fit)
        m_boxes = boxes.copy()
        m_boxes[:, 0] = w_img - (boxes[:, 0] + boxes[:, 2]) + 2.0 * self.convention.offset[0] * boxes[:, 2]
        if start_mean:  # detection: the mirrored face starts from the mean shape, as any face would
            return m_boxes, init
        # tracking: the given start shape, mirrored exactly into the mirrored box; points mirror as
        # x -> W - 1 + 2c - x (the annotation convention the model keeps)
        c2 = 2.0 * self.annotation_offset(boxes[:, 2])[:, None]
        m_init = init[:, FLIP_68].astype(np.float64)
        m_init[..., 0] = (1.0 - 2.0 * self.convention.offset[0]) - (m_init[..., 0] + (1.0 - c2) / boxes[:, 2:3])
        return m_boxes, np.ascontiguousarray(m_init, dtype=np.float32)

    def _run_chunks(self, images, boxes, image_index, init) -> np.ndarray:
        b = len(boxes)
        out = []
        # Chunks of BATCH_CHUNK faces: the (B, 2, L, P) pool coordinates (float64 then) of larger batches
        # fall out of the CPU caches, and throughput drops (measured on the 218 test faces, one
        # thread: 16-32 faces a call 1680-1740 faces/s, 64 1590, all 218 at once 1230).
        for k in range(0, b, BATCH_CHUNK):
            sl = slice(k, k + BATCH_CHUNK)
            out.append(self.session.run(["points"], {"image": images, "boxes": boxes[sl], "image_index": image_index[sl],
                                                     "init_shape": init[sl]})[0])
        return out[0] if len(out) == 1 else np.concatenate(out)

    def fit(self, image, boxes, init: np.ndarray | None = None, flip_average: bool | None = None) -> np.ndarray:
        """Landmarks (B, L, 2) for the faces in ``boxes`` (B, 4) of one image.

        ``init`` (B, L, 2): start shapes in pixels (tracking); default: the mean shape in each box.
        ``flip_average``: average with the mirrored image's run (None: the detector's setting).
        """
        gray = to_gray_u8(image)
        b = check_boxes(boxes, gray.shape)
        if init is not None:
            init = np.asarray(init, np.float64).reshape(len(b), self.n_points, 2)
        small = b[:, 2] < self.small_face_px
        out = np.empty((len(b), self.n_points, 2), np.float32)
        flips = self._flips(b[:, 2], flip_average)
        for flip in (False, True):
            sel = ~small & (flips == flip)
            if sel.any() and init is None and (self.n_starts > 1 or self.restarts > 0):
                out[sel] = self._fit_refined(gray, b[sel], flip)
            elif sel.any():
                init_n = None if init is None else (init[sel] - b[sel, None, :2]) / b[sel, None, 2:4]
                out[sel] = self.run(gray[None], b[sel], np.zeros(int(sel.sum()), np.int64), init_n, flip)
        for k in np.flatnonzero(small):
            out[k] = self._fit_upscaled(gray, b[k], None if init is None else init[k], bool(flips[k]))
        return out

    def _fit_refined(self, gray: np.ndarray, boxes: np.ndarray, flip: bool) -> np.ndarray:
        """New faces (B, L, 2) from ``n_starts`` start shapes each, averaged, re-started ``restarts`` times."""
        k, n = self.n_starts, len(boxes)
        mean_c = self.mean_shape.astype(np.float64) - self.mean_shape.mean(axis=0)
        ang = np.arange(k - 1) * 2 * np.pi / max(k - 1, 1)
        shifts = np.concatenate([np.zeros((1, 2)), START_SHIFT * np.stack([np.cos(ang), np.sin(ang)], axis=1)])
        starts = np.broadcast_to(self.mean_shape.astype(np.float64), (n, self.n_points, 2))
        rep_boxes, idx = np.repeat(boxes, k, axis=0), np.zeros(n * k, np.int64)
        for _ in range(1 + self.restarts):
            init = (starts[:, None] + shifts[None, :, None, :]).reshape(n * k, self.n_points, 2)
            pts = self.run(gray[None], rep_boxes, idx, init, flip).reshape(n, k, self.n_points, 2).mean(axis=1)
            norm = (pts - boxes[:, None, :2]) / boxes[:, None, 2:4]   # the next start: the mean shape placed by this result
            starts = np.stack([apply_similarity(similarity_to(mean_c, q), mean_c) for q in norm])
        return pts.astype(np.float32)

    def _flips(self, widths: np.ndarray, flip_average: bool | None) -> np.ndarray:
        """Which faces (B,) of these box widths are fitted flip-averaged: ``flip_average`` when given,
        else the detector's setting, and faces under ``flip_below_px`` in any case."""
        if flip_average is not None:
            return np.full(len(widths), bool(flip_average))
        return (np.asarray(widths) < self.flip_below_px) | self.flip_average

    def _fit_upscaled(self, gray: np.ndarray, box: np.ndarray, init: np.ndarray | None,
                      flip_average: bool | None = None) -> np.ndarray:
        """One face whose box is narrower than ``small_face_px``: fitted on a bilinear upscale of its surroundings.

        The cascade reads single pixels; on a face a few dozen pixels wide neighbouring pool
        points read the same pixel, and an upscaled crop gives them interpolated values instead.
        Pixel centres map as ``p' = (p - origin + 0.5) s - 0.5``.
        """
        x, y, w, h = (float(v) for v in box)
        hh, ww = gray.shape
        x0, y0 = max(0, int(np.floor(x - w))), max(0, int(np.floor(y - h)))
        x1, y1 = min(ww, int(np.ceil(x + 2 * w))), min(hh, int(np.ceil(y + 2 * h)))
        s = self.small_face_px / w
        crop = cv2.resize(gray[y0:y1, x0:x1], (max(1, round((x1 - x0) * s)), max(1, round((y1 - y0) * s))),
                          interpolation=cv2.INTER_LINEAR)
        sx, sy = crop.shape[1] / (x1 - x0), crop.shape[0] / (y1 - y0)
        to_crop = lambda p: (p - [x0, y0] + 0.5) * [sx, sy] - 0.5  # noqa: E731
        b2 = np.array([[*to_crop(np.array([x, y])), w * sx, h * sy]], np.float32)
        init_n = None
        if init is not None:
            init_n = ((to_crop(init) - b2[:, :2]) / b2[:, 2:4])[None]
        pts = self.run(crop[None], b2, np.zeros(1, np.int64), init_n, flip_average)[0]
        return ((pts + 0.5) / [sx, sy] - 0.5 + [x0, y0]).astype(np.float32)

    def detect(self, image) -> Faces:
        """Detect the faces of one image and fit their landmarks."""
        gray = to_gray_u8(image)
        boxes, scores = detect_scored(self.detector, gray)
        boxes = boxes.astype(np.float32)
        return Faces(boxes, self.fit(gray, boxes) if len(boxes) else np.zeros((0, self.n_points, 2), np.float32), scores)

    def fit_batch(self, images: Sequence, boxes: Sequence) -> list[np.ndarray]:
        """Landmarks for many images at once (one onnxruntime call): per image (B_i, L, 2).

        Images of different sizes are padded by edge replication to a common size, which reads
        the same pixels as the per-image border clamp, so results equal :meth:`fit`'s.
        """
        grays = [to_gray_u8(im, f"image {k}") for k, im in enumerate(images)]
        if len(boxes) != len(grays):
            raise InputError("boxes", f"{len(boxes)} box lists for {len(grays)} images")
        checked = [check_boxes(bx, g.shape, f"boxes of image {k}") for k, (g, bx) in enumerate(zip(grays, boxes))]
        if not grays:
            return []
        stack = pad_stack(grays)
        idx = np.concatenate([np.full(len(c), k, np.int64) for k, c in enumerate(checked)])
        allb = np.concatenate(checked) if idx.size else np.zeros((0, 4), np.float32)
        flips = self._flips(allb[:, 2], None)
        pts = np.empty((len(allb), self.n_points, 2), np.float32)
        for flip in (False, True):
            if (flips == flip).any():
                pts[flips == flip] = self.run(stack, allb[flips == flip], idx[flips == flip], flip_average=flip)
        splits = np.cumsum([len(c) for c in checked])[:-1]
        return np.split(pts, splits)

    def detect_batch(self, images: Sequence) -> list[Faces]:
        """Detect faces in each image, then fit all faces in one batched call."""
        grays = [to_gray_u8(im, f"image {k}") for k, im in enumerate(images)]
        boxes = [self.detector.detect(g).astype(np.float32) for g in grays]
        pts = self.fit_batch(grays, boxes) if grays else []
        return [Faces(b, p) for b, p in zip(boxes, pts)]

    def box_from_points(self, points: np.ndarray) -> np.ndarray:
        """The box this model's detector would give the face with landmarks ``points`` (L, 2)."""
        return box_from_landmarks(points, self.convention)

    def shape_residual(self, points: np.ndarray) -> np.ndarray:
        """:func:`shape_residual` of shapes (B, L, 2) against this model's mean shape."""
        return shape_residual(points, self.mean_shape)


def detect_scored(detector, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(boxes, scores) of any face detector: its ``detect_scored`` or, for one with ``detect`` alone, NaN scores."""
    if hasattr(detector, "detect_scored"):
        return detector.detect_scored(gray)
    boxes = np.asarray(detector.detect(gray), np.float64).reshape(-1, 4)
    return boxes, np.full(len(boxes), np.nan)


def shape_residual(points: np.ndarray, mean_shape: np.ndarray) -> np.ndarray:
    """RMS distance of shapes (B, L, 2) to the best similarity-aligned ``mean_shape`` (L, 2), relative to their spread (B,).

    Annotated faces score below ~0.35 (median 0.14 on 300-W); random point sets ~1.

    >>> m = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    >>> float(shape_residual(3 * m[None] + 5, m)[0]) < 1e-12
    True
    """
    pts = np.asarray(points, np.float64)
    mc = mean_shape - mean_shape.mean(axis=0)
    sc = pts - pts.mean(axis=1, keepdims=True)
    norm = (mc * mc).sum()
    a = (sc[..., 0] * mc[:, 0] + sc[..., 1] * mc[:, 1]).sum(axis=1) / norm
    b = (sc[..., 1] * mc[:, 0] - sc[..., 0] * mc[:, 1]).sum(axis=1) / norm
    fit = np.stack([a[:, None] * mc[:, 0] - b[:, None] * mc[:, 1], b[:, None] * mc[:, 0] + a[:, None] * mc[:, 1]], axis=-1)
    spread = np.sqrt((sc * sc).sum(axis=(1, 2)) / pts.shape[1])
    return np.sqrt(((sc - fit) ** 2).sum(axis=(1, 2)) / pts.shape[1]) / np.maximum(spread, 1e-9)


def similarity_to(mean: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """``[a, b, tx, ty]`` of the least-squares similarity taking ``mean`` (L, 2) onto ``pts`` (L, 2)."""
    mc, pc = mean - mean.mean(0), pts - pts.mean(0)
    n = float((mc * mc).sum())
    a = float((pc * mc).sum() / n)
    b = float((pc[:, 1] * mc[:, 0] - pc[:, 0] * mc[:, 1]).sum() / n)
    return np.array([a, b, *pts.mean(0)])


def apply_similarity(s: np.ndarray, mean_centred: np.ndarray) -> np.ndarray:
    """The points (L, 2) of ``mean_centred`` (L, 2, centred) under the similarity ``s`` of :func:`similarity_to`."""
    a, b, tx, ty = s
    x, y = mean_centred[:, 0], mean_centred[:, 1]
    return np.stack([a * x - b * y + tx, b * x + a * y + ty], axis=1)


def pad_stack(grays: Sequence[np.ndarray]) -> np.ndarray:
    """Stack (H_i, W_i) uint8 images into (N, H, W), padding right/bottom by edge replication."""
    h = max(g.shape[0] for g in grays)
    w = max(g.shape[1] for g in grays)
    out = np.empty((len(grays), h, w), np.uint8)
    for k, g in enumerate(grays):
        out[k] = g if g.shape == (h, w) else cv2.copyMakeBorder(g, 0, h - g.shape[0], 0, w - g.shape[1], cv2.BORDER_REPLICATE)
    return out


# --------------------------------------------------------------------------- the output format

# ``hcap landmarks detect`` and ``hcap landmarks track`` write one JSON format:
# {"format": "hcap-landmarks", "version": 1, "model", "n_points", "box_convention",
#  "coordinates": "0-based pixels", "images": [{"image", "width", "height", "faces": [{"box", "score", "points"}]}]}
# (track: each frame an entry, "image" = "VIDEO#FRAME", plus "frame", "lost", "reason").
LANDMARKS_FORMAT = "hcap-landmarks"


@dataclasses.dataclass
class LandmarkEntry:
    """The first (largest) face of one image or frame of a landmarks JSON: its name, points (L, 2), image size."""

    name: str
    points: np.ndarray
    width: int
    height: int


def read_landmarks_output(path: str | os.PathLike) -> list[LandmarkEntry] | None:
    """The faces of a JSON ``hcap landmarks detect``/``track`` wrote; None when the file is not one.

    One entry per image (or tracked frame) with a face: its first face (detect lists the largest
    first).  Images without a face are left out (a warning counts them).
    """
    p = Path(path)
    try:
        doc = json.loads(p.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise InputError(p, f"cannot read JSON ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != LANDMARKS_FORMAT:
        return None
    out, empty = [], 0
    try:
        for item in doc["images"]:
            faces = item.get("faces") or []
            if not faces:
                empty += 1
                continue
            pts = np.asarray(faces[0]["points"], np.float64)
            if pts.ndim != 2 or pts.shape[1] != 2:
                raise InputError(p, f"{item['image']}: points must be [[x, y], ...]")
            out.append(LandmarkEntry(str(item["image"]), pts, int(item["width"]), int(item["height"])))
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(p, f"not a valid {LANDMARKS_FORMAT} file ({exc.__class__.__name__}: {exc})") from None
    if empty:
        log.warning("%s: %d of %d images have no face and are skipped", p, empty, empty + len(out))
    if not out:
        raise InputError(p, "no face in any image")
    return out

