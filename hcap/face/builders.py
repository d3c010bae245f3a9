"""Builders of :class:`~hcap.face.model.BilinearFaceModel` from face data sets, all through :func:`hcap.face.tucker.hosvd`.

* :func:`build_from_tensor` — a data tensor (3V, identities, expressions), as FaceWarehouse gives it.
* :func:`build_additive` — a neutral mesh with identity and expression deltas (ICT-FaceKit, MakeHuman):
  the data tensor of sampled identities x (neutral + each blendshape) is built in an orthonormal
  vertex basis of the deltas, which is exact and never materialises the 3V x I x E array.
* Readers: :func:`read_facewarehouse` (``Tester_k/Blendshape/shape.bs`` + ``shape_0.obj``),
  :func:`read_ict` (ICT-FaceKit's ``FaceXModel`` folder or the compact npz).

Conversion to hcap's convention happens here, once: sources are Y-up with the face looking along +z;
hcap is OpenCV camera space (y down, z forward), so points map by ``diag(1, -1, -1)`` (a rotation of
180° about x: the face then looks at the camera), and lengths are scaled to metres.
"""

from __future__ import annotations

import json
import logging
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from hcap.errors import InputError
from hcap.face.model import N_LANDMARKS, BilinearFaceModel
from hcap.face.tucker import hosvd
from hcap.io.arrays import read_npz

log = logging.getLogger(__name__)

# Y-up, facing +z  ->  OpenCV camera space (y down, z forward), facing the camera.
Y_UP_TO_CAMERA = np.diag([1.0, -1.0, -1.0])


@dataclass
class TuckerSizes:
    """Truncation of the identity and expression modes (the vertex mode is kept whole).

    The method truncates FaceWarehouse's 150 x 47 to 50 x 25; ``None`` keeps a mode whole.
    """

    n_id: int | None = 50
    n_exp: int | None = 25


def to_camera(points: np.ndarray, scale_to_m: float) -> np.ndarray:
    """(..., 3) Y-up points in source units -> camera-convention metres."""
    return (np.asarray(points, dtype=np.float64) @ Y_UP_TO_CAMERA.T) * scale_to_m


def _priors(u_id: np.ndarray, u_exp: np.ndarray, neutral_row: int | None) -> tuple[np.ndarray, ...]:
    """Means and covariances of the weight vectors (the factor rows) of the training faces.

    Identity: the sample mean and covariance of the identity rows.  Expression: when the expression
    mode is neutral + blendshapes, its mean is the neutral row (the mean of the rows would be every
    blendshape at 1/n, a face nobody makes) and its covariance the spread of the blendshape rows around
    it; otherwise the sample statistics.  A small ridge (1e-6 of the trace) keeps Σ invertible.
    """
    id_mean = u_id.mean(0)
    id_cov = np.cov(u_id, rowvar=False).reshape(u_id.shape[1], u_id.shape[1])
    if neutral_row is None:
        exp_mean = u_exp.mean(0)
        d = u_exp - exp_mean
    else:
        exp_mean = u_exp[neutral_row]
        d = np.delete(u_exp, neutral_row, axis=0) - exp_mean
    exp_cov = d.T @ d / max(len(d), 1)
    for c in (id_cov, exp_cov):
        c += np.eye(len(c)) * (1e-6 * np.trace(c) / len(c) + 1e-12)
    return id_mean, id_cov, exp_mean, exp_cov


