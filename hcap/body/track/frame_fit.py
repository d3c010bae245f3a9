"""Pose fitting: the skinned body posed to each depth frame by Gauss–Newton (Levenberg–Marquardt).

One frame is fitted by a loop of small steps (each a plain function):

1. pose the whole mesh at the current ``q`` (:class:`~hcap.body.model.SkinnedBody`), find its
   camera-facing vertices (:func:`vertex_normals`);
2. correspondences, found again every iteration, both ways (KD-trees): each sampled depth point's
   closest visible model vertex, and each visible model vertex's closest depth point
   (:func:`visible_vertices` by a coarse z-buffer), gated by distance and down-weighted beyond
   ``huber_m`` (Huber);
3. the residual vector of all terms of :mod:`hcap.body.energies` (ICP, silhouette, smoothness,
   limits, prior) as a function of ``q`` only, and its Jacobian by ``torch.func.jacfwd``;
4. a Levenberg–Marquardt step on the small normal equations (3 + 3J unknowns), accepted when
   the energy drops (:func:`hcap.optim.lm.lm_iteration`); the normal equations are accumulated per model vertex
   (:meth:`~hcap.body.track.energy.FrameEnergy._normal_equations`) without forming the residuals' Jacobian.

The first frame starts from the rest pose with the root at the centroid of the person's points,
upright on the floor normal, facing the camera or turned away from it (``TrackConfig.facing``;
"auto" fits both and keeps the one that explains the depth better); every later frame starts from the previous
poses (constant-velocity prediction, which is also where E_smooth is zero).

Poses are in the depth camera's frame: the root rotation and translation carry the model frame
(Y up) into camera space, so ``SkinnedBody.forward(q).joints`` are depth-camera points.
"""

from __future__ import annotations

import logging
from dataclasses import replace

import numpy as np
import torch

from hcap.body.depth import PersonSegment
from hcap.body.energies import PosePriorEnergy
from hcap.body.track.config import FrameData, FrameFit, TrackConfig
from hcap.body.track.energy import FrameEnergy
from hcap.body.track.offline import TakeProgress, choose_passes, in_memory_take, run_passes
from hcap.body.track.recovery import LimbRecovery
from hcap.camera import Camera
from hcap.optim.lm import Damping, Linearization, lm_iteration, lm_solve
from hcap.so3 import matrix_to_axis_angle, nearest_equivalent_axis_angle, wrap_axis_angle

log = logging.getLogger("hcap.body.track")


def _third_down(lam: float) -> float:
    return max(lam / 3, 1e-6)


def _tenfold_up_capped(lam: float) -> float:
    return min(lam * 10, 1e4)


# The frame fit's damping rule: a third down (to 1e-6) after a step that does not raise the energy,
# tenfold up (to 1e4) after one that does, 4 tries a linearisation.
FRAME_DAMPING = Damping(after_accept=_third_down, after_reject=_tenfold_up_capped, tries=4, accept_equal=True)


def facing_camera_rotation(up: np.ndarray, centre: np.ndarray, away: bool = False) -> np.ndarray:
    """Axis-angle (3,) turning the model (Y up, facing +Z) upright along ``up`` and facing the camera
    from ``centre`` (camera-space points); ``away``: its back to the camera.

    Example:
        >>> facing_camera_rotation(np.array([0.0, -1, 0]), np.array([0.0, 0, 3])).round(4).tolist()
        [3.1416, 0.0, 0.0]
        >>> facing_camera_rotation(np.array([0.0, -1, 0]), np.array([0.0, 0, 3]), away=True).round(4).tolist()
        [0.0, 0.0, 3.1416]
    """
    y = np.asarray(up, float) / np.linalg.norm(up)
    towards_camera = -np.asarray(centre, float) * (-1.0 if away else 1.0)
    z = towards_camera - (towards_camera @ y) * y
    if np.linalg.norm(z) < 1e-9:
        z = np.array([0.0, 0.0, -1.0])
    z /= np.linalg.norm(z)
    x = np.cross(y, z)
    R = np.stack([x, y, z], axis=1)
    return matrix_to_axis_angle(torch.from_numpy(R)).numpy()


