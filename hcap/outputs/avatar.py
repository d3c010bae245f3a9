"""One avatar from the body and the fitted face: the face model's head replaces the body's.

:func:`build_avatar` works in the body's rest frame (metres, Y up):

1. the fitted face mesh (neutral of the fitted identity) is placed on the head joint by
   ``face_in_head``;
2. the face mesh's open neck (its one boundary loop) defines a cut plane; the body's vertices on the
   head side of it (near the neck's axis) are removed with their triangles, which leaves one open
   loop round the body's neck;
3. the two loops are zipped together by angle round the neck axis (a strip of triangles, no new
   vertices), so the surface is closed: watertight where both meshes were;
4. face vertices are skinned to the Head joint, blended towards the weights of the body's neck over the
   lowest ``blend_m`` of the head (the seam bends with the neck instead of tearing);
5. vertex normals (area weighted) and the face's blendshape deltas turned into the body frame (zero on
   the body's vertices).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import numpy as np

import torch


@dataclass
class FaceMorphs:
    """The face part of the avatar: neutral mesh, blendshape deltas and their weights over time."""

    vertices: np.ndarray      # (V, 3) neutral face of the fitted identity, face-model frame
    triangles: np.ndarray     # (T, 3)
    deltas: np.ndarray        # (E, V, 3) per blendshape at weight 1
    names: list[str]
    weights: np.ndarray       # (F, E) per frame, [0, 1]
    face_in_head: np.ndarray  # (4, 4) face-model frame -> the head joint's frame


def face_morphs(model, w_id: np.ndarray, weights: np.ndarray, face_in_head: np.ndarray) -> FaceMorphs:
    """Morph targets of a :class:`hcap.face.BilinearFaceModel` with named blendshapes for identity ``w_id``.

    The expression factor's rows are the training expressions (neutral, then each blendshape at
    weight 1), so blendshape e's delta is ``face(w_id, U[1 + e]) - face(w_id, U[0])``.
    """
    if model.expression_names is None or model.expression_factor is None:
        raise ValueError("the face model has no named blendshapes")
    U = model.expression_factor
    wid = torch.as_tensor(np.asarray(w_id, np.float32)).reshape(1, -1)
    with torch.no_grad():
        faces = model(wid.expand(U.shape[0], -1), U).double().numpy()  # (1 + E, V, 3)
    return FaceMorphs(faces[0], model.triangles.numpy(), faces[1:] - faces[0], list(model.expression_names),
                      np.clip(np.asarray(weights, np.float64), 0, 1), np.asarray(face_in_head, np.float64))


@dataclass
class Avatar:
    """The merged rest mesh with its skin and morph targets (body rest frame)."""

    vertices: np.ndarray      # (V, 3)
    triangles: np.ndarray     # (T, 3) outward (counter-clockwise seen from outside)
    normals: np.ndarray       # (V, 3) unit
    skin_weights: np.ndarray  # (V, J)
    face_start: int           # vertices[face_start:] are the face's, in the face model's order
    deltas: np.ndarray        # (E, V - face_start, 3) blendshape deltas of the face vertices
    names: list[str]
    removed_body_vertices: int


def boundary_loops(triangles: np.ndarray) -> list[np.ndarray]:
    """Ordered vertex loops (each an index array) of the edges used by one triangle only.

    Example:
        >>> [loop.tolist() for loop in boundary_loops(np.array([[0, 1, 2], [0, 2, 3]]))]
        [[0, 1, 2, 3]]
    """
    T = np.asarray(triangles)
    directed = np.concatenate([T[:, [0, 1]], T[:, [1, 2]], T[:, [2, 0]]])
    count = Counter(map(tuple, np.sort(directed, axis=1)))
    nxt = {int(a): int(b) for a, b in directed if count[(min(a, b), max(a, b))] == 1}
    loops, seen = [], set()
    for s in sorted(nxt):
        if s in seen:
            continue
        loop, v = [], s
        while v not in seen and v in nxt:
            seen.add(v)
            loop.append(v)
            v = nxt[v]
        loops.append(np.array(loop))
    return loops


def vertex_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (V, 3) of an outward-wound mesh."""
    v = vertices[triangles]
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    out = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(out, triangles[:, k], n)
    norm = np.linalg.norm(out, axis=1, keepdims=True)
    return out / np.where(norm > 0, norm, 1.0)


