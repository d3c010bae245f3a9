"""Automatic skin weights and importing a user's own mesh with a skeleton.

Skin weights come from heat diffusion over the mesh (Baran and Popović 2007, "Automatic rigging and
animation of 3D characters"): each vertex is heated by its nearest bone with conductance ``c / d²``
(``d`` its distance to that bone), and the heat of each bone spreads over the surface by the
cotangent Laplacian.  For bone ``j`` the weights solve

    (L + M·H) w_j = M·H·p_j

with ``L`` the cotangent stiffness matrix, ``M`` the lumped vertex areas, ``H`` the diagonal
conductances and ``p_j`` the indicator of the vertices whose nearest bone is ``j``.  One sparse
factorisation serves all bones.  Weights are then cut to the 4 largest per vertex and renormalised
(LBS needs no more, and it keeps far bones from tugging at a vertex).

A bone is the segment from a joint to each of its children (a leaf joint's bone runs on along its
incoming bone to the extremity, :func:`leaf_tails`): joint ``j``'s rotation moves exactly that part.

Skeleton JSON (``hcap body import``)::

    {"joints": [{"name": "Hips", "parent": null, "position": [0, 0.9, 0]},
                {"name": "Spine", "parent": "Hips", "position": [0, 1.1, 0],
                 "limits": [[-1, 1], [-0.8, 0.8], [-0.8, 0.8]]}, ...]}

Positions are in the mesh's frame (metres, Y up, facing +Z, like the default body; ``--scale`` converts
other units).  ``limits`` (radians per axis-angle component) are optional: ±π by default, ±2π for the root.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np
import trimesh
from scipy import sparse
from scipy.sparse import diags
from scipy.sparse.linalg import splu

from hcap.body.model import SkinnedBody
from hcap.camera import read_json
from hcap.errors import InputError

log = logging.getLogger(__name__)


def leaf_tails(vertices: np.ndarray, rest_joints: np.ndarray, parents: np.ndarray, cone_deg: float = 30.0) -> dict[int, np.ndarray]:
    """Where each leaf joint's bone ends: the head top, the toe and finger tips.

    A leaf has no child to end its bone, so it is extended along its incoming bone to the farthest mesh
    vertex within ``cone_deg`` of that direction (the extremity the leaf joint drives).
    """
    tails = {}
    J = len(parents)
    for j in range(1, J):
        if np.any(parents == j):
            continue
        p = parents[j]
        d = rest_joints[j] - rest_joints[p]
        if np.linalg.norm(d) < 1e-6:
            continue
        d = d / np.linalg.norm(d)
        rel = vertices - rest_joints[j]
        along = rel @ d
        dist = np.linalg.norm(rel, axis=1)
        inside = (along > 0) & (along >= np.cos(np.radians(cone_deg)) * dist)
        if inside.any():
            tails[j] = rest_joints[j] + d * along[inside].max()
    return tails


def bone_segments(rest_joints: np.ndarray, parents: np.ndarray, tails: dict[int, np.ndarray] | None = None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Segments (S, 2, 3) of the bones and the joint (S,) each belongs to; also their count per joint.

    ``tails`` gives end points for leaf joints (else a leaf is a point).
    """
    J = len(parents)
    tails = tails or {}
    segs, owner = [], []
    for j in range(J):
        kids = [c for c in range(J) if parents[c] == j]
        ends = [rest_joints[c] for c in kids if np.linalg.norm(rest_joints[c] - rest_joints[j]) > 1e-6]
        if not ends:
            ends = [tails.get(j, rest_joints[j])]  # a leaf (or all children on top of it)
        for e in ends:
            segs.append([rest_joints[j], e])
            owner.append(j)
    return np.asarray(segs, dtype=np.float64), np.asarray(owner), np.bincount(owner, minlength=J)


def point_segment_distance(points: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """Distances (N, S) from points (N, 3) to segments (S, 2, 3).

    Example:
        >>> point_segment_distance(np.array([[0.0, 1.0, 0.0], [3.0, 0.0, 0.0]]),
        ...                        np.array([[[0.0, 0, 0], [2.0, 0, 0]]])).ravel().tolist()
        [1.0, 1.0]
    """
    a, b = segments[:, 0], segments[:, 1]
    ab = b - a
    L2 = (ab * ab).sum(1)
    t = ((points[:, None, :] - a[None]) * ab[None]).sum(-1) / np.where(L2 > 0, L2, 1.0)[None]
    t = np.clip(t, 0.0, 1.0)
    closest = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(points[:, None, :] - closest, axis=-1)


def cotangent_laplacian(vertices: np.ndarray, faces: np.ndarray):
    """Cotangent stiffness ``L`` (V, V, positive semi-definite, sparse) and lumped areas ``M`` (V,).

    Negative cotangents (obtuse triangles) are clamped at zero so the diffusion stays monotone.
    """
    V = len(vertices)
    i, j, k = faces[:, 0], faces[:, 1], faces[:, 2]
    rows, cols, vals = [], [], []
    for a, b, c in ((i, j, k), (j, k, i), (k, i, j)):
        # Angle at c, opposite edge a-b.
        u = vertices[a] - vertices[c]
        v = vertices[b] - vertices[c]
        cross = np.linalg.norm(np.cross(u, v), axis=1)
        cot = (u * v).sum(1) / np.maximum(cross, 1e-12)
        w = np.maximum(cot, 0.0) * 0.5
        rows += [a, b]
        cols += [b, a]
        vals += [w, w]
    W = sparse.coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(V, V)).tocsr()
    L = sparse.diags(np.asarray(W.sum(1)).ravel()) - W
    area = 0.5 * np.linalg.norm(np.cross(vertices[j] - vertices[i], vertices[k] - vertices[i]), axis=1)
    M = np.bincount(faces.ravel(), weights=np.repeat(area / 3.0, 3), minlength=V)
    return L.tocsc(), M


