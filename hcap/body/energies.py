"""The tracking energy, one ``nn.Module`` per term (the method's E_icp, E_smooth, E_silhouette, E_bound, E_prior).

Each term has ``residuals(...)`` returning the vector ``r`` whose squares it sums, and ``forward(...)``
returning the weighted energy ``weight · Σ r²``; the Gauss–Newton solver in :mod:`hcap.body.track`
stacks ``sqrt(weight) · r`` of all terms and differentiates that vector with ``torch.func``.

Units are chosen so that the method's weights (1, 0.01, 3, 20, 1) balance:

* the data terms (ICP and silhouette) are **means** over their samples of squared distances in
  **centimetres**, so their weight does not change with the number of points sampled, and a 1 cm
  misfit costs 1;
* E_smooth is the method's formula on the pose vector as it is (metres, radians): at weight 0.01 it
  only steadies what no data term sees (measured on 45 frames of the held-out bvh11_131_03: counted
  in cm and degrees, i.e. 3300x stronger on rotations, it made the tracker lag behind fast moves,
  76 mm MPJPE against 70 mm, and 100 mm at ten times that);
* E_bound measures the excess over a joint's limits in **degrees**: a joint 1 degree past its limit
  costs 20, twenty times a 1 cm misfit, so the limits hold;
* E_prior is the squared Mahalanobis distance itself (unitless; about the number of angles at a
  typical pose), so at weight 1 it resolves what the data leave open (occluded limbs, twists,
  fingers) without overruling a centimetre of fit.

Example:
    >>> icp = PointToPlaneEnergy(weight=1.0)
    >>> v = torch.tensor([[0.0, 0.0, 2.01]]); p = torch.tensor([[0.0, 0.0, 2.0]]); n = torch.tensor([[0.0, 0.0, -1.0]])
    >>> round(float(icp(v, p, n)), 4)            # 1 cm along the normal
    1.0
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import torch
from torch import nn

CM_PER_M = 100.0
DEG_PER_RAD = 180.0 / math.pi


@dataclass
class EnergyWeights:
    """Weights of the energy terms: the method's values (see the module doc for the units)."""

    icp: float = 1.0
    smooth: float = 0.01
    silhouette: float = 3.0
    bound: float = 20.0
    prior: float = 1.0


def _check(name: str, x: torch.Tensor, shape: tuple) -> None:
    if x.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, x.shape)):
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name} must have shape {want}, got {tuple(x.shape)}")


def pose_units(pose_dim: int, dtype=torch.float32) -> torch.Tensor:
    """Scale (D,) taking a pose vector from (metres, radians) to (centimetres, degrees).

    Example:
        >>> [round(x, 5) for x in pose_units(6).tolist()[:4]]
        [100.0, 100.0, 100.0, 57.29578]
    """
    s = torch.full((pose_dim,), DEG_PER_RAD, dtype=dtype)
    s[:3] = CM_PER_M
    return s


