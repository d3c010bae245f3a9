"""Export a fitted :class:`training.lbf.LBFRegressor` as ONE ONNX graph for the whole cascade.

Graph (opset 18 + ai.onnx.ml 3):

- inputs: ``image`` (N, H, W) uint8 grayscale; ``boxes`` (B, 4) float32 ``(x, y, w, h)``;
  ``image_index`` (B,) int64, the image of each box; ``init_shape`` (B, L, 2) float32, the
  starting shape in box-normalised coordinates (the mean shape from the metadata, or the previous
  frame's shape when tracking).
- output: ``points`` (B, L, 2) float32, 0-based pixels.

Per stage: similarity from the mean shape (float64), pool coordinates in the planar (2, L, P)
layout in float32, nearest-pixel GatherElements (int32 indices) from the flattened images, pixel
differences of the pairs the trees use, one ``TreeEnsembleRegressor`` whose output for tree ``k``
is the global id of the leaf the sample reaches (int32), then a Gather of the int16 regression
weights (in the principal directions of the increments), their exact integer-valued sum over the
trees as a MatMul of ones, a MatMul back to the 2L coordinates, and the increment rotated back into the image (the shape state float64).
The numpy predictor (:func:`training.lbf.pool_pixel_index_f32`) rounds the float32 pool
coordinates exactly as onnxruntime does (its MatMul of K = 2 is two fused multiply-adds in k
order on CPUs with FMA: tested), and the sums are exact, so the graph agrees with it to ~2e-5 px
(float32 output rounding; tested to 1e-3 px).  float32 instead of float64 for the (B, 2, L, P)
coordinates: one face 0.82 -> 0.74 ms, batches 2500 -> 3330 faces/s (CPU time, one thread).
The tree sum as a (1, K) x (B, K, C) MatMul of ones instead of a ReduceSum over the middle axis
(same sums, outputs bit-identical), with int32 leaf ids and pair indices: one face 1.066 -> 1.004
and 1.141 -> 1.052 ms, batches 1927 -> 1966 and 1798 -> 1866 faces/s (two interleaved sets of 30
rounds, one thread, wall clock, load 2.7-4.6: the host ~1.4x slower than for the figures above).
Measured then and not kept: one top-level ``If`` around two whole cascades instead of one per
stage (21.4 MB, within the noise both ways); GatherElements with the pair indices expanded to
(B, F) for both cases, no ``If`` (one face the same, batches ~10 % slower); session options (no
memory pattern or arena, extended optimisation): within the noise.  A node costs ~0.45 us
(a chain of 300 trivial ones), so ~0.12 ms of a run is node overhead.

Why not fold the regression into the trees (a ``TreeEnsembleRegressor`` with ``n_targets`` = C
whose leaf weights are the rows of W, summed by the ensemble)?  Measured on the default model
(one stage, onnxruntime 1.32, one thread): 51 us a face against 22 us for leaf ids + Gather +
ReduceSum, and the file would grow by ~11 bytes per leaf and component (unpacked repeated
``ints`` attributes: ~40 MB for 7 stages), over the 30 MB budget.

Metadata (``metadata_props``): ``hcap_lbf`` JSON with the mean shape, box convention, training set,
number of points, and the measured NME.
"""

from __future__ import annotations

import json
import os

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from hcap.io import write_bytes_atomic

OPSET = 18
ML_OPSET = 3
DOC_STRINGS = {"lbf": "LBF face-landmark cascade (Ren et al. 2014)",
               "ert": "ERT face-landmark cascade (Kazemi & Sullivan 2014)"}


