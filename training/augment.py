"""Training augmentation shared by the cascades (LBF, ERT) and the dlib peer: mirrors and initial shapes.

A cascade learns to move a start shape placed in a detector box to the true shape, so its
training samples are (face, start shape) pairs.  Two augmentations make them:

- :func:`mirror_faces`: every face again, mirrored with the 68-point flip map
  (:data:`hcap.face.landmarks.FLIP_68`), its box moved as the detector would box the mirrored face.
- :func:`initial_shapes`: several start shapes per face: the mean shape, then other faces' shapes
  under a random similarity (box jitter in scale, shift and rotation), as a detector's box noise
  places the mean shape.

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
