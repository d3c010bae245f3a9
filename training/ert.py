"""Ensemble of regression trees (Kazemi & Sullivan, CVPR 2014): gradient-boosted trees on shape-indexed pixels.

Each stage ``t`` of the cascade:

1. a pool of ``n_pool`` points is sampled once at training, uniformly in the mean shape's bounding
   box (padded by ``pool_padding``), each anchored to its nearest mean-shape landmark and stored as
   its offset from it (mean-shape frame, box units); at run time the point is the anchor's current
   position plus the offset under the similarity ``(a, b)`` from the mean to the current shape,
   read from the image at the nearest pixel;
2. ``n_trees`` trees of depth ``tree_depth`` are fitted by gradient boosting (squared loss,
   shrinkage ``nu``) to the remaining shape displacement in the mean-shape frame; every split
   tests one pixel difference against a threshold, the best of ``n_test_splits`` random
   candidates, pairs drawn with the exponential prior ``exp(-distance / lambda_prior)`` (pixels
   close together: differences that survive lighting changes);
3. the leaf vectors of the stage (``n_trees * 2**depth`` of them, ``2L`` values each) are stored
   in the stage's principal directions (``n_components`` of them, a PCA of the leaf vectors) as
   int16 with one scale, the compact form the ONNX graph gathers; the training shapes move by the
   *stored* leaves, so the next stage corrects what the compression lost.

The stored model has exactly the layout of :class:`training.lbf.LBFRegressor`'s global regression
(int16 weights over global leaf ids, a scale and a basis per stage), so one ONNX export
(:mod:`export.onnx_cascade`) and one runtime serve both; only the pixel pool differs (anchored
points instead of discs around every landmark).  Samples, mirrors and initial shapes come from
:mod:`training.augment`, as for LBF.

Example (a tiny synthetic fit: bright dots on dark images, landmarks on the dots):
    >>> rng = np.random.default_rng(0)
    >>> imgs, boxes, shapes = [], [], []
    >>> for k in range(40):
    ...     img = np.zeros((64, 64), np.uint8); c = 32 + rng.uniform(-4, 4, 2)
    ...     pts = c + np.array([[-8.0, 0.0], [8.0, 0.0]])
    ...     for x, y in pts: img[int(y) - 2:int(y) + 3, int(x) - 2:int(x) + 3] = 255
    ...     imgs.append(img); shapes.append(pts); boxes.append([12, 12, 40, 40])
    >>> m = ERTRegressor(n_stages=2, n_trees=10, tree_depth=2, n_pool=20, n_init=2, flip=False,
    ...                  progress=False).fit(imgs, np.array(boxes, float), np.array(shapes))
    >>> m.predict(imgs[:2], np.array(boxes[:2], float)).shape
    (2, 2, 2)
"""

from __future__ import annotations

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
from hcap.io import save_npz_atomic
from training.augment import initial_shapes, mirror_faces, rotate
from training.lbf import (LBFRegressor, PackedImages, denormalise_shapes, normalise_shapes, pool_pixel_coords,
                          pool_pixel_index_f32, similarity_from_mean)

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------- plain functions