def _pool_index_nodes(t: str) -> list:
    """Pool coordinates ``t+pxy`` (B, 2, L, P) float32 (+0.5 already added) -> flat pixel indices ``t+idx_f`` (B*L*P,) int32.

    Cast truncates towards zero: it differs from floor only below 0, which clamps to 0 either way,
    so clamp + Cast equals the predictor's clamp(floor(v + 0.5)) with one pass less over the
    coordinates.  The x and y planes are clamped apart by ``Clip`` with scalar bounds (truncation
    of a value in [0, W - 1] stays in it), then ``x + W y`` in int32 (exact; the runtime refuses
    inputs of 2^31 pixels or more).  Measured against the earlier Cast, broadcast Max/Min against
    (2, 1, 1) bounds and a (1, 2) x (2, L*P) int64 MatMul for the strides: 17 against 24 us a
    stage for one face, 15 against 23 in batches (one thread; the same indices, float64); int32
    instead of int64 indices then saved a further ~4 % in batches.
    """
    N = helper.make_node
    return [
        N("Split", [t + "pxy", "split11"], [t + "px", t + "py"], axis=1),   # (B, 1, L, P) each
        N("Clip", [t + "px", "zero_d", "Wmax_d"], [t + "cx"]),
        N("Clip", [t + "py", "zero_d", "Hmax_d"], [t + "cy"]),
        N("Cast", [t + "cx"], [t + "ix"], to=TensorProto.INT32),
        N("Cast", [t + "cy"], [t + "iy"], to=TensorProto.INT32),
        N("Mul", [t + "iy", "Wi"], [t + "yw"]),
        N("Add", [t + "ix", t + "yw"], [t + "lin"]),
        N("Add", [t + "lin", "img_base"], [t + "lin_b"]),              # + image * H * W
        N("Reshape", [t + "lin_b", "flat"], [t + "idx_f"])]


def _pair_difference_nodes(t: str, c, uniq: np.ndarray) -> list:
    """Pool values ``t+vals`` (B, L*P) -> differences of the pairs ``uniq`` (F, 2) the trees test, ``t+feat`` (B, F).

    Two ways, chosen at run time by an ``If`` on the batch size, because onnxruntime's kernels
    favour different layouts (measured on this model, one thread): for one face, GatherElements
    (a plain loop, ~1 ns an element) beats Gather (one block copy per index, ~6 ns) 3-4x; for
    batches, Gather of whole rows of the transposed (L*P, B) values copies B values per index
    and wins instead (GatherElements would need the indices expanded to (B, 2F)).
    """
    N = helper.make_node
    # two GatherElements rather than one of both index sets and a Split (saves the Split's copy:
    # 17.7 -> 16.0 us a stage for one face, measured)
    single = [
        N("GatherElements", [t + "vals", c(t + "pi1", uniq[:, 0][None].astype(np.int32))], [t + "vi1"], axis=1),
        N("GatherElements", [t + "vals", c(t + "pj1", uniq[:, 1][None].astype(np.int32))], [t + "vj1"], axis=1),
        N("Sub", [t + "vi1", t + "vj1"], [t + "feat1"])]
    batch = [
        N("Transpose", [t + "vals"], [t + "vals_t"], perm=[1, 0]),
        N("Gather", [t + "vals_t", c(t + "pi", uniq[:, 0].astype(np.int32))], [t + "vi"], axis=0),
        N("Gather", [t + "vals_t", c(t + "pj", uniq[:, 1].astype(np.int32))], [t + "vj"], axis=0),
        N("Sub", [t + "vi", t + "vj"], [t + "feat_t"]),
        N("Transpose", [t + "feat_t"], [t + "featB"], perm=[1, 0])]
    g1 = helper.make_graph(single, t + "single", [], [helper.make_tensor_value_info(t + "feat1", TensorProto.FLOAT, None)])
    g2 = helper.make_graph(batch, t + "batch", [], [helper.make_tensor_value_info(t + "featB", TensorProto.FLOAT, None)])
    return [N("If", ["is_single"], [t + "feat"], then_branch=g1, else_branch=g2)]


def _const(nodes: list, inits: list, name: str, value: np.ndarray) -> str:
    inits.append(numpy_helper.from_array(np.asarray(value), name))
    return name


