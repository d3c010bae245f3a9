"""Export a fitted :class:`training.lbf.LBFRegressor` as ONE ONNX graph for the whole cascade.

Graph (opset 18 + ai.onnx.ml 3):

- inputs: ``image`` (N, H, W) uint8 grayscale; ``boxes`` (B, 4) float32 ``(x, y, w, h)``;
  ``image_index`` (B,) int64, the image of each box; ``init_shape`` (B, L, 2) float32, the
  starting shape in box-normalised coordinates (the mean shape from the metadata, or the previous
  frame's shape when tracking).
- output: ``points`` (B, L, 2) float32, 0-based pixels.

Per stage: similarity from the mean shape (float64), pool coordinates in the planar (2, L, P)
layout, nearest-pixel Gather from the flattened images, pixel differences of the pairs the trees
use, one ``TreeEnsembleRegressor`` whose output for tree ``k`` is the global id of the leaf the
sample reaches, then a Gather of the int16 regression weights (in the principal directions of the
increments), an exact integer ReduceSum, a MatMul back to the 2L coordinates, and the increment
rotated back into the image.  The integer sums and the float64 geometry make the graph
agree with the numpy predictor to ~1e-9 px (tested to 1e-3 px).

Metadata (``metadata_props``): ``hcap_lbf`` JSON with the mean shape, box convention, training set,
number of points, and the measured NME.
"""

from __future__ import annotations

import json
import os

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

OPSET = 18
ML_OPSET = 3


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