def heat_weights(vertices: np.ndarray, faces: np.ndarray, rest_joints: np.ndarray, parents: np.ndarray,
                 heat: float = 1.0, top_k: int = 4, min_weight: float = 0.01) -> np.ndarray:
    """Automatic skin weights (V, J) by heat diffusion from the bones (see the module doc).

    Args:
        heat: the conductance constant ``c`` (Baran and Popović use 1).
        top_k: weights kept per vertex. min_weight: smaller weights dropped before renormalising.
    """
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(faces, dtype=np.int64)
    J = len(parents)
    rest_joints = np.asarray(rest_joints, dtype=np.float64)
    parents = np.asarray(parents)
    segs, owner, _ = bone_segments(rest_joints, parents, leaf_tails(V, rest_joints, parents))
    dist = np.full((len(V), J), np.inf)
    chunk = 20000  # vertices at a time: the (N, S, 3) intermediates of a large scan stay ~50 MB
    for start in range(0, len(V), chunk):
        dist_seg = point_segment_distance(V[start:start + chunk], segs)  # (N, S)
        for s, j in enumerate(owner):
            dist[start:start + chunk, j] = np.minimum(dist[start:start + chunk, j], dist_seg[:, s])
    nearest = dist.argmin(1)
    d_near = np.maximum(dist[np.arange(len(V)), nearest], 1e-3)
    L, M = cotangent_laplacian(V, F)
    M = np.maximum(M, 1e-12)
    H = heat / d_near**2
    A = (L + diags(M * H)).tocsc()
    rhs = np.zeros((len(V), J))
    rhs[np.arange(len(V)), nearest] = M * H
    W = splu(A).solve(rhs)
    W = np.clip(W, 0.0, None)
    # Keep the top_k weights per vertex, drop tiny ones, renormalise.
    if top_k < J:
        cut = np.partition(W, J - top_k, axis=1)[:, J - top_k][:, None]
        W = np.where(W >= cut, W, 0.0)
    W = np.where(W >= min_weight * W.max(1, keepdims=True), W, 0.0)
    s = W.sum(1, keepdims=True)
    lone = s[:, 0] <= 0
    W[lone, nearest[lone]] = 1.0
    s[lone] = 1.0
    return (W / s).astype(np.float32)


# -- reading skeletons and meshes ------------------------------------------------------------
def read_skeleton(path: str | os.PathLike, scale: float = 1.0) -> dict:
    """Read a skeleton JSON (module doc) -> dict(names, parents, rest_joints, limits_lo, limits_hi).

    Joints are reordered so each parent comes before its children (keeping the file's order otherwise).
    """
    d = read_json(path)
    joints = d.get("joints")
    if not isinstance(joints, list) or not joints:
        raise InputError(path, "skeleton needs a non-empty 'joints' list")
    names: list[str] = []
    parent_name: dict[str, str | None] = {}
    pos: dict[str, np.ndarray] = {}
    lims: dict[str, np.ndarray | None] = {}
    for k, jt in enumerate(joints):
        if not isinstance(jt, dict) or "name" not in jt or "position" not in jt:
            raise InputError(path, f"joint {k} needs 'name' and 'position'")
        n = str(jt["name"])
        if n in pos:
            raise InputError(path, f"joint name {n!r} used twice")
        try:
            p = np.asarray(jt["position"], dtype=np.float64)
        except (TypeError, ValueError):
            raise InputError(path, f"joint {n!r}: position must be 3 numbers") from None
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise InputError(path, f"joint {n!r}: position must be 3 finite numbers")
        names.append(n)
        parent_name[n] = jt.get("parent")
        pos[n] = p * scale
        lim = jt.get("limits")
        if lim is not None:
            try:
                lim = np.asarray(lim, dtype=np.float64)
            except (TypeError, ValueError):
                raise InputError(path, f"joint {n!r}: limits must be [[lo, hi]] x 3") from None
            if lim.shape != (3, 2) or np.any(lim[:, 0] > lim[:, 1]):
                raise InputError(path, f"joint {n!r}: limits must be three [lo, hi] pairs with lo <= hi")
        lims[n] = lim
    roots = [n for n in names if parent_name[n] in (None, "")]
    if len(roots) != 1:
        raise InputError(path, f"skeleton needs exactly one root (a joint with parent null), found {len(roots)}")
    for n in names:
        p = parent_name[n]
        if p not in (None, "") and p not in pos:
            raise InputError(path, f"joint {n!r}: unknown parent {p!r}")
    order: list[str] = []
    placed = set()

    def place(n: str) -> None:
        order.append(n)
        placed.add(n)
        for c in names:
            if parent_name[c] == n and c not in placed:
                place(c)

    place(roots[0])
    if len(order) != len(names):
        missing = sorted(set(names) - placed)
        raise InputError(path, f"joints not connected to the root (a cycle?): {', '.join(missing)}")
    parents = np.array([-1 if parent_name[n] in (None, "") else order.index(parent_name[n]) for n in order])
    lo = np.array([(lims[n][:, 0] if lims[n] is not None else np.full(3, -np.pi)) for n in order])
    hi = np.array([(lims[n][:, 1] if lims[n] is not None else np.full(3, np.pi)) for n in order])
    if lims[roots[0]] is None:
        lo[0], hi[0] = -2 * np.pi, 2 * np.pi
    return dict(names=order, parents=parents, rest_joints=np.stack([pos[n] for n in order]), limits_lo=lo, limits_hi=hi)