class PointToPlaneEnergy(nn.Module):
    """E_icp: mean squared point-to-plane distance (cm) of model points to their closest depth points.

    ``r_i = sqrt(c_i / N) · n_i · (v_i − p_i) · 100`` with robust weights ``c_i`` (1 when not given);
    without normals the whole offset ``v_i − p_i`` (point-to-point).  With normals and a
    ``tangent_weight`` α > 0 the offset's component along the plane counts too, scaled by α:
    ``r_i = sqrt(c_i / N) · (n nᵀ + α (I − n nᵀ)) (v_i − p_i) · 100`` (3 rows a point), whose square is
    ``(n·d)² + α² |d − (n·d) n|²``: α = 1 is point-to-point (the normals are then not used), α = 0
    point-to-plane.

    Example:
        >>> icp = PointToPlaneEnergy()
        >>> v = torch.tensor([[0.03, 0.0, 2.01]]); p = torch.tensor([[0.0, 0.0, 2.0]]); n = torch.tensor([[0.0, 0.0, -1.0]])
        >>> [round(float(icp(v, p, n, tangent_weight=a)), 4) for a in (0.0, 0.5, 1.0)]   # 1 cm along n, 3 cm along the plane
        [1.0, 3.25, 10.0]
    """

    def __init__(self, weight: float = 1.0):
        super().__init__()
        self.weight = float(weight)

    def residuals(self, model_points: torch.Tensor, target_points: torch.Tensor, target_normals: torch.Tensor | None,
                  robust_weights: torch.Tensor | None = None, tangent_weight: float = 0.0) -> torch.Tensor:
        """Residuals for model points (N, 3), depth points (N, 3) and unit normals (N, 3): (N,)
        point-to-plane distances, or (3N,) offsets when ``target_normals`` is None (point-to-point)
        or ``tangent_weight`` > 0 (the plane's component scaled by it)."""
        _check("model_points", model_points, (None, 3))
        n = model_points.shape[0]
        _check("target_points", target_points, (n, 3))
        d = (model_points - target_points) * CM_PER_M
        if target_normals is not None:
            _check("target_normals", target_normals, (n, 3))
        if target_normals is None or tangent_weight >= 1:
            r = d
        else:
            r = (d * target_normals).sum(-1)
            if tangent_weight > 0:
                r = r[:, None] * target_normals + tangent_weight * (d - r[:, None] * target_normals)
        if robust_weights is not None:
            r = r * (robust_weights.sqrt() if r.ndim == 1 else robust_weights.sqrt()[:, None])
        return r.reshape(-1) / math.sqrt(max(n, 1))

    def point_jacobian(self, model_points: torch.Tensor, target_normals: torch.Tensor | None,
                       robust_weights: torch.Tensor | None = None, tangent_weight: float = 0.0) -> torch.Tensor:
        """∂ residuals / ∂ model points, per point: (N, 1, 3) point-to-plane or (N, 3, 3) point-to-point
        or with a ``tangent_weight`` (each residual row depends on its own model point only), for the
        Gauss–Newton chain rule.

        Example:
            >>> icp = PointToPlaneEnergy()
            >>> icp.point_jacobian(torch.zeros(4, 3), torch.tensor([[0.0, 0, 1]] * 4))[0].tolist()
            [[0.0, 0.0, 50.0]]
        """
        scale = self.point_scale(model_points, robust_weights)
        if target_normals is None or tangent_weight >= 1:
            return scale[:, None, None] * torch.eye(3, dtype=model_points.dtype)
        if tangent_weight > 0:
            nn_t = target_normals[:, :, None] * target_normals[:, None, :]
            eye = torch.eye(3, dtype=model_points.dtype)
            return scale[:, None, None] * (nn_t + tangent_weight * (eye - nn_t))
        return (scale[:, None] * target_normals)[:, None, :]

    def point_scale(self, model_points: torch.Tensor, robust_weights: torch.Tensor | None = None) -> torch.Tensor:
        """The (N,) scale ``s_i = 100 sqrt(c_i / N)`` of each pair's residual rows: point-to-point,
        :meth:`point_jacobian` is ``s_i I`` (which a Gauss–Newton step can use as it is)."""
        n = model_points.shape[0]
        scale = torch.full((n,), CM_PER_M / math.sqrt(max(n, 1)), dtype=model_points.dtype)
        return scale if robust_weights is None else scale * robust_weights.sqrt()

    def distances(self, model_points: torch.Tensor, target_points: torch.Tensor, target_normals: torch.Tensor | None,
                  tangent_weight: float = 0.0) -> torch.Tensor:
        """The distance (N,) in metres this term measures for each pair (its residual rows, unweighted):
        along the normal, the whole offset, or the two parts with the tangent's scaled.

        Example:
            >>> icp = PointToPlaneEnergy()
            >>> v = torch.tensor([[0.03, 0.0, 2.04]]); p = torch.tensor([[0.0, 0.0, 2.0]]); n = torch.tensor([[0.0, 0.0, -1.0]])
            >>> [round(float(icp.distances(v, p, n, a)[0]), 4) for a in (0.0, 1.0)]
            [0.04, 0.05]
        """
        n = model_points.shape[0]
        r = self.residuals(model_points, target_points, target_normals, None, tangent_weight).reshape(n, -1)
        return r.norm(dim=-1) * math.sqrt(max(n, 1)) / CM_PER_M

    def forward(self, *args, **kwargs) -> torch.Tensor:
        return self.weight * self.residuals(*args, **kwargs).square().sum()