def build_from_tensor(data: np.ndarray | torch.Tensor, triangles: np.ndarray, landmark_ids: Sequence[int],
                      sizes: TuckerSizes = TuckerSizes(), expression_names: Sequence[str] | None = None,
                      name: str = "") -> BilinearFaceModel:
    """A model from a data tensor (3V, n_identities, n_expressions) already in camera convention and metres.

    Expression 0 must be the neutral when ``expression_names`` (for expressions 1..) are given.
    """
    X = torch.as_tensor(np.asarray(data), dtype=torch.float64)
    if X.ndim != 3 or X.shape[0] % 3:
        raise ValueError(f"data must be (3V, n_id, n_exp), got {tuple(X.shape)}")
    # Each identity is shifted (all its expressions alike) so its neutral's landmark centroid is at the
    # mean one: identities must not translate the face, or T stops being the face's position.
    lm = torch.as_tensor(np.asarray(landmark_ids), dtype=torch.long)
    V3 = X.reshape(-1, 3, X.shape[1], X.shape[2])
    centroid = V3[lm, :, :, 0].mean(0)                                    # (3, n_id)
    X = (V3 - (centroid - centroid.mean(1, keepdim=True))[None, :, :, None]).reshape(X.shape)
    if expression_names is not None and len(expression_names) != X.shape[2] - 1:
        raise ValueError(f"need {X.shape[2] - 1} expression names (expression 0 is the neutral), got {len(expression_names)}")
    t = hosvd(X, (None, _rank(sizes.n_id, X.shape[1]), _rank(sizes.n_exp, X.shape[2])))
    u_id, u_exp = t.factors[1].numpy(), t.factors[2].numpy()
    id_mean, id_cov, exp_mean, exp_cov = _priors(u_id, u_exp, 0 if expression_names is not None else None)
    return BilinearFaceModel(t.core.float(), id_mean, id_cov, exp_mean, exp_cov, triangles, landmark_ids,
                             list(expression_names) if expression_names is not None else None,
                             u_exp if expression_names is not None else None, None, name=name)


def build_additive(neutral: np.ndarray, id_deltas: np.ndarray, expr_deltas: np.ndarray, id_coeffs: np.ndarray,
                   triangles: np.ndarray, landmark_ids: Sequence[int], sizes: TuckerSizes = TuckerSizes(),
                   expression_names: Sequence[str] | None = None, name: str = "") -> BilinearFaceModel:
    """A model from a linear face model (camera convention, metres): neutral (V, 3), identity deltas
    (K, V, 3), expression deltas (E, V, 3), and identities to put in the data tensor as coefficient
    rows (S, K).

    The data tensor has the S identities x (neutral + each expression at weight 1).  It lies in the span
    of B = [neutral, id deltas, expr deltas] (3V, 1+K+E); with B = Q·Rb (thin QR) it is Q ×₁ (Rb·D)
    where D holds the coefficients, and HOSVD of the small tensor Rb·D in modes 2 and 3 equals HOSVD of
    the full one (Q is orthonormal).  The model keeps Q as its ``vertex_basis``.
    """
    V = neutral.shape[0]
    K, E = id_deltas.shape[0], expr_deltas.shape[0]
    # An identity must not move or turn the face: T would stop being the face's position (and the depth
    # prior could not hold it), and R would trade against shape.  Each identity delta loses its rigid
    # part (least-squares small rotation ω and translation t of its landmarks, D ≈ ω × (x − c) + t).
    id_deltas = remove_rigid_part(id_deltas, neutral, np.asarray(landmark_ids))
    if id_deltas.shape[1:] != (V, 3) or expr_deltas.shape[1:] != (V, 3) or id_coeffs.shape[1] != K:
        raise ValueError("neutral (V,3), id_deltas (K,V,3), expr_deltas (E,V,3), id_coeffs (S,K) disagree: "
                         f"{neutral.shape}, {id_deltas.shape}, {expr_deltas.shape}, {id_coeffs.shape}")
    basis = np.concatenate([neutral.reshape(1, -1), id_deltas.reshape(K, -1), expr_deltas.reshape(E, -1)]).T
    q, rb = (a.numpy() for a in torch.linalg.qr(torch.from_numpy(basis)))   # (3V, m), (m, 1+K+E)
    S = id_coeffs.shape[0]
    D = np.zeros((1 + K + E, S, 1 + E))
    D[0] = 1.0                                                     # every face has the neutral
    D[1:1 + K] = id_coeffs.T[:, :, None]                           # identity i in every expression
    for e in range(E):
        D[1 + K + e, :, 1 + e] = 1.0                               # expression e at weight 1
    small = np.einsum("mc,cse->mse", rb, D)
    t = hosvd(torch.from_numpy(small), (None, _rank(sizes.n_id, S), _rank(sizes.n_exp, 1 + E)))
    u_id, u_exp = t.factors[1].numpy(), t.factors[2].numpy()
    id_mean, id_cov, exp_mean, exp_cov = _priors(u_id, u_exp, 0)
    # Truncating the identities leaves the core spanning fewer vertex directions than Q has: keep
    # only those (numerical rank of the core's vertex mode; exact, and the asset shrinks 3x).
    unf = t.core.reshape(t.core.shape[0], -1)
    s = torch.linalg.eigvalsh(unf @ unf.T).flip(0).clamp_min(0).sqrt()      # singular values, from the small Gram
    r_v = int((s > s[0] * 1e-6).sum())
    tv = hosvd(t.core, (r_v, None, None))
    vertex_basis = torch.from_numpy(q) @ tv.factors[0]
    return BilinearFaceModel(tv.core.float(), id_mean, id_cov, exp_mean, exp_cov, triangles, landmark_ids,
                             list(expression_names) if expression_names is not None else None,
                             u_exp, vertex_basis.float(), name=name)


