"""Training augmentation shared by the cascades (LBF, ERT) and the dlib peer: mirrors and initial shapes.

A cascade learns to move a start shape placed in a detector box to the true shape, so its
training samples are (face, start shape) pairs.  Two augmentations make them:

- :func:`mirror_faces`: every face again, mirrored with the 68-point flip map
  (:data:`hcap.face.landmarks.FLIP_68`), its box moved as the detector would box the mirrored face.
- :func:`initial_shapes`: several start shapes per face: the mean shape, then other faces' shapes
  under a random similarity (box jitter in scale, shift and rotation), as a detector's box noise
  places the mean shape.
- :func:`rare_shape_repeats` and :func:`donor_shapes`: faces whose expression is rare in the
  training set (eyes nearly closed, mouth wide open, mouth much wider or narrower than usual) get
  more start shapes, so the cascade's trees and its regression see those shapes more than the
  few annotated faces that have them.

Example:
    >>> import numpy as np
    >>> s = np.array([[[10.0, 5.0], [20.0, 5.0]]]); b = np.array([[5.0, 0.0, 20.0, 20.0]])
    >>> ms, mb = mirror_faces(s, b, np.array([40]), np.array([1, 0]))
    >>> ms.tolist(), mb.tolist()
    ([[[19.0, 5.0], [29.0, 5.0]]], [[15.0, 0.0, 20.0, 20.0]])
"""

from __future__ import annotations

import numpy as np