def predict_pose(q_prev: np.ndarray, q_prev2: np.ndarray, max_root_step_m: float) -> np.ndarray:
    """The constant-velocity guess (D,) of the next pose, the root's step capped at ``max_root_step_m``:
    a body that lost its data must not fly off at the speed of its last jump.

    Example:
        >>> predict_pose(np.array([1.0, 0, 0, 0.2]), np.array([0.0, 0, 0, 0.1]), 0.15).round(3).tolist()
        [1.15, 0.0, 0.0, 0.3]
    """
    step = np.asarray(q_prev, float) - np.asarray(q_prev2, float)
    speed = float(np.linalg.norm(step[:3]))
    if speed > max_root_step_m:
        step[:3] *= max_root_step_m / speed
    return np.asarray(q_prev, float) + step


def cut_at_bottom(seg: PersonSegment, rows: int = 4) -> bool:
    """Whether the person runs off the bottom of the view: the silhouette reaches within ``rows``
    of the lowest image row that has depth readings (a Kinect leaves the last rows blank)."""
    valid_rows = np.flatnonzero((seg.depth_m > 0).any(axis=1))
    mask_rows = np.flatnonzero(seg.mask.any(axis=1))
    return bool(len(valid_rows) and len(mask_rows) and mask_rows[-1] >= valid_rows[-1] - rows)