def _plane_basis(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.array([1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
    u = np.cross(normal, a)
    u /= np.linalg.norm(u)
    return u, np.cross(normal, u)


def zip_loops(points: np.ndarray, loop_a: np.ndarray, loop_b: np.ndarray, centre: np.ndarray,
              axis: np.ndarray) -> np.ndarray:
    """Triangles (N, 3) joining two closed loops round ``axis`` (a strip with no new vertices).

    Both loops are ordered by angle round the axis from the angle nearest 0; the strip advances on
    the loop whose next vertex has the smaller angle.  The winding is the one whose normals point away
    from the axis.
    """
    u, w = _plane_basis(axis)

    def ordered(loop):
        d = points[loop] - centre
        ang = np.arctan2(d @ w, d @ u)
        if np.unwrap(ang)[-1] < np.unwrap(ang)[0]:
            loop, ang = loop[::-1], ang[::-1]
        k = int(np.argmin(np.mod(ang, 2 * np.pi)))
        return np.roll(loop, -k), np.maximum.accumulate(np.mod(np.roll(ang, -k), 2 * np.pi))

    A, ta = ordered(np.asarray(loop_a))
    B, tb = ordered(np.asarray(loop_b))
    tri, i, j = [], 0, 0
    na, nb = len(A), len(B)
    while i < na or j < nb:
        ai, bj = A[i % na], B[j % nb]
        next_a = ta[i + 1] if i + 1 < na else 2 * np.pi
        next_b = tb[j + 1] if j + 1 < nb else 2 * np.pi
        if j >= nb or (i < na and next_a <= next_b):
            tri.append([ai, A[(i + 1) % na], bj])
            i += 1
        else:
            tri.append([ai, B[(j + 1) % nb], bj])
            j += 1
    tri = np.array(tri)
    v = points[tri]
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    radial = v.mean(1) - centre
    radial -= np.outer(radial @ axis, axis)
    if np.sum(np.einsum("ij,ij->i", n, radial)) < 0:
        tri = tri[:, ::-1]
    return tri


def _outward(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """The triangles wound so their normals point away from the mesh's centroid on the whole."""
    v = vertices[triangles]
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    return triangles if np.sum(np.einsum("ij,ij->i", n, v.mean(1) - vertices.mean(0))) >= 0 else triangles[:, ::-1]


def build_avatar(body, face: FaceMorphs, head: str = "Head", axis_radius_m: float = 0.2,
                 blend_m: float = 0.05) -> Avatar:
    """The body with the face model's head in place of its own (see the module's text)."""
    rest_v = body.rest_vertices.double().numpy()
    rest_j = body.rest_joints.double().numpy()
    W = body.skin_weights.double().numpy()
    tris = body.faces.numpy().astype(np.int64)
    h = body.joint_index(head)
    M = face.face_in_head.copy()
    M[:3, 3] += rest_j[h]  # rest frames are axis aligned: the head joint's rest frame is a translation
    fv = face.vertices @ M[:3, :3].T + M[:3, 3]
    ftri = _outward(fv, np.asarray(face.triangles, dtype=np.int64))
    loops = boundary_loops(ftri)
    if not loops:
        raise ValueError("the face mesh has no open neck to join the body at")
    neck_f = max(loops, key=len)
    c = fv[neck_f].mean(0)
    n = np.linalg.svd(fv[neck_f] - c)[2][2]
    n = n if (fv.mean(0) - c) @ n > 0 else -n          # towards the head
    d = rest_v - c
    radial = np.linalg.norm(d - np.outer(d @ n, n), axis=1)
    drop = (d @ n > 0) & (radial < axis_radius_m)
    keep_t = ~drop[tris].any(1)
    keep_v = np.flatnonzero(~drop)
    remap = -np.ones(len(rest_v), np.int64)
    remap[keep_v] = np.arange(len(keep_v))
    btri = remap[tris[keep_t]]
    bv = rest_v[keep_v]
    body_loops = [lp for lp in boundary_loops(btri)]
    if not body_loops:
        raise ValueError("cutting the body's head left no open neck")
    neck_b = min(body_loops, key=lambda lp: np.linalg.norm(bv[lp].mean(0) - c))
    V = np.concatenate([bv, fv])
    nb = len(bv)
    seam = zip_loops(V, neck_b, neck_f + nb, c, n)
    T = np.concatenate([btri, ftri + nb, seam])
    # Skin: the head joint, blended to the nearest neck vertex's weights near the seam.
    Wb = W[keep_v]
    near = neck_b[np.argmin(np.linalg.norm(bv[neck_b][None] - fv[:, None], axis=2), axis=1)]
    s = np.clip(((fv - c) @ n) / blend_m, 0.0, 1.0)[:, None]
    onehot = np.zeros((len(fv), W.shape[1]))
    onehot[:, h] = 1.0
    Wf = s * onehot + (1 - s) * Wb[near]
    deltas = np.einsum("ij,evj->evi", M[:3, :3], face.deltas)
    return Avatar(V, T, vertex_normals(V, T), np.concatenate([Wb, Wf]), nb, deltas, list(face.names), int(drop.sum()))
