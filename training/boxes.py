"""Face boxes for training: the runtime's detector, matched to each annotated face.

The regressor learns to move the mean shape placed in a box to the true shape, so training boxes
must come from the detector the runtime uses (dlib's HOG detector by default, OpenCV's Haar cascade
as its fallback and as the choice when dlib is missing: :mod:`hcap.face.face_detect`).  Images in
which the primary detector finds nothing get the fallback's box converted to the primary's
convention, as the runtime does (:class:`hcap.face.face_detect.FallbackFaceDetector`).  Faces
still without a box get one derived from their landmarks with the detector's convention as
measured on the faces it found (median offset and scale), so they still teach the cascade with
boxes of the right kind.
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Sequence

import cv2
import numpy as np
from tqdm.auto import tqdm

from hcap.face.face_detect import (BoxConvention, DlibHogFaceDetector, box_from_landmarks, box_relative_to_landmarks,
                                   convert_box, make_face_detector, match_detection)

log = logging.getLogger(__name__)


@dataclasses.dataclass
class TrainingBoxes:
    """Boxes (N, 4) for N faces, which came from the detector (N,) bool, and the measured convention."""

    boxes: np.ndarray
    detected: np.ndarray
    convention: BoxConvention


def _detect_one(path: str, conv: BoxConvention) -> np.ndarray:
    gray = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
    if gray is None:
        return np.zeros((0, 4))
    if conv.kind == "dlib-hog":
        # one search at the convention's upsampling: the faces it misses take the fallback's box
        # (the boxes the detection cache keys by the convention's parameters)

        return DlibHogFaceDetector(conv, retry_upsample=False).detect(gray)
    return make_face_detector(conv).detect(gray)


def detect_all(paths: Sequence[str], conv: BoxConvention, n_jobs: int = 2, progress: bool = True) -> list[np.ndarray]:
    """Detector boxes (K, 4) for each image path (threads: OpenCV and dlib release the GIL)."""
    from joblib import Parallel, delayed  # optional: the train extra (pip install 'hcap[train]')

    gen = Parallel(n_jobs=n_jobs, prefer="threads", return_as="generator")(delayed(_detect_one)(str(p), conv) for p in paths)
    return list(tqdm(gen, total=len(paths), desc=f"face detection ({conv.kind})", disable=not progress, leave=False))


def with_fallback(primary: TrainingBoxes, primary_dets: Sequence[np.ndarray], fallback: TrainingBoxes,
                  shapes: np.ndarray) -> TrainingBoxes:
    """Boxes of ``primary``, where its detector found nothing in the image replaced by ``fallback``'s.

    The runtime falls back only when the primary detector returns no box at all, so only those
    images take the fallback's box (the one matched to the face), converted to the primary's
    convention; ``detected`` then counts them as found.
    """
    boxes, detected = primary.boxes.copy(), primary.detected.copy()
    n_fb = 0
    for k in range(len(boxes)):
        if len(primary_dets[k]) == 0 and fallback.detected[k]:
            boxes[k] = convert_box(fallback.boxes[k], fallback.convention, primary.convention)
            detected[k] = True
            n_fb += 1
    log.info("face boxes: %d faces from the fallback detector (converted), %d of %d boxed by a detector",
             n_fb, detected.sum(), len(shapes))
    return TrainingBoxes(boxes, detected, primary.convention)

def match_boxes(detections: Sequence[np.ndarray], shapes: np.ndarray, conv: BoxConvention | None = None) -> TrainingBoxes:
    """Match detections to faces; measure the convention; derive boxes for the faces missed.

    Args:
        detections: per face, the detector's boxes (K, 4) in its image.
        shapes: (N, L, 2) annotated landmarks, pixels.
        conv: detector parameters (offset/scale are measured here and replaced).
    """
    conv = conv or BoxConvention()
    detections = [np.asarray(d, dtype=np.float64).reshape(-1, 4) for d in detections]
    n = len(shapes)
    boxes = np.zeros((n, 4))
    detected = np.zeros(n, bool)
    rel_offset, rel_scale = [], []
    for k in range(n):
        j = match_detection(detections[k], shapes[k])
        if j is not None:
            boxes[k] = detections[k][j]
            detected[k] = True
            o, s = box_relative_to_landmarks(boxes[k], shapes[k])
            rel_offset.append(o)
            rel_scale.append(s)
    if rel_scale:
        # Medians: a few wrong matches (a neighbour's face, a half-face box) must not move the convention.
        conv = dataclasses.replace(conv, offset=tuple(float(v) for v in np.median(rel_offset, axis=0)),
                                   scale=float(np.median(rel_scale)))
    else:
        log.warning("the detector found none of the %d faces: boxes derived from landmarks with scale 1", n)
    for k in np.flatnonzero(~detected):
        boxes[k] = box_from_landmarks(shapes[k], conv)
    log.info("face boxes: %s found %d of %d faces (%.1f %%); convention offset (%.3f, %.3f), scale %.3f",
             conv.kind, detected.sum(), n, 100 * detected.mean(), *conv.offset, conv.scale)
    return TrainingBoxes(boxes, detected, conv)