def remove_rigid_part(deltas: np.ndarray, neutral: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """Deltas (K, V, 3) minus their best infinitesimal rigid motion on the vertices ``ids`` of ``neutral`` (V, 3).

    Example:
        >>> x = np.random.default_rng(0).normal(size=(10, 3))
        >>> rigid = np.cross([0.0, 0.01, 0.0], x - x.mean(0)) + [0.1, 0.0, 0.0]
        >>> float(np.abs(remove_rigid_part(rigid[None], x, np.arange(10))).max()) < 1e-12
        True
    """
    c = neutral[ids].mean(0)
    X = neutral[ids] - c
    # D = ω × X + t = -[X]× ω + t: the (3n, 6) design matrix, the same for every delta.
    z = np.zeros(len(X))
    skew = np.stack([np.stack([z, X[:, 2], -X[:, 1]], 1), np.stack([-X[:, 2], z, X[:, 0]], 1),
                     np.stack([X[:, 1], -X[:, 0], z], 1)], 1)              # (n, 3, 3) = -[X]×
    A = np.concatenate([skew, np.broadcast_to(np.eye(3), (len(X), 3, 3))], axis=2).reshape(-1, 6)
    sol = np.linalg.lstsq(A, deltas[:, ids].reshape(len(deltas), -1).T, rcond=None)[0]   # (6, K)
    omega, t = sol[:3].T, sol[3:].T
    return deltas - (np.cross(omega[:, None, :], (neutral - c)[None]) + t[:, None, :])


def _rank(r: int | None, n: int) -> int:
    return n if r is None else min(int(r), n)


# -- OBJ ---------------------------------------------------------------------------------------
def read_obj(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) and triangles (F, 3) of an OBJ (polygons fan-triangulated, 1-based indices)."""
    p = Path(path)
    if not p.is_file():
        raise InputError(p, "mesh file not found")
    verts, tris = [], []
    try:
        for line in p.read_text(errors="replace").splitlines():
            if line.startswith("v "):
                verts.append([float(x) for x in line.split()[1:4]])
            elif line.startswith("f "):
                idx = [int(tok.split("/")[0]) - 1 for tok in line.split()[1:]]
                tris.extend([idx[0], idx[k], idx[k + 1]] for k in range(1, len(idx) - 1))
    except ValueError as exc:
        raise InputError(p, f"not a valid OBJ ({exc})") from None
    if not verts:
        raise InputError(p, "OBJ has no vertices")
    return np.asarray(verts), np.asarray(tris, dtype=np.int64).reshape(-1, 3)


def _read_landmark_ids(path: Path) -> np.ndarray:
    try:
        ids = np.array([int(x) for x in re.split(r"[\s,]+", path.read_text().strip()) if x])
    except ValueError as exc:
        raise InputError(path, f"landmark ids must be integers ({exc})") from None
    if ids.size != N_LANDMARKS:
        raise InputError(path, f"need {N_LANDMARKS} landmark vertex ids, got {ids.size}")
    return ids


# -- FaceWarehouse -----------------------------------------------------------------------------
def read_shape_bs(path: str | os.PathLike) -> np.ndarray:
    """A FaceWarehouse ``shape.bs``: int32 n_shapes, n_verts, n_faces, then float32 (n_shapes+1, n_verts, 3)."""
    p = Path(path)
    if not p.is_file():
        raise InputError(p, "blendshape file not found")
    raw = p.read_bytes()
    if len(raw) < 12:
        raise InputError(p, "too short for a shape.bs header")
    n_shapes, n_verts, _n_faces = (int(x) for x in np.frombuffer(raw[:12], dtype="<i4"))
    need = 12 + 4 * (n_shapes + 1) * n_verts * 3
    if n_shapes <= 0 or n_verts <= 0 or len(raw) < need:
        raise InputError(p, f"header says {n_shapes}+1 shapes of {n_verts} vertices ({need} bytes), file has {len(raw)}")
    return np.frombuffer(raw[12:need], dtype="<f4").reshape(n_shapes + 1, n_verts, 3).astype(np.float64)


def read_facewarehouse(folder: str | os.PathLike, scale_to_m: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """The data tensor (3V, n_testers, n_shapes+1) in camera metres and triangles of a FaceWarehouse-layout folder.

    ``folder/Tester_<k>/Blendshape/shape.bs`` for each tester (sorted by k), triangles from the first
    tester's ``shape_0.obj``.  FaceWarehouse meshes are in decimetres-like units (a head ~2 units
    wide), hence ``scale_to_m=0.1``.
    """
    root = Path(folder)
    testers = sorted(root.glob("Tester_*/Blendshape/shape.bs"), key=lambda p: int(re.sub(r"\D", "", p.parts[-3]) or 0))
    if not testers:
        raise InputError(root, "no Tester_*/Blendshape/shape.bs found (not a FaceWarehouse-layout folder)")
    shapes = [read_shape_bs(p) for p in testers]
    if len({s.shape for s in shapes}) != 1:
        raise InputError(root, f"testers disagree in blendshape count or vertex count: {sorted({s.shape for s in shapes})}")
    obj = testers[0].parent / "shape_0.obj"
    _, tris = read_obj(obj)
    data = np.stack([to_camera(s, scale_to_m) for s in shapes], axis=1)      # (E, S, V, 3)
    E, S, V, _ = data.shape
    return data.transpose(2, 3, 1, 0).reshape(3 * V, S, E), tris


def build_facewarehouse(folder: str | os.PathLike, sizes: TuckerSizes = TuckerSizes(),
                        landmark_ids: Sequence[int] | None = None) -> BilinearFaceModel:
    """A model from a FaceWarehouse-layout folder; the 68 landmark vertex ids come from ``landmark_ids`` or
    the folder's ``landmarks68.txt`` (FaceWarehouse itself ships 74 points of its own, not iBUG 68)."""
    root = Path(folder)
    data, tris = read_facewarehouse(root)
    if landmark_ids is None:
        f = root / "landmarks68.txt"
        if not f.is_file():
            raise InputError(root, "needs landmarks68.txt: 68 vertex ids (0-based, iBUG order) of the mesh")
        landmark_ids = _read_landmark_ids(f)
    # FaceWarehouse's expressions are a blendshape rig (shape_0 the neutral): keep them as named
    # blendshapes so fits report their weights.
    names = [f"shape_{k}" for k in range(1, data.shape[2])]
    return build_from_tensor(data, tris, landmark_ids, sizes, names, name=f"FaceWarehouse layout {root.name}")


