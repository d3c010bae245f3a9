"""Rig a body scan: fit the default body's shape and pose to the scan, then give the scan its skeleton.

``hcap body rig scan.ply --out body.npz`` turns the mesh of ``hcap body scan`` (body frame: metres,
Y up, floor at ``y = 0``, facing +Z) into a body file that :meth:`hcap.body.SkinnedBody.load` reads and
that drives with the default's rig, joint limits and pose prior:

1. **Shape** (:func:`shape_body`): per-bone length and girth scales of the default, left and right
   tied.  Bone ``j`` (from joint ``j`` towards its children, direction ``d_j``) scales by
   ``S_j = g_j I + (l_j - g_j) d_j d_jᵀ``: its children move to ``J'_c = J'_j + S_j (J_c - J_j)`` and a
   vertex to ``v' = Σ_j w_vj (J'_j + S_j (v - J_j))`` (the skin follows its bones' scales as LBS follows
   their rotations).
2. **Fit** (:func:`fit_body_to_scan`): Levenberg-Marquardt over pose ``q`` and log-scales, with autograd
   (forward-mode) Jacobians of :class:`ScanFitEnergy`: point-to-plane residuals both ways between the
   model and the scan (closest points found again each iteration by KD-trees), a pull towards the rest
   pose (the person holds the default's A-pose while turning), joint limits and a shape prior.  Started
   from the height ratio, facing +Z and facing -Z; the better fit wins.
3. **Rig** (:func:`rig_scan`): skin weights of every scan vertex interpolated from the fitted model's
   nearest vertices (or computed on the scan by heat diffusion, :mod:`hcap.body.skinning`), the scan
   un-posed by inverse LBS into the fitted rest pose, with the fitted rest joints: so ``q = 0`` means the
   default's rest pose and ``body(q_fit)`` gives back the scan.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp
import torch
import trimesh
from scipy.spatial import cKDTree
from torch import nn

from hcap.body.lbs import axis_angle_to_matrix, forward_kinematics, linear_blend_skinning, skinning_transforms, split_pose
from hcap.body.model import SkinnedBody
from hcap.body.skinning import heat_weights, read_mesh
from hcap.errors import InputError
from hcap.io.atomic import save_npz_atomic
from hcap.optim.lm import Damping, Linearization, clamped_diagonal_solve_step, lm_iteration

log = logging.getLogger(__name__)


@dataclass
class RigConfig:
    """``hcap body rig`` settings (configs/body_scan.toml, table [rig]); defaults and their reasons."""

    # Points of the scan and of the model used per iteration: a few thousand pin a body to ~mm.
    scan_points: int = 4000
    # LM iterations: the fit converges in ~15 from the height-ratio start.  Each start heading gets
    # heading_iterations first, the best one goes on (facing the camera is the rule, the back the slip).
    iterations: int = 15
    heading_iterations: int = 6
    headings_deg: tuple[float, ...] = (0.0, 180.0)
    # Correspondences farther than this are outliers (a scan's stray parts, the model's unseen soles).
    max_distance_m: float = 0.10
    # Huber scale of the data residuals: ~ the scan's noise.
    huber_m: float = 0.01
    # Pull of each joint angle towards the rest pose (per radian, against metres of surface): weak,
    # it only settles directions the surface does not see (a finger's twist).
    pose_weight: float = 0.02
    # Shape prior per log-scale: a 10% change costs as much as 1 mm of misfit at every point.
    shape_weight: float = 0.01
    # Joint limits: a residual per radian beyond the limit.
    limit_weight: float = 1.0
    # Skin weights: "transfer" from the fitted default (same look as the default's), or "heat"
    # diffusion on the scan itself (hcap.body.skinning), slower.
    weights: str = "transfer"
    # Transfer from this many nearest model vertices (inverse-distance), then this many smoothing passes.
    transfer_neighbours: int = 4
    smooth_iterations: int = 3
    # Plausibility (warned about with the numbers; outside the refuse range the rig is refused):
    # adult heights 1.2-2.1 m; a bone 25 % shorter or longer than the template's is not a person's
    # proportion (CMU subjects' bone ratios stay within ~15 %).
    height_range_m: tuple[float, float] = (1.2, 2.1)
    refuse_height_range_m: tuple[float, float] = (0.9, 2.4)
    length_scale_range: tuple[float, float] = (0.75, 1.33)
    # A bone was seen when this share of its skin (the fitted template's vertices it mostly drives)
    # lies within seen_distance_m of the scan.
    seen_share: float = 0.3
    seen_distance_m: float = 0.03

    def __post_init__(self):
        if self.weights not in ("transfer", "heat"):
            raise ValueError(f"weights must be 'transfer' or 'heat', got {self.weights!r}")
        if self.iterations < 1 or self.scan_points < 100:
            raise ValueError("iterations must be >= 1 and scan_points >= 100")


# -- shape -------------------------------------------------------------------------------------
def mirror_groups(joint_names: list[str]) -> np.ndarray:
    """(J,) group index per joint: a left joint shares its right twin's group.

    Example:
        >>> mirror_groups(["Hips", "LeftUpLeg", "RightUpLeg", "LThumb", "RThumb"]).tolist()
        [0, 1, 1, 2, 2]
    """
    def key(n: str) -> str:
        for a, b in (("Left", "Right"), ("L", "R")):
            if n.startswith(b) and (n[len(b):] and (b != "R" or n[1:2].isupper())):
                return a + n[len(b):]
        return n

    keys = [key(n) for n in joint_names]
    uniq: dict[str, int] = {}
    return np.array([uniq.setdefault(k, len(uniq)) for k in keys], dtype=np.int64)


def bone_directions(rest_joints: torch.Tensor, parents: torch.Tensor) -> torch.Tensor:
    """(J, 3) unit direction of each joint's bone: towards the mean of its children, else along the
    incoming bone; straight up where both are degenerate (the hips' zero-length helpers)."""
    J = rest_joints.shape[0]
    par = parents.tolist()
    dirs = torch.zeros(J, 3, dtype=rest_joints.dtype)
    for j in range(J):
        kids = [c for c in range(J) if par[c] == j]
        d = torch.zeros(3, dtype=rest_joints.dtype)
        if kids:
            d = rest_joints[kids].mean(0) - rest_joints[j]
        if d.norm() < 1e-3 and par[j] >= 0:
            d = rest_joints[j] - rest_joints[par[j]]
        if d.norm() < 1e-3:
            d = torch.tensor([0.0, 1.0, 0.0], dtype=rest_joints.dtype)
        dirs[j] = d / d.norm()
    return dirs


def shape_body(rest_vertices: torch.Tensor, rest_joints: torch.Tensor, parents: torch.Tensor,
               skin_weights: torch.Tensor, length: torch.Tensor, girth: torch.Tensor,
               directions: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Rest vertices (V, 3) and joints (J, 3) of the body with bones scaled (see the module doc).

    Args:
        length, girth: (J,) scale of each bone along and across it (1 = unchanged).
        directions: (J, 3) bone directions (:func:`bone_directions` if omitted).

    Example:
        >>> rest_j = torch.tensor([[0.0, 0.0, 0.0], [0.0, 1.0, 0.0]]); par = torch.tensor([-1, 0])
        >>> v = torch.tensor([[0.1, 0.5, 0.0]]); w = torch.tensor([[1.0, 0.0]])
        >>> V, J = shape_body(v, rest_j, par, w, torch.tensor([2.0, 1.0]), torch.tensor([3.0, 1.0]))
        >>> V.tolist(), J[1].tolist()
        ([[0.30000001192092896, 1.0, 0.0]], [0.0, 2.0, 0.0])
    """
    Jn = rest_joints.shape[0]
    d = bone_directions(rest_joints, parents) if directions is None else directions
    eye = torch.eye(3, dtype=rest_joints.dtype)
    S = girth[:, None, None] * eye + (length - girth)[:, None, None] * d[:, :, None] * d[:, None, :]  # (J, 3, 3)
    par = parents.tolist()
    new = [rest_joints[0]]
    for j in range(1, Jn):
        p = par[j]
        new.append(new[p] + S[p] @ (rest_joints[j] - rest_joints[p]))
    Jnew = torch.stack(new)
    # v' = sum_j w_vj (J'_j + S_j (v - J_j)) = sum_j w_vj (S_j v + (J'_j - S_j J_j)).
    off = Jnew - (S @ rest_joints[:, :, None]).squeeze(-1)  # (J, 3)
    Sv = torch.einsum("vj,jab->vab", skin_weights, S)  # (V, 3, 3)
    V = (Sv @ rest_vertices[:, :, None]).squeeze(-1) + skin_weights @ off
    return V, Jnew


# -- the energy ------------------------------------------------------------------------------
class ScanFitEnergy(nn.Module):
    """Residuals of the default body (shape + pose) against a scan; an ``nn.Module`` with the body's
    arrays and the current correspondences as buffers.

    The variable ``theta`` is ``[q (3 + 3J), log length (G), log girth (G)]`` with G mirror groups.
    Residual blocks: model -> scan point-to-plane (scan normals), scan -> model point-to-plane (model
    normals), pose pull, joint limits, shape prior.
    """

    def __init__(self, body, config: RigConfig):
        super().__init__()
        self.cfg = config
        self.register_buffer("rest_vertices", body.rest_vertices.double())
        self.register_buffer("rest_joints", body.rest_joints.double())
        self.register_buffer("parents", body.parents)
        self.register_buffer("skin_weights", body.skin_weights.double())
        self.register_buffer("limits_lo", body.limits_lo.double().reshape(-1))
        self.register_buffer("limits_hi", body.limits_hi.double().reshape(-1))
        self.register_buffer("groups", torch.from_numpy(mirror_groups(body.joint_names)))
        self.register_buffer("directions", bone_directions(self.rest_joints, self.parents))
        self.num_joints = body.num_joints
        self.num_groups = int(self.groups.max()) + 1
        # Correspondences (set by :meth:`associate`).
        self.m2s_index = torch.zeros(0, dtype=torch.long)
        self.m2s_target = torch.zeros(0, 3, dtype=torch.float64)
        self.m2s_normal = torch.zeros(0, 3, dtype=torch.float64)
        self.m2s_w = torch.zeros(0, dtype=torch.float64)
        self.s2m_point = torch.zeros(0, 3, dtype=torch.float64)
        self.s2m_bary_faces = torch.zeros(0, 3, dtype=torch.long)
        self.s2m_bary = torch.zeros(0, 3, dtype=torch.float64)
        self.s2m_normal = torch.zeros(0, 3, dtype=torch.float64)
        self.s2m_w = torch.zeros(0, dtype=torch.float64)

    @property
    def dim(self) -> int:
        return 3 + 3 * self.num_joints + 2 * self.num_groups

    def split(self, theta: torch.Tensor):
        nq = 3 + 3 * self.num_joints
        q = theta[:nq]
        ll = theta[nq:nq + self.num_groups][self.groups]
        lg = theta[nq + self.num_groups:][self.groups]
        return q, ll.exp(), lg.exp()

    def posed(self, theta: torch.Tensor):
        """Posed vertices (V, 3), posed joints (J, 3), shaped rest joints (J, 3) and transforms (J, 4, 4)."""
        q, length, girth = self.split(theta)
        Vr, Jr = shape_body(self.rest_vertices, self.rest_joints, self.parents, self.skin_weights, length, girth,
                            self.directions)
        t, aa = split_pose(q[None], self.num_joints)
        G = forward_kinematics(axis_angle_to_matrix(aa), Jr, self.parents, t)
        V = linear_blend_skinning(Vr, self.skin_weights, G, Jr)[0]
        return V, G[0, :, :3, 3], Jr, G[0]

    def residuals(self, theta: torch.Tensor) -> torch.Tensor:
        V, _, _, _ = self.posed(theta)
        cfg = self.cfg
        r_m2s = self.m2s_w.sqrt() * ((V[self.m2s_index] - self.m2s_target) * self.m2s_normal).sum(-1)
        P = (V[self.s2m_bary_faces] * self.s2m_bary[..., None]).sum(1)
        r_s2m = self.s2m_w.sqrt() * ((P - self.s2m_point) * self.s2m_normal).sum(-1)
        q, _, _ = self.split(theta)
        nq = 3 + 3 * self.num_joints
        angles = q[6:]  # joint rotations apart from the root's
        n_data = max(len(r_m2s) + len(r_s2m), 1)
        # Prior weights scale with the data's size so they mean the same at any point count.
        s = math.sqrt(n_data)
        r_pose = cfg.pose_weight * s * angles
        lo, hi = self.limits_lo, self.limits_hi
        r_lim = cfg.limit_weight * s * (torch.relu(lo - q[3:]) + torch.relu(q[3:] - hi))
        r_shape = cfg.shape_weight * s * theta[nq:]
        return torch.cat([r_m2s, r_s2m, r_pose, r_lim, r_shape])

    def associate(self, theta: torch.Tensor, scan_points: np.ndarray, scan_normals: np.ndarray, scan_tree,
                  faces: np.ndarray, scan_subsample: np.ndarray) -> float:
        """Find closest points both ways for the current fit; returns the mean data distance (m)."""
        cfg = self.cfg
        with torch.no_grad():
            V = self.posed(theta)[0].numpy()
        # model -> scan: each model vertex to its nearest scan point, along the scan's normal.
        d, i = scan_tree.query(V)
        ok = d < cfg.max_distance_m
        self.m2s_index = torch.from_numpy(np.nonzero(ok)[0])
        self.m2s_target = torch.from_numpy(scan_points[i[ok]])
        self.m2s_normal = torch.from_numpy(scan_normals[i[ok]])
        res = ((V[ok] - scan_points[i[ok]]) * scan_normals[i[ok]]).sum(-1)
        self.m2s_w = torch.from_numpy(_huber_weights(res, cfg.huber_m))
        # scan -> model: the scan subsample to the nearest point of the model's surface.
        res2 = _s2m_associate(self, scan_subsample, V, faces)
        return float(0.5 * (np.abs(res).mean() + np.abs(res2).mean())) if ok.any() and len(res2) else float("inf")


def _huber_weights(r: np.ndarray, k: float) -> np.ndarray:
    a = np.abs(r)
    return np.where(a <= k, 1.0, k / np.maximum(a, 1e-12))


def _barycentric(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Barycentric coordinates (N, 3) of points projected onto triangles (N, 3, 3), clipped into the triangle."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    v0, v1, v2 = b - a, c - a, p - a
    d00 = (v0 * v0).sum(1); d01 = (v0 * v1).sum(1); d11 = (v1 * v1).sum(1)
    d20 = (v2 * v0).sum(1); d21 = (v2 * v1).sum(1)
    den = np.maximum(d00 * d11 - d01 * d01, 1e-18)
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    bc = np.stack([1 - v - w, v, w], 1).clip(0, None)
    return bc / np.maximum(bc.sum(1, keepdims=True), 1e-12)


def linearize(energy: ScanFitEnergy, theta: torch.Tensor) -> Linearization:
    """The normal equations of the energy's residuals at ``theta`` (their Jacobian by ``torch.func.jacfwd``)."""
    r = energy.residuals(theta)
    J = torch.func.jacfwd(energy.residuals)(theta)
    return Linearization(J.T @ J, J.T @ r, float(r.pow(2).sum()))


def _third_down(lam: float) -> float:
    return max(lam / 3, 1e-6)


def _fourfold_up(lam: float) -> float:
    return min(lam * 4, 1e4)


# One step a linearisation (the correspondences are found again before the next): a third down (to
# 1e-6) after a step that lowers the cost, fourfold up (to 1e4) after one that does not.
SCAN_DAMPING = Damping(after_accept=_third_down, after_reject=_fourfold_up, tries=1)


def _add(theta: torch.Tensor, step: torch.Tensor) -> torch.Tensor:
    return theta + step


class RigFit(NamedTuple):
    theta: torch.Tensor  # the fitted variables
    q: np.ndarray  # (3 + 3J,) fitted pose (the scan's frame)
    length: np.ndarray  # (J,) bone length scales
    girth: np.ndarray  # (J,) bone girth scales
    rest_joints: np.ndarray  # (J, 3) shaped rest joints
    joints: np.ndarray  # (J, 3) posed joints in the scan's frame
    vertices: np.ndarray  # (V, 3) the fitted default's posed vertices
    mean_distance_m: float  # mean point-to-plane distance at the end
    heading_deg: float = 0.0  # the start heading that won (0: facing +Z, 180: the back)
    heading_margin_mm: float = float("nan")  # the other headings' best distance minus the winner's, mm


def fit_body_to_scan(scan_vertices: np.ndarray, scan_normals: np.ndarray, body=None, config: RigConfig | None = None,
                     seed: int = 0, source: str | os.PathLike = "<scan>") -> RigFit:
    """Fit the default body's shape and pose to a scan's points (see the module doc).

    Args:
        scan_vertices, scan_normals: (N, 3) points and outward unit normals of the scan, body frame.
        body: the template (:class:`hcap.body.SkinnedBody`, default ``"default"``).

    Raises:
        InputError: a scan too small or not body-shaped to fit.
    """
    cfg = config or RigConfig()
    body = SkinnedBody.load("default") if body is None else body
    P = np.asarray(scan_vertices, dtype=np.float64)
    N = np.asarray(scan_normals, dtype=np.float64)
    rng = np.random.default_rng(seed)
    # The scan -> model term uses the model's normals: only the points are subsampled.
    P_s = P[rng.choice(len(P), cfg.scan_points, replace=False)] if len(P) > cfg.scan_points else P
    tree = cKDTree(P)
    energy = ScanFitEnergy(body, cfg)
    faces = body.faces.numpy()
    height_scan = float(P[:, 1].max() - max(P[:, 1].min(), 0.0))
    height_model = float(body.rest_vertices[:, 1].max() - body.rest_vertices[:, 1].min())
    ratio = height_scan / height_model
    if not 0.3 < ratio < 2.0:
        raise InputError(source, f"the scan is {height_scan:.2f} m tall against the default body's {height_model:.2f} m: "
                                   "not a standing person in the body frame (Y up, floor at y=0)")
    nq = 3 + 3 * energy.num_joints

    def cost(theta: torch.Tensor) -> float:
        return float(energy.residuals(theta).pow(2).sum())

    def run(theta: torch.Tensor, iterations: int) -> tuple[torch.Tensor, float]:
        lam = 1e-3
        for it in range(iterations):
            energy.associate(theta, P, N, tree, faces, P_s)
            lin = linearize(energy, theta)
            step = lm_iteration(lin, theta, lam, cost, _add, clamped_diagonal_solve_step, SCAN_DAMPING,
                                stop_when_converged=False)
            theta, lam, c0, c1 = step.x, step.damping, lin.cost, step.tried_cost
            if abs(c0 - c1) < 1e-7 * max(c0, 1e-12) and it > 5:
                break
        return theta, energy.associate(theta, P, N, tree, faces, P_s)

    best = None
    tried = []
    for heading in cfg.headings_deg:
        theta = torch.zeros(energy.dim, dtype=torch.float64)
        theta[nq:] = math.log(ratio)
        theta[4] = math.radians(heading)
        with torch.no_grad():
            V0 = energy.posed(theta)[0].numpy()
        theta[0] = P[:, 0].mean() - V0[:, 0].mean()
        theta[1] = P[:, 1].min() - V0[:, 1].min()
        theta[2] = P[:, 2].mean() - V0[:, 2].mean()
        n_it = cfg.heading_iterations if len(cfg.headings_deg) > 1 else cfg.iterations
        theta, dist = run(theta, min(n_it, cfg.iterations))
        log.info("rig: heading %.0f deg -> mean distance %.1f mm", heading, dist * 1000)
        tried.append((dist, heading))
        if best is None or dist < best[1]:
            best = (theta.clone(), dist)
    if len(cfg.headings_deg) > 1 and cfg.iterations > cfg.heading_iterations:
        best = run(best[0], cfg.iterations - cfg.heading_iterations)
    theta, dist = best
    with torch.no_grad():
        V, Jp, Jr, _ = energy.posed(theta)
        q, length, girth = energy.split(theta)
    tried.sort()
    margin = (tried[1][0] - tried[0][0]) * 1000 if len(tried) > 1 else float("nan")
    return RigFit(theta, q.numpy(), length.numpy(), girth.numpy(), Jr.numpy(), Jp.numpy(), V.numpy(), dist,
                  float(tried[0][1]), float(margin))


def _s2m_associate(energy: ScanFitEnergy, P_s: np.ndarray, V: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Scan subsample -> closest point on the model surface (the nearest of the projections onto the
    4 faces with the nearest centroids); sets the scan -> model block and returns its residuals."""
    cfg = energy.cfg
    tri = V[faces]
    cent = tri.mean(1)
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-12)
    _, fi = cKDTree(cent).query(P_s, k=4)
    best_f = np.zeros(len(P_s), dtype=np.int64)
    best_b = np.zeros((len(P_s), 3))
    best_d = np.full(len(P_s), np.inf)
    for c in range(fi.shape[1]):
        f = fi[:, c]
        b = _barycentric(P_s, tri[f])
        q = (tri[f] * b[..., None]).sum(1)
        dd = np.linalg.norm(q - P_s, axis=1)
        take = dd < best_d
        best_f[take], best_b[take], best_d[take] = f[take], b[take], dd[take]
    ok = best_d < cfg.max_distance_m
    energy.s2m_point = torch.from_numpy(P_s[ok])
    energy.s2m_bary_faces = torch.from_numpy(faces[best_f[ok]].astype(np.int64))
    energy.s2m_bary = torch.from_numpy(best_b[ok])
    energy.s2m_normal = torch.from_numpy(fn[best_f[ok]])
    q = (tri[best_f[ok]] * best_b[ok][..., None]).sum(1)
    res = ((q - P_s[ok]) * fn[best_f[ok]]).sum(-1)
    energy.s2m_w = torch.from_numpy(_huber_weights(res, cfg.huber_m))
    return res


# -- skin weights and the rigged scan ----------------------------------------------------------
def transfer_weights(scan_vertices: np.ndarray, scan_faces: np.ndarray, model_vertices: np.ndarray,
                     model_weights: np.ndarray, neighbours: int = 4, smooth_iterations: int = 3) -> np.ndarray:
    """Skin weights (N, J) for scan vertices from the fitted model's nearest vertices (inverse-distance
    weighted), smoothed over the scan's edges; rows sum to 1.

    Example:
        >>> mv = np.array([[0.0, 0, 0], [1.0, 0, 0]]); mw = np.array([[1.0, 0.0], [0.0, 1.0]])
        >>> transfer_weights(np.array([[0.1, 0, 0]]), np.zeros((0, 3), int), mv, mw, 1, 0).tolist()
        [[1.0, 0.0]]
    """
    k = min(neighbours, len(model_vertices))
    d, i = cKDTree(model_vertices).query(scan_vertices, k=k)
    d, i = d.reshape(len(scan_vertices), k), i.reshape(len(scan_vertices), k)
    w = 1.0 / np.maximum(d, 1e-4) ** 2
    W = (model_weights[i] * w[..., None]).sum(1) / w.sum(1, keepdims=True)
    if smooth_iterations and len(scan_faces):
        f = np.asarray(scan_faces)
        n = len(scan_vertices)
        rows = np.concatenate([f[:, 0], f[:, 1], f[:, 2], f[:, 1], f[:, 2], f[:, 0]])
        cols = np.concatenate([f[:, 1], f[:, 2], f[:, 0], f[:, 0], f[:, 1], f[:, 2]])
        A = sp.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n)).tocsr()
        A.data[:] = 1.0
        deg = np.asarray(A.sum(1)).ravel()
        for _ in range(smooth_iterations):
            W = 0.5 * W + 0.5 * (A @ W) / np.maximum(deg, 1)[:, None]
    W = np.clip(W, 0, None)
    return (W / np.maximum(W.sum(1, keepdims=True), 1e-12)).astype(np.float32)


def unpose_vertices(posed: np.ndarray, weights: np.ndarray, transforms: np.ndarray, rest_joints: np.ndarray) -> np.ndarray:
    """Inverse LBS: rest positions (N, 3) of posed vertices under weights (N, J) and global transforms (J, 4, 4)."""
    A = skinning_transforms(torch.from_numpy(transforms)[None].double(), torch.from_numpy(rest_joints).double())[0]
    M = torch.einsum("vj,jrc->vrc", torch.from_numpy(weights).double(), A)  # (N, 4, 4)
    Minv = torch.linalg.inv(M[:, :3, :3])
    rest = (Minv @ (torch.from_numpy(posed).double() - M[:, :3, 3])[..., None]).squeeze(-1)
    return rest.numpy()


class RiggedScan(NamedTuple):
    body: object  # hcap.body.SkinnedBody of the scan
    fit: RigFit
    report: dict


def rig_scan(mesh_vertices: np.ndarray, mesh_faces: np.ndarray, body=None, config: RigConfig | None = None,
             source: str | os.PathLike = "<scan>") -> RiggedScan:
    """Fit the template to a scan mesh and build the scan's :class:`hcap.body.SkinnedBody` (module doc, step 3)."""
    cfg = config or RigConfig()
    body = SkinnedBody.load("default") if body is None else body
    mesh = trimesh.Trimesh(np.asarray(mesh_vertices, np.float64), np.asarray(mesh_faces), process=False)
    if len(mesh.faces) < 100:
        raise InputError(source, f"the scan has {len(mesh.faces)} faces; too few to fit a body to")
    fit = fit_body_to_scan(mesh.vertices, mesh.vertex_normals, body, cfg, source=source)
    if cfg.weights == "heat":
        # Heat diffusion needs the bones in the scan's pose: the fitted posed joints.
        W = heat_weights(mesh.vertices, mesh.faces, fit.joints, body.parents.numpy()).astype(np.float32)
    else:
        W = transfer_weights(mesh.vertices, mesh.faces, fit.vertices, body.skin_weights.numpy(),
                             cfg.transfer_neighbours, cfg.smooth_iterations)
    q = torch.from_numpy(fit.q)[None]
    t, aa = split_pose(q, body.num_joints)
    G = forward_kinematics(axis_angle_to_matrix(aa), torch.from_numpy(fit.rest_joints), body.parents, t)[0].numpy()
    rest_v = unpose_vertices(np.asarray(mesh.vertices), W, G, fit.rest_joints)
    # Stand the rest pose on the floor as the default does (its soles at y = 0).
    dy = float(body.rest_vertices[:, 1].min()) - float(rest_v[:, 1].min())
    rest_v[:, 1] += dy
    rest_j = fit.rest_joints.copy()
    rest_j[:, 1] += dy
    scanned = SkinnedBody(rest_v.astype(np.float32), np.asarray(mesh.faces, np.int32), body.parents.numpy(),
                          np.array(body.joint_names), rest_j.astype(np.float32), W, body.limits_lo.numpy(),
                          body.limits_hi.numpy(), source="<rigged scan>")
    q_body = fit.q.copy()
    q_body[1] -= dy  # the same posed scan from the shifted rest pose
    report = {"vertices": int(len(rest_v)), "mean_distance_mm": round(fit.mean_distance_m * 1000, 2),
              "height_m": round(float(rest_v[:, 1].max() - rest_v[:, 1].min()), 3),
              "length_scale": {n: round(float(x), 3) for n, x in zip(body.joint_names, fit.length)},
              "girth_scale": {n: round(float(x), 3) for n, x in zip(body.joint_names, fit.girth)},
              "heading_deg": fit.heading_deg, "heading_margin_mm": round(fit.heading_margin_mm, 2)}
    report.update(rig_plausibility(mesh.vertices, fit, body, cfg, source))
    return RiggedScan(scanned, fit._replace(q=q_body), report)


def rig_plausibility(scan_vertices: np.ndarray, fit: RigFit, body, config: RigConfig | None = None,
                     source: str | os.PathLike = "<scan>") -> dict:
    """Which bones the scan saw, and whether the fitted height and bone scales are a person's.

    Returns ``{"not_seen": [...], "legs_seen": bool, "warnings": [...]}``; a warning names the
    numbers (and is logged).  A height outside ``refuse_height_range_m`` is an
    :class:`~hcap.errors.InputError`: no person's proportions.  Bones not seen keep the scales
    the fit gave them from the rest of the body; they are left out of the scale checks.
    """
    cfg = config or RigConfig()
    names = list(body.joint_names)
    d, _ = cKDTree(np.asarray(scan_vertices, dtype=np.float64)).query(fit.vertices, k=1)
    owner = body.skin_weights.numpy().argmax(axis=1)
    near = d < cfg.seen_distance_m
    not_seen = [n for j, n in enumerate(names) if (owner == j).any() and near[owner == j].mean() < cfg.seen_share]
    legs = [n for n in names if any(k in n for k in ("UpLeg", "Leg", "Foot", "Toe"))]
    # A thigh or shin the fit shrank below any person's proportions, to lie against the scan, was not
    # seen either: the scan had no leg of a leg's length there (an upper body cut at the hips).
    slo, shi = cfg.length_scale_range
    shrunk = [n for n in legs if "Leg" in n and float(fit.length[names.index(n)]) < slo]   # thighs, shins
    not_seen += [n for n in shrunk if n not in not_seen]
    legs_seen = not any(n in not_seen for n in legs)
    warnings = []
    if not legs_seen:
        warnings.append("the legs were not seen (" + ", ".join(n for n in legs if n in not_seen) + "): their length "
                        "and the height are not measured"
                        + ("; the fit shrank " + ", ".join(f"{n} to x{float(fit.length[names.index(n)]):.2f}"
                                                            for n in shrunk) + " against the scan" if shrunk else ""))
    height = float(np.ptp(fit.vertices[:, 1]))
    lo, hi = cfg.height_range_m
    rlo, rhi = cfg.refuse_height_range_m
    if not rlo <= height <= rhi and legs_seen:
        raise InputError(source, f"the fitted body is {height:.2f} m tall: outside any person's {rlo}-{rhi} m")
    if not lo <= height <= hi:
        warnings.append(f"height {height:.2f} m is outside the adult range {lo}-{hi} m"
                        + ("" if legs_seen else " (the legs were not seen: the height is a guess)"))
    odd = [(n, float(x)) for n, x in zip(names, fit.length) if n not in not_seen and not slo <= x <= shi
           and (owner == names.index(n)).any()]
    if odd:
        warnings.append(f"bone length scales outside x{slo}-x{shi} of the template: "
                        + ", ".join(f"{n} x{x:.2f}" for n, x in odd))
    if np.isfinite(fit.heading_margin_mm) and fit.heading_margin_mm < 1.0:
        warnings.append(f"front and back fit almost equally ({fit.heading_margin_mm:.2f} mm apart): the facing "
                        f"({fit.heading_deg:.0f} deg) is uncertain")
    for w in warnings:
        log.warning("%s: %s", source, w)
    return {"not_seen": not_seen, "legs_seen": bool(legs_seen), "warnings": warnings}


def save_rigged(path: str | os.PathLike, rigged: RiggedScan) -> None:
    """Write the body file (atomically) with the fit beside the body arrays: ``scan_pose`` (the pose
    that gives back the scan), ``scan_joints`` (J, 3, the scan's frame), ``length_scale``, ``girth_scale``."""
    arrays = rigged.body.to_arrays()
    save_npz_atomic(path, **arrays, scan_pose=rigged.fit.q.astype(np.float32),
                    scan_joints=rigged.fit.joints.astype(np.float32),
                    length_scale=rigged.fit.length.astype(np.float32), girth_scale=rigged.fit.girth.astype(np.float32))


def read_scan_mesh(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and faces of a scan mesh file (PLY/OBJ/STL/...), with clear errors
    (:func:`hcap.body.skinning.read_mesh`, the one mesh reader)."""
    return read_mesh(path)


def reshaped_body(body, length: dict[str, float] | None = None, girth: dict[str, float] | None = None):
    """A copy of ``body`` with named bones scaled (:func:`shape_body`), standing on the floor again
    (its lowest vertex at the template's): a known shape change for ground truth.

    Example:
        >>> from hcap.body import SkinnedBody
        >>> tall = reshaped_body(SkinnedBody.load("default"), length={"LeftLeg": 1.1, "RightLeg": 1.1})
        >>> round(float(tall.rest_vertices[:, 1].max() - SkinnedBody.load("default").rest_vertices[:, 1].max()), 2)
        0.04
    """
    J = body.num_joints
    ln = torch.ones(J, dtype=torch.float64)
    gi = torch.ones(J, dtype=torch.float64)
    for table, vec in ((length or {}, ln), (girth or {}, gi)):
        for name, s in table.items():
            vec[body.joint_index(name)] = float(s)
    V, Jr = shape_body(body.rest_vertices.double(), body.rest_joints.double(), body.parents, body.skin_weights.double(), ln, gi)
    dy = float(body.rest_vertices[:, 1].min()) - float(V[:, 1].min())
    V[:, 1] += dy
    Jr[:, 1] += dy
    a = body.to_arrays()
    return SkinnedBody(V.float().numpy(), a["faces"], a["parents"], a["joint_names"], Jr.float().numpy(),
                       a["skin_weights"], a["limits_lo"], a["limits_hi"], source="<reshaped>")
