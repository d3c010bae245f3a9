"""Getting a lost body back: limb re-seeding (a limb lost in a fast move tried at the prior's
draws and at angles aimed at the unexplained depth, scored by a batched approximation of the data
terms, the best refitted) and relocation (the whole body fitted again from a fresh start)."""

from __future__ import annotations

import logging
import math
from typing import NamedTuple

import numpy as np
import torch
from scipy.spatial import cKDTree

from hcap.body.depth import PersonSegment
from hcap.body.energies import CM_PER_M, PosePriorEnergy
from hcap.body.track.config import FrameData, FrameFit
from hcap.body.track.energy import vertex_normals
from hcap.body.track.skinning import pose_transforms
from hcap.so3 import axis_angle_to_matrix, matrix_to_axis_angle

log = logging.getLogger("hcap.body.track")


class LimbCandidates(NamedTuple):
    """One limb's re-seeding candidates (:meth:`BodyTracker.reseed_limbs`)."""

    name: str
    columns: torch.Tensor      # (k,) entries of q: the chain's joint angles
    angles: torch.Tensor       # (C, k) candidate values (the prior's mean first, then draws)
    rows: torch.Tensor         # (L,) vertices of the tracker's subset that the limb moves (every other one)
    bones: torch.Tensor        # (L,) each such vertex's heaviest joint (its normal turns with it)
    row_weight: float          # vertices moved per vertex in rows (sums over rows are scaled by it)
    fixed: torch.Tensor        # (K,) bool: the subset's vertices the limb does not move
    joints: tuple[int, int, int]   # (ball, child, end): the limb's long segments, ball -> child -> end


def limb_chain(parents: list[int], root: int, length: int = 3) -> list[int]:
    """Joint ``root`` and its first child, grandchild, ... (``length`` joints): shoulder, arm, forearm.

    Example:
        >>> limb_chain([-1, 0, 1, 2, 0], 1)
        [1, 2, 3]
    """
    chain = [root]
    while len(chain) < length:
        kids = [k for k, p in enumerate(parents) if p == chain[-1]]
        if not kids:
            break
        chain.append(kids[0])
    return chain


def prior_marginal_samples(prior: PosePriorEnergy, columns: torch.Tensor, n: int,
                           rng: np.random.Generator) -> torch.Tensor:
    """(n, k) values of the pose entries ``columns`` (k,): the prior's mean, then ``n - 1`` draws from
    its marginal Gaussian over those entries (the covariance's block: marginals of a Gaussian are
    its sub-blocks)."""
    pos = {int(c): i for i, c in enumerate(prior.index.tolist())}
    missing = [int(c) for c in columns.tolist() if int(c) not in pos]
    if missing:
        raise ValueError(f"the pose prior does not cover pose entries {missing}")
    kk = torch.tensor([pos[int(c)] for c in columns.tolist()])
    cov = torch.cholesky_inverse(prior.chol.double())[kk][:, kk]
    mean = prior.mean.double()[kk]
    L = torch.linalg.cholesky(cov + 1e-9 * torch.eye(len(kk), dtype=cov.dtype))
    z = torch.from_numpy(rng.standard_normal((max(0, n - 1), len(kk))))
    return torch.cat([mean[None], mean + z @ L.T]).float()