# -- ICT-FaceKit -------------------------------------------------------------------------------
ICT_CM_TO_M = 0.01
ICT_FACE_HEAD_VERTICES = 11248    # face (0..9408) and head/neck; the rest are eyes, teeth, mouth socket


@dataclass
class LinearFaceModel:
    """A linear face model in source units and axes: neutral (V, 3), deltas (K, V, 3) and (E, V, 3)."""

    neutral: np.ndarray
    id_deltas: np.ndarray
    expr_deltas: np.ndarray
    expr_names: list[str]
    triangles: np.ndarray
    landmark_ids: np.ndarray


def read_ict(path: str | os.PathLike) -> LinearFaceModel:
    """ICT-FaceKit from its compact npz or from its original folder (``FaceXModel/*.obj`` + ``vertex_indices.json``)."""
    p = Path(path)
    if p.is_file():
        d = read_npz(p, "an ICT-FaceKit npz", required=("neutral", "id_deltas", "expr_deltas", "expr_names",
                                                          "triangles", "landmarks_multipie68"))
        try:
            tri = d["triangles"].astype(np.int64)
            return LinearFaceModel(d["neutral"].astype(np.float64), d["id_deltas"].astype(np.float64),
                                   d["expr_deltas"].astype(np.float64), [str(x) for x in d["expr_names"]],
                                   tri, d["landmarks_multipie68"].astype(np.int64))
        except (ValueError, TypeError) as exc:   # arrays of the wrong kind (text where numbers belong, ...)
            raise InputError(p, f"not an ICT-FaceKit npz ({exc})") from None
    if p.is_dir():
        if p.name != "FaceXModel" and (p / "FaceXModel").is_dir():
            p = p / "FaceXModel"
        idx_file = p / "vertex_indices.json"
        if not idx_file.is_file():
            idx_file = p.parent / "vertex_indices.json"
        if not idx_file.is_file():
            raise InputError(p, "no vertex_indices.json (not an ICT-FaceKit FaceXModel folder)")
        try:
            meta = json.loads(idx_file.read_text())
            names = list(meta["expressions"])
            lm = np.asarray(meta["idx_to_landmark_verts"], dtype=np.int64)
        except (KeyError, json.JSONDecodeError) as exc:
            raise InputError(idx_file, f"invalid ICT vertex_indices.json ({exc})") from None
        nv = ICT_FACE_HEAD_VERTICES
        neutral, tris = read_obj(p / "generic_neutral_mesh.obj")
        neutral = neutral[:nv]
        tris = tris[(tris < nv).all(1)]
        ids = sorted(p.glob("identity*.obj"))
        if not ids:
            raise InputError(p, "no identity*.obj shape modes")
        id_d = np.stack([read_obj(f)[0][:nv] - neutral for f in ids])
        missing = [n for n in names if not (p / f"{n}.obj").is_file()]
        if missing:
            raise InputError(p, f"expression meshes missing: {', '.join(missing[:5])}")
        ex_d = np.stack([read_obj(p / f"{n}.obj")[0][:nv] - neutral for n in names])
        return LinearFaceModel(neutral, id_d, ex_d, names, tris, lm)
    raise InputError(p, "ICT-FaceKit model not found (give the compact .npz or the FaceXModel folder)")


def build_ict(path: str | os.PathLike, sizes: TuckerSizes = TuckerSizes(n_id=50, n_exp=None),
              n_identities: int = 150, seed: int = 0) -> BilinearFaceModel:
    """The bilinear model of ICT-FaceKit: ``n_identities`` random identities (coefficients ~ N(0, 1), ICT's
    own prior) x (neutral + 53 expressions), truncated to ``sizes``.

    The expression mode is kept whole by default so the 53 blendshape weights come back exactly;
    50 identity components keep 99 % of the sampled identity variance.
    """
    lin = read_ict(path)
    rng = np.random.default_rng(seed)
    coeffs = rng.standard_normal((n_identities, lin.id_deltas.shape[0]))
    cam = lambda a: to_camera(a, ICT_CM_TO_M)  # noqa: E731
    return build_additive(cam(lin.neutral), cam(lin.id_deltas), cam(lin.expr_deltas), coeffs, lin.triangles,
                          lin.landmark_ids, sizes, lin.expr_names, name=f"ICT-FaceKit {Path(path).name}")