def _tree_ensemble_attrs(pairs_used: np.ndarray, thr: np.ndarray, depth: int, feature_of_node: np.ndarray) -> dict:
    """TreeEnsembleRegressor attributes for complete trees whose leaf values are global leaf ids."""
    n_trees, n_internal = thr.shape
    n_leaves = 2 ** depth
    n_nodes = n_internal + n_leaves
    node_ids = np.tile(np.arange(n_nodes), n_trees)
    tree_ids = np.repeat(np.arange(n_trees), n_nodes)
    internal = np.arange(n_nodes) < n_internal
    modes = np.where(np.tile(internal, n_trees), "BRANCH_LEQ", "LEAF")
    feat = np.zeros((n_trees, n_nodes), np.int64)
    feat[:, :n_internal] = feature_of_node
    vals = np.zeros((n_trees, n_nodes), np.float32)
    vals[:, :n_internal] = thr
    k = np.arange(n_nodes)
    true_ids = np.where(internal, 2 * k + 1, 0)   # x <= threshold: left child
    false_ids = np.where(internal, 2 * k + 2, 0)
    leaf_nodes = np.arange(n_internal, n_nodes)
    target_tree = np.repeat(np.arange(n_trees), n_leaves)
    target_node = np.tile(leaf_nodes, n_trees)
    target_weight = (np.arange(n_trees)[:, None] * n_leaves + np.arange(n_leaves)[None]).reshape(-1).astype(np.float32)
    return dict(
        nodes_treeids=tree_ids.tolist(), nodes_nodeids=node_ids.tolist(), nodes_featureids=feat.reshape(-1).tolist(),
        nodes_values=vals.reshape(-1).tolist(), nodes_modes=modes.tolist(),
        nodes_truenodeids=np.tile(true_ids, n_trees).tolist(), nodes_falsenodeids=np.tile(false_ids, n_trees).tolist(),
        nodes_missing_value_tracks_true=[0] * (n_trees * n_nodes),
        target_treeids=target_tree.tolist(), target_nodeids=target_node.tolist(), target_ids=target_tree.tolist(),
        target_weights=target_weight.tolist(), n_targets=n_trees, aggregate_function="SUM", post_transform="NONE")


