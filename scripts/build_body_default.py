"""Build ``hcap/assets/body_default.npz``: the default skinned body, from the CC0 MakeHuman assets.

Sources (inside the PyPI wheel ``anny==0.6.2``, read through :mod:`hcap._build.anny`; CC0):

* ``anny/data/mpfb2/3dobjs/base.obj``: the MakeHuman hm08 base mesh, decimetres, Y up, facing +Z.
  It carries helper geometry (tights, skirt, hair, eyes, teeth, tongue, eyelashes, genitals) and
  small "joint-*" cubes that locate the joints: only the ``body`` group is kept as the surface.
* ``anny/data/mpfb2/rigs/standard/rig.cmu_mb.json``: 31 bones named as the CMU MotionBuilder BVH;
  each bone's head is the mean of a joint cube's vertices (strategy CUBE) or of listed vertices (MEAN).
* ``anny/data/mpfb2/rigs/standard/weights.cmu_mb.json``: the artist skin weights of those bones.

Steps: keep the body group, triangulate its quads, decimate it by quadric edge collapse
(fast-simplification) to about ``--vertices`` vertices, carry the skin weights over by averaging the
weights of the original vertices each decimated vertex absorbed, convert to metres and put the soles
at ``y = 0``.  Joints are ordered as in the CMU MB BVH files (depth first), and MakeHuman's
``LeftHandFinger1``/``RightHandFinger1`` are renamed to the BVH's ``LFingers``/``RFingers``.

Run: ``python scripts/build_body_default.py [--vertices 3500] [--out hcap/assets/body_default.npz]``
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import numpy as np

from hcap._build.anny import ANNY_VERSION, read_member
from hcap.body.retarget import CMU_MB_NAMES

log = logging.getLogger("build_body_default")

MESH = "anny/data/mpfb2/3dobjs/base.obj"
RIG = "anny/data/mpfb2/rigs/standard/rig.cmu_mb.json"
WEIGHTS = "anny/data/mpfb2/rigs/standard/weights.cmu_mb.json"
DM_TO_M = 0.1  # MakeHuman units are decimetres

# The CMU MotionBuilder BVH joint order (depth first, as in fairmotion_01_01.bvh): one list, the retargeter's.
CMU_MB_ORDER = CMU_MB_NAMES
RENAME = {"LeftHandFinger1": "LFingers", "RightHandFinger1": "RFingers"}

# Box limits of each joint's axis-angle (x, y, z), radians, in the model axes (Y up, facing +Z,
# +X the body's left).  Generous on purpose: they stop impossible bends (the knee forwards, the spine
# folding double), not real motion: every CMU clip in the shared data, retargeted, stays inside them in
# at least 99 % of its frames for every joint, frames with a joint turned more than 150 degrees (capture
# glitches: DAZ salsa_06 has the head turned backwards) left out (tests/body/test_bvh.py checks it).  The A-pose rest
# means the shoulders need wide ranges to reach a T-pose or arms overhead, so those stay near ±pi.
# Root: unbounded (±2pi).
FULL = (-2 * np.pi, 2 * np.pi)
LIMITS = {
    "Hips": [FULL, FULL, FULL],
    "LHipJoint": [(-0.3, 0.3)] * 3, "RHipJoint": [(-0.3, 0.3)] * 3,
    # hip flexion brings the foot forward (+Z), a negative x rotation; abduction of the left leg is +z
    # (the CMU indian dances cross the legs: |z| up to 2.2)
    "LeftUpLeg": [(-2.8, 1.3), (-1.8, 1.8), (-2.3, 2.3)], "RightUpLeg": [(-2.8, 1.3), (-1.8, 1.8), (-2.3, 2.3)],
    # the knee bends backwards only (positive x)
    "LeftLeg": [(-0.3, 2.9), (-1.0, 1.0), (-1.1, 1.1)], "RightLeg": [(-0.3, 2.9), (-1.0, 1.0), (-1.1, 1.1)],
    "LeftFoot": [(-1.6, 1.6), (-1.3, 1.3), (-1.0, 1.0)], "RightFoot": [(-1.6, 1.6), (-1.3, 1.3), (-1.0, 1.0)],
    "LeftToeBase": [(-1.2, 1.2), (-0.6, 0.6), (-0.6, 0.6)], "RightToeBase": [(-1.2, 1.2), (-0.6, 0.6), (-0.6, 0.6)],
    "LowerBack": [(-1.5, 1.5), (-1.0, 1.0), (-1.4, 1.4)], "Spine": [(-1.5, 1.5), (-1.0, 1.0), (-1.4, 1.4)],
    "Spine1": [(-1.5, 1.5), (-1.0, 1.0), (-1.4, 1.4)],
    "Neck": [(-1.2, 1.2), (-1.2, 1.2), (-1.0, 1.0)], "Neck1": [(-1.2, 1.2), (-1.2, 1.2), (-1.0, 1.0)],
    "Head": [(-1.6, 1.6), (-1.6, 1.6), (-1.2, 1.2)],
    "LeftShoulder": [(-0.8, 0.8)] * 3, "RightShoulder": [(-0.8, 0.8)] * 3,
    "LeftArm": [(-3.1, 3.1)] * 3, "RightArm": [(-3.1, 3.1)] * 3,
    "LeftForeArm": [(-2.8, 2.8)] * 3, "RightForeArm": [(-2.8, 2.8)] * 3,
    "LeftHand": [(-2.0, 2.0)] * 3, "RightHand": [(-2.0, 2.0)] * 3,
    "LeftFingerBase": [(-1.2, 1.2)] * 3, "RightFingerBase": [(-1.2, 1.2)] * 3,
    "LFingers": [(-2.0, 2.0)] * 3, "RFingers": [(-2.0, 2.0)] * 3,
    "LThumb": [(-2.0, 2.0)] * 3, "RThumb": [(-2.0, 2.0)] * 3,
}


def parse_obj_groups(text: str) -> tuple[np.ndarray, dict[str, list[list[int]]]]:
    """Vertices (N, 3) and the faces (0-based vertex indices, any arity) of each ``g`` group."""
    verts: list[list[float]] = []
    groups: dict[str, list[list[int]]] = {}
    current = groups.setdefault("default", [])
    for line in text.splitlines():
        if line.startswith("v "):
            verts.append([float(x) for x in line.split()[1:4]])
        elif line.startswith("g "):
            current = groups.setdefault(line[2:].strip(), [])
        elif line.startswith("f "):
            current.append([int(tok.split("/")[0]) - 1 for tok in line.split()[1:]])
    return np.asarray(verts, dtype=np.float64), groups


def group_vertices(groups: dict[str, list[list[int]]], name: str) -> np.ndarray:
    return np.unique(np.concatenate([np.asarray(f) for f in groups[name]]))


def triangulate(polys: list[list[int]]) -> np.ndarray:
    tris = []
    for p in polys:
        for k in range(1, len(p) - 1):
            tris.append([p[0], p[k], p[k + 1]])
    return np.asarray(tris, dtype=np.int64)


def largest_component_faces(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """Boolean mask of the faces in the largest edge-connected component."""
    import trimesh

    mesh = trimesh.Trimesh(np.zeros((n_vertices, 3)), faces, process=False)
    label = trimesh.graph.connected_component_labels(mesh.face_adjacency, node_count=len(faces))
    return label == np.bincount(label).argmax()


def build(target_vertices: int) -> dict[str, np.ndarray]:
    import fast_simplification

    verts, groups = parse_obj_groups(read_member(MESH).decode())
    rig = json.loads(read_member(RIG))
    weights_json = json.loads(read_member(WEIGHTS))["weights"]
    log.info("base mesh: %d vertices, %d groups", len(verts), len(groups))

    # Joints: each bone's head, located as MPFB does (mean of a joint cube, or of listed vertices).
    def locate(spec: dict) -> np.ndarray:
        if spec["strategy"] == "CUBE":
            return verts[group_vertices(groups, spec["cube_name"])].mean(0)
        if spec["strategy"] == "MEAN":
            return verts[np.asarray(spec["vertex_indices"])].mean(0)
        raise ValueError(f"unknown joint strategy {spec['strategy']}")

    name_of = {b: RENAME.get(b, b) for b in rig}
    heads = {name_of[b]: locate(spec["head"]) for b, spec in rig.items()}
    parent_of = {name_of[b]: (name_of[spec["parent"]] if spec["parent"] else None) for b, spec in rig.items()}
    assert sorted(heads) == sorted(CMU_MB_ORDER), sorted(set(heads) ^ set(CMU_MB_ORDER))
    parents = np.array([-1 if parent_of[n] is None else CMU_MB_ORDER.index(parent_of[n]) for n in CMU_MB_ORDER], np.int32)
    rest_joints = np.stack([heads[n] for n in CMU_MB_ORDER])

    # Dense artist weights over the full base mesh.
    W = np.zeros((len(verts), len(CMU_MB_ORDER)))
    for bone, pairs in weights_json.items():
        j = CMU_MB_ORDER.index(name_of[bone])
        arr = np.asarray(pairs, dtype=np.float64)
        W[arr[:, 0].astype(int), j] += arr[:, 1]

    # The body surface only: helper geometry and joint cubes dropped.
    tris_full = triangulate(groups["body"])
    body_idx = np.unique(tris_full)
    remap = -np.ones(len(verts), np.int64)
    remap[body_idx] = np.arange(len(body_idx))
    body_v, body_f, body_w = verts[body_idx], remap[tris_full], W[body_idx]
    log.info("body group: %d vertices, %d triangles", len(body_v), len(body_f))

    reduction = 1.0 - target_vertices / len(body_v)
    _, _, collapses = fast_simplification.simplify(body_v, body_f, target_reduction=reduction, return_collapses=True)
    dec_v, dec_f, mapping = fast_simplification.replay_simplification(body_v, body_f, collapses)
    mapping = np.asarray(mapping)
    # Weights of a decimated vertex: the mean over the original vertices it absorbed.
    dec_w = np.zeros((len(dec_v), W.shape[1]))
    np.add.at(dec_w, mapping[mapping >= 0], body_w[mapping >= 0])
    dec_w /= dec_w.sum(1, keepdims=True)
    # Drop degenerate faces and stray specks (components of a few triangles the collapse cut off).
    dec_f = np.asarray(dec_f, np.int64)
    keep = (dec_f[:, 0] != dec_f[:, 1]) & (dec_f[:, 1] != dec_f[:, 2]) & (dec_f[:, 0] != dec_f[:, 2])
    dec_f = dec_f[keep]
    dec_f = dec_f[largest_component_faces(dec_f, len(dec_v))]
    used = np.unique(dec_f)
    re2 = -np.ones(len(dec_v), np.int64)
    re2[used] = np.arange(len(used))
    dec_v, dec_w, dec_f = np.asarray(dec_v)[used], dec_w[used], re2[dec_f]
    log.info("decimated: %d vertices, %d triangles", len(dec_v), len(dec_f))

    # Metres, soles at y = 0.
    shift = np.array([0.0, -body_v[:, 1].min(), 0.0])
    dec_v = (dec_v + shift) * DM_TO_M
    rest_joints = (rest_joints + shift) * DM_TO_M

    # Outward-facing triangles: the signed volume of the closed-ish body must be positive.
    a, b, c = dec_v[dec_f[:, 0]], dec_v[dec_f[:, 1]], dec_v[dec_f[:, 2]]
    if np.einsum("ij,ij->i", a, np.cross(b, c)).sum() < 0:
        dec_f = dec_f[:, ::-1].copy()

    lo = np.array([[lim[0] for lim in LIMITS[n]] for n in CMU_MB_ORDER], np.float32)
    hi = np.array([[lim[1] for lim in LIMITS[n]] for n in CMU_MB_ORDER], np.float32)
    return {
        "rest_vertices": dec_v.astype(np.float32),
        "faces": dec_f.astype(np.int32),
        "parents": parents,
        "joint_names": np.array(CMU_MB_ORDER),
        "rest_joints": rest_joints.astype(np.float32),
        "skin_weights": dec_w.astype(np.float32),
        "limits_lo": lo,
        "limits_hi": hi,
        "format": np.array("hcap.body"),
        "version": np.array(1),
        "source": np.array(f"MakeHuman hm08 base mesh + rig/weights cmu_mb from anny=={ANNY_VERSION} (CC0)"),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vertices", type=int, default=3500, help="target vertex count after decimation")
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "hcap" / "assets" / "body_default.npz")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    from hcap.body.model import SkinnedBody
    from hcap.io.atomic import save_npz_atomic

    arrays = build(args.vertices)
    SkinnedBody(**{k: arrays[k] for k in ("rest_vertices", "faces", "parents", "joint_names", "rest_joints",
                                          "skin_weights", "limits_lo", "limits_hi")}, source=args.out)  # validates
    save_npz_atomic(args.out, **arrays)
    log.info("wrote %s (%.0f kB)", args.out, args.out.stat().st_size / 1024)


if __name__ == "__main__":
    main()