def mirror_faces(shapes: np.ndarray, boxes: np.ndarray, widths: np.ndarray, perm: np.ndarray,
                 annotation_offset_x: float = 0.0, box_offset_x: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Mirrored shapes (N, L, 2) and boxes (N, 4) of faces in images ``widths`` (N,) pixels wide.

    Points: ``x -> W - 1 - x + 2 c`` (pixel centres mirror to pixel centres; ``c`` =
    ``annotation_offset_x``, the annotators' horizontal offset, kept rather than mirrored into its
    opposite: see :class:`training.lbf.LBFRegressor`), then permuted by ``perm``.  Boxes
    ``(x, y, w, h)`` cover pixels ``x .. x + w - 1``; mirrored they cover ``W - x - w .. W - x - 1``,
    moved by twice the detector's horizontal offset ``box_offset_x`` (box widths), since a detector
    on the mirrored image boxes with its own offset, not the mirrored one.
    """
    w = np.asarray(widths, np.float64)
    mshape = np.asarray(shapes, np.float64)[:, perm].copy()
    mshape[..., 0] = (w[:, None] - 1) - mshape[..., 0] + 2.0 * annotation_offset_x
    mbox = np.asarray(boxes, np.float64).copy()
    mbox[:, 0] = w - (mbox[:, 0] + mbox[:, 2]) + 2.0 * box_offset_x * mbox[:, 2]
    return mshape, mbox


def rotate(v: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Apply ``[[a, -b], [b, a]]`` (a, b (N,)) to vectors v (N, L, 2)."""
    a, b = a[:, None], b[:, None]
    return np.stack([a * v[..., 0] - b * v[..., 1], b * v[..., 0] + a * v[..., 1]], axis=-1)


def jitter_shapes(shapes: np.ndarray, centre: np.ndarray, rng: np.random.Generator, scale: float,
                  shift: float, rotation_deg: float) -> np.ndarray:
    """Box-normalised shapes (K, L, 2) under a random similarity, re-centred on ``centre`` (2,).

    Scale ``1 +- scale``, rotation ``+- rotation_deg`` about the shape centre, shift ``+- shift``
    box units (uniform).  Re-centring: a donor's own offset in its box is not information about
    another face; the jitter models the detector's.
    """
    k = len(shapes)
    s = 1.0 + rng.uniform(-scale, scale, size=k)
    ang = np.deg2rad(rng.uniform(-rotation_deg, rotation_deg, size=k))
    d = shapes - shapes.mean(axis=1, keepdims=True)
    return rotate(d, s * np.cos(ang), s * np.sin(ang)) + centre + rng.uniform(-shift, shift, size=(k, 1, 2))


def initial_shapes(gt: np.ndarray, mean_shape: np.ndarray, n_init: int, rng: np.random.Generator,
                   scale: float, shift: float, rotation_deg: float) -> np.ndarray:
    """Start shapes (M, n_init, L, 2) for M box-normalised faces ``gt`` (M, L, 2).

    The first is the mean shape (what the runtime starts from); the others are other faces' shapes
    (never the face's own), jittered by :func:`jitter_shapes`.
    """
    m = len(gt)
    init = np.empty((m, n_init) + mean_shape.shape)
    init[:, 0] = mean_shape
    for k in range(1, n_init):
        donors = rng.integers(0, m, size=m)
        donors = np.where(donors == np.arange(m), (donors + 1) % m, donors)
        init[:, k] = jitter_shapes(gt[donors], mean_shape.mean(axis=0), rng, scale, shift, rotation_deg)
    return init


def eye_apertures(shapes: np.ndarray) -> np.ndarray:
    """(N, 2) lid distance / eye width of the 68-point shapes (N, 68, 2): points 36-41 and 42-47.

    >>> eye = np.array([[0.0, 0], [1, -0.1], [2, -0.1], [3, 0], [2, 0.1], [1, 0.1]])
    >>> p = np.zeros((1, 68, 2)); p[0, 36:42] = eye; p[0, 42:48] = eye + [5, 0]
    >>> eye_apertures(p).round(3).tolist()
    [[0.067, 0.067]]
    """
    out = []
    for a in (36, 42):
        width = np.linalg.norm(shapes[:, a + 3] - shapes[:, a], axis=-1)
        lids = (np.linalg.norm(shapes[:, a + 1] - shapes[:, a + 5], axis=-1)
                + np.linalg.norm(shapes[:, a + 2] - shapes[:, a + 4], axis=-1)) / 2
        out.append(lids / np.maximum(width, 1e-12))
    return np.stack(out, axis=1)


def rare_shape_repeats(shapes: np.ndarray, tail: float, repeats: int) -> np.ndarray:
    """How many sets of start shapes (N,) each 68-point face (N, 68, 2) gets: ``repeats`` for a rare
    expression, else 1.

    Rare = in the outer ``tail`` of the set on one of: either eye's aperture (:func:`eye_apertures`,
    low tail: nearly closed), the mouth's opening (inner lips 62-66 / outer eye corners, high tail),
    the mouth's width (corners 48-54 / outer eye corners, both tails).  On the 2012 training faces
    and their mirrors, ``tail`` 0.05 marks 18 % of the faces.
    """
    shapes = np.asarray(shapes, np.float64)
    if shapes.shape[1] != 68 or repeats <= 1 or tail <= 0:
        return np.ones(len(shapes), np.int64)
    io = np.maximum(np.linalg.norm(shapes[:, 45] - shapes[:, 36], axis=-1), 1e-12)
    eyes = eye_apertures(shapes).min(axis=1)
    opening = np.linalg.norm(shapes[:, 66] - shapes[:, 62], axis=-1) / io
    width = np.linalg.norm(shapes[:, 54] - shapes[:, 48], axis=-1) / io
    rare = ((eyes < np.quantile(eyes, tail)) | (opening > np.quantile(opening, 1 - tail))
            | (width < np.quantile(width, tail)) | (width > np.quantile(width, 1 - tail)))
    return np.where(rare, int(repeats), 1).astype(np.int64)


def donor_shapes(gt: np.ndarray, faces: np.ndarray, mean_shape: np.ndarray, n_init: int, rng: np.random.Generator,
                 scale: float, shift: float, rotation_deg: float) -> np.ndarray:
    """Extra start shapes (K, n_init, L, 2) for the faces ``faces`` (K,) of ``gt`` (M, L, 2): all jittered
    donors (:func:`jitter_shapes`, never the face's own shape), for faces given more starts than
    :func:`initial_shapes`' set (whose mean-shape start they already have)."""
    m, k = len(gt), len(faces)
    out = np.empty((k, n_init) + mean_shape.shape)
    for j in range(n_init):
        donors = rng.integers(0, m, size=k)
        donors = np.where(donors == faces, (donors + 1) % m, donors)
        out[:, j] = jitter_shapes(gt[donors], mean_shape.mean(axis=0), rng, scale, shift, rotation_deg)
    return out
