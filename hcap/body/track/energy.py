"""The energy of one frame: correspondences at a pose (both halves of E_icp, by KD-trees, with
visibility by a coarse z-buffer), the stacked weighted residuals of all terms of
:mod:`hcap.body.energies` at fixed correspondences, and their Gauss–Newton normal equations folded
per model vertex (:class:`FrameEnergy`, the base of :class:`~hcap.body.track.frame_fit.BodyTracker`)."""

from __future__ import annotations

import json
import math
import zlib
from dataclasses import replace

import cv2
import numpy as np
import torch
from scipy.spatial import cKDTree

from hcap.body.depth import PersonSegment
from hcap.body.depth.components import _median
from hcap.body.energies import JointLimitEnergy, PointToPlaneEnergy, PosePriorEnergy, SilhouetteEnergy, SmoothnessEnergy
from hcap.body.track.config import FrameData, TrackConfig
from hcap.body.track.skinning import SkinningJacobian, sparse_design
from hcap.camera import Camera


def vertex_normals(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Area-weighted unit vertex normals (V, 3) of a mesh (V, 3) with faces (F, 3).

    Example:
        >>> v = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]); f = torch.tensor([[0, 1, 2]])
        >>> vertex_normals(v, f)[0].tolist()
        [0.0, 0.0, 1.0]
    """
    tri = vertices[faces]
    fn = torch.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], dim=-1)
    vn = torch.zeros_like(vertices).index_add_(0, faces.reshape(-1), fn.repeat_interleave(3, 0))
    return vn / vn.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def visible_vertices(points: np.ndarray, normals: np.ndarray, camera: Camera, tolerance_m: float = 0.05,
                     cell_m: float = 0.04, occluders: np.ndarray | None = None,
                     point_rows: np.ndarray | None = None) -> np.ndarray:
    """Bool (N,) of camera-space points (N, 3) with normals (N, 3) that the camera sees.

    A point is seen when it faces the camera and no occluder (default: the points themselves; give
    all of a mesh's vertices to test a subset) splats more than ``tolerance_m`` nearer into its
    z-buffer cell; cells are ``cell_m`` wide at the median depth, wider than the mesh's vertex
    spacing so a surface fills them without gaps and hides what is behind it.  ``point_rows`` (N,)
    says the points are those rows of ``occluders`` (their cells are then looked up, not recomputed).

    Example:
        >>> cam = Camera.from_focal(100.0, (64, 48))
        >>> P = np.array([[0.0, 0, 2.0], [0.0, 0, 2.5], [0.5, 0, 2.5]]); N = np.tile([0.0, 0, -1], (3, 1))
        >>> visible_vertices(P, N, cam).tolist()
        [True, False, True]
    """
    P = np.asarray(points, dtype=np.float64)
    O = P if occluders is None else np.asarray(occluders, dtype=np.float64)
    facing = np.einsum("ij,ij->i", np.asarray(normals, np.float64), P) < 0
    ok_o = O[:, 2] > 1e-3
    all_ok = bool(ok_o.all())   # (the usual case: no mask to apply)
    zmed = _median(O[:, 2] if all_ok else O[ok_o, 2]) if ok_o.any() else 1.0
    cell_px = max(1.0, cell_m * camera.fx / zmed)
    gw, gh = int(camera.size[0] / cell_px) + 2, int(camera.size[1] / cell_px) + 2

    def cells(X):
        z = np.where(X[:, 2] > 1e-3, X[:, 2], 1.0)
        iu = np.clip(np.round((X[:, 0] / z * camera.fx + camera.cx) / cell_px).astype(np.int64), 0, gw - 1)
        iv = np.clip(np.round((X[:, 1] / z * camera.fy + camera.cy) / cell_px).astype(np.int64), 0, gh - 1)
        return iv * gw + iu

    zbuf = np.full(gw * gh, np.inf)
    cells_o = cells(O)
    if all_ok:
        np.minimum.at(zbuf, cells_o, O[:, 2])
    else:
        np.minimum.at(zbuf, cells_o[ok_o], O[ok_o, 2])
    cells_p = cells_o if occluders is None else (cells_o[point_rows] if point_rows is not None else cells(P))
    return (P[:, 2] > 1e-3) & facing & (P[:, 2] <= zbuf[cells_p] + tolerance_m)


def silhouette_target(mask: np.ndarray, depth_m: np.ndarray, hole_px: int) -> np.ndarray:
    """(H, W) bool: the person's ``mask`` grown by ``hole_px`` pixels (a square) into the pixels of
    ``depth_m`` without a reading (0): what E_silhouette pulls the model into.  A depth camera loses
    readings along the person's outline; those pixels may be the person, those with a reading
    behind them are not.

    Example:
        >>> m = np.zeros((1, 6), bool); m[0, 2:4] = True
        >>> d = np.array([[2.0, 0.0, 2.0, 2.0, 4.0, 0.0]], np.float32)
        >>> silhouette_target(m, d, 1).astype(int).tolist()
        [[0, 1, 1, 1, 0, 0]]
    """
    mask = np.asarray(mask, dtype=bool)
    if hole_px <= 0:
        return mask
    k = np.ones((2 * int(hole_px) + 1, 2 * int(hole_px) + 1), np.uint8)
    grown = cv2.dilate(mask.astype(np.uint8), k) > 0
    return mask | (grown & ~(np.asarray(depth_m) > 0))


def _set_generator_state(rng: np.random.Generator, state: str) -> None:
    """Set ``rng`` to ``state`` (JSON of a ``bit_generator.state``); ValueError when it is not one."""
    try:
        rng.bit_generator.state = json.loads(str(state))
    except (ValueError, TypeError, KeyError) as exc:
        raise ValueError(f"not a state of a {type(rng.bit_generator).__name__} generator: {exc}") from None


def in_sensor_view(points: np.ndarray, camera: Camera, depth_m: np.ndarray) -> np.ndarray:
    """(N,) bool: which camera-space ``points`` (N, 3) project inside the part of the image where the
    sensor gives readings at all (the bounding box of the rows and columns of ``depth_m`` with one;
    a Kinect leaves its last rows and columns blank).

    Example:
        >>> cam = Camera.from_focal(100.0, (64, 48))
        >>> d = np.zeros((48, 64), np.float32); d[:40] = 2.0          # the last 8 rows blank
        >>> in_sensor_view(np.array([[0.0, 0.0, 2.0], [0.0, 0.9, 2.0], [0.0, 0.0, -1.0]]), cam, d).tolist()
        [True, False, False]
    """
    rows = np.flatnonzero((depth_m > 0).any(axis=1))
    cols = np.flatnonzero((depth_m > 0).any(axis=0))
    p = np.asarray(points, dtype=np.float64)
    if not len(rows):
        return np.zeros(len(p), bool)
    z = p[:, 2]
    ok = z > 1e-6
    zs = np.where(ok, z, 1.0)
    u = camera.fx * p[:, 0] / zs + camera.cx
    v = camera.fy * p[:, 1] / zs + camera.cy
    return ok & (u >= cols[0] - 0.5) & (u <= cols[-1] + 0.5) & (v >= rows[0] - 0.5) & (v <= rows[-1] + 0.5)


class FrameEnergy:
    """The energy of a body's pose on one depth frame, and its normal equations (the half of
    :class:`~hcap.body.track.frame_fit.BodyTracker` that evaluates; the tracker iterates it).

    Args:
        body: the :class:`~hcap.body.model.SkinnedBody` to pose.
        camera: the depth camera.
        prior: optional :class:`~hcap.body.energies.PosePriorEnergy` (its weight is the config's).
        config: :class:`~hcap.body.track.config.TrackConfig`.
    """

    def __init__(self, body, camera: Camera, prior: PosePriorEnergy | None = None, config: TrackConfig | None = None):
        self.body = body
        self.camera = camera
        self.prior = prior
        self.config = config or TrackConfig()
        for name in ("data_tangent_weight", "refine_tangent_weight"):
            if not 0.0 <= float(getattr(self.config, name)) <= 1.0:
                raise ValueError(f"{name} must lie in [0, 1] (1: point-to-point, 0: point-to-plane), "
                                 f"got {getattr(self.config, name)}")
        if not (math.isfinite(float(self.config.choice_jump_weight)) and self.config.choice_jump_weight >= 0):
            raise ValueError(f"choice_jump_weight must be a finite number >= 0 (0: each frame's choice on its own), "
                             f"got {self.config.choice_jump_weight}")
        w = self.config.weights
        D = body.pose_dim
        self.icp = PointToPlaneEnergy(w.icp)
        self.smooth = SmoothnessEnergy(D, w.smooth)
        lo, hi = body.pose_limits()
        self.bound = JointLimitEnergy(lo, hi, w.bound)
        if prior is not None:
            prior.weight = w.prior
        # The vertex subset the energy is evaluated on, posed (and differentiated) by its
        # SkinningJacobian; the whole mesh's design matrix too (correspondences pose it once per
        # iteration: a GEMM is ~4x cheaper than the model's own forward, the same vertices).
        V, J = body.num_vertices, body.num_joints
        step = max(1, V // max(1, self.config.n_model_vertices))
        self._vidx = torch.arange(0, V, step)
        self._vidx_np = self._vidx.numpy()
        self._design_all = sparse_design(body.skin_weights, body.rest_vertices)
        self._skin_jac = SkinningJacobian(body, self._vidx)
        # The subset's vertex normals from the faces around its vertices only (the same sums as
        # vertex_normals of the whole mesh, a third of the scatter): which face each used corner is
        # on, and which subset vertex it adds to.
        slot = torch.full((V,), -1, dtype=torch.long)
        slot[self._vidx] = torch.arange(len(self._vidx))
        corner_slot = slot[body.faces]
        near = (corner_slot >= 0).any(1)
        # the faces' first, second and third corners (three contiguous gathers)
        self._normal_corners = tuple(body.faces[near][:, i].contiguous() for i in range(3))
        used = corner_slot[near] >= 0
        self._normal_corner_face = torch.nonzero(used)[:, 0]
        self._normal_corner_slot = corner_slot[near][used]
        self._const_jac: dict = {}
        self._rng = np.random.default_rng(self.config.seed)
        # Free entries of q: all but the rotations of the held joints.
        held = [body.joint_index(n) for n in self.config.held_joints if n in body.joint_names]
        free = np.ones(D, bool)
        for j in held:
            free[3 + 3 * j: 6 + 3 * j] = False
        self._free = torch.from_numpy(np.flatnonzero(free))
        self._free_joints = torch.tensor([j for j in range(J) if free[3 + 3 * j]])
        # Held joints sit at the prior's mean (the most likely angle), else at rest.
        self._held_value = torch.zeros(D)
        if prior is not None:
            self._held_value[prior.index] = prior.mean
        self._held = torch.from_numpy(np.flatnonzero(~free))

    def _subset_normals(self, vertices: torch.Tensor) -> torch.Tensor:
        """Unit normals (K, 3) of the vertex subset on the posed mesh (V, 3): ``vertex_normals(vertices,
        faces)[subset]``, from the faces around the subset only."""
        # index_select rather than fancy indexing throughout the fit's hot paths: the same gather,
        # 3-4x faster on these sizes.
        v0, v1, v2 = (vertices.index_select(0, corner) for corner in self._normal_corners)
        fn = torch.cross(v1 - v0, v2 - v0, dim=-1)
        vn = torch.zeros(len(self._vidx), 3, dtype=vertices.dtype).index_add_(
            0, self._normal_corner_slot, fn.index_select(0, self._normal_corner_face))
        return vn / vn.norm(dim=-1, keepdim=True).clamp_min(1e-12)

    def posed_subset(self, q: torch.Tensor, design: tuple | None = None) -> torch.Tensor:
        """Posed positions (K, 3) of the vertex subset (or of the vertices of ``design``, from
        :func:`sparse_design`) at pose ``q`` (D,) (exact linear blend skinning)."""
        return self._skin_jac.posed(q, design)

    def _residual_fn(self, d2m, m2d, sil_data, q_prev, q_prev2, with_prior: bool = True,
                     prior_weight: float | None = None):
        """The function q (D,) -> stacked weighted residuals (R,) with correspondences held fixed.

        ``d2m``/``m2d``: (subset index (N,), depth points (N, 3), normals (N, 3), robust weights (N,))
        for the data->model and model->data halves of E_icp; ``prior_weight`` replaces the config's.
        """
        sil, sil_idx, lin = sil_data
        w = self.config.weights
        if prior_weight is not None:
            w = replace(w, prior=prior_weight)
        sw = {k: math.sqrt(getattr(w, k)) for k in ("icp", "silhouette", "smooth", "bound", "prior")}

        def residuals(q: torch.Tensor) -> torch.Tensor:
            v = self.posed_subset(q)
            parts = []
            for pairs in (d2m, m2d):
                if pairs is not None and len(pairs[0]):
                    idx, p, n, c, tw = pairs
                    parts.append(sw["icp"] * self.icp.residuals(v.index_select(0, idx), p, n, c, tw))
            if sil is not None and len(sil_idx):
                parts.append(sw["silhouette"] * sil.residuals(v.index_select(0, sil_idx), *lin))
            if q_prev2 is not None and w.smooth > 0:
                parts.append(sw["smooth"] * self.smooth.residuals(q, q_prev, q_prev2))
            parts.append(sw["bound"] * self.bound.residuals(q))
            if with_prior and self.prior is not None and w.prior > 0:
                parts.append(sw["prior"] * self.prior.residuals(q))
            return torch.cat(parts)

        return residuals

    def _normal_equations(self, q, d2m, m2d, sil_data, q_prev, q_prev2, prior_weight: float | None = None):
        """Gauss–Newton normal equations over the free entries of q: ``H = JᵀJ`` (F, F), ``g = Jᵀr``
        (F,) and the energy ``rᵀr``, by the chain rule without forming J.

        Every point residual depends on one model vertex: its closed-form derivative ``D_i`` with
        respect to that vertex (``point_jacobian`` of its term) is folded into a 3x3 block per vertex,
        ``H_v = Σ_i D_iᵀD_i`` and ``g_v = Σ_i D_iᵀ r_i`` (a thousand depth points land on a few hundred
        vertices), and then ``H = Σ_v ∂v/∂qᵀ H_v ∂v/∂q`` with the skinning's Jacobian
        (:class:`SkinningJacobian`): two small GEMMs instead of a (rows x F) matrix.  The pose terms
        add their own (diagonal for smoothness and limits, a constant for the linear prior).
        ``jacobian = "autograd"`` builds J by torch.func instead (tested equal).
        """
        sil, sil_idx, lin = sil_data
        w = self.config.weights
        if prior_weight is not None:
            w = replace(w, prior=prior_weight)
        free = self._free
        with torch.no_grad():
            v = self.posed_subset(q.detach())
        K, F = v.shape[0], len(free)
        Hv = torch.zeros(K, 3, 3)
        gv = torch.zeros(K, 3)
        energy = torch.zeros(())

        def point_term(idx, r, dr_dv):
            """Add the residuals r of the vertices idx (N,) with per-point Jacobians dr_dv (N, k, 3), or
            (N,) scales s_i of point-to-point rows (D = s_i I: DᵀD = s_i² I, Dᵀr = s_i r_i)."""
            nonlocal energy
            if dr_dv.ndim == 1:
                Hv.diagonal(dim1=1, dim2=2).index_add_(0, idx, (dr_dv * dr_dv)[:, None].expand(-1, 3))
                gv.index_add_(0, idx, dr_dv[:, None] * r.reshape(-1, 3))
                energy = energy + r.square().sum()
                return
            rk = r.reshape(dr_dv.shape[0], dr_dv.shape[1])                # (N, k)
            if dr_dv.shape[1] == 1:
                # One row a point: DᵀD is an outer product and Dᵀr a scaling, single products each (the
                # same numbers as the batched matrix products, without their per-matrix cost).
                row = dr_dv[:, 0]
                Hv.index_add_(0, idx, row[:, :, None] * row[:, None, :])
                gv.index_add_(0, idx, row * rk)
            else:
                Hv.index_add_(0, idx, dr_dv.transpose(1, 2) @ dr_dv)
                gv.index_add_(0, idx, (dr_dv.transpose(1, 2) @ rk[..., None]).squeeze(-1))
            energy = energy + rk.square().sum()

        with torch.no_grad():
            for pairs in (d2m, m2d):
                if pairs is not None and len(pairs[0]):
                    idx, p, n, c, tw = pairs
                    P = v.index_select(0, idx)
                    sw = math.sqrt(w.icp)
                    # Point-to-point rows (the default data->model half) pass their scales, not s_i I.
                    if n is None or tw >= 1:
                        dr_dv = self.icp.point_scale(P, c)
                    else:
                        dr_dv = self.icp.point_jacobian(P, n, c, tw)
                    point_term(idx, sw * self.icp.residuals(P, p, n, c, tw), sw * dr_dv)
            if sil is not None and len(sil_idx):
                P = v.index_select(0, sil_idx)
                sw = math.sqrt(w.silhouette)
                point_term(sil_idx, sw * sil.residuals(P, *lin), sw * sil.point_jacobian(P, *lin))
            # Only vertices some residual depends on (about half: the silhouette rows of vertices inside
            # the silhouette are zero) need the skinning's Jacobian.
            used = torch.nonzero(Hv.reshape(K, 9).abs().sum(1) > 0).squeeze(1)
            dvu = self._skin_jac(q, self._free_joints, used)[1]            # (U, 3, F)
            H = dvu.reshape(-1, F).T @ (Hv.index_select(0, used) @ dvu).reshape(-1, F)
            g = dvu.reshape(-1, F).T @ gv.index_select(0, used).reshape(-1)
            # Each pose row depends on one entry of q: the Jacobians are diagonals (D,).
            q = q.detach()
            pose_rows, pose_jacs = [], []
            if q_prev2 is not None and w.smooth > 0:
                pose_rows.append(math.sqrt(w.smooth) * self.smooth.residuals(q, q_prev, q_prev2))
                pose_jacs.append((math.sqrt(w.smooth) * self.smooth.diagonal_jacobian()).index_select(0, free))
            pose_rows.append(math.sqrt(w.bound) * self.bound.residuals(q))
            pose_jacs.append((math.sqrt(w.bound) * self.bound.diagonal_jacobian(q)).index_select(0, free))
            for r, dj in zip(pose_rows, pose_jacs):                        # diagonal Jacobians (D,) -> free
                rf = r.index_select(0, free)
                H = H + torch.diag(dj * dj)
                g = g + dj * rf
                energy = energy + r.square().sum()
            if self.prior is not None and w.prior > 0:
                JtJ, g_p, e_p = self._prior_normal_terms(q, w.prior)
                H = H + JtJ
                g = g + g_p
                energy = energy + e_p
        return H, g, float(energy)

    def _prior_normal_terms(self, q: torch.Tensor, weight: float):
        """The prior's share of the normal equations at q with weight ``weight``: ``JᵀJ`` (F, F),
        ``Jᵀr`` (F,) and its energy (the prior is linear in q: its Jacobian, and JᵀJ, are constants,
        made once unweighted)."""
        if "prior" not in self._const_jac:
            Jp = self.prior.jacobian(q.shape[0])[:, self._free]
            self._const_jac["prior"] = (Jp, Jp.T @ Jp)
        Jp, JtJ = self._const_jac["prior"]
        with torch.no_grad():
            rp = self.prior.residuals(q.detach())
        return weight * JtJ, weight * (Jp.T @ rp), weight * rp.square().sum()

    @property
    def sampling_state(self) -> str:
        """The state (JSON) of the generator each frame's depth points are drawn from: a resumed run
        sets it back (:meth:`BodySequence.from_state`) and draws the points the uninterrupted run drew."""
        return json.dumps(self._rng.bit_generator.state)

    @sampling_state.setter
    def sampling_state(self, state: str) -> None:
        _set_generator_state(self._rng, state)

    def _sample_points(self, seg: PersonSegment, rng: np.random.Generator | None = None) -> np.ndarray:
        """The frame's ``n_points`` depth points for the data->model half, drawn with ``rng``; by
        default with a generator seeded by the config's seed and the points themselves: the same
        depth gives the same draw, so a still scene gives a still pose (a fresh draw each frame
        moved the joints of a repeated real frame by 8 mm a frame), and a resumed run draws what
        the uninterrupted one did."""
        n = len(seg.points)
        if n > self.config.n_points:
            if rng is None:
                pts = np.ascontiguousarray(seg.points)
                rng = np.random.default_rng([int(self.config.seed), zlib.crc32(pts.view(np.uint8))])
            return seg.points[np.sort(rng.choice(n, self.config.n_points, replace=False))]
        return seg.points

    def frame_data(self, seg: PersonSegment, rng: np.random.Generator | None = None,
                   like: "FrameData | None" = None) -> "FrameData":
        """What every iteration of a frame's fit reads: sampled points, a KD-tree of all points, the
        silhouette term.  The points are drawn with ``rng``, by default the tracker's own generator;
        ``like``: the same frame's data drawn otherwise, whose KD-tree and silhouette term (which do not
        depend on the draw) are reused."""
        cfg = self.config
        pts_np = self._sample_points(seg, rng).astype(np.float32)
        if like is not None and like.seg is seg:
            return like._replace(points_np=pts_np, points=torch.from_numpy(pts_np))
        all_pts = seg.points.astype(np.float32)
        sil = (SilhouetteEnergy(silhouette_target(seg.mask, seg.depth_m, self._silhouette_hole_px(seg)), self.camera.K,
                                cfg.weights.silhouette) if cfg.weights.silhouette > 0 else None)
        return FrameData(seg, pts_np, torch.from_numpy(pts_np), all_pts, cKDTree(all_pts), sil)

    def _silhouette_hole_px(self, seg: PersonSegment) -> int:
        """How far the silhouette term's mask grows into the pixels without a reading on ``seg``:
        ``silhouette_hole_px`` where a pixel spans at least ``silhouette_hole_min_pixel_m`` at the
        person's median depth, else 0 (see the config)."""
        cfg = self.config
        if cfg.silhouette_hole_px <= 0 or not len(seg.points):
            return 0
        pixel_m = float(np.median(seg.points[:, 2])) / float(self.camera.fx)
        return int(cfg.silhouette_hole_px) if pixel_m >= cfg.silhouette_hole_min_pixel_m else 0

    def _matches(self, q: torch.Tensor, frame: "FrameData", gate: float, tangent_weight: float | None = None):
        """Correspondences at pose ``q`` (D,): (d2m, m2d, silhouette vertex subset, its linearisation);
        the data->model pairs carry ``tangent_weight`` (default: the config's ``data_tangent_weight``)."""
        cfg = self.config
        seg = frame.seg
        vidx = self._vidx
        pts_np, pts, all_pts, data_tree, sil = frame.points_np, frame.points, frame.all_points, frame.tree, frame.silhouette
        with torch.no_grad():
            verts = self.posed_subset(q.detach(), self._design_all)
            vn = self._subset_normals(verts)
            vs = verts.index_select(0, vidx)
        vs_np, vn_np = vs.numpy(), vn.numpy()
        vis = visible_vertices(vs_np, vn_np, self.camera, cfg.visibility_m, occluders=verts.numpy(),
                               point_rows=self._vidx_np)
        vis_idx = np.flatnonzero(vis)
        # Model vertices the preprocessing could not have kept: those within the floor's clearance.
        if seg.floor is not None and cfg.depth.floor:
            observable = seg.floor.distance(vs_np) > cfg.depth.floor_clearance_m + cfg.floor_margin_m
        else:
            observable = np.ones(len(vs_np), bool)
        # ... and those outside the sensor's view (below the frame, or in the blank rows and columns
        # at its edges): an upper body's legs hang there, and pulled into the silhouette they folded
        # back behind the torso.
        observable &= in_sensor_view(vs_np, self.camera, seg.depth_m)
        # data -> model: each sampled depth point to its closest visible model vertex.
        d2m = m2d = None
        if len(vis_idx):
            dist, k = cKDTree(vs_np[vis_idx]).query(pts_np, k=1)
            # Depth no part of the model explains must still pull the nearest part over (a lost
            # leg comes back this way), so this half's gate is wide; Huber weights keep it gentle.
            keep = dist < max(gate, cfg.data_match_m)
            sub = torch.from_numpy(vis_idx[k[keep]])
            c = torch.from_numpy(np.minimum(1.0, cfg.huber_m / np.maximum(dist[keep], 1e-9)).astype(np.float32))
            # Point-to-plane along the model's normal: the mesh normal is exact, while normals of
            # a Kinect's depth at 3 m (noise ~2 cm) are not; it is held fixed within the iteration.
            tw = float(cfg.data_tangent_weight if tangent_weight is None else tangent_weight)
            d2m = (sub, pts.index_select(0, torch.from_numpy(np.flatnonzero(keep))), vn.index_select(0, sub), c, tw)
            # model -> data: each visible model vertex to its closest depth point (the method's E_icp).
            # Only where the depth could show it: the soles near the floor were cut away with it.
            seen_idx = vis_idx[observable[vis_idx]]
            dist2, k2 = data_tree.query(vs_np[seen_idx], k=1)
            keep2 = dist2 < gate
            sub2 = torch.from_numpy(seen_idx[keep2])
            c2 = torch.from_numpy(np.minimum(1.0, cfg.huber_m / np.maximum(dist2[keep2], 1e-9)).astype(np.float32))
            m2d = (sub2, torch.from_numpy(all_pts[k2[keep2]]), vn.index_select(0, sub2), c2, 0.0)
        sil_sub = torch.from_numpy(np.flatnonzero(observable))
        lin = sil.linearise(vs.index_select(0, sil_sub)) if sil is not None else None
        return d2m, m2d, sil_sub, lin

    def frame_energy(self, frame: FrameData, q: np.ndarray, q_prev: np.ndarray | None = None,
                     q_prev2: np.ndarray | None = None, prior: bool = True, prior_weight: float | None = None) -> float:
        """The energy at pose ``q`` (D,) with correspondences found at ``q`` (compares poses of one
        frame); ``prior=False`` leaves the pose prior out (how well a pose explains the data),
        ``prior_weight`` replaces the config's."""
        qt = torch.from_numpy(np.asarray(q, np.float32))
        d2m, m2d, sil_sub, lin = self._matches(qt, frame, self.config.max_match_m)
        qp = torch.from_numpy(np.asarray(q_prev, np.float32)) if q_prev is not None else None
        qp2 = torch.from_numpy(np.asarray(q_prev2, np.float32)) if q_prev2 is not None else None
        with torch.no_grad():
            fn = self._residual_fn(d2m, m2d, (frame.silhouette, sil_sub, lin), qp, qp2, with_prior=prior,
                                   prior_weight=prior_weight)
            return float(fn(qt).square().sum())
