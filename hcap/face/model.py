"""The bilinear (Tucker) face model: a face is the core tensor contracted with identity and expression weights.

    face(w_id, w_exp) = Cr ×₂ w_id ×₃ w_exp,      Cr: (3V, n_id, n_exp)

Everything is stored in hcap's camera convention (OpenCV: x right, y down, z forward) and in
metres: a face with R = 0 looks at the camera (its nose points to -z).  Builders convert their
sources (Y-up, facing +z, cm or dm) once, so the fit never has to.

The core may be kept factored as ``vertex_basis @ core`` with an orthonormal ``vertex_basis``
(3V, r): models built from additive sources (ICT-FaceKit, MakeHuman) are exactly of that form and it
keeps the shipped asset small.  Fitting uses only the 68 landmark rows, precomputed at construction
as :attr:`landmark_core` (68·3, n_id, n_exp).

Example:
    >>> m = BilinearFaceModel.load("default")
    >>> w_id, w_exp = m.id_mean[None], m.exp_mean[None]
    >>> m(w_id, w_exp).shape[0], m.landmarks(w_id, w_exp).shape
    (1, torch.Size([1, 68, 3]))
    >>> bool(torch.allclose(m(w_id, w_exp)[:, m.landmark_ids], m.landmarks(w_id, w_exp), atol=1e-6))
    True
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from hcap.errors import InputError
from hcap.io import save_npz_atomic
from hcap.io.arrays import read_npz

log = logging.getLogger(__name__)

N_LANDMARKS = 68
MODEL_FORMAT = "hcap.face.bilinear"
FORMAT_VERSION = 1
ASSET_DIR = Path(__file__).resolve().parents[1] / "assets"
DEFAULT_ASSET = ASSET_DIR / "face_default.npz"


def _check_batch(w: Tensor, n: int, name: str) -> Tensor:
    if w.ndim == 1:
        w = w[None]
    if w.ndim != 2 or w.shape[1] != n:
        raise ValueError(f"{name} must be (B, {n}), got {tuple(w.shape)}")
    return w


class BilinearFaceModel(nn.Module):
    """A multilinear face model with Gaussian priors on its identity and expression weights.

    Args:
        core: (3V, n_id, n_exp), or (r, n_id, n_exp) with ``vertex_basis`` (3V, r): the Tucker core,
            rows ordered x0, y0, z0, x1, ... in metres, camera convention.
        id_mean, id_cov: (n_id,), (n_id, n_id) mean and covariance of w_id over the training identities.
        exp_mean, exp_cov: (n_exp,), (n_exp, n_exp) the same for w_exp.
        triangles: (F, 3) vertex indices.
        landmark_ids: (68,) vertex ids of the iBUG 68 landmarks, in iBUG order (0-based).
        expression_names: names of the blendshapes, if the model has them (ARKit 52 for the default).
        expression_factor: (1 + n_names, n_exp) the expression-mode Tucker factor whose rows are the
            neutral then each blendshape at weight 1; maps w_exp back to blendshape weights.
        vertex_basis: optional (3V, r) orthonormal basis the core is expressed in.
        name: a short description (where the model came from).
    """

    def __init__(self, core: Tensor, id_mean: Tensor, id_cov: Tensor, exp_mean: Tensor, exp_cov: Tensor,
                 triangles: Tensor, landmark_ids: Tensor, expression_names: list[str] | None = None,
                 expression_factor: Tensor | None = None, vertex_basis: Tensor | None = None, name: str = ""):
        super().__init__()
        f = torch.float32
        core = torch.as_tensor(core, dtype=f)
        if core.ndim != 3:
            raise ValueError(f"core must be (3V, n_id, n_exp), got {tuple(core.shape)}")
        rows, n_id, n_exp = core.shape
        if vertex_basis is not None:
            vertex_basis = torch.as_tensor(vertex_basis, dtype=f)
            if vertex_basis.ndim != 2 or vertex_basis.shape[1] != rows:
                raise ValueError(f"vertex_basis must be (3V, {rows}), got {tuple(vertex_basis.shape)}")
            rows = vertex_basis.shape[0]
        if rows % 3:
            raise ValueError(f"the core's vertex rows must be 3V, got {rows}")
        self.n_vertices = rows // 3
        self.n_id, self.n_exp = n_id, n_exp
        lm = torch.as_tensor(np.asarray(landmark_ids), dtype=torch.long).reshape(-1)
        if lm.numel() != N_LANDMARKS or lm.min() < 0 or lm.max() >= self.n_vertices:
            raise ValueError(f"landmark_ids must be {N_LANDMARKS} vertex ids in [0, {self.n_vertices}), got {lm.numel()}")
        self.register_buffer("core", core)
        self.register_buffer("vertex_basis", vertex_basis)
        self.register_buffer("id_mean", torch.as_tensor(id_mean, dtype=f).reshape(n_id))
        self.register_buffer("id_cov", torch.as_tensor(id_cov, dtype=f).reshape(n_id, n_id))
        self.register_buffer("exp_mean", torch.as_tensor(exp_mean, dtype=f).reshape(n_exp))
        self.register_buffer("exp_cov", torch.as_tensor(exp_cov, dtype=f).reshape(n_exp, n_exp))
        self.register_buffer("triangles", torch.as_tensor(np.asarray(triangles), dtype=torch.long).reshape(-1, 3))
        self.register_buffer("landmark_ids", lm)
        self.expression_names = list(expression_names) if expression_names is not None else None
        if expression_factor is not None:
            expression_factor = torch.as_tensor(expression_factor, dtype=f)
            if self.expression_names is not None and expression_factor.shape != (len(self.expression_names) + 1, n_exp):
                raise ValueError(f"expression_factor must be ({len(self.expression_names) + 1}, {n_exp}), "
                                 f"got {tuple(expression_factor.shape)}")
        self.register_buffer("expression_factor", expression_factor)
        self.name = name
        # Whitening of the priors: (w - mean)ᵀ Σ⁻¹ (w - mean) = ‖Lᵀ (w - mean)‖² with L Lᵀ = Σ⁻¹.
        self.register_buffer("id_prior_sqrt", _precision_sqrt(self.id_cov))
        self.register_buffer("exp_prior_sqrt", _precision_sqrt(self.exp_cov))
        rows_lm = torch.stack([3 * lm, 3 * lm + 1, 3 * lm + 2], dim=1).reshape(-1)
        if vertex_basis is None:
            lm_core = core[rows_lm]
        else:
            lm_core = torch.einsum("ir,rjk->ijk", vertex_basis[rows_lm].double(), core.double()).float()
        # (68·3, n_id, n_exp): everything the fit evaluates.
        self.register_buffer("landmark_core", lm_core.contiguous())

    # -- evaluation ---------------------------------------------------------------------------
    def forward(self, w_id: Tensor, w_exp: Tensor) -> Tensor:
        """All vertices (B, V, 3) for weights w_id (B, n_id) and w_exp (B, n_exp)."""
        w_id = _check_batch(w_id, self.n_id, "w_id")
        w_exp = _check_batch(w_exp, self.n_exp, "w_exp")
        reduced = torch.einsum("rjk,bj,bk->br", self.core, w_id, w_exp)
        flat = reduced if self.vertex_basis is None else reduced @ self.vertex_basis.T
        return flat.reshape(flat.shape[0], self.n_vertices, 3)

    def landmarks(self, w_id: Tensor, w_exp: Tensor) -> Tensor:
        """The 68 landmark points (B, 68, 3) only: the fast path of the fit."""
        w_id = _check_batch(w_id, self.n_id, "w_id")
        w_exp = _check_batch(w_exp, self.n_exp, "w_exp")
        # Two matmuls instead of one 3-operand einsum: ~20x faster for the 204 x n_id x n_exp core on CPU.
        t = torch.matmul(self.landmark_core, w_exp.T)                    # (204, n_id, B)
        return (t * w_id.T[None]).sum(1).T.reshape(-1, N_LANDMARKS, 3)

    def landmark_exp_basis(self, w_id: Tensor) -> Tensor:
        """(68·3, n_exp): with the identity held, the landmarks are linear in w_exp."""
        return torch.einsum("ijk,j->ik", self.landmark_core, w_id.reshape(self.n_id))

    def landmark_id_basis(self, w_exp: Tensor) -> Tensor:
        """(68·3, n_id): with the expression held, the landmarks are linear in w_id."""
        return torch.einsum("ijk,k->ij", self.landmark_core, w_exp.reshape(self.n_exp))

    def blendshape_weights(self, w_exp: Tensor) -> Tensor | None:
        """Blendshape weights (B, n_names) in [0, 1] under :attr:`expression_names`, or None without names.

        The expression factor's rows are the training expressions (neutral, then each blendshape
        at weight 1), so ``c = factor @ w_exp`` are the coefficients of w_exp over them; a face
        ``Σ c_e X_e`` is the identity plus ``c_j`` of blendshape j.  Clamped to [0, 1], the range
        rigs and ARKit consumers accept.
        """
        if self.expression_names is None or self.expression_factor is None:
            return None
        w_exp = _check_batch(w_exp, self.n_exp, "w_exp")
        c = w_exp @ self.expression_factor.T
        return c[:, 1:].clamp(0.0, 1.0)

    # -- files --------------------------------------------------------------------------------
    def head_centre(self) -> np.ndarray:
        """The head centre (3,) of the mean face in model coordinates (metres): the point the depth
        camera's head centre P_depth, and so the translation prior T_g, refers to.

        See :func:`head_centre_of`; the default model is built with its origin there (so this is ~0).
        """
        with torch.no_grad():
            v = self(self.id_mean[None], self.exp_mean[None])[0].double().numpy()
        return head_centre_of(v)

    def save(self, path: str | os.PathLike) -> None:
        """Save as npz (no pickle); reload with :meth:`load`."""
        arrays = {
            "format": np.array(MODEL_FORMAT), "version": np.array(FORMAT_VERSION), "name": np.array(self.name),
            "core": self.core.numpy(), "id_mean": self.id_mean.numpy(), "id_cov": self.id_cov.numpy(),
            "exp_mean": self.exp_mean.numpy(), "exp_cov": self.exp_cov.numpy(),
            "triangles": self.triangles.numpy().astype(np.int32), "landmark_ids": self.landmark_ids.numpy().astype(np.int32),
        }
        if self.vertex_basis is not None:
            arrays["vertex_basis"] = self.vertex_basis.numpy()
        if self.expression_names is not None:
            arrays["expression_names"] = np.array(self.expression_names)
        if self.expression_factor is not None:
            arrays["expression_factor"] = self.expression_factor.numpy()
        save_npz_atomic(path, **arrays)

    @classmethod
    def load(cls, spec: str | os.PathLike = "default") -> "BilinearFaceModel":
        """Load ``"default"`` (the shipped MakeHuman model) or a model ``.npz`` saved by :meth:`save`.
        Models built from face data sets (``"ict:PATH"``, ``"facewarehouse:PATH"``):
        :func:`hcap.face.sources.load_face_model`."""
        s = os.fspath(spec)
        if s == "default":
            if not DEFAULT_ASSET.is_file():
                raise InputError(DEFAULT_ASSET, "the default face model asset is missing (run scripts/build_face_default.py)")
            return cls.load_npz(DEFAULT_ASSET)
        if s.split(":", 1)[0] in ("ict", "facewarehouse"):
            raise InputError(s, "a face data set, not a model file: load it with hcap.face.sources.load_face_model")
        return cls.load_npz(s)

    @classmethod
    def load_npz(cls, path: str | os.PathLike) -> "BilinearFaceModel":
        p = Path(path)
        tensors = ("core", "id_mean", "id_cov", "exp_mean", "exp_cov", "triangles", "landmark_ids")
        d = read_npz(p, "an hcap face model", required=("format", "version") + tensors)
        if str(d["format"]) != MODEL_FORMAT:
            raise InputError(p, f"not an hcap face model (no format '{MODEL_FORMAT}')")
        try:
            if int(d["version"]) > FORMAT_VERSION:
                raise InputError(p, f"face model version {int(d['version'])} is newer than this hcap reads")
            t = {k: torch.from_numpy(np.array(d[k])) for k in tensors}
            vb = torch.from_numpy(np.array(d["vertex_basis"])) if "vertex_basis" in d else None
            names = [str(x) for x in d["expression_names"]] if "expression_names" in d else None
            ef = torch.from_numpy(np.array(d["expression_factor"])) if "expression_factor" in d else None
            name = str(d["name"]) if "name" in d else p.name
        except (ValueError, TypeError) as exc:   # arrays of the wrong kind (a non-scalar version, ...)
            raise InputError(p, f"cannot read face model ({exc})") from None
        try:
            return cls(t["core"], t["id_mean"], t["id_cov"], t["exp_mean"], t["exp_cov"], t["triangles"],
                       t["landmark_ids"], names, ef, vb, name=name)
        except ValueError as exc:
            raise InputError(p, f"inconsistent face model ({exc})") from None

    def extra_repr(self) -> str:
        return (f"name={self.name!r}, vertices={self.n_vertices}, n_id={self.n_id}, n_exp={self.n_exp}, "
                f"blendshapes={len(self.expression_names) if self.expression_names else 0}")


# The depth camera finds the head as the person's top 20 cm (hcap.body.depth.DepthConfig.head_band_m).
HEAD_BAND_M = 0.20


def head_centre_of(vertices: np.ndarray, band_m: float = HEAD_BAND_M) -> np.ndarray:
    """Centre of the head in camera-convention vertices (V, 3), metres: the middle of the bounding box
    of the vertices within ``band_m`` of the top of the head (y points down, so the top is min y).

    This is the point the depth camera measures as the head centre (the top ``band_m`` of the person,
    centred in the head's volume).  A bounding box, not a vertex mean: faces are meshed more densely
    than the backs of heads.

    Example:
        >>> v = np.array([[-0.1, -0.1, -0.1], [0.1, 0.05, 0.1], [0.0, 0.5, 0.0]])  # the last one is low (neck)
        >>> head_centre_of(v).round(3).tolist()
        [0.0, -0.025, 0.0]
    """
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must be (V, 3), got {v.shape}")
    band = v[v[:, 1] < v[:, 1].min() + band_m]
    return (band.min(0) + band.max(0)) / 2.0


def _precision_sqrt(cov: Tensor) -> Tensor:
    """L with L Lᵀ = Σ⁻¹, from the eigendecomposition (robust to a nearly singular Σ)."""
    c = cov.double()
    c = 0.5 * (c + c.T)
    evals, evecs = torch.linalg.eigh(c)
    floor = evals.max().clamp_min(1e-30) * 1e-8
    return (evecs / evals.clamp_min(floor).sqrt()).float()
