"""Local binary features (Ren et al., CVPR 2014): a cascade of landmark-wise forests + global regression.

Each stage ``t``:

1. the similarity ``(a, b)`` taking the mean shape to the current shape (both in box-normalised
   coordinates ``u = (x - box_x) / box_w``) orients and scales the feature offsets;
2. for every landmark ``l`` a pool of ``n_pool`` points, sampled once at training in a disc of
   radius ``radii[t]`` (mean-shape units) around the landmark, is read from the image (nearest
   pixel, clamped at the border) - the planar ``(2, L, P)`` layout the ONNX graph uses;
3. every tree of landmark ``l`` (complete binary trees of depth ``tree_depth``) tests pixel
   differences of pairs of pool points and falls into one leaf: the binary local feature;
4. one global ridge regression from all leaves of all landmarks to all landmark increments (in the
   mean-shape frame) updates the shape: ``S += R(a, b) (W[leaves].sum())``.

Training runs the geometry in float64; prediction computes the pool coordinates in float32 with the
exported ONNX graph's rounding (:func:`pool_pixel_index_f32`), and the trees compare integer pixel
differences, so the graph reproduces this predictor to well below 1e-3 px.

Example (a tiny synthetic fit: bright dots on dark images, landmarks on the dots):
    >>> rng = np.random.default_rng(0)
    >>> imgs, boxes, shapes = [], [], []
    >>> for k in range(40):
    ...     img = np.zeros((64, 64), np.uint8); c = 32 + rng.uniform(-4, 4, 2)
    ...     pts = c + np.array([[-8.0, 0.0], [8.0, 0.0]])
    ...     for x, y in pts: img[int(y) - 2:int(y) + 3, int(x) - 2:int(x) + 3] = 255
    ...     imgs.append(img); shapes.append(pts); boxes.append([12, 12, 40, 40])
    >>> m = LBFRegressor(n_stages=2, n_trees=2, tree_depth=2, n_pool=8, n_candidates=20, n_init=2,
    ...                  flip=False, radii=(0.3, 0.2), n_jobs=1, progress=False).fit(imgs, np.array(boxes, float), np.array(shapes))
    >>> m.predict(imgs[:2], np.array(boxes[:2], float)).shape
    (2, 2, 2)
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import time
from pathlib import Path
from typing import Sequence

import numpy as np
import scipy.sparse as sp
from tqdm.auto import tqdm

from hcap.errors import InputError
from hcap.face.landmarks import FLIP_68  # noqa: F401  (re-exported: the trainer's default permutation)
from hcap.io import save_npz_atomic
from training.augment import donor_shapes, initial_shapes, mirror_faces, rare_shape_repeats, rotate

log = logging.getLogger(__name__)

# Threshold for padded (unused) nodes: every value goes left, as in a tree that stopped early.
PAD_THRESHOLD = np.float32(1e30)


# --------------------------------------------------------------------------- plain functions

def normalise_shapes(shapes: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Pixel shapes (N, L, 2) -> box-normalised (N, L, 2) for boxes (N, 4) ``(x, y, w, h)``."""
    return (shapes - boxes[:, None, :2]) / boxes[:, None, 2:4]