def sample_pool(mean_shape: np.ndarray, n_pool: int, padding: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Pool points of one stage: anchors (Q,) int and offsets (2, Q) from them, mean-shape frame.

    Uniform in the mean shape's bounding box grown by ``padding`` of its size on each side; each
    point is anchored to its nearest mean-shape landmark (Kazemi & Sullivan, section 2.3.1).
    """
    lo, hi = mean_shape.min(axis=0), mean_shape.max(axis=0)
    pad = padding * (hi - lo)
    pts = rng.uniform(lo - pad, hi + pad, size=(n_pool, 2))
    d = np.linalg.norm(pts[:, None] - mean_shape[None], axis=-1)
    anchors = d.argmin(axis=1)
    return anchors.astype(np.int64), (pts - mean_shape[anchors]).T.copy()


def pool_positions(mean_shape: np.ndarray, anchors: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Mean-shape positions (Q, 2) of pool points (for the split prior's distances)."""
    return mean_shape[anchors] + offsets.T


def draw_pairs(positions: np.ndarray, n: int, lambda_prior: float, rng: np.random.Generator) -> np.ndarray:
    """``n`` pairs (n, 2) of distinct pool points, accepted with probability ``exp(-distance / lambda_prior)``."""
    out = np.empty((0, 2), np.int64)
    q = len(positions)
    while len(out) < n:
        cand = rng.integers(0, q, size=(8 * n, 2))
        cand = cand[cand[:, 0] != cand[:, 1]]
        dist = np.linalg.norm(positions[cand[:, 0]] - positions[cand[:, 1]], axis=1)
        keep = rng.uniform(size=len(cand)) < np.exp(-dist / lambda_prior)
        out = np.concatenate([out, cand[keep]])
    return out[:n]


def fit_tree(values_t: np.ndarray, search: np.ndarray, positions: np.ndarray, depth: int, n_test_splits: int,
             lambda_prior: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One regression tree on pixel differences, greedy by the squared-error reduction.

    Args:
        values_t: (Q, M) int16 pool pixels of the M samples (transposed: a candidate's pixel row
            is one contiguous copy).
        search: (M, K) float32 residuals the splits are scored on.
    Returns:
        pairs (2**depth - 1, 2) pool indices of each internal node (breadth first), thresholds
        (2**depth - 1,) float32 (``diff > threshold`` goes right), and the leaf (M,) of every sample.
    """
    n_internal = 2 ** depth - 1
    pairs = np.zeros((n_internal, 2), np.int64)
    thr = np.zeros(n_internal, np.float32)
    nodes = [np.arange(values_t.shape[1])]
    for k in range(n_internal):
        idx = nodes[k]
        cand = draw_pairs(positions, n_test_splits, lambda_prior, rng)
        if len(idx) < 2:
            pairs[k], thr[k] = cand[0], np.float32(1e30)     # nothing to split: everything left
            nodes += [idx, idx[:0]]
            continue
        whole = len(idx) == values_t.shape[1]
        vi, vj = values_t[cand[:, 0]], values_t[cand[:, 1]]   # (S, M) row copies
        diff = (vi - vj) if whole else (vi[:, idx] - vj[:, idx])
        diff = diff.astype(np.float32)                        # (S, n)
        # thresholds: the difference of a random sample of the node (quantile-uniform over the data)
        t = diff[np.arange(n_test_splits), rng.integers(0, len(idx), size=n_test_splits)]
        right = diff > t[:, None]                              # (S, n)
        r = search if whole else search[idx]
        total = r.sum(axis=0, dtype=np.float64)
        sum_r = right.astype(np.float32) @ r                   # (S, K), contiguous: BLAS
        n_r = right.sum(axis=1).astype(np.float64)
        n_l = len(idx) - n_r
        sum_l = total[None] - sum_r
        with np.errstate(divide="ignore", invalid="ignore"):
            score = np.where(n_r > 0, (sum_r.astype(np.float64) ** 2).sum(axis=1) / n_r, 0.0) + \
                np.where(n_l > 0, (sum_l ** 2).sum(axis=1) / n_l, 0.0)
        best = int(np.argmax(score))
        pairs[k], thr[k] = cand[best], t[best]
        go = right[best]
        nodes += [idx[~go], idx[go]]
    leaf_of = np.empty(values_t.shape[1], np.int64)
    for j, idx in enumerate(nodes[n_internal:]):
        leaf_of[idx] = j
    return pairs, thr, leaf_of


def leaf_means(leaf_of: np.ndarray, residual: np.ndarray, n_leaves: int) -> np.ndarray:
    """Mean residual (n_leaves, D) of the samples in each leaf (0 for an empty leaf)."""
    m = len(leaf_of)
    onehot = sp.csr_matrix((np.ones(m, np.float32), (leaf_of, np.arange(m))), shape=(n_leaves, m))
    counts = np.bincount(leaf_of, minlength=n_leaves)
    return np.asarray(onehot @ residual, np.float64) / np.maximum(counts, 1)[:, None]


def tree_leaves(values: np.ndarray, pairs: np.ndarray, thr: np.ndarray, depth: int) -> np.ndarray:
    """Leaf (N, T) of every sample in complete trees ``pairs`` (T, I, 2), ``thr`` (T, I) over pool values (N, Q)."""
    n, t = len(values), len(thr)
    node = np.zeros((n, t), np.int64)
    tree = np.arange(t)[None]
    rows = np.arange(n)[:, None]
    for _ in range(depth):
        p = pairs[tree, node]                                   # (N, T, 2)
        diff = (values[rows, p[..., 0]] - values[rows, p[..., 1]]).astype(np.float32)
        node = 2 * node + 1 + (diff > thr[tree, node])
    return node - (2 ** depth - 1)


def compress_leaves(leaf_values: np.ndarray, n_components: int) -> tuple[np.ndarray, float, np.ndarray]:
    """Leaf vectors (K, D) -> int16 coefficients (K, C), their scale and an orthonormal basis (C, D).

    The basis is the leading principal directions (uncentred) of the leaf vectors; ``n_components``
    0 or >= D keeps all D (then only the int16 rounding remains).
    """
    d = leaf_values.shape[1]
    c = d if not n_components or n_components >= d else n_components
    _, _, vt = np.linalg.svd(leaf_values, full_matrices=False)
    basis = vt[:c].copy()
    coef = leaf_values @ basis.T
    scale = max(float(np.abs(coef).max()), 1e-12) / 32767.0
    return np.round(coef / scale).astype(np.int16), scale, basis


# --------------------------------------------------------------------------- the estimator

class ERTRegressor:
    """ERT face-alignment cascade (Kazemi & Sullivan 2014), scikit-learn style.

    Args:
        n_stages: cascade length (the paper and dlib: 10).
        n_trees: boosted trees a stage (paper, dlib: 500).
        tree_depth: depth of every tree (paper, dlib: 4 -> 16 leaves).
        nu: shrinkage of each tree's leaf values (paper, dlib: 0.1).
        n_pool: pool pixels a stage (paper, dlib: 400).
        n_test_splits: random candidate splits tried at each node (paper, dlib: 20).
        lambda_prior: the split-pair prior's length, box units (dlib: 0.1).
        pool_padding: growth of the pool's sampling box around the mean shape, of its size.
        n_init: start shapes per training face (dlib's oversampling; the mean shape + jittered donors).
        flip: also train on mirrored faces (68-point flip map).
        annotation_offset_x, jitter_scale, jitter_shift, jitter_rotation_deg: as for
            :class:`training.lbf.LBFRegressor` (shared augmentation, :mod:`training.augment`).
        n_components: principal directions kept per stage for the leaf vectors (0: all 2L).
        search_components: principal directions of the stage's residuals the split search scores
            candidates on (the leaf values use all 2L): the search costs K / 2L of the full one.
        seed: makes the fit reproducible.
        progress: tqdm bar over the trees of each stage.
    """

    _PARAMS = ("n_stages", "n_trees", "tree_depth", "nu", "n_pool", "n_test_splits", "lambda_prior", "pool_padding",
               "n_init", "flip", "annotation_offset_x", "jitter_scale", "jitter_shift", "jitter_rotation_deg",
               "n_components", "search_components", "seed", "progress")

    def __init__(self, n_stages: int = 10, n_trees: int = 500, tree_depth: int = 4, nu: float = 0.1, n_pool: int = 400,
                 n_test_splits: int = 20, lambda_prior: float = 0.1, pool_padding: float = 0.1, n_init: int = 10,
                 flip: bool = True, annotation_offset_x: float = 0.0, jitter_scale: float = 0.08, jitter_shift: float = 0.05,
                 jitter_rotation_deg: float = 10.0, n_components: int = 0, search_components: int = 32, seed: int = 0,
                 progress: bool = True):
        for k, v in locals().items():
            if k != "self":
                setattr(self, k, v)

    def get_params(self, deep: bool = True) -> dict:
        return {k: getattr(self, k) for k in self._PARAMS}

    # fit ------------------------------------------------------------------------------------
    def fit(self, images: Sequence[np.ndarray], boxes: np.ndarray, shapes: np.ndarray, box_offset_x: float = 0.0) -> "ERTRegressor":
        """Train on grayscale images (list of (H, W) uint8), boxes (N, 4), pixel shapes (N, L, 2).

        ``box_offset_x``: the detector's horizontal box offset (box widths), as for LBF.
        """
        from threadpoolctl import threadpool_limits  # optional: scikit-learn's, with the train extra

        # one BLAS thread: the products are small (20 x n x K), and OpenBLAS's spinning threads
        # cost ~1000x on a loaded machine (a 20 x 40000 x 32 product: 1.6 s against 1 ms, measured)
        with threadpool_limits(1):
            return self._fit(images, boxes, shapes, box_offset_x)

    def _fit(self, images, boxes, shapes, box_offset_x):
        boxes = np.asarray(boxes, np.float64)
        shapes = np.asarray(shapes, np.float64)
        n, n_points = shapes.shape[:2]
        if boxes.shape != (n, 4) or len(images) != n:
            raise ValueError(f"need N images, boxes (N, 4), shapes (N, L, 2); got {len(images)}, {boxes.shape}, {shapes.shape}")
        if self.tree_depth < 1 or self.n_trees < 1 or self.n_pool < 2 or self.n_trees * 32768 > 2 ** 24:
            raise ValueError("tree_depth, n_trees >= 1, n_pool >= 2 and n_trees <= 512 are needed")
        perm = LBFRegressor(flip=self.flip)._check(n_points) if self.flip else None
        rng = np.random.default_rng(self.seed)
        t0 = time.perf_counter()
        packed = PackedImages.pack(images)
        face, flip, gt_px, bx = np.arange(n), np.zeros(n, bool), shapes, boxes
        if perm is not None:
            ms, mb = mirror_faces(shapes, boxes, packed.width, perm, self.annotation_offset_x, box_offset_x)
            face, flip = np.concatenate([face, face]), np.concatenate([flip, ~flip])
            gt_px, bx = np.concatenate([shapes, ms]), np.concatenate([boxes, mb])
        gt = normalise_shapes(gt_px, bx)
        self.mean_shape_ = gt.mean(axis=0)
        init = initial_shapes(gt, self.mean_shape_, self.n_init, rng, self.jitter_scale, self.jitter_shift,
                              self.jitter_rotation_deg)
        rep = lambda arr: np.repeat(arr, self.n_init, axis=0)  # noqa: E731
        s_face, s_flip, s_box, s_gt = rep(face), rep(flip), rep(bx), rep(gt)
        cur = init.reshape(-1, n_points, 2)
        m = len(cur)
        log.info("ERT: %d faces, %d training samples (flip=%s, %d initial shapes each), %d points",
                 n, m, perm is not None, self.n_init, n_points)
        n_leaves = 2 ** self.tree_depth
        self.anchors_, self.offsets_, self.pairs_, self.thresholds_ = [], [], [], []
        self.weights_, self.weight_scales_, self.bases_, self.train_nme_ = [], [], [], []
        self.compression_energy_ = []
        self.leaf_values_ = []   # uncompressed leaves (float32, 2L), kept in memory only: the compression's cost
        for stage in range(self.n_stages):
            ts = time.perf_counter()
            a, b = similarity_from_mean(self.mean_shape_, cur)
            delta = s_gt - cur
            det = (a * a + b * b)[:, None]
            target = np.stack([(a[:, None] * delta[..., 0] + b[:, None] * delta[..., 1]) / det,
                               (-b[:, None] * delta[..., 0] + a[:, None] * delta[..., 1]) / det], axis=-1)
            anchors, offsets = sample_pool(self.mean_shape_, self.n_pool, self.pool_padding, rng)
            positions = pool_positions(self.mean_shape_, anchors, offsets)
            x, y = pool_pixel_coords(cur[:, anchors], offsets[:, :, None], a, b, s_box)
            values = packed.sample(s_face, s_flip, x[..., 0], y[..., 0])           # (M, Q) int16
            resid = target.reshape(m, -1).astype(np.float32)
            values_t = np.ascontiguousarray(values.T)
            # splits are scored on the residual's leading principal directions (of the stage's
            # targets): a (S, n) x (n, K) product per node instead of (n, 2L); the leaves keep all 2L
            evals, evecs = np.linalg.eigh(resid.T.astype(np.float64) @ resid)
            proj = evecs[:, np.argsort(evals)[::-1][:self.search_components]].astype(np.float32)
            search = resid @ proj
            pairs = np.zeros((self.n_trees, n_leaves - 1, 2), np.int64)
            thr = np.zeros((self.n_trees, n_leaves - 1), np.float32)
            leaf_vals = np.zeros((self.n_trees, n_leaves, resid.shape[1]), np.float64)
            for t in tqdm(range(self.n_trees), desc=f"ERT stage {stage + 1}/{self.n_stages}", disable=not self.progress,
                          leave=False):
                pairs[t], thr[t], leaf_of = fit_tree(values_t, search, positions, self.tree_depth, self.n_test_splits,
                                                     self.lambda_prior, rng)
                leaf_vals[t] = self.nu * leaf_means(leaf_of, resid, n_leaves)
                step_t = leaf_vals[t].astype(np.float32)
                resid -= step_t[leaf_of]
                search -= (step_t @ proj)[leaf_of]
            flat = leaf_vals.reshape(-1, resid.shape[1])
            w16, scale, basis = compress_leaves(flat, self.n_components)
            kept = float(((flat @ basis.T) ** 2).sum() / max((flat ** 2).sum(), 1e-300))
            # the training shapes move by the stored (compressed, quantised) leaves, as at run time
            leaves = tree_leaves(values, pairs, thr, self.tree_depth) + (np.arange(self.n_trees) * n_leaves)[None]
            step = LBFRegressor._regress(w16, scale, basis, leaves).reshape(m, n_points, 2)
            cur = cur + rotate(step, a, b)
            self.anchors_.append(anchors)
            self.offsets_.append(offsets)
            self.pairs_.append(pairs.astype(np.int16))
            self.thresholds_.append(thr)
            self.weights_.append(w16)
            self.weight_scales_.append(scale)
            self.bases_.append(basis)
            self.compression_energy_.append(kept)
            self.leaf_values_.append(flat.astype(np.float32))
            err = np.linalg.norm(cur - s_gt, axis=-1).mean(axis=1) / LBFRegressor._eye_distance(s_gt)
            self.train_nme_.append(float(100 * err.mean()))
            log.info("ERT stage %d/%d: train NME (inter-ocular) %.2f %%, leaf basis %d of %d keeps %.3f %% of the "
                     "leaf energy, %.1f s", stage + 1, self.n_stages, self.train_nme_[-1], len(basis), basis.shape[1],
                     100 * kept, time.perf_counter() - ts)
        self.n_points_ = n_points
        self.fit_seconds_ = time.perf_counter() - t0
        return self

    # predict --------------------------------------------------------------------------------
    def _fitted(self) -> None:
        if not hasattr(self, "weights_"):
            raise RuntimeError("ERTRegressor is not fitted")

    def predict(self, images: Sequence[np.ndarray], boxes: np.ndarray, init: np.ndarray | None = None,
                uncompressed: bool = False) -> np.ndarray:
        """Shapes (N, L, 2), 0-based pixels, for grayscale images (list of (H, W) uint8) and boxes (N, 4).

        ``init`` (N, L, 2), box-normalised, starts the cascade elsewhere than the mean shape.
        ``uncompressed``: use the float leaves of a fit in this process instead of the stored ones
        (measures the compression's cost).
        Pool coordinates in the float32 arithmetic of the ONNX graph (:func:`training.lbf.pool_pixel_index_f32`).
        """
        self._fitted()
        boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
        if len(images) != len(boxes):
            raise ValueError(f"{len(images)} images for {len(boxes)} boxes")
        packed = PackedImages.pack(images)
        n = len(boxes)
        idx = np.arange(n)
        start = self.mean_shape_.astype(np.float32).astype(np.float64)
        cur = np.broadcast_to(start, (n,) + start.shape).copy() if init is None else np.asarray(init, np.float64).copy()
        n_leaves = 2 ** self.tree_depth
        for s in range(self.n_stages):
            a, b = similarity_from_mean(self.mean_shape_, cur)
            xi, yi = pool_pixel_index_f32(cur[:, self.anchors_[s]], self.offsets_[s][:, :, None], a, b, boxes,
                                          packed.width, packed.height)
            values = packed.read(idx, xi[..., 0], yi[..., 0])
            leaves = tree_leaves(values, self.pairs_[s].astype(np.int64), self.thresholds_[s], self.tree_depth)
            leaves = leaves + (np.arange(self.n_trees) * n_leaves)[None]
            if uncompressed:
                step = self.leaf_values_[s][leaves].sum(axis=1, dtype=np.float64)
            else:
                step = LBFRegressor._regress(self.weights_[s], self.weight_scales_[s], self.bases_[s], leaves)
            cur = cur + rotate(step.reshape(n, -1, 2), a, b)
        return denormalise_shapes(cur, boxes)

    def stage_tables(self, s: int) -> dict:
        """Stage ``s`` in the layout :mod:`export.onnx_cascade` writes (see :meth:`training.lbf.LBFRegressor.stage_tables`)."""
        self._fitted()
        return {"anchors": self.anchors_[s], "offsets": self.offsets_[s][:, :, None],
                "pairs": self.pairs_[s].astype(np.int64), "thresholds": self.thresholds_[s],
                "weights": self.weights_[s], "scale": float(self.weight_scales_[s]), "basis": self.bases_[s]}

    # persistence ----------------------------------------------------------------------------
    _ARRAYS = ("anchors", "offsets", "pairs", "thresholds", "weights", "bases")

    def save(self, path: str | os.PathLike, **metadata) -> None:
        """Save as npz (no pickle): arrays per stage, parameters and ``metadata`` as JSON."""
        self._fitted()
        params = {k: v for k, v in self.get_params().items() if k != "progress"}
        meta = {"format": "hcap-ert", "version": 1, "regressor": "ert", "params": params,
                "train_nme_interocular": self.train_nme_, "compression_energy": self.compression_energy_,
                "fit_seconds": getattr(self, "fit_seconds_", None), **metadata}
        arrays = {"mean_shape": self.mean_shape_, "meta_json": np.array(json.dumps(meta)),
                  "weight_scales": np.array(self.weight_scales_)}
        for s in range(self.n_stages):
            for name in self._ARRAYS:
                arrays[f"{name}_{s}"] = getattr(self, name + "_")[s]
        save_npz_atomic(path, **arrays)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "ERTRegressor":
        p = Path(path)
        try:
            with np.load(p, allow_pickle=False) as z:
                meta = json.loads(str(z["meta_json"]))
                if meta.get("format") != "hcap-ert":
                    raise InputError(p, "not an hcap ERT model (format tag missing)")
                model = cls(**meta["params"], progress=False)
                model.mean_shape_ = z["mean_shape"]
                model.weight_scales_ = [float(v) for v in z["weight_scales"]]
                for name in cls._ARRAYS:
                    setattr(model, name + "_", [z[f"{name}_{s}"] for s in range(model.n_stages)])
        except (OSError, ValueError, KeyError) as exc:
            raise InputError(p, f"cannot read ERT model ({exc})") from None
        model.metadata_ = meta
        model.train_nme_ = meta.get("train_nme_interocular", [])
        model.compression_energy_ = meta.get("compression_energy", [])
        model.n_points_ = model.mean_shape_.shape[0]
        return model