class BodyTracker(LimbRecovery, FrameEnergy):
    """Track a skinned body through depth frames (an estimator: configure, then :meth:`fit`).

    Args:
        body: the :class:`~hcap.body.model.SkinnedBody` to pose.
        camera: the depth camera.
        prior: optional :class:`~hcap.body.energies.PosePriorEnergy` (its weight is the config's).
        config: :class:`TrackConfig`.

    After :meth:`fit`, ``poses_`` (F, D) and ``fits_`` (list of :class:`FrameFit`) hold the result.
    :meth:`fit_frame` fits one frame given the previous poses, with no state of its own.
    """

    def __init__(self, body, camera: Camera, prior: PosePriorEnergy | None = None, config: TrackConfig | None = None):
        super().__init__(body, camera, prior, config)
        if self.config.facing not in ("toward", "away", "auto"):
            raise ValueError(f"facing must be 'toward', 'away' or 'auto', got {self.config.facing!r}")
        self._limbs = self._limb_candidates() if prior is not None and self.config.reseed_unexplained > 0 else []

    def initial_pose(self, seg: PersonSegment, facing: str = "toward") -> np.ndarray:
        """Rest pose with the root at the points' centroid (pushed back ~10 cm, the body's half
        depth behind its visible front), upright on ``seg.up``, facing the camera ("toward") or
        turned away from it ("away")."""
        if facing not in ("toward", "away"):
            raise ValueError(f"facing must be 'toward' or 'away', got {facing!r}")
        b = self.body
        q = np.zeros(b.pose_dim)
        c = seg.points.mean(axis=0).astype(np.float64)
        ray = c / np.linalg.norm(c)
        root = c + 0.10 * ray
        if cut_at_bottom(seg):
            # Only the upper body in view (the legs below the frame): the model hangs from the head,
            # its legs out of view, instead of standing in the middle of the torso, where the fit
            # would fold the legs into the data.
            names = list(b.joint_names)
            if "Head" in names:
                up = np.asarray(seg.up, float) / np.linalg.norm(seg.up)
                rest = b.rest_joints.double().numpy()
                head_above_root = float(rest[names.index("Head"), 1] - rest[0, 1])   # model Y up
                root = root + ((seg.head_center - root) @ up - head_above_root) * up
        q[:3] = root - b.rest_joints[0].numpy()
        q[3:6] = facing_camera_rotation(seg.up, c, away=facing == "away")
        return q

    def fresh_fit(self, seg: PersonSegment, frame: FrameData, reseed_rounds: int = 0) -> FrameFit:
        """A fit from the rest pose (a take's first frame, a body found again): from each facing
        allowed (:meth:`facings`), each with up to ``reseed_rounds`` rounds of limb re-seeding; with
        both the fit leaving less of the depth unexplained (by more than ``facing_unexplained_margin``,
        else the lower energy) is kept, its ``facing_margin`` the other's unexplained share minus its own."""
        cfg = self.config
        facings = self.facings(seg)
        fits = []
        for facing in facings:
            fit = self.fit_frame(seg, q_init=self.initial_pose(seg, facing), frame=frame)
            for _ in range(reseed_rounds):
                new = self.reseed_limbs(seg, fit, None, None, frame)
                if new is fit:
                    break
                fit = new
            fit.unexplained = float(self.unexplained_points(frame, fit.q).mean())
            fit.facing = facing
            fits.append(fit)
        if len(fits) == 1:
            return fits[0]
        a, b = fits
        d = b.unexplained - a.unexplained
        if abs(d) > cfg.facing_unexplained_margin:
            best, other = (a, b) if d > 0 else (b, a)
        else:
            ea, eb = self.frame_energy(frame, a.q), self.frame_energy(frame, b.q)
            best, other = (a, b) if ea <= eb else (b, a)
        best.facing_margin = float(other.unexplained - best.unexplained)
        log.info("facing %s (unexplained depth %.1f %% against %.1f %% facing %s)", best.facing,
                 100 * best.unexplained, 100 * other.unexplained, other.facing)
        return best

    def facings(self, seg: PersonSegment) -> tuple[str, ...]:
        """The facings a fresh fit of ``seg`` tries: ``TrackConfig.facing`` when set; with "auto" the
        segment's own ``facing`` when another sensor saw it (capture's face camera: "toward"), else
        both.  Depth alone tells front from back by a weak signal (docs/decisions/facing-from-depth.md);
        a face seen decides it.  A ``facing`` that is a callable is asked here, so only where a fit
        starts afresh (live capture looks at the frame's face then, before the body fit)."""
        if self.config.facing != "auto":
            return (self.config.facing,)
        hint = getattr(seg, "facing", "")
        hint = hint() if callable(hint) else hint
        if hint not in ("", "toward", "away"):
            raise ValueError(f"a segment's facing must be 'toward', 'away' or '', got {hint!r}")
        return (hint,) if hint else ("toward", "away")

    def track_frame(self, seg: PersonSegment, q_prev: np.ndarray | None = None, q_prev2: np.ndarray | None = None,
                    reseed: bool = True) -> FrameFit:
        """:meth:`fit_frame`, then (when ``reseed``; see :func:`reseed_due`) :meth:`reseed_limbs`,
        which brings back a limb lost in a fast move (on a first frame, up to ``first_reseed_rounds``
        rounds: the rest pose it starts from leaves a dancer's limbs behind); on a later frame
        :meth:`relocate` when the fit lost the body; then :meth:`polish`."""
        cfg = self.config
        frame = self.frame_data(seg)
        if q_prev is None:
            fit = self.fresh_fit(seg, frame, cfg.first_reseed_rounds if reseed else 0)
            return self.polish(seg, fit, q_prev, q_prev2, frame)
        fit = self.fit_frame(seg, q_prev, q_prev2, frame=frame)
        if reseed:
            fit = self.reseed_limbs(seg, fit, q_prev, q_prev2, frame)
        if cfg.relocate_unexplained > 0:
            fit = self.relocate(seg, fit, frame)
        return self.polish(seg, fit, q_prev, q_prev2, frame)

    def polish(self, seg: PersonSegment, fit: FrameFit, q_prev: np.ndarray | None = None,
               q_prev2: np.ndarray | None = None, frame: FrameData | None = None) -> FrameFit:
        """``fit`` with ``q_polished`` refined by ``polish_iterations`` Gauss–Newton iterations (fresh
        correspondences each) of the energy with the prior at ``polish_prior_weight``, from the
        linearised polish :meth:`fit_frame` made; ``fit.q``, which the next frame starts from, stays.
        Unchanged when ``polish_iterations`` is 0 or the polish is off."""
        cfg = self.config
        if not (cfg.polish_iterations > 0 and self._polishes() and fit.tracked):
            return fit
        return replace(fit, q_polished=self._weak_prior_fit(seg, fit.estimate, q_prev, q_prev2, cfg.polish_iterations,
                                                            frame))

    def refine(self, seg: PersonSegment, q: np.ndarray, q_prev: np.ndarray | None = None,
               q_prev2: np.ndarray | None = None) -> np.ndarray:
        """``q`` (D,) moved towards the optimum of the energy with the prior at ``polish_prior_weight``
        (the method's weight when the polish is off): ``refine_iterations`` Gauss-Newton iterations
        from ``q`` with fresh correspondences, with the smoothness term when the (refined) poses of
        the two frames before, ``q_prev`` and ``q_prev2``, are given, and the data->model half at
        ``refine_tangent_weight``.  The offline last step of ``hcap body track``
        (TrackConfig.refine_iterations); ``q`` itself when that is 0."""
        q = np.asarray(q, dtype=np.float64)
        if self.config.refine_iterations <= 0:
            return q.copy()
        return self._weak_prior_fit(seg, q, q_prev, q_prev2, self.config.refine_iterations,
                                    tangent_weight=self.config.refine_tangent_weight)

    def refine_candidates(self, seg: PersonSegment, candidates, previous, key: int = 0) -> tuple[list, np.ndarray]:
        """Each candidate pose (D,) of one frame (the passes' poses) refined (:meth:`refine`) against
        its own refined poses of the two frames before (``previous``: a ``(q_prev, q_prev2)`` per
        candidate, either None), and the refined poses' scores (C,): the weak-prior energy, i.e. the
        data terms and joint limits at correspondences found at the pose (on points drawn as
        :meth:`choose_pose` draws them, keyed by ``key``) plus the prior at ``polish_prior_weight``; no
        smoothness.  A pass with a limb in a wrong basin can explain the depth best before the
        refinement and worse after it, which choosing first misses (``refine_every_pass``)."""
        refined = [self.refine(seg, q, *prev) for q, prev in zip(candidates, previous)]
        frame = self.frame_data(seg, np.random.default_rng([int(self.config.seed), int(key)]))
        scores = np.array([self.frame_energy(frame, q, prior_weight=self._weak_prior_weight()) for q in refined])
        return refined, scores

    def _weak_prior_fit(self, seg: PersonSegment, q_init: np.ndarray, q_prev: np.ndarray | None,
                        q_prev2: np.ndarray | None, iterations: int, frame: FrameData | None = None,
                        tangent_weight: float | None = None) -> np.ndarray:
        """Exactly ``iterations`` Gauss-Newton iterations from ``q_init`` (D,) of the energy with the
        prior at ``polish_prior_weight`` (the method's weight when the polish is off), the smoothness
        term when both poses before are given: what :meth:`polish` and :meth:`refine` iterate.  With
        ``q_prev`` None (a take's first frame) the fit is still a later frame's (its gates and that many
        iterations), against ``q_init`` itself, without the smoothness term."""
        first = q_prev is None
        return self.fit_frame(seg, q_init if first else q_prev, None if first else q_prev2, q_init=q_init,
                              frame=frame, prior_weight=self._weak_prior_weight(), iterations=iterations,
                              tangent_weight=tangent_weight).q

    def choose_passes(self, refined: np.ndarray, scores: np.ndarray) -> np.ndarray:
        """The pass (F,) each frame reports (-1: none) among the passes' refined poses (P, F, D) with
        their scores (P, F) (inf: not refined): :func:`choose_passes` on the poses' joints with the
        config's ``choice_jump_weight``."""
        P, F, D = refined.shape
        joints = self.joints(refined.reshape(-1, D)).reshape(P, F, -1, 3)
        return choose_passes(scores, joints, self.config.choice_jump_weight)

    def _refines_every_pass(self, n_passes: int) -> bool:
        """Whether the offline refinement refines every pass's pose and chooses among them
        (``refine_every_pass`` with more than one pass), or refines the chosen pose only."""
        return bool(self.config.refine_every_pass) and n_passes > 1

    def _chooses_over_take(self, n_passes: int) -> bool:
        """Whether the pass each frame reports is chosen after the refinement, over the whole take
        (:meth:`choose_passes`): the refinement on and every pass's pose refined."""
        return self.config.refine_iterations > 0 and self._refines_every_pass(n_passes)

    def _weak_prior_weight(self) -> float | None:
        """The prior weight of the polish and the refinement: ``polish_prior_weight``, or None (the
        config's) when the polish is off."""
        return self.config.polish_prior_weight if self._polishes() else None

    def choose_pose(self, seg: PersonSegment, poses, key: int = 0) -> int:
        """Index of the pose among ``poses`` (each (D,)) that explains the frame's depth best: the
        energy's data terms and joint limits at correspondences found at each pose, no prior (it
        prefers the pose nearer its mean, not the one nearer the data) and no smoothness.  Every pose
        is scored on the same sampled points, drawn with a generator of their own seeded by
        (``seed``, ``key``), so that choosing does not move the tracker's own sampling.
        """
        if len(poses) == 1:
            return 0
        frame = self.frame_data(seg, np.random.default_rng([int(self.config.seed), int(key)]))
        return int(np.argmin([self.frame_energy(frame, q, prior=False) for q in poses]))

    def fit_frame(self, seg: PersonSegment, q_prev: np.ndarray | None = None, q_prev2: np.ndarray | None = None,
                  q_init: np.ndarray | None = None, frame: FrameData | None = None,
                  prior_weight: float | None = None, iterations: int | None = None,
                  tangent_weight: float | None = None) -> FrameFit:
        """Fit one frame; ``q_prev``/``q_prev2`` are the poses of the two frames before (None at the
        start, which starts from :meth:`initial_pose` or ``q_init`` with the first frame's schedule).
        ``q_init`` on a later frame replaces the constant-velocity start (the schedule stays a
        warm-started frame's); ``frame`` is the frame's :meth:`frame_data` when already made.
        ``prior_weight`` replaces the config's prior weight, and ``iterations`` (a later frame only)
        the schedule by exactly that many iterations (both for :meth:`polish`); ``tangent_weight``
        the config's ``data_tangent_weight`` (for :meth:`refine`).

        With the config's prior weight, the fit also gets its ``q_polished`` (see
        ``TrackConfig.polish_prior_weight``): the last linearisation solved again with the weaker
        prior, at the cost of one small solve."""
        cfg = self.config
        first = q_prev is None
        if q_prev is not None and q_prev2 is not None:
            q_prev2 = np.array(q_prev2, dtype=float)
            q_prev2[3:6] = nearest_equivalent_axis_angle(q_prev2[3:6], q_prev[3:6])
        if first:
            q0 = self.initial_pose(seg) if q_init is None else np.asarray(q_init, float)
        elif q_init is not None:
            q0 = np.asarray(q_init, float)
        elif q_prev2 is not None and cfg.predict_velocity:
            q0 = predict_pose(q_prev, q_prev2, cfg.max_root_step_m)
        else:
            q0 = q_prev.copy()
        iters = (cfg.first_iterations if q_init is None else cfg.relocate_iterations) if first else cfg.iterations
        max_iters = iters if first else cfg.max_iterations
        if iterations is not None and not first:
            iters = max_iters = int(iterations)
        frame = self.frame_data(seg) if frame is None else frame
        sil = frame.silhouette
        qp = torch.from_numpy(np.asarray(q_prev, np.float32)) if q_prev is not None else None
        qp2 = torch.from_numpy(np.asarray(q_prev2, np.float32)) if q_prev2 is not None else None
        q = torch.from_numpy(np.asarray(q0, np.float32)).clone()
        q[self._held] = self._held_value[self._held]
        lam = cfg.damping
        energy, icp_rms = float("nan"), float("nan")
        it, e_before = 0, float("inf")
        while True:
            if it >= max_iters:
                break
            if not first and it >= iters and not (energy < e_before * (1.0 - cfg.min_decrease)):
                break
            e_before = energy if it > 0 else float("inf")
            it += 1
            gate = cfg.max_match_m
            if first:
                # Tighten the gate geometrically from first_max_match_m to max_match_m over the first half.
                frac = min(1.0, (it - 1) / max(1, iters // 2))
                gate = cfg.first_max_match_m * (cfg.max_match_m / cfg.first_max_match_m) ** frac
            d2m, m2d, sil_sub, lin = self._matches(q, frame, gate, tangent_weight)
            fn = self._residual_fn(d2m, m2d, (sil, sil_sub, lin), qp, qp2, prior_weight=prior_weight)
            # Differentiate with respect to the free entries of q only (the held joints stay put).
            free = self._free
            if cfg.jacobian == "autograd":
                r = fn(q)
                Jm = torch.func.jacfwd(lambda x: fn(torch.index_put(q, (free,), x)))(q[free])
                H, g, e0 = Jm.T @ Jm, Jm.T @ r, float(r.square().sum())
            else:
                H, g, e0 = self._normal_equations(q, d2m, m2d, (sil, sil_sub, lin), qp, qp2, prior_weight)
            last = (q, H, g)
            q, energy, lam, _, _ = lm_iteration(Linearization(H, g, e0), q, lam, lambda x: float(fn(x).square().sum()),
                                                self._step_free, lm_solve, FRAME_DAMPING, stop_when_converged=False)
        with torch.no_grad():
            v = self.posed_subset(q)
            res = []
            for pairs in (d2m, m2d):
                if pairs is not None and len(pairs[0]):
                    idx, p, n, _, tw = pairs
                    res.append(self.icp.distances(v.index_select(0, idx), p, n, tw))
            icp_rms = float(torch.cat(res).square().mean().sqrt()) if res else float("nan")
        q_out = q.double().numpy()
        q_out[3:6] = wrap_axis_angle(q_out[3:6])
        q_pol = None
        if it > 0 and prior_weight is None and self._polishes():
            q_pol = self._polish_step(*last, lam)
        return FrameFit(q=q_out, energy=energy, iterations=it, icp_rms_m=icp_rms, q_polished=q_pol)

    def _step_free(self, q: torch.Tensor, step: torch.Tensor) -> torch.Tensor:
        """``q`` (D,) with ``step`` (F,) added to its free entries (the held joints stay put)."""
        q_new = q.clone()
        q_new.index_add_(0, self._free, step)
        return q_new

    def _polishes(self) -> bool:
        """Whether fits get a ``q_polished``: a prior to weaken, and a polish weight below its weight."""
        w = self.config.polish_prior_weight
        return self.prior is not None and self.config.weights.prior > 0 and 0 <= w < self.config.weights.prior

    def _polish_step(self, q_lin: torch.Tensor, H: torch.Tensor, g: torch.Tensor, damping: float) -> np.ndarray:
        """The pose the normal equations ``H``, ``g`` made at ``q_lin`` put at the optimum of the
        energy with the prior at ``polish_prior_weight``: one Levenberg–Marquardt step from ``q_lin``
        with the prior's share of ``H`` and ``g`` lowered (the rest of the energy is unchanged)."""
        cut = self.config.weights.prior - self.config.polish_prior_weight
        JtJ, g_p, _ = self._prior_normal_terms(q_lin, cut)
        q = q_lin.clone()
        q.index_add_(0, self._free, lm_solve(H - JtJ, g - g_p, damping))
        q_out = q.double().numpy()
        q_out[3:6] = wrap_axis_angle(q_out[3:6])
        return q_out

    def fit(self, segments, q_start: np.ndarray | None = None) -> "BodyTracker":
        """Track an iterable of :class:`PersonSegment` (None for a frame without a person; frames
        before the first person hold the pose it reports) by :func:`~hcap.body.track.offline.run_passes`,
        the driver :func:`~hcap.body.track.folder.track_folder` runs too.

        A whole take (``q_start`` None) gets every offline stage: ``passes`` passes (backward first,
        :func:`~hcap.body.track.offline.pass_plan`), the refinement (``refine_iterations``; with
        ``refine_every_pass`` every pass's pose refined along its pass and the pass each frame reports
        chosen over the take, :func:`~hcap.body.track.offline.choose_passes`) and the smoothing over
        time (``output_smoothing_frames``).  ``q_start`` (K, D): the poses of the frames just before
        (to go on from a run, approximately: an exact resume goes on from a
        :meth:`~hcap.body.track.sequence.BodySequence.state` with ``BodySequence.from_state``, as
        :func:`~hcap.body.track.folder.track_folder` and ``hcap capture`` do): one forward pass only.

        Sets ``poses_`` (F, D) the poses reported (smoothed on a whole take), ``poses_per_frame_``
        (F, D) the same before the smoothing, ``fits_`` (list of :class:`FrameFit`, ``estimate`` the
        per-frame pose) and ``pass_index_`` (F,) the pass each frame's fit is from (0: the first).
        Raises ValueError when no frame has a person.
        """
        segments = list(segments)
        progress = TakeProgress.start(self, len(segments), q_start, keep_fits=True)
        self.poses_ = run_passes(self, in_memory_take(segments), progress, whole_take=q_start is None)
        D = self.body.pose_dim
        self.poses_per_frame_ = np.asarray(progress.poses, dtype=np.float64).reshape(-1, D)
        self.fits_ = progress.fits
        self.pass_index_ = np.asarray(progress.records["pass"], dtype=np.int64)
        return self

    def joints(self, poses: np.ndarray) -> np.ndarray:
        """Joint positions (F, J, 3), depth-camera frame, of poses (F, D)."""
        with torch.no_grad():
            q = torch.from_numpy(np.asarray(poses, np.float32))
            return self.body.joints(q).double().numpy()