def denormalise_shapes(norm: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Inverse of :func:`normalise_shapes`."""
    return boxes[:, None, :2] + norm * boxes[:, None, 2:4]


def similarity_from_mean(mean: np.ndarray, shapes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares similarity ``(a, b)`` (N,), ``R = [[a, -b], [b, a]]``, taking centred ``mean`` (L, 2) to ``shapes`` (N, L, 2).

    >>> m = np.array([[-1.0, 0.0], [1.0, 0.0]])
    >>> a, b = similarity_from_mean(m, np.array([[[0.0, -2.0], [0.0, 2.0]]]))   # 90 degrees, scale 2
    >>> float(a[0]), float(b[0])
    (0.0, 2.0)
    """
    mc = mean - mean.mean(axis=0)
    sc = shapes - shapes.mean(axis=1, keepdims=True)
    norm = float((mc * mc).sum())
    a = (sc[..., 0] * mc[:, 0] + sc[..., 1] * mc[:, 1]).sum(axis=1) / norm
    b = (sc[..., 1] * mc[:, 0] - sc[..., 0] * mc[:, 1]).sum(axis=1) / norm
    return a, b


def pool_pixel_coords(norm_shapes: np.ndarray, offsets: np.ndarray, a: np.ndarray, b: np.ndarray,
                      boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (N, L, P) x and y of the pool points ``offsets`` (2, L, P) (mean-shape frame)."""
    ox, oy = offsets[0][None], offsets[1][None]
    a, b = a[:, None, None], b[:, None, None]
    u = norm_shapes[:, :, 0:1] + (a * ox - b * oy)
    v = norm_shapes[:, :, 1:2] + (b * ox + a * oy)
    x = boxes[:, 0, None, None] + u * boxes[:, 2, None, None]
    y = boxes[:, 1, None, None] + v * boxes[:, 3, None, None]
    return x, y


def pool_coords_f32(norm_shapes: np.ndarray, offsets: np.ndarray, a: np.ndarray, b: np.ndarray,
                    boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pool point coordinates (N, L, P) x and y + 0.5, float32, rounded exactly as the ONNX graph rounds them.

    Per face in float64, rounded to float32: ``R = [[a w, -b w], [b h, a h]]`` and the landmark
    centres in pixels + 0.5; then, in float32, ``R @ offsets`` as onnxruntime's MatMul of K = 2
    computes it, ``fma(r1, o1, round(r0 o0))`` (two fused multiply-adds in k order: MLAS on FMA
    CPUs, tested; emulated in float64, where float32 products are exact: only a double rounding,
    ~2^-29 of the values, could differ), plus the centre.
    """
    f32, f64 = np.float32, np.float64
    w, h = boxes[:, 2], boxes[:, 3]
    o0, o1 = (offsets[k].astype(f32).astype(f64)[None] for k in (0, 1))          # (1, L, P)

    def plane(r0, r1, origin, norm, size):
        r0, r1 = (r.astype(f32).astype(f64)[:, None, None] for r in (r0, r1))
        ro = (r1 * o1 + (r0 * o0).astype(f32)).astype(f32)                          # fma(r1, o1, round(r0 o0))
        return ro + (norm * size[:, None] + (origin[:, None] + 0.5)).astype(f32)[..., None]

    return (plane(a * w, -b * w, boxes[:, 0], norm_shapes[:, :, 0], w),
            plane(b * h, a * h, boxes[:, 1], norm_shapes[:, :, 1], h))


def pool_pixel_index_f32(norm_shapes: np.ndarray, offsets: np.ndarray, a: np.ndarray, b: np.ndarray,
                         boxes: np.ndarray, width: np.ndarray, height: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest pixels (N, L, P) x and y of the pool points, in the float32 arithmetic of the ONNX graph.

    The prediction twin of :func:`pool_pixel_coords` + :func:`nearest_pixel_index` (training keeps
    float64): :func:`pool_coords_f32`, clamped into the image (``width``, ``height`` (N,) of each
    face's image) and truncated (= floor(v + 0.5) of the coordinate).
    """
    x, y = pool_coords_f32(norm_shapes, offsets, a, b, boxes)
    f32 = np.float32
    xi = np.clip(x, f32(0), (width - 1).astype(f32)[:, None, None]).astype(np.int64)
    yi = np.clip(y, f32(0), (height - 1).astype(f32)[:, None, None]).astype(np.int64)
    return xi, yi


def nearest_pixel_index(x: np.ndarray, y: np.ndarray, width: np.ndarray, height: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest pixel ``floor(v + 0.5)``, clamped into the image; width/height broadcast with x, y."""
    xi = np.clip(np.floor(x + 0.5), 0, width - 1).astype(np.int64)
    yi = np.clip(np.floor(y + 0.5), 0, height - 1).astype(np.int64)
    return xi, yi


def complete_tree_leaves(values: np.ndarray, feature: np.ndarray, threshold: np.ndarray, depth: int) -> np.ndarray:
    """Leaf (0 .. 2**depth - 1) of complete binary trees for samples.

    Args:
        values: (N, F) float32 feature values.
        feature: (T, 2**depth - 1) int feature index of each internal node (breadth-first order).
        threshold: (T, 2**depth - 1) float32; a value ``<=`` the threshold goes left.
    Returns:
        (N, T) int64 leaf index.
    """
    n, t = values.shape[0], feature.shape[0]
    node = np.zeros((n, t), dtype=np.int64)
    tree = np.arange(t)[None, :]
    rows = np.arange(n)[:, None]
    for _ in range(depth):
        f = feature[tree, node]
        go_right = values[rows, f] > threshold[tree, node]
        node = 2 * node + 1 + go_right
    return node - (2 ** depth - 1)


def sklearn_tree_to_complete(tree, depth: int) -> tuple[np.ndarray, np.ndarray]:
    """(feature, threshold) arrays (2**depth - 1,) of a fitted sklearn tree, padded to a complete tree."""
    n_internal = 2 ** depth - 1
    feature = np.zeros(n_internal, dtype=np.int64)
    threshold = np.full(n_internal, PAD_THRESHOLD, dtype=np.float32)
    t = tree.tree_
    stack = [(0, 0)]  # (complete index, sklearn node or -1 for padding below a leaf)
    while stack:
        k, s = stack.pop()
        if k >= n_internal:
            continue
        if s >= 0 and t.children_left[s] >= 0:
            feature[k] = t.feature[s]
            threshold[k] = np.float32(t.threshold[s])
            stack += [(2 * k + 1, t.children_left[s]), (2 * k + 2, t.children_right[s])]
        else:  # a leaf above full depth: pad so everything goes left
            stack += [(2 * k + 1, -1), (2 * k + 2, -1)]
    return feature, threshold


def ridge_pcg(leaves: np.ndarray, targets: np.ndarray, n_features: int, alpha: float,
              tol: float = 1e-3, max_iter: int = 30, w0: np.ndarray | None = None) -> tuple[np.ndarray, int]:
    """Ridge regression from one-hot leaves to targets, by Jacobi-preconditioned conjugate gradients.

    Solves ``(Phi^T Phi + alpha I) W = Phi^T Y`` where row i of the binary matrix Phi has ones at
    ``leaves[i]`` (N, K) (global leaf ids < n_features).  A dense Gram matrix would cost N K^2
    operations and D^2 memory; CG needs only two sparse products an iteration.  The leaves of one
    tree are disjoint, so the diagonal of ``Phi^T Phi`` is the leaf counts: the preconditioner.
    CG stopped early (``max_iter``) regularises like a stronger ridge: the first iterations fit
    the directions the data determine best.

    ``w0`` warm-starts the iteration (e.g. from the solution for a neighbouring ``alpha``).

    Returns:
        W (n_features, M) float64 and the number of iterations.
    """
    n, k = leaves.shape
    phi = sp.csr_matrix((np.ones(n * k, np.float32), leaves.reshape(-1).astype(np.int64), np.arange(0, n * k + 1, k)),
                        shape=(n, n_features))
    phi_t = phi.T.tocsr()
    precond = (1.0 / (np.bincount(leaves.reshape(-1), minlength=n_features) + alpha))[:, None]

    def apply_a(w):
        w32 = w.astype(np.float32)
        return (phi_t @ (phi @ w32)).astype(np.float64) + alpha * w

    rhs = (phi_t @ targets.astype(np.float32)).astype(np.float64)
    w = precond * rhs if w0 is None else w0.copy()
    r = rhs - apply_a(w)
    z = precond * r
    p = z.copy()
    rz = (r * z).sum(axis=0)
    rhs_norm = np.maximum(np.linalg.norm(rhs, axis=0), 1e-30)
    it = 0
    for it in range(1, max_iter + 1):
        ap = apply_a(p)
        step = rz / np.maximum((p * ap).sum(axis=0), 1e-300)
        w += step * p
        r -= step * ap
        if float((np.linalg.norm(r, axis=0) / rhs_norm).max()) < tol:
            break
        z = precond * r
        rz_new = (r * z).sum(axis=0)
        p = z + (rz_new / np.maximum(rz, 1e-300)) * p
        rz = rz_new
    return w, it


@dataclasses.dataclass
class PackedImages:
    """Grayscale images packed into one flat uint8 array (cheap to share with worker threads)."""

    pixels: np.ndarray   # (sum H*W,) uint8
    start: np.ndarray    # (n,) int64 offset of each image
    width: np.ndarray    # (n,) int64
    height: np.ndarray   # (n,) int64

    @classmethod
    def pack(cls, images: Sequence[np.ndarray]) -> "PackedImages":
        for k, im in enumerate(images):
            if im.ndim != 2 or im.dtype != np.uint8:
                raise ValueError(f"image {k}: expected (H, W) uint8, got {im.shape} {im.dtype}")
        sizes = np.array([im.size for im in images], dtype=np.int64)
        start = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        return cls(np.concatenate([im.reshape(-1) for im in images]), start,
                   np.array([im.shape[1] for im in images], np.int64), np.array([im.shape[0] for im in images], np.int64))

    def sample(self, image: np.ndarray, flip: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Nearest-pixel values (N, ...) int16 at x, y (N, ...) of image ``image`` (N,), mirrored where ``flip``."""
        extra = (slice(None),) + (None,) * (x.ndim - 1)
        w, h = self.width[image][extra], self.height[image][extra]
        xi, yi = nearest_pixel_index(x, y, w, h)
        xi = np.where(flip[extra], w - 1 - xi, xi)
        return self.pixels[self.start[image][extra] + yi * w + xi].astype(np.int16)

    def read(self, image: np.ndarray, xi: np.ndarray, yi: np.ndarray) -> np.ndarray:
        """Pixel values (N, ...) int16 at integer in-image pixels xi, yi (N, ...) of image ``image`` (N,)."""
        extra = (slice(None),) + (None,) * (xi.ndim - 1)
        return self.pixels[self.start[image][extra] + yi * self.width[image][extra] + xi].astype(np.int16)


# --------------------------------------------------------------------------- the estimator

def _fit_landmark_forest(rng_seed: int, values: np.ndarray, candidates: np.ndarray, targets: np.ndarray,
                         n_trees: int, depth: int, subsample: float, max_features: float, min_samples_leaf: int,
                         train_rows: np.ndarray):
    """Forest of one landmark: returns (pairs (T, I, 2), thresholds (T, I), leaves (N, T))."""
    from sklearn.tree import DecisionTreeRegressor  # optional: the train extra (pip install 'hcap[train]')

    rng = np.random.default_rng(rng_seed)
    x = (values[:, candidates[:, 0]] - values[:, candidates[:, 1]]).astype(np.float32)
    feats, thrs = [], []
    for t in range(n_trees):
        rows = rng.choice(train_rows, size=max(2, int(subsample * len(train_rows))), replace=False)
        tree = DecisionTreeRegressor(max_depth=depth, max_features=max_features, min_samples_leaf=min_samples_leaf,
                                     random_state=int(rng.integers(2**31)))
        tree.fit(x[rows], targets[rows])
        f, th = sklearn_tree_to_complete(tree, depth)
        feats.append(f)
        thrs.append(th)
    feat, thr = np.stack(feats), np.stack(thrs)
    leaves = complete_tree_leaves(x, feat, thr, depth)
    return candidates[feat], thr, leaves


class LBFRegressor:
    """LBF face-alignment cascade, scikit-learn style.

    Args:
        n_stages: cascade length; Ren et al. use 5-7, later stages add little.
        n_trees: trees per landmark per stage (the "fast" LBF uses few small trees).
        tree_depth: depth of each complete tree (2**depth leaves = local binary feature length).
        n_pool: pool points sampled per landmark per stage; features are differences of pairs.
        n_candidates: candidate pairs of pool points offered to the trees of one landmark.
        radii: sampling radius of each stage in mean-shape (box) units, shrinking as the shape
            converges (coarse-to-fine, as in the paper); its length must be ``n_stages``.
        n_init: initial shapes per training face: the mean shape plus other faces' shapes.
        flip: also train on mirrored faces (needs ``flip_permutation``; the 68-point one is built in).
        annotation_offset_x: horizontal offset (px) of the annotations from the image content
            that mirroring must keep.  A model trained on mirrored faces cannot tell a face from
            its mirror, so an annotation convention offset ``c`` (points drawn ``c`` px right of
            the feature) turns into ``-c`` on mirrored faces and averages out: the model then
            predicts ``c`` px left of the annotations, on training and test faces alike.  With
            it, mirrored points are placed at ``W - 1 - x + 2c`` (the annotators' convention
            applied to the mirrored image).  Measure it as minus the mean horizontal residual
            that a fit with 0 leaves on its training faces (``horizontal_bias_px_`` after
            ``fit``; the 300-W crops here: +1.06 px, see configs/landmarks.toml).
        jitter_scale, jitter_shift, jitter_rotation_deg: random similarity applied to the extra
            initial shapes, so the cascade learns to recover from detector box noise.
        rare_repeats, rare_tail: faces whose expression lies in the outer ``rare_tail`` of the
            training set (:func:`training.augment.rare_shape_repeats`: eyes nearly closed, mouth
            wide open, mouth stretched or pursed) get ``rare_repeats`` times the start shapes
            (1: no oversampling, the shipped model's setting).  For sets where such faces are
            few (54 of the 2012 faces of the shipped model's set have an eye shut); measured in
            docs/decisions/landmark-rare-expressions.md.
        subsample: fraction of the training samples each tree sees (forest diversity).
        max_features: fraction of candidate pairs tried at each split.
        min_samples_leaf: smallest leaf while growing the trees.
        ridge_alpha: ridge penalty of the global regression, as a fraction of the mean leaf count.
        alpha_grid: if given, each stage picks its penalty from these by the error on
            ``validation_fraction`` held-out faces (the trees never see them), then refits on all.
        n_components: principal directions of the shape increments regressed (0: all 2L).
        cg_iterations: conjugate-gradient iterations of the global regression (early stopping).
        seed: makes the whole fit reproducible.
        n_jobs: parallel landmarks (threads; the tree fitting releases the GIL).
        progress: show a tqdm bar over landmarks per stage.
    """

    def __init__(self, n_stages: int = 6, n_trees: int = 5, tree_depth: int = 5, n_pool: int = 48,
                 n_candidates: int = 400, radii: Sequence[float] = (0.30, 0.20, 0.14, 0.10, 0.07, 0.05),
                 n_init: int = 4, flip: bool = True, flip_permutation: Sequence[int] | None = None,
                 annotation_offset_x: float = 0.0,
                 jitter_scale: float = 0.08, jitter_shift: float = 0.05, jitter_rotation_deg: float = 10.0,
                 rare_repeats: int = 1, rare_tail: float = 0.05, subsample: float = 0.25, max_features: float = 0.15, min_samples_leaf: int = 5,
                 ridge_alpha: float = 8.0, alpha_grid: Sequence[float] = (), validation_fraction: float = 0.1,
                 n_components: int = 48, cg_iterations: int = 30, seed: int = 0, n_jobs: int = 2, progress: bool = True):
        self.n_stages = n_stages
        self.n_trees = n_trees
        self.tree_depth = tree_depth
        self.n_pool = n_pool
        self.n_candidates = n_candidates
        self.radii = tuple(float(r) for r in radii)
        self.n_init = n_init
        self.flip = flip
        self.flip_permutation = None if flip_permutation is None else list(flip_permutation)
        self.annotation_offset_x = float(annotation_offset_x)
        self.jitter_scale = jitter_scale
        self.jitter_shift = jitter_shift
        self.jitter_rotation_deg = jitter_rotation_deg
        self.rare_repeats = int(rare_repeats)
        self.rare_tail = float(rare_tail)
        self.subsample = subsample
        self.max_features = max_features
        self.min_samples_leaf = min_samples_leaf
        self.ridge_alpha = ridge_alpha
        self.alpha_grid = tuple(float(v) for v in alpha_grid)
        self.validation_fraction = validation_fraction
        self.n_components = n_components
        self.cg_iterations = cg_iterations
        self.seed = seed
        self.n_jobs = n_jobs
        self.progress = progress

    # parameters -----------------------------------------------------------------------------
    _PARAMS = ("n_stages", "n_trees", "tree_depth", "n_pool", "n_candidates", "radii", "n_init", "flip",
               "flip_permutation", "annotation_offset_x", "jitter_scale", "jitter_shift", "jitter_rotation_deg", "rare_repeats", "rare_tail", "subsample",
               "max_features", "min_samples_leaf", "ridge_alpha", "alpha_grid", "validation_fraction", "n_components", "cg_iterations", "seed", "n_jobs", "progress")

    def get_params(self, deep: bool = True) -> dict:
        return {k: getattr(self, k) for k in self._PARAMS}

    def set_params(self, **params) -> "LBFRegressor":
        for k, v in params.items():
            if k not in self._PARAMS:
                raise ValueError(f"unknown parameter {k!r}")
            setattr(self, k, v)
        return self

    # fit ------------------------------------------------------------------------------------
    def _check(self, n_points: int) -> np.ndarray | None:
        if len(self.radii) != self.n_stages:
            raise ValueError(f"radii has {len(self.radii)} values for {self.n_stages} stages")
        if self.n_pool < 2 or self.n_candidates < 1 or self.tree_depth < 1 or self.n_trees < 1:
            raise ValueError("n_pool >= 2, n_candidates, tree_depth and n_trees >= 1 are needed")
        if not self.flip:
            return None
        perm = np.asarray(self.flip_permutation if self.flip_permutation is not None else
                          (FLIP_68 if n_points == 68 else []), dtype=np.int64)
        if len(perm) != n_points or sorted(perm.tolist()) != list(range(n_points)):
            raise ValueError(f"flip=True needs a permutation of {n_points} points (flip_permutation)")
        return perm

    def fit(self, images: Sequence[np.ndarray], boxes: np.ndarray, shapes: np.ndarray,
            box_offset_x: float = 0.0) -> "LBFRegressor":
        """Train on grayscale images (list of (H, W) uint8), boxes (N, 4) and pixel shapes (N, L, 2).

        ``box_offset_x``: the detector's systematic horizontal offset (box centre minus landmark
        centre, in box widths; :class:`hcap.face.face_detect.BoxConvention`).  A detector is not
        mirror-symmetric: on a mirrored image it would put its box at the same offset, not at the
        mirrored one.  Mirrored samples get their box moved by ``2 * box_offset_x`` widths so
        they see boxes of the detector's kind (the mean shape then fits both).
        """
        from joblib import Parallel, delayed  # optional: the train extra (pip install 'hcap[train]')

        boxes = np.asarray(boxes, dtype=np.float64)
        shapes = np.asarray(shapes, dtype=np.float64)
        n, n_points = shapes.shape[:2]
        if boxes.shape != (n, 4) or shapes.shape != (n, n_points, 2) or len(images) != n:
            raise ValueError(f"need N images, boxes (N, 4), shapes (N, L, 2); got {len(images)}, {boxes.shape}, {shapes.shape}")
        perm = self._check(n_points)
        rng = np.random.default_rng(self.seed)
        t0 = time.perf_counter()
        packed = PackedImages.pack(images)

        # Samples: (face, mirrored?) x n_init initial shapes (training.augment, shared with ERT).
        # Mirrored faces live in the mirrored image frame: x -> W - 1 - x, points permuted, the box mirrored.
        face = np.arange(n)
        flip = np.zeros(n, bool)
        gt_px, bx = shapes, boxes
        if perm is not None:
            mshape, mbox = mirror_faces(shapes, boxes, packed.width, perm, self.annotation_offset_x, box_offset_x)
            face, flip = np.concatenate([face, face]), np.concatenate([flip, ~flip])
            gt_px, bx = np.concatenate([shapes, mshape]), np.concatenate([boxes, mbox])
        gt = normalise_shapes(gt_px, bx)
        self.mean_shape_ = gt.mean(axis=0)
        rows, cur, extra = self._start_shapes(gt, gt_px, rng)
        s_face, s_flip, s_box, s_gt = face[rows], flip[rows], bx[rows], gt[rows]
        n_samples = self.n_samples_ = len(cur)
        log.info("LBF: %d faces, %d training samples (flip=%s, %d initial shapes each, %d more for %d rare faces), %d points",
                 n, n_samples, perm is not None, self.n_init, len(extra) * self.n_init, len(np.unique(extra)), n_points)

        n_leaves = 2 ** self.tree_depth
        n_feat = n_points * self.n_trees * n_leaves
        # Held-out faces (with their mirror images) choose each stage's ridge penalty; the trees
        # never see them, and the final regression of the stage uses all faces.
        val_rows = np.zeros(0, np.int64)
        if len(self.alpha_grid) > 1 and self.validation_fraction > 0:
            val_faces = rng.permutation(n)[:max(1, int(round(self.validation_fraction * n)))]
            val_rows = np.flatnonzero(np.isin(s_face, val_faces))
        train_rows = np.setdiff1d(np.arange(n_samples), val_rows)
        self.alphas_ = []
        self.offsets_, self.pairs_, self.thresholds_, self.weights_, self.weight_scales_, self.bases_ = [], [], [], [], [], []
        self.train_nme_ = []
        for stage in range(self.n_stages):
            ts = time.perf_counter()
            a, b = similarity_from_mean(self.mean_shape_, cur)
            # Targets: remaining displacement, in the mean-shape frame (R^-1 delta).
            delta = s_gt - cur
            det = (a * a + b * b)[:, None]
            tx = (a[:, None] * delta[..., 0] + b[:, None] * delta[..., 1]) / det
            ty = (-b[:, None] * delta[..., 0] + a[:, None] * delta[..., 1]) / det
            offsets = self._sample_offsets(rng, n_points, self.radii[stage])
            x, y = pool_pixel_coords(cur, offsets, a, b, s_box)
            seeds = rng.integers(0, 2**31, size=n_points)
            cands = [self._candidates(np.random.default_rng(seeds[l])) for l in range(n_points)]

            def job(l):
                values = packed.sample(s_face, s_flip, x[:, l], y[:, l])
                return _fit_landmark_forest(int(seeds[l]), values, cands[l], np.stack([tx[:, l], ty[:, l]], axis=1),
                                            self.n_trees, self.tree_depth, self.subsample, self.max_features,
                                            self.min_samples_leaf, train_rows)

            results = Parallel(n_jobs=self.n_jobs, prefer="threads", return_as="generator")(
                delayed(job)(l) for l in range(n_points))
            results = list(tqdm(results, total=n_points, desc=f"LBF stage {stage + 1}/{self.n_stages}",
                                disable=not self.progress, leave=False))
            pairs = np.stack([r[0] for r in results])          # (L, T, I, 2)
            thr = np.stack([r[1] for r in results])            # (L, T, I)
            local = np.stack([r[2] for r in results], axis=1)  # (N, L, T)
            glob = (local + (np.arange(n_points * self.n_trees).reshape(n_points, self.n_trees) * n_leaves)[None])
            glob = glob.reshape(n_samples, -1)
            target = np.stack([tx, ty], axis=-1).reshape(n_samples, -1)
            # Regress onto the leading principal directions of the increments: shape increments are
            # strongly correlated across points, so n_components << 2L keep almost all of them, and
            # both the CG and the runtime regression get 2L / n_components times cheaper.
            basis = self._increment_basis(target)
            coef = target @ basis.T
            alpha_rel, w = self._select_alpha(glob, coef, basis, cur, s_gt, a, b, n_feat, n_leaves, train_rows, val_rows)
            self.alphas_.append(alpha_rel)
            w, iters = ridge_pcg(glob, coef, n_feat, alpha_rel * n_samples / n_leaves, max_iter=self.cg_iterations, w0=w)
            # Stored as int16 with one scale per stage: half the size of float32, and integer sums
            # are exact in any order, so numpy and onnxruntime agree bit for bit.  The training
            # update below uses the stored weights, exactly as the predictor will.
            w_scale = max(float(np.abs(w).max()), 1e-12) / 32767.0
            w16 = np.round(w / w_scale).astype(np.int16)
            step = self._regress(w16, w_scale, basis, glob).reshape(n_samples, n_points, 2)
            cur = cur + self._rotate(step, a, b)
            self.offsets_.append(offsets.astype(np.float64))
            self.pairs_.append(pairs.astype(np.int16))
            self.thresholds_.append(thr.astype(np.float32))
            self.weights_.append(w16)
            self.weight_scales_.append(w_scale)
            self.bases_.append(basis)
            err = np.linalg.norm((cur - s_gt), axis=-1).mean(axis=1) / self._eye_distance(s_gt)
            self.train_nme_.append(float(np.mean(err) * 100))
            log.info("LBF stage %d/%d: radius %.3f, ridge %d CG iterations, train NME (inter-ocular) %.2f %%, %.1f s",
                     stage + 1, self.n_stages, self.radii[stage], iters, self.train_nme_[-1], time.perf_counter() - ts)
        # Horizontal bias left on the (unmirrored) training faces, px: with flip, minus the
        # annotation offset the mirroring could not represent (see ``annotation_offset_x``).
        plain = ~s_flip
        self.horizontal_bias_px_ = float(((cur[plain, :, 0] - s_gt[plain, :, 0]) * s_box[plain, 2:3]).mean())
        log.info("horizontal bias on the training faces: %+.2f px (annotation_offset_x %.2f)",
                 self.horizontal_bias_px_, self.annotation_offset_x)
        self.n_points_ = n_points
        self.fit_seconds_ = time.perf_counter() - t0
        return self

    def _start_shapes(self, gt: np.ndarray, gt_px: np.ndarray, rng: np.random.Generator):
        """The training samples' faces (S,) (rows of ``gt``), start shapes (S, L, 2), and the faces given
        extra start shapes (one entry an extra set): ``n_init`` starts a face (training.augment), more
        for rare expressions (eyes closed, mouth wide open or stretched) with ``rare_repeats`` > 1."""
        m, n_points = gt.shape[:2]
        jitter = (self.jitter_scale, self.jitter_shift, self.jitter_rotation_deg)
        init = initial_shapes(gt, self.mean_shape_, self.n_init, rng, *jitter)
        rows = np.repeat(np.arange(m), self.n_init)
        cur = init.reshape(m * self.n_init, n_points, 2)
        extra = np.repeat(np.arange(m), rare_shape_repeats(gt_px, self.rare_tail, self.rare_repeats) - 1)
        if len(extra):
            more = donor_shapes(gt, extra, self.mean_shape_, self.n_init, rng, *jitter)
            rows = np.concatenate([rows, np.repeat(extra, self.n_init)])
            cur = np.concatenate([cur, more.reshape(-1, n_points, 2)])
        return rows, cur, extra

    @staticmethod
    def _eye_distance(norm_shapes: np.ndarray) -> np.ndarray:
        if norm_shapes.shape[1] == 68:
            return np.linalg.norm(norm_shapes[:, 36] - norm_shapes[:, 45], axis=-1)
        lo, hi = norm_shapes.min(axis=1), norm_shapes.max(axis=1)
        return np.sqrt(np.prod(hi - lo, axis=-1))

    _rotate = staticmethod(rotate)

    def _sample_offsets(self, rng: np.random.Generator, n_points: int, radius: float) -> np.ndarray:
        # Uniform in the disc (sqrt for the radius), as in the paper.
        r = radius * np.sqrt(rng.uniform(0, 1, size=(n_points, self.n_pool)))
        phi = rng.uniform(0, 2 * np.pi, size=(n_points, self.n_pool))
        return np.stack([r * np.cos(phi), r * np.sin(phi)])  # (2, L, P)

    def _candidates(self, rng: np.random.Generator) -> np.ndarray:
        i, j = np.triu_indices(self.n_pool, k=1)
        pick = rng.choice(len(i), size=min(self.n_candidates, len(i)), replace=False)
        return np.stack([i[pick], j[pick]], axis=1)

    # predict --------------------------------------------------------------------------------
    def _fitted(self) -> None:
        if not hasattr(self, "weights_"):
            raise RuntimeError("LBFRegressor is not fitted")

    def predict(self, images: Sequence[np.ndarray], boxes: np.ndarray, init: np.ndarray | None = None) -> np.ndarray:
        """Shapes (N, L, 2), 0-based pixels, for grayscale images (list of (H, W) uint8) and boxes (N, 4).

        ``init`` (N, L, 2), box-normalised, starts the cascade elsewhere than the mean shape (tracking).
        """
        self._fitted()
        boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
        if len(images) != len(boxes):
            raise ValueError(f"{len(images)} images for {len(boxes)} boxes")
        packed = PackedImages.pack(images)
        return self._predict_packed(packed, np.arange(len(boxes)), boxes, init)

    def _predict_packed(self, packed: PackedImages, image_index: np.ndarray, boxes: np.ndarray,
                        init: np.ndarray | None) -> np.ndarray:
        n = len(boxes)
        # The start shape rounded to float32, as the ONNX graph receives it (``init_shape`` is float32):
        # the float32 pool geometry would otherwise round differently where a coordinate falls on a
        # pixel boundary (a 6e-6 px difference moved 2 of the 224 test faces by >1 px, measured).
        start = self.mean_shape_.astype(np.float32).astype(np.float64)
        cur = np.broadcast_to(start, (n,) + start.shape).copy() if init is None else \
            np.asarray(init, dtype=np.float64).copy()
        n_points = self.mean_shape_.shape[0]
        for offsets, pairs, thr, w, scale, basis in zip(self.offsets_, self.pairs_, self.thresholds_, self.weights_,
                                                        self.weight_scales_, self.bases_):
            a, b = similarity_from_mean(self.mean_shape_, cur)
            # float32 pool geometry, as the ONNX graph (training samples in float64)
            xi, yi = pool_pixel_index_f32(cur, offsets, a, b, boxes, packed.width[image_index], packed.height[image_index])
            values = packed.read(image_index, xi, yi).reshape(n, -1)  # (N, L*P)
            leaves = self._leaves(values, pairs, thr)
            step = self._regress(w, scale, basis, leaves).reshape(n, n_points, 2)
            cur = cur + self._rotate(step, a, b)
        return denormalise_shapes(cur, boxes)

    def _select_alpha(self, glob, coef, basis, cur, s_gt, a, b, n_feat, n_leaves, train_rows, val_rows):
        """The ridge penalty of ``alpha_grid`` with the lowest held-out error, and its solution (warm start)."""
        if len(val_rows) == 0:
            return float(self.ridge_alpha), None
        best, best_err, best_w, w = None, np.inf, None, None
        n_train = len(train_rows)
        for alpha_rel in sorted(self.alpha_grid, reverse=True):  # strong to weak: each warm-starts the next
            w, _ = ridge_pcg(glob[train_rows], coef[train_rows], n_feat, alpha_rel * n_train / n_leaves,
                             max_iter=self.cg_iterations, w0=w)
            step = (np.zeros((len(val_rows), w.shape[1])) + w[glob[val_rows]].sum(axis=1)) @ basis
            moved = cur[val_rows] + self._rotate(step.reshape(len(val_rows), -1, 2), a[val_rows], b[val_rows])
            err = float(np.mean(np.linalg.norm(moved - s_gt[val_rows], axis=-1).mean(axis=1) / self._eye_distance(s_gt[val_rows])))
            log.debug("ridge alpha %.3g: held-out NME %.3f %%", alpha_rel, 100 * err)
            if err < best_err:
                best, best_err, best_w = alpha_rel, err, w.copy()
        log.info("ridge alpha %.3g chosen on %d held-out samples (held-out NME after the stage %.2f %%)",
                 best, len(val_rows), 100 * best_err)
        return float(best), best_w

    def _increment_basis(self, target: np.ndarray) -> np.ndarray:
        """(C, 2L) orthonormal rows: leading eigenvectors of the increments' second moment."""
        dim = target.shape[1]
        c = dim if not self.n_components else min(self.n_components, dim)
        evals, evecs = np.linalg.eigh(target.T @ target)
        order = np.argsort(evals)[::-1]
        kept = float(evals[order[:c]].sum() / max(evals.sum(), 1e-300))
        log.info("increment basis: %d of %d components keep %.2f %% of the increments' energy", c, dim, 100 * kept)
        return evecs[:, order[:c]].T.copy()

    @staticmethod
    def _regress(w_q: np.ndarray, scale: float, basis: np.ndarray, leaves: np.ndarray) -> np.ndarray:
        """Increments (N, 2L) float64: exact integer sum of the quantised weights of the leaves (N, K), times the basis."""
        out = np.zeros((len(leaves), w_q.shape[1]), dtype=np.int64)
        for k in range(leaves.shape[1]):  # loop keeps memory at (N, C), not (N, K, C)
            out += w_q[leaves[:, k]]
        return (out.astype(np.float64) * scale) @ basis

    def stage_tables(self, s: int) -> dict:
        """Stage ``s`` in the layout :mod:`export.onnx_cascade` writes, shared with ERT.

        ``offsets`` (2, G, P): P pool points around each of G centres (mean-shape frame), the
        centres the landmarks ``anchors`` (G,) (None: all L landmarks in order); ``pairs`` (K, I, 2)
        indices into the flattened (G*P) pool values of the I internal nodes of K complete trees,
        ``thresholds`` (K, I); ``weights`` (K * 2**depth, C) int16 over global leaf ids
        (tree * 2**depth + leaf), ``scale``, ``basis`` (C, 2L) interleaved x, y.
        """
        self._fitted()
        pairs = np.asarray(self.pairs_[s], np.int64)                       # (L, T, I, 2)
        base = (np.arange(pairs.shape[0]) * self.n_pool)[:, None, None, None]
        n_int = pairs.shape[2]
        return {"anchors": None, "offsets": np.asarray(self.offsets_[s], np.float64),
                "pairs": (pairs + base).reshape(-1, n_int, 2), "thresholds": np.asarray(self.thresholds_[s]).reshape(-1, n_int),
                "weights": self.weights_[s], "scale": float(self.weight_scales_[s]), "basis": self.bases_[s]}

    def quantized_weights(self, stage: int) -> tuple[np.ndarray, float, np.ndarray]:
        """Global regression of ``stage``: int16 weights (D, C), their scale, and the basis (C, 2L)."""
        self._fitted()
        return self.weights_[stage], float(self.weight_scales_[stage]), self.bases_[stage]

    def _leaves(self, values: np.ndarray, pairs: np.ndarray, thr: np.ndarray) -> np.ndarray:
        """Global leaf ids (N, L*T) for pool values (N, L*P)."""
        n_points, n_trees, n_internal = thr.shape
        p = self.n_pool
        base = (np.arange(n_points) * p)[:, None, None]
        i = (pairs[..., 0] + base).reshape(n_points * n_trees, n_internal)
        j = (pairs[..., 1] + base).reshape(n_points * n_trees, n_internal)
        node = np.zeros((len(values), n_points * n_trees), dtype=np.int64)
        tree = np.arange(n_points * n_trees)[None]
        rows = np.arange(len(values))[:, None]
        t = thr.reshape(n_points * n_trees, n_internal)
        for _ in range(self.tree_depth):
            fi, fj = i[tree, node], j[tree, node]
            diff = (values[rows, fi] - values[rows, fj]).astype(np.float32)
            node = 2 * node + 1 + (diff > t[tree, node])
        local = node - (2 ** self.tree_depth - 1)
        return local + (np.arange(n_points * n_trees) * 2 ** self.tree_depth)[None]

    # persistence ----------------------------------------------------------------------------
    def save(self, path: str | os.PathLike, **metadata) -> None:
        """Save as npz (no pickle): arrays per stage plus the parameters and ``metadata`` as JSON."""
        self._fitted()
        params = {k: v for k, v in self.get_params().items() if k not in ("n_jobs", "progress")}
        meta = {"format": "hcap-lbf", "version": 1, "params": params, "train_nme_interocular": self.train_nme_, "horizontal_bias_px": getattr(self, "horizontal_bias_px_", None), "ridge_alphas": getattr(self, "alphas_", []),
                "fit_seconds": getattr(self, "fit_seconds_", None), **metadata}
        arrays = {"mean_shape": self.mean_shape_, "meta_json": np.array(json.dumps(meta))}
        for s in range(self.n_stages):
            arrays[f"offsets_{s}"] = self.offsets_[s]
            arrays[f"pairs_{s}"] = self.pairs_[s]
            arrays[f"thresholds_{s}"] = self.thresholds_[s]
            arrays[f"weights_{s}"] = self.weights_[s]
            arrays[f"weight_scale_{s}"] = np.array(self.weight_scales_[s])
            arrays[f"basis_{s}"] = self.bases_[s]
        save_npz_atomic(path, **arrays)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "LBFRegressor":
        p = Path(path)
        try:
            with np.load(p, allow_pickle=False) as z:
                meta = json.loads(str(z["meta_json"]))
                if meta.get("format") != "hcap-lbf":
                    raise InputError(p, "not an hcap LBF model (format tag missing)")
                model = cls(**meta["params"], n_jobs=1, progress=False)
                model.mean_shape_ = z["mean_shape"]
                model.offsets_ = [z[f"offsets_{s}"] for s in range(model.n_stages)]
                model.pairs_ = [z[f"pairs_{s}"] for s in range(model.n_stages)]
                model.thresholds_ = [z[f"thresholds_{s}"] for s in range(model.n_stages)]
                model.weights_ = [z[f"weights_{s}"] for s in range(model.n_stages)]
                model.weight_scales_ = [float(z[f"weight_scale_{s}"]) for s in range(model.n_stages)]
                model.bases_ = [z[f"basis_{s}"] for s in range(model.n_stages)]
        except (OSError, ValueError, KeyError) as exc:
            raise InputError(p, f"cannot read LBF model ({exc})") from None
        model.metadata_ = meta
        model.train_nme_ = meta.get("train_nme_interocular", [])
        model.n_points_ = model.mean_shape_.shape[0]
        return model