def _stage_nodes(model, s: int, cur: str, c, inits: list, depth: int) -> tuple[list, str]:
    """The nodes of cascade stage ``s`` from the planar state ``cur`` (B, 2L): its pool pixels, trees
    and regression; returns them and the name of the next state.  ``c`` makes a named constant."""
    N = helper.make_node
    t = f"s{s}_"
    st = model.stage_tables(s)
    offsets3 = np.asarray(st["offsets"], np.float64)             # (2, G, P): P points around each of G centres
    n_groups, p = offsets3.shape[1:]
    offsets = offsets3.reshape(2, -1)                            # (2, G*P)
    anchors = st["anchors"]                                      # (G,) landmark of each centre, None: G = L
    flat_pairs = np.asarray(st["pairs"], np.int64).reshape(-1, 2)   # into the (G*P) value vector
    thr = np.asarray(st["thresholds"], np.float32)               # (K, I)
    w_q, w_scale, basis = st["weights"], st["scale"], st["basis"]   # (D, C) int16, float, (C, 2L) interleaved
    # basis columns in planar order, scale folded in: step = sum_int @ (scale * basis)
    planar_basis = w_scale * np.concatenate([basis[:, 0::2], basis[:, 1::2]], axis=1)
    n_trees_total = len(thr)
    uniq, inverse = np.unique(flat_pairs, axis=0, return_inverse=True)
    feature_of_node = inverse.reshape(n_trees_total, -1)
    gp = f"{n_groups}x{p}"
    if not any(i.name == "s2gp_" + gp for i in inits):
        c("s2gp_" + gp, np.array([-1, 2, n_groups, p], np.int64))
        c("sgp_" + gp, np.array([-1, n_groups * p], np.int64))
    # float32 holding the int16 weights: a sum of K of them stays below 2^24 for K <= 512
    # trees, so it is exact in any order (the float ReduceSum is also 2-3x faster than int32's).
    # Gathering int16 and casting (half the file) was measured: the Cast of the (B, K, C)
    # gathered rows costs ~5 us a face a stage in batches (profiled, 32 faces), so not done.
    w_dtype = np.float32 if n_trees_total * 32768 <= 2 ** 24 else np.int32
    ones_k = f"ones_{n_trees_total}_{np.dtype(w_dtype).name}"   # (1, K), shared by the stages
    if not any(i.name == ones_k for i in inits):
        c(ones_k, np.ones((1, n_trees_total), w_dtype))
    centre = [N("Reshape", [t + "cpx_f", "s2l1"], [t + "cpx4"])]
    if anchors is not None:   # the centres are landmarks picked by the anchors: (B, 2, G, 1)
        centre = [N("Reshape", [t + "cpx_f", "s2l1"], [t + "cpxl"]),
                  N("Gather", [t + "cpxl", c(t + "anchors", np.asarray(anchors, np.int64))], [t + "cpx4"], axis=2)]
    attrs = _tree_ensemble_attrs(uniq, thr, depth, feature_of_node)
    nodes = [
        # similarity R = [[a, -b], [b, a]] as [a, -b, b, a]  (B, 4)
        N("MatMul", [cur, "sim_rot"], [t + "r4"]),
        # pool points (B, 2, L, P) in pixels: (box origin + 0.5 + size * shape) + (size * R) offsets,
        # then the nearest pixel, clamped, as a linear index y * W + x + image * H * W
        N("Mul", [t + "r4", "bwh4"], [t + "rs4"]),                                  # rows scaled by w, h
        N("Reshape", [t + "rs4", "s22"], [t + "Rs"]),
        # the (B, 2, L, P) pool coordinates in float32 (training.lbf.pool_pixel_index_f32 is
        # the same arithmetic): half the memory traffic of doubles, the per-face terms rounded
        N("Cast", [t + "Rs"], [t + "Rs_f"], to=TensorProto.FLOAT),
        N("MatMul", [t + "Rs_f", c(t + "off", offsets.astype(np.float32))], [t + "ro"]),   # (B, 2, L*P)
        N("Reshape", [t + "ro", "s2gp_" + gp], [t + "ro4"]),
        N("Mul", [cur, "bscale"], [t + "cs"]),
        N("Add", [t + "cs", "borigin_r"], [t + "cpx"]),                             # (B, 2L)
        N("Cast", [t + "cpx"], [t + "cpx_f"], to=TensorProto.FLOAT),
    ] + centre + [
        N("Add", [t + "cpx4", t + "ro4"], [t + "pxy"]),
    ] + _pool_index_nodes(t) + [
        # GatherElements, not Gather: onnxruntime's Gather copies one block per index (~6 ns
        # each), GatherElements runs a plain loop (measured 2-4x faster here)
        N("GatherElements", ["pixels", t + "idx_f"], [t + "val8"], axis=0),       # (B*L*P,) uint8
        N("Cast", [t + "val8"], [t + "valf"], to=TensorProto.FLOAT),
        N("Reshape", [t + "valf", "sgp_" + gp], [t + "vals"]),                     # (B, G*P)
    ] + _pair_difference_nodes(t, c, uniq) + [
        # the trees: the global id of the leaf each reaches (B, K)
        N("TreeEnsembleRegressor", [t + "feat"], [t + "leaf_f"], domain="ai.onnx.ml", **attrs),
        N("Cast", [t + "leaf_f"], [t + "leaf"], to=TensorProto.INT32),
        # global regression: exact integer sum of the quantised weights, then the basis; the sum
        # over the K trees as a (1, K) x (B, K, C) MatMul of ones rather than a ReduceSum (exact
        # either way, see w_dtype; one face 6-8 % faster overall, batches the same: module docstring)
        N("Gather", [c(t + "W", w_q.astype(w_dtype)), t + "leaf"], [t + "wg"], axis=0),   # (B, K, C)
        N("MatMul", [ones_k, t + "wg"], [t + "wsum"]),                                      # (B, 1, C)
        N("Cast", [t + "wsum"], [t + "wsum_d"], to=TensorProto.DOUBLE),
        N("MatMul", [t + "wsum_d", c(t + "basis", planar_basis)], [t + "step0"]),         # (B, 2L)
        N("Reshape", [t + "step0", "s2l_planar"], [t + "step"]),                           # (B, 2, L)
        # rotate the increment into the box frame and add
        N("Reshape", [t + "r4", "s22"], [t + "R"]),
        N("MatMul", [t + "R", t + "step"], [t + "upd"]),
        N("Reshape", [t + "upd", "s2l"], [t + "upd2"]),
        N("Add", [cur, t + "upd2"], [t + "next"]),
    ]
    return nodes, t + "next"