class SmoothnessEnergy(nn.Module):
    """E_smooth = ‖q_t − 2 q_{t−1} + q_{t−2}‖², the pose vector in its own units (metres, radians)."""

    def __init__(self, pose_dim: int, weight: float = 0.01):
        super().__init__()
        self.weight = float(weight)
        self.register_buffer("units", torch.ones(pose_dim))

    def residuals(self, q: torch.Tensor, q_prev: torch.Tensor, q_prev2: torch.Tensor) -> torch.Tensor:
        """(D,) residuals for poses (D,) at t, t−1, t−2."""
        _check("q", q, (self.units.shape[0],))
        return (q - 2 * q_prev + q_prev2) * self.units

    def diagonal_jacobian(self) -> torch.Tensor:
        """∂ residuals / ∂ q (D,): each residual depends on its own entry of q only (the diagonal)."""
        return self.units.clone()

    def forward(self, q, q_prev, q_prev2) -> torch.Tensor:
        return self.weight * self.residuals(q, q_prev, q_prev2).square().sum()


class SilhouetteEnergy(nn.Module):
    """E_silhouette: model points that project outside the depth silhouette are pulled back in.

    The distance transform of the silhouette's complement (0 inside, pixels to the silhouette
    outside) is sampled at the projected model points and back-projected to centimetres at the
    point's depth: ``r_j = DT(π(v_j)) · z_j / f · 100 / sqrt(M)``.  For the solver the distance
    transform is linearised around the current projections ``uv0`` (value and gradient by bilinear
    interpolation), which is exact at ``uv0`` and keeps the residual differentiable everywhere.

    Args:
        silhouette: (H, W) bool mask of the person.
        K: (3, 3) intrinsics of the depth camera.
    """

    def __init__(self, silhouette: np.ndarray, K: np.ndarray, weight: float = 3.0):
        super().__init__()

        self.weight = float(weight)
        mask = np.asarray(silhouette, dtype=bool)
        outside = (~mask).astype(np.uint8)
        dt = cv2.distanceTransform(outside, cv2.DIST_L2, cv2.DIST_MASK_PRECISE).astype(np.float32)
        gy, gx = np.gradient(dt)
        # (H, W, 3): the distance and its gradient (x, y) per pixel, gathered together by sample().
        self.register_buffer("field", torch.from_numpy(np.stack([dt, gx, gy], -1).astype(np.float32)))
        self.register_buffer("K", torch.as_tensor(np.asarray(K, dtype=np.float32)))
        # (fx, fy) and (cx, cy) made once: the fit projects several times an iteration.
        self.register_buffer("focal", torch.stack([self.K[0, 0], self.K[1, 1]]), persistent=False)
        self.register_buffer("centre", torch.stack([self.K[0, 2], self.K[1, 2]]), persistent=False)
        w = dt.shape[1]   # a pixel's four bilinear neighbours in the flattened field
        self.register_buffer("_corner_offsets", torch.tensor([0, 1, w, w + 1]), persistent=False)

    def project(self, points: torch.Tensor) -> torch.Tensor:
        """Pixels (M, 2) of camera-space points (M, 3)."""
        z = points[:, 2:3].clamp_min(1e-3)
        return points[:, :2] / z * self.focal + self.centre

    def sample(self, uv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Bilinear distance (M,) and gradient (M, 2) of the distance transform at pixels (M, 2);
        pixels beyond the image take the border's value plus their distance from it."""
        h, w = self.field.shape[:2]
        u = uv[:, 0].clamp(0, w - 1.001)
        v = uv[:, 1].clamp(0, h - 1.001)
        u0, v0 = u.floor().long(), v.floor().long()
        fu, fv = (u - u0), (v - v0)
        wts = torch.stack([(1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv], 1)        # (M, 4)
        # The four neighbours' (distance, gradient) in one gather of the flattened field.
        corner = (v0 * w + u0)[:, None] + self._corner_offsets
        # (index_select: the same gather as fancy indexing, ~3x faster.)
        near = self.field.reshape(h * w, 3).index_select(0, corner.reshape(-1)).view(len(uv), 4, 3)
        dg = (wts[..., None] * near).sum(1)                                                       # (M, 3)
        beyond = (uv - torch.stack([u, v], -1))
        return dg[:, 0] + beyond.norm(dim=-1), dg[:, 1:]

    def residuals(self, points: torch.Tensor, uv0: torch.Tensor | None = None, dist0: torch.Tensor | None = None,
                  grad0: torch.Tensor | None = None, depth0: torch.Tensor | None = None) -> torch.Tensor:
        """(M,) residuals for model points (M, 3).

        With ``uv0, dist0, grad0, depth0`` (from :meth:`linearise`) the distance transform is the
        first-order expansion around ``uv0`` at the fixed depths ``depth0``; without them it is sampled.
        """
        _check("points", points, (None, 3))
        m = points.shape[0]
        uv = self.project(points)
        if uv0 is None:
            d, _ = self.sample(uv)
            z = points[:, 2]
        else:
            d = dist0 + ((uv - uv0) * grad0).sum(-1)
            z = depth0
        return d * z / self.K[0, 0] * CM_PER_M / math.sqrt(max(m, 1))

    def point_jacobian(self, points: torch.Tensor, uv0, dist0, grad0, depth0) -> torch.Tensor:
        """∂ linearised residuals / ∂ points (M, 1, 3) at points (M, 3) (see :meth:`residuals`)."""
        m = points.shape[0]
        x, y, z = points.unbind(-1)
        z = z.clamp_min(1e-3)
        fx, fy = self.K[0, 0], self.K[1, 1]
        s = depth0 / fx * CM_PER_M / math.sqrt(max(m, 1))
        gu, gv = grad0[:, 0] * fx / z, grad0[:, 1] * fy / z
        # d(uv)/dv for the pinhole: u = fx x/z + cx, v = fy y/z + cy.
        return (s[:, None] * torch.stack([gu, gv, -(gu * x + gv * y) / z], -1))[:, None, :]

    def linearise(self, points: torch.Tensor):
        """The expansion point for :meth:`residuals`: (uv0, dist0, grad0, depth0) of points (M, 3)."""
        with torch.no_grad():
            uv0 = self.project(points)
            d, g = self.sample(uv0)
            # Inside the silhouette the distance is 0 and flat: nothing pulls a point that fits.
            g = torch.where((d > 0)[:, None], g, torch.zeros_like(g))
            return uv0, d, g, points[:, 2].clone()

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        return self.weight * self.residuals(points).square().sum()


class JointLimitEnergy(nn.Module):
    """E_bound: squared excess (degrees) of each joint's axis-angle over its box limits.

    Args:
        lower, upper: (D,) bounds of the pose vector (±inf where unbounded, e.g. the translation).
    """

    def __init__(self, lower: torch.Tensor, upper: torch.Tensor, weight: float = 20.0):
        super().__init__()
        self.weight = float(weight)
        _check("lower", lower, (None,))
        _check("upper", upper, (lower.shape[0],))
        self.register_buffer("lower", lower.clone().float())
        self.register_buffer("upper", upper.clone().float())
        self.register_buffer("units", pose_units(lower.shape[0]))

    def residuals(self, q: torch.Tensor) -> torch.Tensor:
        """(D,) residuals: how far each entry of ``q`` (D,) lies outside [lower, upper], in degrees."""
        _check("q", q, (self.lower.shape[0],))
        over = torch.relu(q - self.upper.clamp(max=1e6)) - torch.relu(self.lower.clamp(min=-1e6) - q)
        return over * self.units

    def diagonal_jacobian(self, q: torch.Tensor) -> torch.Tensor:
        """∂ residuals / ∂ q (D,) at ``q`` (D,), the diagonal (each residual is its own entry's excess):
        the unit scale outside the box, 0 inside (and on its edge, as autograd's ``relu``).

        Example:
            >>> e = JointLimitEnergy(torch.tensor([0.0, 0, 0, -1]), torch.tensor([0.0, 0, 0, 1]))
            >>> [round(x, 3) for x in e.diagonal_jacobian(torch.tensor([0.0, 0, 0, 2])).tolist()]
            [0.0, 0.0, 0.0, 57.296]
        """
        _check("q", q, (self.lower.shape[0],))
        outside = (q > self.upper.clamp(max=1e6)) | (q < self.lower.clamp(min=-1e6))
        return outside.to(self.units.dtype) * self.units

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        return self.weight * self.residuals(q).square().sum()


class PosePriorEnergy(nn.Module):
    """E_prior: squared Mahalanobis distance of (part of) the pose vector to a Gaussian prior.

    Args:
        mean: (K,) prior mean of the entries ``index`` of q (radians).
        precision: (K, K) inverse covariance.
        index: (K,) indices into the pose vector that the prior covers.

    ``r = Lᵀ (q[index] − mean)`` with ``L Lᵀ = precision``, so ``Σ r² = (q − μ)ᵀ Σ⁻¹ (q − μ)``.

    Example:
        >>> prior = PosePriorEnergy(torch.zeros(2), torch.diag(torch.tensor([4.0, 1.0])), torch.tensor([3, 4]))
        >>> float(prior(torch.tensor([0.0, 0.0, 0.0, 0.5, 1.0])))     # 4·0.25 + 1·1
        2.0
    """

    def __init__(self, mean: torch.Tensor, precision: torch.Tensor, index: torch.Tensor, weight: float = 1.0):
        super().__init__()
        self.weight = float(weight)
        _check("mean", mean, (None,))
        k = mean.shape[0]
        _check("precision", precision, (k, k))
        _check("index", index, (k,))
        P = precision.double()
        P = 0.5 * (P + P.T)
        L = torch.linalg.cholesky(P)
        self._init_buffers(mean, L, index)

    def _init_buffers(self, mean, L, index) -> None:
        self.register_buffer("mean", mean.clone().float())
        self.register_buffer("chol", L.float())
        self.register_buffer("index", index.clone().long())

    @classmethod
    def from_pose_prior(cls, prior, weight: float = 1.0) -> "PosePriorEnergy":
        """The energy of a :class:`hcap.body.prior.PosePrior` (the shipped CMU prior or a fitted one),
        which covers the joint angles from its ``first_joint`` on."""
        self = cls.__new__(cls)
        nn.Module.__init__(self)
        self.weight = float(weight)
        start = 3 + 3 * int(prior.first_joint)
        index = torch.arange(start, start + prior.dim)
        self._init_buffers(prior.mean.detach(), prior.precision_cholesky.detach().double(), index)
        return self

    def residuals(self, q: torch.Tensor) -> torch.Tensor:
        """(K,) whitened deviations of ``q`` (D,) from the prior mean."""
        _check("q", q, (None,))
        return (q.index_select(0, self.index) - self.mean) @ self.chol

    def jacobian(self, pose_dim: int) -> torch.Tensor:
        """∂ residuals / ∂ q (K, D), a constant (the residuals are linear in q): ``cholᵀ`` in the
        prior's columns.  Written out rather than by ``torch.func.jacfwd``, whose first call imports
        torch's compiler stack (~2 s on the first tracked frame)."""
        J = torch.zeros(self.mean.shape[0], pose_dim, dtype=self.chol.dtype)
        J[:, self.index] = self.chol.T
        return J

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        return self.weight * self.residuals(q).square().sum()