def _rotation_between(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """The least rotation (3, 3) turning direction ``a`` (3,) onto direction ``b`` (3,)."""
    a = a / a.norm().clamp_min(1e-12)
    b = b / b.norm().clamp_min(1e-12)
    axis = torch.linalg.cross(a, b)
    s, c = axis.norm(), (a * b).sum()
    if s < 1e-8:
        if c > 0:
            return torch.eye(3, dtype=a.dtype)
        # Opposite: half a turn about any axis perpendicular to a.
        perp = torch.linalg.cross(a, torch.eye(3, dtype=a.dtype)[int(torch.argmin(a.abs()))])
        return axis_angle_to_matrix((math.pi * perp / perp.norm())[None])[0]
    return axis_angle_to_matrix((axis / s * torch.atan2(s, c))[None])[0]


def person_depth_image(seg: PersonSegment) -> torch.Tensor:
    """(H, W) the person's depth in metres at their pixels, 0 elsewhere (a lookup for projective
    model -> data distances)."""
    depth = torch.zeros(seg.mask.shape)
    if len(seg.points):
        px = torch.from_numpy(np.asarray(seg.pixels)).long()
        depth[px[:, 1], px[:, 0]] = torch.from_numpy(np.asarray(seg.points[:, 2], np.float32))
    return depth


def robust_square_cm(d_m: torch.Tensor, huber_m: float) -> torch.Tensor:
    """The tracker's robust cost of distances (metres) in cm²: ``d²`` below ``huber_m``, ``huber_m · d``
    beyond (the squared residual times the Huber weight ``min(1, huber_m / d)``)."""
    d = d_m * CM_PER_M
    h = huber_m * CM_PER_M
    return torch.where(d < h, d * d, h * d)


class LimbRecovery:
    """Limb re-seeding and relocation, the recovery half of
    :class:`~hcap.body.track.frame_fit.BodyTracker` (a base class: it refits with the tracker's
    :meth:`~hcap.body.track.frame_fit.BodyTracker.fit_frame` and scores with its energy)."""

    def _limb_candidates(self) -> list[LimbCandidates]:
        """The re-seeding candidates of each limb of ``reseed_limbs`` (drawn once, from the config's seed)."""
        cfg, b = self.config, self.body
        rng = np.random.default_rng(cfg.seed + 1)
        par = b.parents.tolist()
        weights = self._skin_jac.weights                                    # (K, J)
        rest_n = vertex_normals(b.rest_vertices.float(), b.faces)[self._vidx]
        self._rest_normals = rest_n
        limbs = []
        if cfg.reseed_candidates < 1:
            raise ValueError(f"reseed_candidates must be at least 1, got {cfg.reseed_candidates}")
        for name in cfg.reseed_limbs:
            if name not in b.joint_names:
                raise ValueError(f"reseed_limbs: the body has no joint {name!r}")
            chain = limb_chain(par, b.joint_index(name))
            if len(chain) < 3 or not any(p == chain[-1] for p in par):
                raise ValueError(f"reseed_limbs: {name!r} does not start a limb (a chain of three joints "
                                 f"and a joint after them, as shoulder, arm, forearm, hand)")
            cols = torch.tensor([3 + 3 * j + a for j in chain for a in range(3)])
            angles = prior_marginal_samples(self.prior, cols, cfg.reseed_candidates, rng)
            # Vertices any joint of the limb's subtree moves (its blended shoulder or hip included).
            moved = (weights * self._skin_jac.subtree[chain[0]][None]).sum(1) > 1e-3
            # Every other one is scored: the candidates' scores cost (points x candidates x vertices).
            moved_rows = torch.nonzero(moved).squeeze(1)
            rows = moved_rows[::2]
            # The ball joint: the chain's joint with the longest bone (the arm's, not the clavicle's).
            rest = b.rest_joints
            ends = chain[1:] + [next(k for k, p in enumerate(par) if p == chain[-1])]
            ball = max(range(len(chain)), key=lambda i: float((rest[ends[i]] - rest[chain[i]]).norm()))
            child = ends[ball]
            end = next(k for k, p in enumerate(par) if p == child)
            limbs.append(LimbCandidates(name, cols, angles, rows, weights[rows].argmax(1),
                                        len(moved_rows) / len(rows), ~moved, (chain[ball], child, end)))
        return limbs

    def unexplained_points(self, frame: FrameData, q: np.ndarray) -> np.ndarray:
        """(N,) bool: which of the frame's sampled depth points lie farther than ``reseed_distance_m``
        from the model's mesh posed at ``q`` (D,) — a lost limb leaves its points unexplained."""
        with torch.no_grad():   # the whole mesh: the subset's ~4 cm spacing would blur the 8 cm test
            v = self.posed_subset(torch.from_numpy(np.asarray(q, np.float32)), self._design_all).numpy()
        # An unbalanced tree builds in half the time and the bound prunes the search (same answer).
        d, _ = cKDTree(v, balanced_tree=False, compact_nodes=False).query(
            frame.points_np, k=1, distance_upper_bound=self.config.reseed_distance_m)
        return ~np.isfinite(d)

    def _posed_batch(self, Q: torch.Tensor, rows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Subset vertices ``rows`` (L,) posed at poses Q (B, D): positions (B, L, 3) and the global
        joint transforms (B, J, 4, 4) (linear blend skinning of many poses at once)."""
        _, _, G, A = pose_transforms(self.body, Q)
        return self._skin_jac.phi.index_select(0, rows) @ A.transpose(-1, -2).reshape(Q.shape[0], -1, 3), G

    def directed_limb_candidates(self, frame: FrameData, q: np.ndarray, lost: np.ndarray,
                                 limb: LimbCandidates) -> torch.Tensor:
        """(M, k) angle vectors of ``limb`` aimed at the unexplained depth points ``lost`` (N,) within
        its reach: the limb's upper segment turned (the least rotation, twist kept) towards the
        farthest of them (their 90th percentile of distance from the ball joint; with the limb
        straightened, and with its lower joint as it is) and towards their centre (straightened).  A lost limb's data usually stick out of the body where the
        limb is, which samples of the prior rarely hit; empty when no such points are in reach."""
        b = self.body
        ball, child, end = limb.joints
        qt = torch.from_numpy(np.asarray(q, np.float32))
        aa, _, G, _ = self._skin_jac.transforms(qt)
        rest = b.rest_joints.float()
        o_u, o_f = rest[child] - rest[ball], rest[end] - rest[child]
        pos = G[ball, :3, 3]
        P = torch.from_numpy(frame.points_np[lost])
        dist = (P - pos).norm(dim=1)
        reach = dist < 1.15 * float(o_u.norm() + o_f.norm())
        P, dist = P[reach], dist[reach]
        if len(P) < 5:
            return torch.zeros(0, len(limb.columns))
        far = P[int(torch.argsort(dist)[int(0.9 * (len(P) - 1))])]
        straight = matrix_to_axis_angle(_rotation_between(o_f, o_u))
        par = int(b.parents[ball])
        R_parent = G[par, :3, :3] if par >= 0 else torch.eye(3)
        R_ball = G[ball, :3, :3]
        out = []
        for target, lower in ((far, straight), (far, aa[child]), (P.mean(0), straight)):
            turn = _rotation_between(R_ball @ o_u, target - pos)
            angles = aa.clone()
            # The ball's global rotation becomes turn · R_ball; its local one R_parentᵀ · turn · R_ball.
            angles[ball] = matrix_to_axis_angle(R_parent.T @ turn @ R_ball)
            angles[child] = lower
            out.append(angles.reshape(-1)[limb.columns - 3])
        return torch.stack(out)

    def limb_candidate_scores(self, frame: FrameData, q: np.ndarray, limb: LimbCandidates,
                              angles: torch.Tensor | None = None, depth: torch.Tensor | None = None) -> torch.Tensor:
        """Approximate change (C,) of the data terms (and limits) when ``limb``'s angles take each
        candidate value (``angles`` (C, k), by default the limb's own), all at once, relative to ``q`` (D,);
        ``depth`` is the frame's :func:`person_depth_image` when already made.

        Only the limb's vertices move, so only their terms are recomputed: data -> model from each
        depth point the fixed part of the body leaves unexplained (farther than 5 cm) to the nearer
        of the fixed part and the candidate limb; model -> data projectively (the depth reading at
        each camera-facing limb vertex's pixel: a lookup, not a search; normals turned with each
        vertex's heaviest bone; no self-occlusion — the exact rescoring of the best candidates has
        it); the silhouette's distance transform at the projected limb vertices; the joint limits.
        Robust costs and normalisations follow the energy's terms (means of squared cm).
        """
        cfg, w = self.config, self.config.weights
        qt = torch.from_numpy(np.asarray(q, np.float32))
        angles = limb.angles if angles is None else angles
        C = angles.shape[0]
        Q = qt.expand(C + 1, -1).clone()
        Q[1:, limb.columns] = angles
        with torch.no_grad():
            V, G = self._posed_batch(Q, limb.rows)                                   # (B, L, 3)
            rest_n = self._rest_normals.index_select(0, limb.rows)
            n = (G.index_select(1, limb.bones)[:, :, :3, :3] @ rest_n[..., None]).squeeze(-1)
            facing = (n * V).sum(-1) < 0
            v_all = self.posed_subset(qt)
            # data -> model
            d_fixed, _ = cKDTree(v_all[limb.fixed].numpy()).query(frame.points_np, k=1)
            far = np.flatnonzero(d_fixed > 0.05)
            # At most 150 of them (evenly spread in the sampled order, their cost scaled up).
            n_far = len(far)
            far = far[np.linspace(0, n_far - 1, min(n_far, 150)).astype(int)] if n_far else far
            score = torch.zeros(C + 1)
            if n_far:
                P = frame.points[torch.from_numpy(far)]
                # Squared distances of every point to every candidate's vertices in one GEMM: the
                # minimum over a candidate's vertices of |v|² − 2 p·v (one fused product), then + |p|².
                Vf = V.reshape(-1, 3)
                d2 = torch.addmm(Vf.square().sum(1)[None], P, Vf.T, alpha=-2.0)
                d2 = d2.reshape(len(P), C + 1, -1).amin(-1) + P.square().sum(1)[:, None]
                d_limb = d2.clamp_min(0).sqrt().T                                          # (B, Nf)
                d = torch.minimum(d_limb, torch.from_numpy(d_fixed[far].astype(np.float32))[None])
                score += (w.icp * n_far / len(far) / len(frame.points_np)
                          * robust_square_cm(d.clamp(max=cfg.data_match_m), cfg.huber_m).sum(-1))
            # model -> data, projectively, and the silhouette
            K = self.camera.K
            z = V[..., 2].clamp_min(1e-3)
            u = (V[..., 0] / z * float(K[0, 0]) + float(K[0, 2])).round().long()
            v = (V[..., 1] / z * float(K[1, 1]) + float(K[1, 2])).round().long()
            depth = person_depth_image(frame.seg) if depth is None else depth
            H, W = depth.shape
            inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
            zd = depth[v.clamp(0, H - 1), u.clamp(0, W - 1)]
            # Vertices within the floor cut have no data (as in the exact terms, they are left out).
            seg = frame.seg
            if seg.floor is not None and cfg.depth.floor:
                nrm = torch.as_tensor(np.asarray(seg.floor.normal), dtype=V.dtype)
                observable = V @ nrm + float(seg.floor.offset) > cfg.depth.floor_clearance_m + cfg.floor_margin_m
            else:
                observable = torch.ones(V.shape[:2], dtype=torch.bool)
            seen = facing & inside & (zd > 0) & observable
            dz = (z - zd).abs()
            m2d_cost = torch.where(seen & (dz < cfg.max_match_m), robust_square_cm(dz, cfg.huber_m), torch.zeros_like(dz))
            # The term is a mean over the visible vertices: about half the subset faces the camera.
            score += w.icp * limb.row_weight * m2d_cost.sum(-1) / max(1.0, 0.5 * v_all.shape[0])
            sil = frame.silhouette
            if sil is not None:
                flat = V.reshape(-1, 3)
                dt, _ = sil.sample(sil.project(flat))
                r = (dt * flat[:, 2] / sil.K[0, 0] * CM_PER_M).reshape(V.shape[:2]) * observable
                score += w.silhouette * limb.row_weight * r.square().sum(-1) / v_all.shape[0]
            over = torch.relu(Q - self.bound.upper.clamp(max=1e6)) - torch.relu(self.bound.lower.clamp(min=-1e6) - Q)
            score += w.bound * (over * self.bound.units).square().sum(-1)
        return score[1:] - score[0]

    def relocate(self, seg: PersonSegment, fit: FrameFit, frame: FrameData) -> FrameFit:
        """The body found again when the fit lost it (more than ``relocate_unexplained`` of the
        depth unexplained: the correspondences' gates then see no data, and nothing pulls the body
        back): a fresh fit as on a first frame — the rest pose at the points' centroid, facing the
        camera — kept when it leaves less of the depth unexplained."""
        share = fit.unexplained if np.isfinite(fit.unexplained) else float(self.unexplained_points(frame, fit.q).mean())
        fit.unexplained = share
        if share <= self.config.relocate_unexplained:
            return fit
        fresh = self.fit_frame(seg, q_init=self.initial_pose(seg), frame=frame)
        fresh.unexplained = float(self.unexplained_points(frame, fresh.q).mean())
        log.info("body lost (%.0f %% of the depth unexplained): found again from a fresh start (%.0f %%)%s",
                 100 * share, 100 * fresh.unexplained, "" if fresh.unexplained < share else " - not better, kept")
        if fresh.unexplained < share:
            fresh.relocated = True
            return fresh
        return fit

    def reseed_limbs(self, seg: PersonSegment, fit: FrameFit, q_prev: np.ndarray | None, q_prev2: np.ndarray | None,
                     frame: FrameData, thorough: bool | None = None) -> FrameFit:
        """A lost limb brought back (see ``TrackConfig.reseed_unexplained``): ``fit`` itself when the
        frame's depth is explained, no candidate explains it better, or the refit does not.

        ``thorough`` (default: on a first frame, ``q_prev`` None) refits the best
        ``first_reseed_draws`` prior draws and aimed candidates of each limb tried instead of the best
        ``reseed_refits`` across them, and combines two limbs that both explain more; it costs several
        times a try, which a first frame can afford and a live frame cannot."""
        cfg = self.config
        if not self._limbs:
            return fit
        lost = self.unexplained_points(frame, fit.q)
        share = float(lost.mean())
        fit.unexplained = share
        if share <= cfg.reseed_unexplained:
            return fit
        fit.reseed_tried = True
        # The limbs that the most unexplained points lie nearest to (by their roots, shoulder or hip:
        # a lost limb's data stay attached to the body where the limb is; two lost limbs both count).
        with torch.no_grad():
            joints = self._skin_jac.transforms(torch.from_numpy(np.asarray(fit.q, np.float32)))[2][:, :3, 3].numpy()
        roots = joints[[self.body.joint_index(limb.name) for limb in self._limbs]]
        nearest = np.linalg.norm(frame.points_np[lost][:, None] - roots[None], axis=-1).argmin(1)
        votes = np.bincount(nearest, minlength=len(roots))
        order = np.argsort(-votes, kind="stable")[:cfg.reseed_nearest_limbs]
        order = order[votes[order] > 0]
        # Per limb tried, the best draw of the prior and the best aimed candidate by the approximate
        # score (the aimed ones are straightened limbs, which the approximation ranks low before a
        # refit bends them onto the data); the best few are refitted and judged by the exact data terms.
        cands = []
        depth = person_depth_image(frame.seg)
        thorough = q_prev is None if thorough is None else thorough
        per_group = cfg.first_reseed_draws if thorough else 1
        for li in order.tolist():
            limb = self._limbs[li]
            angles = torch.cat([limb.angles, self.directed_limb_candidates(frame, fit.q, lost, limb)])
            delta = self.limb_candidate_scores(frame, fit.q, limb, angles, depth)
            n_prior = len(limb.angles)
            for lo, hi in ((0, n_prior), (n_prior, len(angles))):
                if hi > lo:
                    for c in (lo + torch.argsort(delta[lo:hi])[:per_group]).tolist():
                        cands.append((float(delta[c]), li, angles[c]))
        cands.sort(key=lambda r: r[0])
        if thorough:
            # Every limb's candidates: ranked across limbs, the aimed candidates can lose every place
            # to the prior's draws before any refit (on 8 first frames of the dev windows that
            # re-seeding changes, this search improved one: indian_14 from 480, 101 -> 56 mm).
            chosen = cands
        else:
            chosen = cands[:cfg.reseed_refits]
        e_fit = self.frame_energy(frame, fit.q, prior=False)
        best, best_e = fit, (1.0 - cfg.reseed_min_gain) * e_fit
        gains = {}   # limb -> (data terms, refit) of its best refit that explains more than the fit
        for _, li, value in chosen:
            cand = fit.q.copy()
            cand[self._limbs[li].columns.numpy()] = value.double().numpy()
            refit = self.fit_frame(seg, q_prev, q_prev2, q_init=cand, frame=frame)
            e = self.frame_energy(frame, refit.q, prior=False)
            # The data terms are gated, so a pose that drifted off its data also costs little: a
            # refit must leave no more depth unexplained, too.
            if e < e_fit:
                share_refit = float(self.unexplained_points(frame, refit.q).mean())
                if share_refit <= share:
                    refit.reseeded, refit.reseed_tried, refit.unexplained = 1 + li, True, share_refit
                    if li not in gains or e < gains[li][0]:
                        gains[li] = (e, refit)
                    if e < best_e:
                        best, best_e = refit, e
        if thorough and len(gains) > 1:
            # Two limbs that each explain more (a raised arm and a raised leg): the better refit with
            # the other limb's angles too, refitted.  Alone, each may fall short of the gain, or the
            # greedy choice keeps one limb a frame.
            li_a, li_b = sorted(gains, key=lambda k: gains[k][0])[:2]
            cand = gains[li_a][1].q.copy()
            cols = self._limbs[li_b].columns.numpy()
            cand[cols] = gains[li_b][1].q[cols]
            both = self.fit_frame(seg, q_prev, q_prev2, q_init=cand, frame=frame)
            e = self.frame_energy(frame, both.q, prior=False)
            if e < best_e:
                share_both = float(self.unexplained_points(frame, both.q).mean())
                if share_both <= gains[li_a][1].unexplained:   # (which is at most the fit's share)
                    both.reseeded, both.reseed_tried, both.unexplained = 1 + li_a, True, share_both
                    best, best_e = both, e
        log.debug("limb re-seeding: data energy %.2f -> %.2f (limb %d)", e_fit, e_fit if best is fit else best_e,
                  best.reseeded - 1)
        return best