def build_graph(model, metadata: dict | None = None) -> onnx.ModelProto:
    """The ONNX model of fitted LBF ``model`` (a :class:`training.lbf.LBFRegressor`)."""
    if not hasattr(model, "weights_"):
        raise ValueError("the LBF model is not fitted")
    mean = np.asarray(model.mean_shape_, np.float64)  # (L, 2)
    n_points = mean.shape[0]
    depth, p = model.tree_depth, model.n_pool
    nodes: list = []
    inits: list = []
    N = helper.make_node

    # Image geometry: flattened pixels, H and W as int64 and float64.
    nodes += [
        N("Shape", ["image"], ["img_shape"]),
        N("Gather", ["img_shape", _const(nodes, inits, "i1", np.array(1, np.int64))], ["H"]),
        N("Gather", ["img_shape", _const(nodes, inits, "i2", np.array(2, np.int64))], ["W"]),
        N("Mul", ["H", "W"], ["HW"]),
        N("Reshape", ["image", _const(nodes, inits, "flat", np.array([-1], np.int64))], ["pixels"]),
        N("Cast", ["H"], ["Hd"], to=TensorProto.DOUBLE),
        N("Cast", ["W"], ["Wd"], to=TensorProto.DOUBLE),
        N("Sub", ["Hd", _const(nodes, inits, "one_d", np.array(1.0))], ["Hmax"]),
        N("Sub", ["Wd", "one_d"], ["Wmax"]),
        # image_index (B,) -> (B, 1, 1) base offset into the flat pixels
        N("Mul", ["image_index", "HW"], ["img_base0"]),
        N("Unsqueeze", ["img_base0", _const(nodes, inits, "ax12", np.array([1, 2], np.int64))], ["img_base"]),
        # boxes (B, 4) -> x, y, w, h each (B, 1, 1) float64
        N("Cast", ["boxes"], ["boxes_d"], to=TensorProto.DOUBLE),
        N("Unsqueeze", ["boxes_d", _const(nodes, inits, "ax2", np.array([2], np.int64))], ["boxes_d3"]),
        N("Split", ["boxes_d3"], ["bx", "by", "bw", "bh"], axis=1, num_outputs=4),  # (B, 1, 1)
        # state: (B, 2, L) planar, float64
        N("Cast", ["init_shape"], ["init_d"], to=TensorProto.DOUBLE),
        N("Transpose", ["init_d"], ["cur_0"], perm=[0, 2, 1]),
    ]
    mc = mean - mean.mean(axis=0)
    norm = float((mc * mc).sum())
    # a = sum(c . mc) / |mc|^2, b = sum(c . perp(mc)) / |mc|^2, constants planar (2, L)
    _const(nodes, inits, "mc_a", np.stack([mc[:, 0], mc[:, 1]]) / norm)
    _const(nodes, inits, "mc_b", np.stack([-mc[:, 1], mc[:, 0]]) / norm)
    _const(nodes, inits, "ax12_r", np.array([1, 2], np.int64))
    _const(nodes, inits, "ax2_r", np.array([2], np.int64))
    _const(nodes, inits, "ax1_r", np.array([1], np.int64))
    _const(nodes, inits, "half", np.array(0.5))
    _const(nodes, inits, "zero_d", np.array(0.0))
    _const(nodes, inits, "shape_bl2", np.array([0, 2, n_points], np.int64))

    cur = "cur_0"
    for s in range(model.n_stages):
        t = f"s{s}_"
        offsets = np.asarray(model.offsets_[s], np.float64)   # (2, L, P)
        pairs = np.asarray(model.pairs_[s], np.int64)        # (L, T, I, 2) pool indices
        thr = np.asarray(model.thresholds_[s], np.float32)    # (L, T, I)
        w_q, w_scale, basis = model.quantized_weights(s)      # (D, C) int16, float, (C, 2L)
        n_trees = pairs.shape[1]
        base = (np.arange(n_points) * p)[:, None, None]
        flat_pairs = (pairs + base[..., None]).reshape(-1, 2)   # into the (L*P) value vector
        uniq, inverse = np.unique(flat_pairs, axis=0, return_inverse=True)
        feature_of_node = inverse.reshape(n_points * n_trees, -1)
        attrs = _tree_ensemble_attrs(uniq, thr.reshape(n_points * n_trees, -1), depth, feature_of_node)
        nodes += [
            # similarity (a, b): (B, 1, 1)
            N("ReduceMean", [cur, "ax2_r"], [t + "ctr"], keepdims=1),
            N("Sub", [cur, t + "ctr"], [t + "cc"]),
            N("Mul", [t + "cc", "mc_a"], [t + "pa"]),
            N("ReduceSum", [t + "pa", "ax12_r"], [t + "a"], keepdims=1),
            N("Mul", [t + "cc", "mc_b"], [t + "pb"]),
            N("ReduceSum", [t + "pb", "ax12_r"], [t + "b"], keepdims=1),
            # current shape per landmark as (B, L, 1)
            N("Split", [cur], [t + "cx0", t + "cy0"], axis=1, num_outputs=2),   # (B, 1, L)
            N("Transpose", [t + "cx0"], [t + "cx"], perm=[0, 2, 1]),
            N("Transpose", [t + "cy0"], [t + "cy"], perm=[0, 2, 1]),
            # rotated offsets: (B, L, P)
            N("Mul", [t + "a", _const(nodes, inits, t + "ox", offsets[0])], [t + "a_ox"]),
            N("Mul", [t + "b", _const(nodes, inits, t + "oy", offsets[1])], [t + "b_oy"]),
            N("Sub", [t + "a_ox", t + "b_oy"], [t + "rx"]),
            N("Mul", [t + "b", t + "ox"], [t + "b_ox"]),
            N("Mul", [t + "a", t + "oy"], [t + "a_oy"]),
            N("Add", [t + "b_ox", t + "a_oy"], [t + "ry"]),
            N("Add", [t + "cx", t + "rx"], [t + "u"]),
            N("Add", [t + "cy", t + "ry"], [t + "v"]),
            N("Mul", [t + "u", "bw"], [t + "uw"]),
            N("Add", ["bx", t + "uw"], [t + "px"]),
            N("Mul", [t + "v", "bh"], [t + "vh"]),
            N("Add", ["by", t + "vh"], [t + "py"]),
            # nearest pixel, clamped
            N("Add", [t + "px", "half"], [t + "px5"]),
            N("Floor", [t + "px5"], [t + "pxf"]),
            N("Max", [t + "pxf", "zero_d"], [t + "pxc0"]),
            N("Min", [t + "pxc0", "Wmax"], [t + "pxc"]),
            N("Add", [t + "py", "half"], [t + "py5"]),
            N("Floor", [t + "py5"], [t + "pyf"]),
            N("Max", [t + "pyf", "zero_d"], [t + "pyc0"]),
            N("Min", [t + "pyc0", "Hmax"], [t + "pyc"]),
            N("Cast", [t + "pxc"], [t + "xi"], to=TensorProto.INT64),
            N("Cast", [t + "pyc"], [t + "yi"], to=TensorProto.INT64),
            N("Mul", [t + "yi", "W"], [t + "yw"]),
            N("Add", [t + "yw", t + "xi"], [t + "idx0"]),
            N("Add", [t + "idx0", "img_base"], [t + "idx"]),
            N("Gather", ["pixels", t + "idx"], [t + "val8"], axis=0),                 # (B, L, P) uint8
            N("Cast", [t + "val8"], [t + "valf"], to=TensorProto.FLOAT),
            N("Reshape", [t + "valf", _const(nodes, inits, t + "flatlp", np.array([0, -1], np.int64))], [t + "vals"]),
            # pixel differences of the used pairs (B, F)
            N("Gather", [t + "vals", _const(nodes, inits, t + "pi", uniq[:, 0])], [t + "vi"], axis=1),
            N("Gather", [t + "vals", _const(nodes, inits, t + "pj", uniq[:, 1])], [t + "vj"], axis=1),
            N("Sub", [t + "vi", t + "vj"], [t + "feat"]),
            N("TreeEnsembleRegressor", [t + "feat"], [t + "leaf_f"], domain="ai.onnx.ml", **attrs),
            N("Cast", [t + "leaf_f"], [t + "leaf"], to=TensorProto.INT64),
            # global regression: exact integer sum of the quantised weights
            N("Gather", [_const(nodes, inits, t + "W", w_q), t + "leaf"], [t + "wg"], axis=0),   # (B, K, C) int16
            N("Cast", [t + "wg"], [t + "wg32"], to=TensorProto.INT32),
            N("ReduceSum", [t + "wg32", "ax1_r"], [t + "wsum"], keepdims=0),                    # (B, C)
            N("Cast", [t + "wsum"], [t + "wsum_d"], to=TensorProto.DOUBLE),
            N("Mul", [t + "wsum_d", _const(nodes, inits, t + "wscale", np.array(w_scale))], [t + "coef"]),
            N("MatMul", [t + "coef", _const(nodes, inits, t + "basis", np.asarray(basis, np.float64))], [t + "step0"]),
            N("Reshape", [t + "step0", _const(nodes, inits, t + "lx2", np.array([0, n_points, 2], np.int64))], [t + "step1"]),
            N("Transpose", [t + "step1"], [t + "step"], perm=[0, 2, 1]),                         # (B, 2, L)
            N("Split", [t + "step"], [t + "dx", t + "dy"], axis=1, num_outputs=2),             # (B, 1, L)
            # rotate the increment by (a, b) into the box frame and add
            N("Mul", [t + "a", t + "dx"], [t + "a_dx"]),
            N("Mul", [t + "b", t + "dy"], [t + "b_dy"]),
            N("Sub", [t + "a_dx", t + "b_dy"], [t + "ux"]),
            N("Mul", [t + "b", t + "dx"], [t + "b_dx"]),
            N("Mul", [t + "a", t + "dy"], [t + "a_dy"]),
            N("Add", [t + "b_dx", t + "a_dy"], [t + "uy"]),
            N("Concat", [t + "ux", t + "uy"], [t + "upd"], axis=1),
            N("Add", [cur, t + "upd"], [t + "next"]),
        ]
        cur = t + "next"
    # back to pixels: (B, 2, L) -> (B, L, 2)
    nodes += [
        N("Split", [cur], ["fx", "fy"], axis=1, num_outputs=2),
        N("Mul", ["fx", "bw"], ["fxw"]), N("Add", ["bx", "fxw"], ["ox_"]),
        N("Mul", ["fy", "bh"], ["fyh"]), N("Add", ["by", "fyh"], ["oy_"]),
        N("Concat", ["ox_", "oy_"], ["out_planar"], axis=1),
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
                                   producer_name="hcap.export.onnx_lbf", doc_string="LBF face-landmark cascade (Ren et al. 2014)")
    onnx_model.ir_version = 9
    meta = {"format": "hcap-lbf-onnx", "version": 1, "n_points": n_points, "n_stages": model.n_stages,
            "mean_shape": mean.tolist(), **(getattr(model, "metadata_", {}) or {}), **(metadata or {})}
    meta.pop("params", None)
    meta["params"] = {k: v for k, v in model.get_params().items() if k not in ("n_jobs", "progress")}
    helper.set_model_props(onnx_model, {"hcap_lbf": json.dumps(meta)})
    onnx.checker.check_model(onnx_model)
    return onnx_model


def export_onnx(model, path: str | os.PathLike, metadata: dict | None = None) -> onnx.ModelProto:
    """Build the graph of ``model`` and write it atomically to ``path``."""
    from hcap.io import write_bytes_atomic

    onnx_model = build_graph(model, metadata)
    write_bytes_atomic(path, onnx_model.SerializeToString())
    return onnx_model