def build_graph(model, metadata: dict | None = None) -> onnx.ModelProto:
    """The ONNX model of fitted LBF ``model`` (a :class:`training.lbf.LBFRegressor`).

    The graph is written for the kernels onnxruntime runs fastest, not for few nodes (a node costs
    only ~0.2-0.5 us, measured): the similarity is one MatMul (the mean shape is centred, so the
    current shape needs no centring), pool points are one (B, 2, 2) x (2, L*P) MatMul in the
    planar layout, pixels are read by GatherElements, the regression is Gather + exact sum (a MatMul
    of ones) + one MatMul with the scaled basis, and the rotation of the increment is one batched MatMul.
    """
    if not hasattr(model, "weights_"):
        raise ValueError("the landmark model is not fitted")
    regressor = "ert" if model.__class__.__name__ == "ERTRegressor" else "lbf"
    mean = np.asarray(model.mean_shape_, np.float64)  # (L, 2)
    n_points = mean.shape[0]
    depth = model.tree_depth
    nodes: list = []
    inits: list = []
    N = helper.make_node

    def c(name, value):
        return _const(nodes, inits, name, value)

    mc = mean - mean.mean(axis=0)
    norm = float((mc * mc).sum())
    # planar state (B, 2L) = [x_0..x_L-1, y_0..y_L-1];  [a, b] = state @ sim
    sim = np.zeros((2 * n_points, 2))
    sim[:n_points, 0], sim[n_points:, 0] = mc[:, 0] / norm, mc[:, 1] / norm
    sim[:n_points, 1], sim[n_points:, 1] = -mc[:, 1] / norm, mc[:, 0] / norm
    # [a, b] @ rot = [a, -b, b, a] -> R (B, 2, 2)
    rot = np.array([[1.0, 0.0, 0.0, 1.0], [0.0, -1.0, 1.0, 0.0]])
    # boxes (x, y, w, h) @ sel -> [w, w, h, h], planar [w]*L + [h]*L, and planar [x]*L + [y]*L
    sel_wh4 = np.zeros((4, 4))
    sel_wh4[2, :2], sel_wh4[3, 2:] = 1.0, 1.0
    sel_scale = np.zeros((4, 2 * n_points))
    sel_scale[2, :n_points], sel_scale[3, n_points:] = 1.0, 1.0
    sel_origin = np.zeros((4, 2 * n_points))
    sel_origin[0, :n_points], sel_origin[1, n_points:] = 1.0, 1.0
    nodes += [
        N("Shape", ["image"], ["img_shape"]),
        N("Slice", ["img_shape", c("s1", np.array([1], np.int64)), c("s3", np.array([3], np.int64))], ["HW2"]),  # [H, W]
        N("ReduceProd", ["HW2"], ["HW"], keepdims=1),
        N("Reshape", ["image", c("flat", np.array([-1], np.int64))], ["pixels"]),
        # clamp bounds W - 1, H - 1 (double scalars) and the row stride W (int64)
        N("Sub", ["HW2", c("one_i", np.array([1], np.int64))], ["HWmax"]),
        N("Cast", ["HWmax"], ["HWmax_d"], to=TensorProto.FLOAT),
        N("Gather", ["HWmax_d", c("i0", np.array(0, np.int64))], ["Hmax_d"], axis=0),   # scalars: Clip's bounds
        N("Gather", ["HWmax_d", c("i1", np.array(1, np.int64))], ["Wmax_d"], axis=0),
        N("Gather", ["HW2", "i1"], ["Wi64"], axis=0),                                  # the row stride W
        N("Cast", ["Wi64"], ["Wi"], to=TensorProto.INT32),
        # image_index (B,) -> (B, 1, 1) offset into the flat pixels
        N("Mul", ["image_index", "HW"], ["img_base0"]),
        N("Reshape", ["img_base0", c("sb111", np.array([-1, 1, 1, 1], np.int64))], ["img_base64"]),
        N("Cast", ["img_base64"], ["img_base"], to=TensorProto.INT32),
        # boxes (B, 4) -> [w, w, h, h] (scales the rotation rows), and the planar (B, 2L) scale
        # [w]*L + [h]*L and origin (+ 0.5 for rounding) of the box
        N("Cast", ["boxes"], ["boxes_d"], to=TensorProto.DOUBLE),
        N("MatMul", ["boxes_d", c("sel_wh4", sel_wh4)], ["bwh4"]),
        N("MatMul", ["boxes_d", c("sel_scale", sel_scale)], ["bscale"]),
        N("MatMul", ["boxes_d", c("sel_origin", sel_origin)], ["borigin"]),
        N("Add", ["borigin", c("half", np.array(0.5))], ["borigin_r"]),
        # one face or a batch: picks the faster pair-difference kernels (_pair_difference_nodes)
        N("Shape", ["boxes"], ["boxes_shape"]),
        N("Slice", ["boxes_shape", c("s0", np.array([0], np.int64)), "s1"], ["B1"]),
        N("Equal", ["B1", "one_i"], ["is_single"]),
        # state (B, 2L) planar float64: [x_0 .. x_L-1, y_0 .. y_L-1]
        N("Cast", ["init_shape"], ["init_d"], to=TensorProto.DOUBLE),
        N("Transpose", ["init_d"], ["init_planar"], perm=[0, 2, 1]),
        N("Reshape", ["init_planar", c("s2l", np.array([-1, 2 * n_points], np.int64))], ["cur_0"]),
    ]
    c("sim_rot", sim @ rot)   # state @ sim = [a, b]; [a, b] @ rot = [a, -b, b, a]: one MatMul
    c("s22", np.array([-1, 2, 2], np.int64))
    c("s2l1", np.array([-1, 2, n_points, 1], np.int64))
    c("split11", np.array([1, 1], np.int64))
    c("s2l_planar", np.array([-1, 2, n_points], np.int64))
    c("zero_d", np.array(0.0, np.float32))

    cur = "cur_0"
    for s in range(model.n_stages):
        stage, cur = _stage_nodes(model, s, cur, c, inits, depth)
        nodes += stage
    nodes += [
        N("Mul", [cur, "bscale"], ["outs"]),
        N("MatMul", ["boxes_d", c("sel_origin_out", sel_origin)], ["borigin_o"]),
        N("Add", ["borigin_o", "outs"], ["out_flat"]),
        N("Reshape", ["out_flat", "s2l_planar"], ["out_planar"]),
        N("Transpose", ["out_planar"], ["out_d"], perm=[0, 2, 1]),
        N("Cast", ["out_d"], ["points"], to=TensorProto.FLOAT),
    ]
    graph = helper.make_graph(
        nodes, "hcap_lbf_cascade",
        inputs=[helper.make_tensor_value_info("image", TensorProto.UINT8, ["N", "H", "W"]),
                helper.make_tensor_value_info("boxes", TensorProto.FLOAT, ["B", 4]),
                helper.make_tensor_value_info("image_index", TensorProto.INT64, ["B"]),
                helper.make_tensor_value_info("init_shape", TensorProto.FLOAT, ["B", n_points, 2])],
        outputs=[helper.make_tensor_value_info("points", TensorProto.FLOAT, ["B", n_points, 2])],
        initializer=inits)
    onnx_model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET), helper.make_opsetid("ai.onnx.ml", ML_OPSET)],
                                   producer_name="hcap.export.onnx_cascade", doc_string=DOC_STRINGS[regressor])
    onnx_model.ir_version = 9
    meta = {"format": "hcap-lbf-onnx", "version": 1, "regressor": regressor, "n_points": n_points, "n_stages": model.n_stages,
            "mean_shape": mean.tolist(), **(getattr(model, "metadata_", {}) or {}), **(metadata or {})}
    meta["params"] = {k: v for k, v in model.get_params().items() if k not in ("n_jobs", "progress")}
    helper.set_model_props(onnx_model, {"hcap_lbf": json.dumps(meta)})
    onnx.checker.check_model(onnx_model)
    return onnx_model


def export_onnx(model, path: str | os.PathLike, metadata: dict | None = None) -> onnx.ModelProto:
    """Build the graph of ``model`` and write it atomically to ``path``."""
    onnx_model = build_graph(model, metadata)
    write_bytes_atomic(path, onnx_model.SerializeToString())
    return onnx_model