def skeleton_json(names, parents, rest_joints, limits_lo=None, limits_hi=None) -> dict:
    """The skeleton JSON object of a joint hierarchy (for :func:`read_skeleton`)."""
    out = []
    for j, n in enumerate(names):
        e = {"name": str(n), "parent": None if parents[j] < 0 else str(names[parents[j]]),
             "position": [float(x) for x in rest_joints[j]]}
        if limits_lo is not None:
            e["limits"] = [[float(limits_lo[j][a]), float(limits_hi[j][a])] for a in range(3)]
        out.append(e)
    return {"joints": out}


def read_mesh(path: str | os.PathLike, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) and triangles (F, 3) of a mesh file (anything trimesh reads; scenes are merged)."""
    p = Path(path)
    if not p.is_file():
        raise InputError(p, "mesh file not found")
    try:
        m = trimesh.load(p, force="mesh", process=False)
    except Exception as exc:  # trimesh raises many kinds for unreadable files
        raise InputError(p, f"cannot read the mesh ({type(exc).__name__}: {exc})") from None
    faces = np.asarray(getattr(m, "faces", np.zeros((0, 3))), dtype=np.int64)
    verts = np.asarray(getattr(m, "vertices", np.zeros((0, 3))), dtype=np.float64)
    if faces.ndim != 2 or len(faces) == 0:
        raise InputError(p, "the mesh has no faces (a point cloud?): skinning needs a surface")
    if not np.all(np.isfinite(verts)):
        raise InputError(p, "the mesh has NaN or infinite vertices")
    return verts * scale, faces


def import_body(mesh_path: str | os.PathLike, skeleton_path: str | os.PathLike, scale: float = 1.0):
    """Build a :class:`hcap.body.SkinnedBody` from a mesh and a skeleton JSON with automatic weights.

    Returns the body and a report dict (vertex, face and joint counts; joints outside the mesh's box).
    """
    if not scale > 0:
        raise InputError("--scale", f"must be positive, got {scale}")
    verts, faces = read_mesh(mesh_path, scale)
    sk = read_skeleton(skeleton_path, scale)
    lo, hi = verts.min(0), verts.max(0)
    pad = 0.05 * (hi - lo).max()
    outside = [n for n, p in zip(sk["names"], sk["rest_joints"]) if np.any(p < lo - pad) or np.any(p > hi + pad)]
    if len(outside) > len(sk["names"]) // 2:
        raise InputError(skeleton_path, f"most joints lie outside the mesh ({', '.join(outside[:5])} ...): "
                                        "are the units or axes of the skeleton and the mesh the same?")
    # Drop unreferenced vertices (a loose point would get no weights from the diffusion).
    used = np.unique(faces)
    remap = -np.ones(len(verts), np.int64)
    remap[used] = np.arange(len(used))
    verts, faces = verts[used], remap[faces]
    W = heat_weights(verts, faces, sk["rest_joints"], sk["parents"])
    body = SkinnedBody(verts.astype(np.float32), faces.astype(np.int32), sk["parents"], np.array(sk["names"]),
                       sk["rest_joints"].astype(np.float32), W, sk["limits_lo"].astype(np.float32),
                       sk["limits_hi"].astype(np.float32), source=mesh_path)
    report = {"vertices": int(len(verts)), "faces": int(len(faces)), "joints": len(sk["names"]),
              "joints_outside_mesh": outside}
    log.info("imported body: %s", report)
    return body, report
