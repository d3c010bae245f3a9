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
   the energy drops (:func:`lm_solve`); the normal equations are accumulated per model vertex
   (:meth:`BodyTracker._normal_equations`) without forming the residuals' Jacobian.

The first frame starts from the rest pose with the root at the centroid of the person's points,
upright on the floor normal and facing the camera; every later frame starts from the previous
poses (constant-velocity prediction, which is also where E_smooth is zero).

Poses are in the depth camera's frame: the root rotation and translation carry the model frame
(Y up) into camera space, so ``SkinnedBody.forward(q).joints`` are depth-camera points.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field, replace
from typing import NamedTuple

import numpy as np
import torch

from hcap.body.depth import DepthConfig, PersonSegment, _median
from hcap.body.energies import (CM_PER_M, EnergyWeights, JointLimitEnergy, PointToPlaneEnergy, PosePriorEnergy,
                                SilhouetteEnergy, SmoothnessEnergy)
from hcap.body.lbs import axis_angle_to_matrix, matrix_to_axis_angle, skinning_transforms, split_pose
from hcap.camera import Camera

log = logging.getLogger(__name__)


@dataclass
class TrackConfig:
    """How frames are fitted (defaults with their reasons)."""

    weights: EnergyWeights = field(default_factory=EnergyWeights)
    # The depth preprocessing; its normals are not computed, the energy uses the model's.
    depth: DepthConfig = field(default_factory=lambda: DepthConfig(normals=False))
    # Depth points per frame for the data->model half of E_icp: ~1k cover every limb at 320x240
    # (a forearm at 3 m is ~150 px) while keeping the normal equations cheap.
    n_points: int = 1000
    # Model vertices the energy is evaluated on (a fixed, spread-out subset of the mesh): the
    # Jacobian's cost grows with it; ~1000 of the default body's 3500 leave ~4 cm between samples.
    n_model_vertices: int = 1000
    # Gauss-Newton iterations on a warm-started frame, and on the first frame (from the rest pose);
    # a frame keeps iterating (up to max_iterations) while an iteration still lowers the energy by
    # more than min_decrease of it: slow motion costs two iterations, a kick gets what it needs.
    iterations: int = 2
    max_iterations: int = 6
    min_decrease: float = 0.03
    first_iterations: int = 40
    # The polish.  At the method's weights the prior outweighs a centimetre of fit over a limb's
    # points (the data terms are means, the prior a sum over ~80 angles), so the energy's minimum sits
    # off the true pose even from a perfect start: fitting each frame from the two ground-truth poses
    # before it gives 26.9 mm MPJPE on fairmotion_01_01 (from 300), 17.2 mm with the prior at 0.1.
    # A weaker prior in the tracking itself loses spinning dancers, so the tracked pose (FrameFit.q,
    # which the next frame starts from) keeps the method's prior, and the pose reported
    # (FrameFit.estimate) is moved to the optimum of the energy with the prior at polish_prior_weight:
    # the last Gauss-Newton linearisation solved again (one small solve, no new correspondences), then
    # polish_iterations full iterations.  On the 23 dev windows: 53.9 -> 50.2 mm (0.1: 50.6, 0.01:
    # 50.1), and with 1 / 2 iterations 48.1 / 46.9 mm at ~8 ms a frame each.  A negative
    # weight (or one at least the prior's) turns the polish off.
    polish_prior_weight: float = 0.03
    polish_iterations: int = 0
    # hcap body track (offline) smooths the reported poses over time by a Gaussian of this many frames
    # (smooth_poses; 0: off): each frame's fit carries the depth's noise.  On the 23 dev windows
    # 49.4 -> 48.4 mm at 1 frame, 22 of 23 windows better (0.7: 48.5, 1.5: 49.0 mm: lag).  Session 9,
    # on the outputs of the Viterbi choice (choice_jump_weight): 28.9 mm unsmoothed, 0.5: 28.2,
    # 0.7: 28.0, 1: 28.4, 1.5: 30.3 (session 8's outputs: 0.7 29.8, 1: 30.1).
    output_smoothing_frames: float = 0.7
    # hcap body track (offline) tracks the recording this many times, alternately backwards (from the
    # last frame to the first) and forwards, each pass after the first two with another seed, and
    # reports for each frame whichever pass's pose explains that frame's depth best (choose_pose: the
    # data terms, no prior).  The tracker is chaotic: a limb lost in one pass is usually held in
    # another, and a backward pass meets each move from its other side.  On the 23 dev windows
    # (passes' outputs combined offline): 1 pass 48.4 mm, 2 (+ backward) 40.3, 3 (+ forward, seed + 1)
    # 37.8, 4 (+ backward, seed + 1) 37.1; two forward passes (seeds 0, 1) 42.8.  The library with 3:
    # see docs/body_tracking.md.  Offline only, at ~passes times the tracking time; 1 is the plain
    # forward tracker.  Tried: a backward pass that starts a frame from the forward pose where that
    # explains the frame better than its own prediction: 46.0 mm (it then follows the forward pass).
    passes: int = 5
    # ... then (offline) each frame's reported pose is refined by this many Gauss-Newton iterations of
    # the energy with the prior at polish_prior_weight and the smoothness to the refined frames before
    # it (BodyTracker.refine; 0: off).  On the 3 passes' outputs of the 23 dev windows: 38.2 -> 34.9 mm
    # at 2 iterations, 33.7 at 4, 32.7 at 8, 32.1 at 15 (~8 ms each); 2 iterations inside every pass
    # instead (polish_iterations = 2): 35.2 mm at three times the cost.
    refine_iterations: int = 8
    # ... with the data->model half at this tangent weight (see data_tangent_weight) instead of the
    # tracking's.  From GT poses on clean renders the point-to-point half moves the elbows ~6 cm off
    # (it lines the sparse vertices up with the data), point-to-plane ~2 cm.  The refinement starts
    # where the passes left the limbs, so the plane's weaker hold on a sliding limb matters less: on
    # the 3 passes' outputs of the 23 dev windows 32.7 mm (1) -> 30.8 (0.1), 30.7 (0.3), 31.0 (0.5),
    # 30.9 (0).  In the tracking itself 0.3 gave 32.6 mm: better on most windows, but two lost a limb
    # for good (indian_14 from 740: 22.6 -> 45.1 mm).
    refine_tangent_weight: float = 0.3
    # ... and every pass's pose of a frame is refined, scored by the energy with the prior at
    # polish_prior_weight (data terms, limits and that prior: no smoothness; refine_candidates), the
    # frame reporting one of them (session 8: the lowest score; since session 9 chosen over the take,
    # see choice_jump_weight); False refines only the pose the data terms chose among the passes.  On
    # the 23 dev windows end to end 31.2 -> 30.1 mm, 19 windows better (on session 7's passes' outputs
    # 30.5 -> 29.7), at the refinement's cost times the passes (hcap body track ~1.3x the time).
    # Choosing by that energy but refining only the chosen pose: 30.4 mm.
    refine_every_pass: bool = True
    # ... each pass's pose refined along its own pass (the smoothness to that pass's refined frames
    # before), and the pass each frame reports chosen over the whole take (choose_passes: Viterbi):
    # the refined poses' scores plus this weight times the mean squared joint displacement (cm²)
    # between the poses reported on consecutive frames.  Frame by frame the scores of a right and
    # a wrong limb are often within noise, while a wrong limb jumps by decimetres from the frames
    # around it.  0: each frame's lowest score on its own.
    choice_jump_weight: float = 0.03
    # Joints held at the prior's mean instead of fitted: at 320x240 a hand is ~6x12 pixels, so finger
    # and thumb angles are not observable, and the zero-length hip bones (LHipJoint/RHipJoint) and the
    # second neck bone only duplicate the rotations of their neighbours.
    held_joints: tuple[str, ...] = ("LHipJoint", "RHipJoint", "Neck1", "LeftFingerBase", "LFingers", "LThumb",
                                    "RightFingerBase", "RFingers", "RThumb")
    # Correspondences farther apart than this are not the same surface (after the first frame).
    max_match_m: float = 0.25
    # The first frame starts far from the person: accept far matches and tighten them as it converges.
    first_max_match_m: float = 0.6
    # Gate of the data->model half (wider: unexplained depth must reach the model).
    data_match_m: float = 0.6
    # Residuals beyond this are down-weighted (Huber): segmentation leftovers must not drag a limb,
    # but a Kinect's noise at 4 m (sigma ~2.7 cm) must not count as an outlier (3 cm cost 15 mm MPJPE).
    huber_m: float = 0.10
    # A model vertex is visible when no other vertex splats this much nearer into its z-buffer cell
    # (cells of ~3 cm at the person's depth): about the thickness of an arm in front of the torso.
    visibility_m: float = 0.05
    # The data->model half: each depth point's offset from its closest model vertex, the component
    # along the vertex normal in full and the one along the tangent plane scaled by this (1:
    # point-to-point, 0: point-to-plane).  Point-to-plane alone lets a limb, whose normals face the
    # camera, slide sideways off its data; but the vertices it is evaluated on lie ~4 cm apart, and a
    # depth point between two of them is ~2 cm from either along the plane, so point-to-point
    # prefers poses that line vertices up with the data over the true one (see docs/body_tracking.md).
    data_tangent_weight: float = 1.0
    # "chain": the skinning's Jacobian by the product rule over the tree (rotation axes from the
    # SO(3) left Jacobian) times the terms' closed-form point derivatives, folded into the normal
    # equations per vertex; "autograd": torch.func.jacfwd of the whole residual vector (the
    # reference; ~4x slower).  Both give the same step (tested).
    jacobian: str = "chain"
    # Model vertices lower than the floor clearance plus this are left out of the model->data and
    # silhouette terms: the floor cut took their data with it, and they would pull the feet up.
    floor_margin_m: float = 0.03
    # Levenberg-Marquardt: initial damping (relative to the diagonal).
    damping: float = 1e-3
    # Predict each frame from the last two (constant velocity) rather than repeating the last pose.
    predict_velocity: bool = True
    # A frame whose ICP RMS exceeds this many times the recent median is fitted again from a fresh
    # start (see BodyTracker.track_frame); 0 (the default) turns that off: on the held-out clips it
    # changed MPJPE by 1 mm (lost arms barely raise the ICP RMS).
    recover_factor: float = 0.0
    recover_iterations: int = 15
    # Limb re-seeding (BodyTracker.reseed_limbs): an arm or leg lost in a fast move stays lost, because
    # the prior holds it where it is and the data term is a mean in which the limb's points are a few
    # percent.  It shows in the depth: the share of sampled points farther than reseed_distance_m
    # from the posed mesh is 0.1-0.8 % while tracking and 2-5.5 % with a limb lost (measured on the
    # held-out clips).  Above reseed_unexplained, each limb of reseed_limbs (a chain of three joints
    # from the one named) is tried at reseed_candidates angle vectors drawn from the prior's
    # marginal, scored by a batched approximation of the data terms (no prior: it is what holds the
    # limb), plus a few aimed at the unexplained points; the reseed_refits best are refitted, and the
    # refit that explains the data best is kept if it beats the plain fit by reseed_min_gain.
    # 0 turns it off.
    reseed_unexplained: float = 0.012
    reseed_distance_m: float = 0.08
    reseed_candidates: int = 100
    reseed_refits: int = 2          # candidates refitted, best across the limbs (first frame: see first_reseed_draws)
    reseed_min_gain: float = 0.05   # a refit must lower the data terms by this share to replace the fit
    reseed_limbs: tuple[str, ...] = ("LeftShoulder", "RightShoulder", "LeftUpLeg", "RightUpLeg")
    reseed_nearest_limbs: int = 2   # only the limbs nearest the most unexplained points are tried
    # While the depth stays unexplained and re-seeding finds nothing (a limb hidden behind the body
    # leaves the data ambiguous), it is tried again only every this many frames (see reseed_due).
    reseed_retry_every: int = 3
    # The first frame starts from the rest pose, far from a dancer's: its lost limbs are re-seeded
    # up to this many rounds (two limbs a round) while a round still explains more of the depth.
    first_reseed_rounds: int = 3
    # ... each round refits, per limb tried, the best first_reseed_draws of the prior's draws and of
    # the aimed candidates by the approximate score (a live frame: the best reseed_refits of all).  The
    # approximation ranks a raised leg's right angles below wrong ones: on the 23 dev windows' first
    # frames 3 gave 55.2 -> 49.3 mm (salsa_27 from 740: 71 -> 18 mm; none worse), 5 the same as 3,
    # at 0.85 -> 1.5 s for the first frame of a take.
    first_reseed_draws: int = 3
    # A fit that leaves more than this share of the depth unexplained has lost the body: it is fitted
    # again from a fresh start (BodyTracker.relocate); 0 turns that off.
    relocate_unexplained: float = 0.3
    # The constant-velocity start moves the root at most this far a frame (4.5 m/s at 30 fps).
    max_root_step_m: float = 0.15
    # Seed of the point subsampling (fixed: a run is reproducible).
    seed: int = 0


class FrameData(NamedTuple):
    """One frame's data as the fit reads it (:meth:`BodyTracker.frame_data`)."""

    seg: PersonSegment
    points_np: np.ndarray       # (N, 3) float32 sampled depth points (data -> model half)
    points: torch.Tensor        # the same as a tensor
    all_points: np.ndarray      # (M, 3) float32 every person point (model -> data half)
    tree: object                # scipy cKDTree of all_points
    silhouette: object          # SilhouetteEnergy or None


@dataclass
class FrameFit:
    """The result of fitting one frame."""

    q: np.ndarray          # (D,) pose vector, depth-camera frame
    energy: float          # total energy at q (with the last correspondences)
    iterations: int
    icp_rms_m: float       # RMS distance of the matched pairs as E_icp measures them (both directions)
    tracked: bool = True   # False when the frame had no person and the pose was held
    reseeded: int = 0      # 0, or 1 + the index in reseed_limbs of the limb brought back (see reseed_limbs)
    unexplained: float = float("nan")   # share of sampled depth points > reseed_distance_m from the mesh
    reseed_tried: bool = False          # limb re-seeding was tried on this frame
    relocated: bool = False             # the body was lost and found again from a fresh start (relocate)
    q_polished: np.ndarray | None = None   # (D,) q moved to the weak-prior optimum (TrackConfig.polish_prior_weight)

    @property
    def estimate(self) -> np.ndarray:
        """The pose to report: ``q_polished`` when made, else ``q`` (``q`` is what the next frame starts from)."""
        return self.q if self.q_polished is None else self.q_polished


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


def forward_kinematics_by_doubling(rotations: torch.Tensor, rest_joints: torch.Tensor, parents: torch.Tensor,
                                   root_translation: torch.Tensor) -> torch.Tensor:
    """:func:`hcap.body.lbs.forward_kinematics` by pointer doubling: the same transforms (B, J, 4, 4).

    Each joint's local transform is composed with its ancestor's ``2^k`` levels up, for
    ``k = 0, 1, ...``: after ``ceil(log2(depth + 1))`` rounds (4 for a 31-joint body, against 30
    sequential products or ~10 levels) every joint holds its global transform.  A handful of batched
    products instead of a Python loop: on a small skeleton dispatch, not arithmetic, is the cost,
    also under ``torch.func.jacfwd``.

    Example:
        >>> R = torch.eye(3).expand(1, 3, 3, 3); rest = torch.tensor([[0.0, 0, 0], [0, 1, 0], [0, 2, 0]])
        >>> G = forward_kinematics_by_doubling(R, rest, torch.tensor([-1, 0, 1]), torch.tensor([[1.0, 0, 0]]))
        >>> G[0, :, :3, 3].tolist()
        [[1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [1.0, 2.0, 0.0]]
    """
    B, J = rotations.shape[:2]
    ancestors = _doubling_plan(tuple(int(p) for p in parents.tolist()))
    rest = rest_joints.to(rotations.dtype)
    par = ancestors[0][:J]
    offsets = rest - torch.where((par < J)[:, None], rest[par.clamp(max=J - 1)], torch.zeros_like(rest))
    t = offsets.expand(B, J, 3).clone()
    t[:, 0] = t[:, 0] + root_translation
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=rotations.dtype).expand(B, J, 1, 4)
    local = torch.cat([torch.cat([rotations, t[..., None]], -1), bottom], -2)
    # Slot J is the identity: the "ancestor" of the root and beyond.
    P = torch.cat([local, torch.eye(4, dtype=rotations.dtype).expand(B, 1, 4, 4)], 1)
    for anc in ancestors:
        P = P.index_select(1, anc) @ P   # (index_select: the same gather as P[:, anc], ~3x faster)
    return P[:, :J]


def _doubling_plan(par: tuple) -> list[torch.Tensor]:
    """The ancestor ``2^k`` levels up of every joint (J + 1,) for each round (cached); J = none."""
    if par not in _PLAN_CACHE:
        J = len(par)
        anc = torch.tensor([p if p >= 0 else J for p in par] + [J])
        depth = [0] * J
        for j in range(1, J):
            depth[j] = depth[par[j]] + 1
        rounds = []
        for _ in range(max(1, math.ceil(math.log2(max(depth) + 1)))):
            rounds.append(anc)
            anc = anc[anc]
        _PLAN_CACHE[par] = rounds
    return _PLAN_CACHE[par]


_PLAN_CACHE: dict = {}


def rotation_derivatives(axis_angles: torch.Tensor) -> torch.Tensor:
    """dR/dθ (J, 3, 3, 3) of :func:`hcap.body.lbs.axis_angle_to_matrix` at axis-angles (J, 3), by
    forward-mode autograd: one pass with the three unit tangents batched (``[j, r, c, a]`` = ∂R_j[r, c]/∂θ_ja).

    Example:
        >>> d = rotation_derivatives(torch.zeros(1, 3))          # at rest: the generators of so(3)
        >>> d[0, :, :, 2].tolist()
        [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
    """
    import torch.autograd.forward_ad as fwAD

    J = axis_angles.shape[0]
    x = axis_angles.detach()[None].expand(3, J, 3).contiguous()
    tangent = torch.eye(3, dtype=x.dtype)[:, None, :].expand(3, J, 3).contiguous()
    with fwAD.dual_level():
        out = axis_angle_to_matrix(fwAD.make_dual(x, tangent))
        d = fwAD.unpack_dual(out).tangent
    return d.permute(1, 2, 3, 0)


def so3_left_jacobian(axis_angles: torch.Tensor) -> torch.Tensor:
    """The left Jacobian J_l (..., 3, 3) of SO(3) at axis-angles (..., 3): turning the axis-angle by
    ``dθ`` turns its rotation by the global angular velocity ``J_l dθ``, i.e.
    ``∂R/∂θ_a = [J_l e_a]× R`` — :func:`rotation_derivatives` in closed form, a handful of batched ops.

    ``J_l = I + (1 − cos t)/t² K + (t − sin t)/t³ K²`` with ``K = [θ]×`` and ``t = |θ|``
    (a Taylor expansion below 1e-4 rad).

    Example:
        >>> so3_left_jacobian(torch.zeros(1, 3))[0].tolist()
        [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    """
    t2 = (axis_angles * axis_angles).sum(-1, keepdim=True)[..., None]
    small = t2 < 1e-8
    t2s = torch.where(small, torch.ones_like(t2), t2)
    t = t2s.sqrt()
    b = torch.where(small, 0.5 - t2 / 24.0, (1.0 - torch.cos(t)) / t2s)
    c = torch.where(small, 1.0 / 6.0 - t2 / 120.0, (t - torch.sin(t)) / (t2s * t))
    x, y, z = axis_angles.unbind(-1)
    zero = torch.zeros_like(x)
    K = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(axis_angles.shape[:-1] + (3, 3))
    return torch.eye(3, dtype=axis_angles.dtype).expand_as(K) + b * K + c * (K @ K)


def pose_transforms(body, Q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Axis-angles (B, J, 3), local rotations (B, J, 3, 3), global transforms (B, J, 4, 4) and
    skinning transforms (B, J, 3, 4) of ``body`` at poses Q (B, D): what posing by
    :func:`skinning_design_matrix` needs, for one pose or many."""
    t, aa = split_pose(Q, body.num_joints)
    R = axis_angle_to_matrix(aa)
    G = forward_kinematics_by_doubling(R, body.rest_joints, body.parents, t)
    return aa, R, G, skinning_transforms(G, body.rest_joints)[..., :3, :]


def skinning_design_matrix(skin_weights: torch.Tensor, rest_vertices: torch.Tensor) -> torch.Tensor:
    """The (V, 4J) matrix ``Φ`` with ``posed = Φ @ A_flat`` for skin weights (V, J) and rest vertices
    (V, 3), where ``A_flat`` (4J, 3) stacks the transposed (3, 4) skinning transforms of all joints:
    linear blend skinning as one GEMM (also under ``jacfwd``) instead of a per-vertex blend of 4x4s.

    Example:
        >>> skinning_design_matrix(torch.ones(1, 1), torch.tensor([[1.0, 2.0, 3.0]])).tolist()
        [[1.0, 2.0, 3.0, 1.0]]
    """
    w = skin_weights.float()
    vh = torch.cat([rest_vertices.float(), torch.ones(len(rest_vertices), 1)], 1)
    return (w[:, :, None] * vh[:, None, :]).reshape(len(rest_vertices), -1)


def _is_plain(q: torch.Tensor) -> bool:
    """Whether ``q`` is a plain tensor: no gradient wanted and not under ``torch.func.jacfwd``."""
    return not q.requires_grad and not torch._C._functorch.is_functorch_wrapped_tensor(q)


def sparse_design(skin_weights: torch.Tensor, rest_vertices: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`skinning_design_matrix` (V, 4J) dense and as a sparse CSR tensor (what
    :meth:`SkinningJacobian.posed` takes for other vertices than its subset)."""
    import warnings

    dense = skinning_design_matrix(skin_weights, rest_vertices)
    with warnings.catch_warnings():   # "sparse CSR support is in beta": only its product with a dense matrix is used
        warnings.simplefilter("ignore", UserWarning)
        return dense, dense.to_sparse_csr()


class SkinningJacobian:
    """Posed vertices of a subset of a body's mesh and their Jacobian with respect to the pose.

    The Jacobian follows the product rule through the kinematic tree: turning joint ``j`` by
    ``dθ_ja`` turns its whole subtree about the joint by the global generator
    ``W_ja = R_p(j) (∂R_j/∂θ_ja R_jᵀ) R_p(j)ᵀ``, so a skinned vertex moves by
    ``W_ja (Σ_{k ∈ subtree(j)} w_k A_k v̂ − m_j t_j)`` with ``m_j`` its weight in the subtree.
    ``W_ja`` is the cross product with the global axis ``R_p(j) J_l(θ_j) e_a``
    (:func:`so3_left_jacobian`; :func:`rotation_derivatives` is its autograd reference).  Equal to
    ``torch.func.jacfwd`` of the skinning to float precision (tested), at a fraction of its cost.

    Args:
        body: a :class:`~hcap.body.model.SkinnedBody`.
        vertex_index: (K,) the vertices of the subset.
    """

    def __init__(self, body, vertex_index: torch.Tensor):
        self.body = body
        J = body.num_joints
        par = body.parents.tolist()
        self.parents = par
        self._parents_t = torch.tensor(par[1:])      # the parents of joints 1.. (the root has none)
        self._last = None
        subtree = torch.zeros(J, J)
        for k in range(J):
            j = k
            while j >= 0:
                subtree[j, k] = 1.0
                j = par[j]
        w = body.skin_weights[vertex_index].float()
        self.weights = w
        # subtree[j, k] = 1 when joint k is in joint j's subtree (j itself included).
        self.subtree = subtree
        self.rest_h = torch.cat([body.rest_vertices[vertex_index].float(), torch.ones(len(vertex_index), 1)], 1)
        self.phi, self.phi_csr = sparse_design(w, body.rest_vertices[vertex_index])
        # The skeleton for _plain_transforms (float64 numpy): rest joints, offsets from the parents,
        # and the pointer-doubling plan of forward_kinematics_by_doubling.
        rest = body.rest_joints.double().numpy()
        self._rest_np = rest
        self._offsets_np = rest - np.where(np.array(par)[:, None] >= 0, rest[np.maximum(par, 0)], 0.0)
        self._plan_np = [a.numpy() for a in _doubling_plan(tuple(par))]

    def transforms(self, q: torch.Tensor):
        """(axis-angles (J, 3), rotations (J, 3, 3), global transforms (J, 4, 4), skinning transforms
        (J, 3, 4)) at pose ``q`` (D,).  The last pose's are kept: a Gauss–Newton iteration needs them
        for its correspondences and its normal equations at the same pose (plain tensors only)."""
        plain = _is_plain(q)
        key = q.numpy().tobytes() if plain else None
        if key is not None and self._last is not None and self._last[0] == key:
            return self._last[1]
        out = self._plain_transforms(q.numpy()) if plain else self._transforms(q)
        if key is not None:
            self._last = (key, out)
        return out

    def _transforms(self, q: torch.Tensor):
        aa, R, G, A = pose_transforms(self.body, q[None])
        return aa[0], R[0], G[0], A[0]

    def _plain_transforms(self, q: np.ndarray):
        """:meth:`_transforms` of one pose (D,) with no gradient, in float64 numpy (returned as
        float32 tensors): on 31 joints each torch op's dispatch costs more than its arithmetic, and
        numpy's per-call cost is a fifth of it (0.16 against 0.73 ms a pose, measured in session 9;
        tested equal to :func:`pose_transforms`).  Rodrigues' formula as
        :func:`hcap.body.lbs.axis_angle_to_matrix`, the tree as :func:`forward_kinematics_by_doubling`."""
        J = len(self.parents)
        q = np.asarray(q, np.float64)
        aa = q[3:].reshape(J, 3)
        t2 = (aa * aa).sum(-1)
        small = t2 < 1e-8
        t2s = np.where(small, 1.0, t2)
        t = np.sqrt(t2s)
        a = np.where(small, 1.0 - t2 / 6.0, np.sin(t) / t)
        b = np.where(small, 0.5 - t2 / 24.0, (1.0 - np.cos(t)) / t2s)
        K = np.zeros((J, 3, 3))
        K[:, 2, 1], K[:, 0, 2], K[:, 1, 0] = aa[:, 0], aa[:, 1], aa[:, 2]
        K[:, 1, 2], K[:, 2, 0], K[:, 0, 1] = -aa[:, 0], -aa[:, 1], -aa[:, 2]
        R = np.eye(3) + a[:, None, None] * K + b[:, None, None] * (K @ K)
        # Slot J is the identity, the "ancestor" of the root (as in forward_kinematics_by_doubling).
        P = np.zeros((J + 1, 4, 4))
        P[:J, :3, :3] = R
        P[:J, :3, 3] = self._offsets_np
        P[0, :3, 3] += q[:3]
        P[:, 3, 3] = 1.0
        P[J, :3, :3] = np.eye(3)
        for anc in self._plan_np:
            P = P[anc] @ P
        G = P[:J]
        A = G[:, :3, :].copy()
        A[:, :, 3] -= np.einsum("jab,jb->ja", G[:, :3, :3], self._rest_np)
        return tuple(torch.from_numpy(x.astype(np.float32)) for x in (aa, R, G, A))

    def posed(self, q: torch.Tensor, design: tuple | None = None) -> torch.Tensor:
        """Posed positions (K, 3) at pose ``q`` (D,), differentiable; with ``design`` (from
        :func:`sparse_design`), of those vertices instead of the subset.

        A plain pose multiplies the sparse (CSR) design matrix, each vertex's few bones only (a
        dense Φ is ~90 % zeros; ~1.5-3x faster, the same positions: tested, and bit-equal on the
        benchmark's render here); autograd and ``jacfwd`` take the dense one."""
        dense, csr = (self.phi, self.phi_csr) if design is None else design
        A_flat = self.transforms(q)[3].transpose(-1, -2).reshape(-1, 3)
        return (csr if _is_plain(q) else dense) @ A_flat

    def __call__(self, q: torch.Tensor, joints: torch.Tensor | None = None,
                 rows: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Posed positions (K, 3) and their Jacobian (K, 3, D) at pose ``q`` (D,).

        ``joints`` (J',): differentiate by the root translation and these joints' angles only, giving
        (K, 3, 3 + 3 J') in the order of q (the tracker's held joints are never needed).
        ``rows`` (K',): only these vertices of the subset (K' rows out).
        """
        with torch.no_grad():
            aa, R, G, A = self.transforms(q.detach())
            rest_h, weights = ((self.rest_h, self.weights) if rows is None else
                               (self.rest_h.index_select(0, rows), self.weights.index_select(0, rows)))
            K = rest_h.shape[0]
            J = R.shape[0]
            X = (rest_h @ A.reshape(J * 3, 4).T).reshape(K, J, 3)   # each bone's image of each vertex
            wX = weights[..., None] * X                                   # (K, J, 3)
            v = wX.sum(1)
            Rg, tg = G[:, :3, :3], G[:, :3, 3]
            Rp = torch.cat([torch.eye(3)[None], Rg.index_select(0, self._parents_t)], 0)
            sub = self.subtree
            if joints is not None:
                aa, Rp, tg, sub = (x.index_select(0, joints) for x in (aa, Rp, tg, sub))
            Jn = aa.shape[0]
            # Global rotation axes (J', 3 xyz, 3 a) of each joint's three angles: Rp J_l.
            axes = Rp @ so3_left_jacobian(aa)
            # rel[j, k] = Σ_{l ∈ subtree(j)} w_kl X_kl − m_kj t_j: the part of vertex k that joint j
            # turns, relative to the joint (one (J', J) x (J, 3K) product).
            wX = wX.permute(1, 0, 2).reshape(J, K * 3)
            mass = sub @ weights.T                                         # (J', K)
            rel = (sub @ wX).reshape(Jn, K, 3) - mass[..., None] * tg[:, None]
            # d v_k / d θ_ja = axis_ja × rel_jk = [axis_ja]x rel_jk: per joint, the three axes' cross
            # products as one (3 c) x (3 i · 3 a) matrix, all vertices in one batched product (half
            # the time of the cross product written out over (K, J', 3) and stacked).
            ax, ay, az = axes[:, 0], axes[:, 1], axes[:, 2]                # (J', 3 a)
            zero = torch.zeros_like(ax)
            skew = torch.stack([zero, -az, ay, az, zero, -ax, -ay, ax, zero], 1).reshape(Jn, 3, 3, 3)   # (J', i, c, a)
            d_rot = torch.bmm(rel, skew.permute(0, 2, 1, 3).reshape(Jn, 3, 9))                       # (J', K, i·a)
            d = torch.empty(K, 3, 3 + 3 * Jn)
            d[:, :, :3] = torch.eye(3)
            d[:, :, 3:].view(K, 3, Jn, 3).copy_(d_rot.view(Jn, K, 3, 3).permute(1, 2, 0, 3))
        return v, d


def lm_step(J: torch.Tensor, r: torch.Tensor, damping: float) -> torch.Tensor:
    """The Levenberg–Marquardt step ``δ = −(JᵀJ + λ diag(JᵀJ) + εI)⁻¹ Jᵀ r`` (D,) for J (R, D), r (R,).

    Example:
        >>> J = torch.eye(2); r = torch.tensor([1.0, -2.0])
        >>> lm_step(J, r, 0.0).round(decimals=4).tolist()
        [-1.0, 2.0]
    """
    return lm_solve(J.T @ J, J.T @ r, damping)


def lm_solve(H: torch.Tensor, g: torch.Tensor, damping: float) -> torch.Tensor:
    """:func:`lm_step` from the normal equations ``H = JᵀJ`` (D, D) and ``g = Jᵀr`` (D,)."""
    diag = torch.diagonal(H)
    # The epsilon keeps directions no term sees (an unseen finger) from blowing up.
    A = H + torch.diag(damping * diag + 1e-6 * (1.0 + diag.mean()))
    return -torch.linalg.solve(A.double(), g.double()).to(H.dtype)


def facing_camera_rotation(up: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Axis-angle (3,) turning the model (Y up, facing +Z) upright along ``up`` and facing the camera
    from ``centre`` (camera-space points).

    Example:
        >>> facing_camera_rotation(np.array([0.0, -1, 0]), np.array([0.0, 0, 3])).round(4).tolist()
        [3.1416, 0.0, 0.0]
    """
    y = np.asarray(up, float) / np.linalg.norm(up)
    towards_camera = -np.asarray(centre, float)
    z = towards_camera - (towards_camera @ y) * y
    if np.linalg.norm(z) < 1e-9:
        z = np.array([0.0, 0.0, -1.0])
    z /= np.linalg.norm(z)
    x = np.cross(y, z)
    R = np.stack([x, y, z], axis=1)
    return matrix_to_axis_angle(torch.from_numpy(R)).numpy()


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


def wrap_axis_angle(aa: np.ndarray) -> np.ndarray:
    """The same rotation (3,) with angle at most π: a spinning root's axis-angle grows past 2π, where
    its limits hold it and the parametrisation degenerates.

    Example:
        >>> wrap_axis_angle(np.array([0.0, 1.5 * np.pi, 0.0]))[1].round(4)
        np.float64(-1.5708)
    """
    t = float(np.linalg.norm(aa))
    if t <= math.pi:
        return np.asarray(aa, float).copy()
    k = math.floor((t + math.pi) / (2 * math.pi))
    return np.asarray(aa, float) * (1.0 - 2 * math.pi * k / t)


def nearest_equivalent_axis_angle(aa: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Of the axis-angles ``aa + 2πk·axis`` (k integer, all one rotation), the one closest to ``ref``
    (3,): keeps the previous poses continuous across a wrap (velocity prediction, E_smooth).

    Example:
        >>> nearest_equivalent_axis_angle(np.array([0.0, -3.0, 0.0]), np.array([0.0, 3.1, 0.0])).round(4).tolist()
        [0.0, 3.2832, 0.0]
    """
    aa = np.asarray(aa, float)
    t = float(np.linalg.norm(aa))
    if t < 1e-9:
        return aa.copy()
    axis = aa / t
    cands = [aa + 2 * math.pi * k * axis for k in range(-2, 3)]
    return min(cands, key=lambda c: float(np.linalg.norm(c - ref)))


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


class BodyTracker:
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
        self._limbs = self._limb_candidates() if prior is not None and self.config.reseed_unexplained > 0 else []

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

    # -- the residual vector -------------------------------------------------------------------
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

    # -- one frame ----------------------------------------------------------------------------
    def initial_pose(self, seg: PersonSegment) -> np.ndarray:
        """Rest pose with the root at the points' centroid (pushed back ~10 cm, the body's half
        depth behind its visible front), upright on ``seg.up`` and facing the camera."""
        b = self.body
        q = np.zeros(b.pose_dim)
        c = seg.points.mean(axis=0).astype(np.float64)
        ray = c / np.linalg.norm(c)
        root = c + 0.10 * ray
        q[:3] = root - b.rest_joints[0].numpy()
        q[3:6] = facing_camera_rotation(seg.up, c)
        return q

    @property
    def sampling_state(self) -> str:
        """The state (JSON) of the generator each frame's depth points are drawn from: a resumed run
        sets it back (:meth:`BodySequence.from_state`) and draws the points the uninterrupted run drew."""
        return json.dumps(self._rng.bit_generator.state)

    @sampling_state.setter
    def sampling_state(self, state: str) -> None:
        _set_generator_state(self._rng, state)

    def _sample_points(self, seg: PersonSegment, rng: np.random.Generator | None = None) -> np.ndarray:
        n = len(seg.points)
        if n > self.config.n_points:
            return seg.points[np.sort((rng or self._rng).choice(n, self.config.n_points, replace=False))]
        return seg.points

    def track_frame(self, seg: PersonSegment, q_prev: np.ndarray | None = None, q_prev2: np.ndarray | None = None,
                    reference_rms_m: float | None = None, reseed: bool = True) -> FrameFit:
        """:meth:`fit_frame`, then (when ``reseed``; see :func:`reseed_due`) :meth:`reseed_limbs`,
        which brings back a limb lost in a fast move (on a first frame, up to ``first_reseed_rounds``
        rounds: the rest pose it starts from leaves a dancer's limbs behind); and when the fit is
        much worse than usual (its ICP RMS above ``recover_factor`` times ``reference_rms_m``, the
        recent median) a second fit from a fresh start — the fitted root with the limbs at the
        prior's mean, as on a first frame — keeping whichever explains the depth better."""
        cfg = self.config
        frame = self.frame_data(seg)
        fit = self.fit_frame(seg, q_prev, q_prev2, frame=frame)
        if reseed:
            for _ in range(1 if q_prev is not None else cfg.first_reseed_rounds):
                new = self.reseed_limbs(seg, fit, q_prev, q_prev2, frame)
                if new is fit:
                    break
                fit = new
        if q_prev is not None and cfg.relocate_unexplained > 0:
            fit = self.relocate(seg, fit, frame)
        if (q_prev is not None and reference_rms_m is not None and cfg.recover_factor > 0
                and fit.icp_rms_m > cfg.recover_factor * reference_rms_m):
            q_reset = self._held_value.double().numpy().copy()
            q_reset[:6] = fit.q[:6]
            retry = self.fit_frame(seg, q_init=q_reset)
            log.debug("recovery fit: ICP RMS %.3f -> %.3f m", fit.icp_rms_m, retry.icp_rms_m)
            fit = retry if retry.icp_rms_m < fit.icp_rms_m else fit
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

    def frame_data(self, seg: PersonSegment, rng: np.random.Generator | None = None) -> "FrameData":
        """What every iteration of a frame's fit reads: sampled points, a KD-tree of all points, the
        silhouette term.  The points are drawn with ``rng``, by default the tracker's own generator."""
        from scipy.spatial import cKDTree

        cfg = self.config
        pts_np = self._sample_points(seg, rng).astype(np.float32)
        all_pts = seg.points.astype(np.float32)
        sil = SilhouetteEnergy(seg.mask, self.camera.K, cfg.weights.silhouette) if cfg.weights.silhouette > 0 else None
        return FrameData(seg, pts_np, torch.from_numpy(pts_np), all_pts, cKDTree(all_pts), sil)

    def _matches(self, q: torch.Tensor, frame: "FrameData", gate: float, tangent_weight: float | None = None):
        """Correspondences at pose ``q`` (D,): (d2m, m2d, silhouette vertex subset, its linearisation);
        the data->model pairs carry ``tangent_weight`` (default: the config's ``data_tangent_weight``)."""
        from scipy.spatial import cKDTree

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

    # -- limb re-seeding ----------------------------------------------------------------------
    def unexplained_points(self, frame: FrameData, q: np.ndarray) -> np.ndarray:
        """(N,) bool: which of the frame's sampled depth points lie farther than ``reseed_distance_m``
        from the model's mesh posed at ``q`` (D,) — a lost limb leaves its points unexplained."""
        from scipy.spatial import cKDTree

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
        from scipy.spatial import cKDTree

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
        iters = (cfg.first_iterations if q_init is None else cfg.recover_iterations) if first else cfg.iterations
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
            for _ in range(4):
                q_new = q.clone()
                q_new.index_add_(0, free, lm_solve(H, g, lam))
                e1 = float(fn(q_new).square().sum())
                if e1 <= e0:
                    q = q_new
                    lam = max(lam / 3, 1e-6)
                    energy = e1
                    break
                lam = min(lam * 10, 1e4)
            else:
                energy = e0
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

    # -- a sequence ---------------------------------------------------------------------------
    def fit(self, segments, q_start: np.ndarray | None = None) -> "BodyTracker":
        """Track an iterable of :class:`PersonSegment` (None for a frame without a person; frames
        before the first person hold the pose it reports, as :func:`track_folder` holds them).

        ``q_start`` (K, D): poses of the frames just before (to resume a run, approximately: an exact
        resume goes on from a :meth:`BodySequence.state` with :meth:`BodySequence.from_state`, as
        :func:`track_folder` and ``hcap capture`` do), else None.  With
        ``passes`` > 1 (and no ``q_start``: a whole take) the take is tracked again, backwards first
        (:func:`pass_plan`), and each frame keeps the best pass's fit (:class:`TrackingPass`);
        ``pass_index_`` (F,) says which pass each frame's fit is from (0: the first, forward).  Then
        (a whole take) each reported pose is refined (:meth:`refine`; ``fits_[i].estimate``), or with
        ``refine_every_pass`` every pass's pose of each frame refined along its pass
        (:meth:`refine_candidates`) and the passes reported chosen over the take
        (:func:`choose_passes`; in ``pass_index_``), as :func:`track_folder` does.
        """
        segments = list(segments)
        seq = BodySequence(self, q_start)
        D = self.body.pose_dim
        # (a take that starts before the person is in view: no pose yet, filled in at the end)
        fits = [_no_pose(D) if seg is None and seq.q_prev is None else seq.step(seg) for seg in segments]
        lead = _first_with_person([f.tracked for f in fits])
        if fits and lead == len(fits):
            raise ValueError("no frame has a person")
        chosen = np.zeros(len(fits), np.int64)
        # Each pass's fit of each frame (None where it saw no person): the refinement's candidates.
        candidates = [[f if f.tracked else None for f in fits]]
        if q_start is None and len(fits) > 1:
            compare = not self._chooses_over_take(self.config.passes)
            for p, (order, seed) in enumerate(pass_plan(self.config.passes, len(fits), self.config.seed), start=1):
                other = TrackingPass(pass_tracker(self, seed))
                candidates.append([None] * len(fits))
                for i in order:
                    fit = other.step(i, segments[i], fits[i].estimate, fits[i].tracked, compare)
                    if other.last is not None and other.last.tracked:
                        candidates[p][i] = other.last
                    if fit is not None:
                        fits[i], chosen[i] = fit, p
        if q_start is None and self._chooses_over_take(len(candidates)):
            # Every pass's pose of each frame refined along its own pass, then the passes reported
            # chosen over the whole take (choose_passes), as track_folder does.
            P, F, D = len(candidates), len(fits), self.body.pose_dim
            refined, scores = np.zeros((P, F, D)), np.full((P, F), np.inf)
            for i, seg in enumerate(segments):
                if seg is None or not fits[i].tracked:
                    continue
                seen = [p for p in range(P) if candidates[p][i] is not None]
                qs, sc = self.refine_candidates(seg, [candidates[p][i].estimate for p in seen],
                                                [_own_previous(refined[p], scores[p], i) for p in seen], key=i)
                refined[seen, i], scores[seen, i] = qs, sc
            choice = self.choose_passes(refined, scores)
            for i in np.flatnonzero(choice >= 0):
                p = int(choice[i])
                fits[i], chosen[i] = replace(candidates[p][i], q_polished=refined[p, i]), p
        elif q_start is None and self.config.refine_iterations > 0:
            for i, seg in enumerate(segments):
                if seg is not None and fits[i].tracked:
                    prev = (fits[i - 1].estimate if i > lead else None, fits[i - 2].estimate if i > lead + 1 else None)
                    fits[i] = replace(fits[i], q_polished=self.refine(seg, fits[i].estimate, *prev))
        for i in range(lead):
            fits[i] = replace(fits[i], q=fits[lead].q.copy(), q_polished=fits[lead].estimate.copy())
        self.poses_ = np.stack([f.estimate for f in fits]) if fits else np.zeros((0, self.body.pose_dim))
        self.fits_ = fits
        self.pass_index_ = chosen
        return self

    def joints(self, poses: np.ndarray) -> np.ndarray:
        """Joint positions (F, J, 3), depth-camera frame, of poses (F, D)."""
        with torch.no_grad():
            q = torch.from_numpy(np.asarray(poses, np.float32))
            return self.body(q).joints.double().numpy()


def _set_generator_state(rng: np.random.Generator, state: str) -> None:
    """Set ``rng`` to ``state`` (JSON of a ``bit_generator.state``); ValueError when it is not one."""
    try:
        rng.bit_generator.state = json.loads(str(state))
    except (ValueError, TypeError, KeyError) as exc:
        raise ValueError(f"not a state of a {type(rng.bit_generator).__name__} generator: {exc}") from None


class RecentFit(NamedTuple):
    """What a :class:`BodySequence` keeps of each recent fit: limb re-seeding's retry schedule
    (:func:`reseed_due`) and the recovery's reference ICP RMS read these."""

    tracked: bool
    icp_rms_m: float
    reseed_tried: bool
    reseeded: int

    @classmethod
    def of(cls, fit: FrameFit) -> "RecentFit":
        return cls(bool(fit.tracked), float(fit.icp_rms_m), bool(fit.reseed_tried), int(fit.reseeded))


class BodySequence:
    """What tracking one take carries from frame to frame: the two tracked poses (``FrameFit.q``) the
    next fit starts from, and the recent fits (limb re-seeding's retry schedule, :func:`reseed_due`,
    and the recovery's reference ICP RMS).  The one loop ``hcap body track``, ``hcap capture``,
    :meth:`BodyTracker.fit` and the benchmark share.  :meth:`state` and :meth:`from_state` carry all
    of it, with the tracker's point sampling, across an interrupted run.

    Args:
        tracker: the :class:`BodyTracker`.
        q_start: (K, D) the poses to go on from (to resume a run): a sequence's :attr:`history`, or
            the tracked poses of the frames just before; None to start a take.
        reseed: limb re-seeding on later frames when due; the first frame is always re-seeded (the
            rest pose it starts from leaves a dancer's raised arm by the body).
        last_estimate: (D,) the last reported pose (``FrameFit.estimate``) of a resumed run, which a
            frame without a person holds; ``q_start[-1]`` when None.

    ``last_estimate`` is the reported pose of the last frame stepped.
    """

    window = 30   # fits kept: the reference RMS's window (re-seeding looks at fewer)

    def __init__(self, tracker: BodyTracker, q_start: np.ndarray | None = None, reseed: bool = True,
                 last_estimate: np.ndarray | None = None):
        self.tracker = tracker
        self.reseed = reseed
        self.q_prev = self.q_prev2 = None
        self.last_estimate = None if last_estimate is None else np.asarray(last_estimate, dtype=np.float64)
        self.recent: list[RecentFit] = []
        if q_start is not None and len(q_start):
            q_start = np.asarray(q_start, dtype=np.float64)
            self.q_prev = q_start[-1]
            self.q_prev2 = q_start[-2] if len(q_start) > 1 else None
            if self.last_estimate is None:
                self.last_estimate = self.q_prev

    @property
    def history(self) -> np.ndarray:
        """(K, D), K <= 2: the poses the next frame starts from, oldest first (``q_start`` resumes them):
        the last two tracked poses, the older one with the angles of a limb the last frame re-seeded
        (all of it after a relocation) set to the newer one's (see :meth:`step`)."""
        D = self.tracker.body.pose_dim
        return np.asarray([q for q in (self.q_prev2, self.q_prev) if q is not None], dtype=np.float64).reshape(-1, D)

    STATE_KEYS = ("history", "last_estimate", "recent", "sampling")

    def state(self) -> dict[str, np.ndarray]:
        """What the next frames' fits depend on, as arrays (a checkpoint saves them;
        :meth:`from_state` goes on exactly as this sequence would): ``history`` (K, D) (see
        :attr:`history`), ``last_estimate`` (1 or 0, D), ``recent`` (R, 4) the recent fits'
        :class:`RecentFit` fields, and ``sampling`` the tracker's :attr:`BodyTracker.sampling_state`
        (a 0-d string array)."""
        D = self.tracker.body.pose_dim
        last = np.zeros((0, D)) if self.last_estimate is None else self.last_estimate.reshape(1, D)
        recent = np.array([tuple(r) for r in self.recent], dtype=np.float64).reshape(-1, 4)
        return {"history": self.history, "last_estimate": last, "recent": recent,
                "sampling": np.array(self.tracker.sampling_state)}

    @classmethod
    def check_state(cls, state, pose_dim: int) -> str | None:
        """Why ``state`` (the arrays of :meth:`state`) cannot be resumed from for a body of ``pose_dim``
        pose entries, or None when it can."""
        missing = [k for k in cls.STATE_KEYS if k not in state]
        if missing:
            return f"it lacks {', '.join(missing)}"
        history, last, recent = (np.asarray(state[k]) for k in ("history", "last_estimate", "recent"))
        if history.ndim != 2 or history.shape[1] != pose_dim or len(history) > 2:
            return f"history has shape {list(history.shape)}, expected (K <= 2, {pose_dim})"
        if last.ndim != 2 or last.shape[1] != pose_dim or len(last) > 1:
            return f"last_estimate has shape {list(last.shape)}, expected (0 or 1, {pose_dim})"
        if recent.ndim != 2 or recent.shape[1] != 4 or len(recent) > cls.window:
            return f"recent has shape {list(recent.shape)}, expected (R <= {cls.window}, 4)"
        try:
            _set_generator_state(np.random.default_rng(), state["sampling"])
        except ValueError as exc:
            return f"sampling: {exc}"
        return None

    @classmethod
    def from_state(cls, tracker: BodyTracker, state, reseed: bool = True) -> "BodySequence":
        """The sequence :meth:`state` saved, on ``tracker`` (its point sampling set back too).  Raises
        ValueError saying what does not fit (:meth:`check_state`)."""
        why = cls.check_state(state, tracker.body.pose_dim)
        if why is not None:
            raise ValueError(f"not a body sequence's state: {why}")
        last = np.asarray(state["last_estimate"], dtype=np.float64)
        seq = cls(tracker, np.asarray(state["history"], dtype=np.float64), reseed=reseed,
                  last_estimate=last[0] if len(last) else None)
        seq.recent = [RecentFit(bool(t), float(r), bool(tried), int(limb)) for t, r, tried, limb in state["recent"]]
        tracker.sampling_state = str(state["sampling"])
        return seq

    def step(self, seg: PersonSegment | None) -> FrameFit:
        """Fit the next frame's person ``seg``; None (no person) holds the last pose (``tracked``
        False), which then counts as a still frame.  Raises ValueError when the first frame has none."""
        if seg is None:
            if self.q_prev is None:
                raise ValueError("no pose to hold: the first frame has no person")
            fit = FrameFit(q=self.q_prev.copy(), energy=float("nan"), iterations=0, icp_rms_m=float("nan"),
                           tracked=False, q_polished=None if self.last_estimate is None else self.last_estimate.copy())
        else:
            cfg = self.tracker.config
            first = self.q_prev is None
            reseed = first or (self.reseed and reseed_due(self.recent, cfg.reseed_retry_every))
            fit = self.tracker.track_frame(seg, self.q_prev, self.q_prev2, _reference_rms(self.recent), reseed=reseed)
        self.recent = self.recent[-(self.window - 1):] + [RecentFit.of(fit)]
        self.q_prev2, self.q_prev = self.q_prev, fit.q
        if self.q_prev2 is not None and (fit.relocated or fit.reseeded):
            # A limb re-seeding brought back (or the whole body, found again) jumped to its pose: the
            # next frame's constant-velocity start and smoothness term would throw it on by as much
            # again.  No velocity across the jump (on the 23 dev windows, session 10: 28.0 -> 27.9 mm,
            # median 27.3 -> 26.6, 13 windows better).
            q2 = np.array(self.q_prev2, dtype=np.float64)
            cols = slice(None) if fit.relocated else self.tracker._limbs[fit.reseeded - 1].columns.numpy()
            q2[cols] = fit.q[cols]
            self.q_prev2 = q2
        self.last_estimate = fit.estimate
        return fit


class TrackingPass:
    """Another pass over a take for offline tracking (``TrackConfig.passes``): its frames in either
    order through a :class:`BodySequence` of its own, each frame's fit kept where it explains the
    depth better than the pose reported so far (:meth:`BodyTracker.choose_pose`).

    ``state``: this pass's sequence's :meth:`BodySequence.state` when resuming it.
    """

    def __init__(self, tracker: "BodyTracker", state: dict | None = None):
        self.sequence = BodySequence(tracker) if state is None else BodySequence.from_state(tracker, state)
        self.last: FrameFit | None = None   # this pass's fit of the last frame stepped (None: no person)

    def step(self, index: int, seg: PersonSegment | None, reported_pose: np.ndarray,
             reported_tracked: bool = True, compare: bool = True) -> "FrameFit | None":
        """This pass's fit of frame ``index`` (person ``seg``, None for none) when it is the better
        one, else None (``reported_pose`` (D,), from the earlier passes, stays); ``last`` is the fit
        either way.  ``compare`` False: the passes are chosen later, over the whole take
        (:func:`choose_passes` after the refinement), which replaces every reported pose it refines;
        the fit is then returned only where the earlier passes held a pose (no comparison made)."""
        seq = self.sequence
        self.last = None
        if seg is None:
            if seq.q_prev is not None:
                seq.step(None)       # held, as the first pass holds
            return None
        fit = self.last = seq.step(seg)
        if not reported_tracked:     # the earlier passes held a pose here; this one saw a person
            return fit
        if not compare:
            return None
        return fit if seq.tracker.choose_pose(seg, [reported_pose, fit.estimate], key=index) == 1 else None


def pass_plan(passes: int, n_frames: int, seed: int) -> list[tuple[list[int], int]]:
    """The frames (in order) and the seed of each pass after the first (``TrackConfig.passes``):
    backward, forward, backward, ... with the seed raised by one every two passes.

    Example:
        >>> [(frames[0], s) for frames, s in pass_plan(4, 3, seed=0)]
        [(2, 0), (0, 1), (2, 1)]
    """
    plan = []
    for p in range(1, max(1, int(passes))):
        order = list(range(n_frames - 1, -1, -1)) if p % 2 else list(range(n_frames))
        plan.append((order, int(seed) + p // 2))
    return plan


def pass_tracker(tracker: "BodyTracker", seed: int) -> "BodyTracker":
    """``tracker`` itself for its own seed, else a tracker like it with that seed (its own point
    sampling and re-seeding draws: the diversity another pass needs)."""
    if seed == tracker.config.seed:
        return tracker
    return BodyTracker(tracker.body, tracker.camera, tracker.prior, replace(tracker.config, seed=seed))


def _reference_rms(fits, window: int = 30, min_frames: int = 5) -> float | None:
    """Median ICP RMS of the last ``window`` tracked frames (None before ``min_frames`` of them)."""
    vals = [f.icp_rms_m for f in fits if f.tracked]
    vals = [v for v in vals[-window:] if v is not None and np.isfinite(v)]
    return float(np.median(vals)) if len(vals) >= min_frames else None


# -- whole recordings ------------------------------------------------------------------------------
def reseed_due(recent_fits, retry_every: int) -> bool:
    """Whether the next frame may try limb re-seeding: not while one of the last ``retry_every - 1``
    frames tried it in vain (the limb is then usually hidden and the data cannot place it; trying
    every frame would cost ~50 ms each)."""
    k = max(0, int(retry_every) - 1)
    return not any(f.reseed_tried and not f.reseeded for f in (list(recent_fits)[-k:] if k else []))


def _own_previous(refined: np.ndarray, scores: np.ndarray, i: int) -> tuple:
    """A pass's refined poses of frames ``i - 1`` and ``i - 2`` (``refined`` (F, D)), each None where
    that frame was not refined (``scores`` (F,) not finite, or before the first frame)."""
    return tuple(refined[j] if j >= 0 and np.isfinite(scores[j]) else None for j in (i - 1, i - 2))


def choose_passes(scores: np.ndarray, joints: np.ndarray, jump_weight: float) -> np.ndarray:
    """The candidate (pass) reported for each frame (F,): the path through the frames that minimises
    the candidates' scores plus ``jump_weight`` times the mean squared joint displacement (cm²)
    between the candidates reported on consecutive frames (Viterbi, exact).

    Args:
        scores: (P, F) each candidate's score (lower is better; ``inf``: no candidate).  A frame
            without any finite score has none to report (-1) and breaks the path: the frames on
            either side are not compared.
        joints: (P, F, J, 3) each candidate's joint positions in metres.
        jump_weight: 0 chooses each frame's lowest score on its own.

    Frame by frame the scores of the right limb and of a wrong one are often within noise of each
    other, while a wrong limb jumps by decimetres from the frames around it (see
    ``TrackConfig.choice_jump_weight``).

    Example:
        >>> scores = np.array([[1.0, 1.0, 1.0], [1.1, 0.9, 1.1]])        # pass 1 wins frame 1 alone
        >>> joints = np.zeros((2, 3, 1, 3)); joints[1, :, 0, 0] = 0.3      # ... where pass 1 is 30 cm off
        >>> choose_passes(scores, joints, 0.0).tolist(), choose_passes(scores, joints, 0.01).tolist()
        ([0, 1, 0], [0, 0, 0])
    """
    scores = np.asarray(scores, dtype=np.float64)
    joints = np.asarray(joints, dtype=np.float64)
    if scores.ndim != 2 or joints.shape[:2] != scores.shape or joints.ndim != 4 or joints.shape[-1] != 3:
        raise ValueError(f"scores must have shape (P, F) and joints (P, F, J, 3), got {scores.shape} and {joints.shape}")
    P, F = scores.shape
    choice = np.full(F, -1, dtype=np.int64)
    ok = np.isfinite(scores)
    back = np.zeros((F, P), dtype=np.int64)   # back[f, p]: the candidate before p on the best path to it
    cost = None                               # the best path's cost ending in each candidate of frame f
    for f in range(F + 1):
        if f < F and ok[:, f].any():
            u = np.where(ok[:, f], scores[:, f], np.inf)
            if cost is None:
                cost, first = u, f
            else:
                jump = ((joints[:, f, None] - joints[None, :, f - 1]) ** 2).sum(-1).mean(-1) * 1e4   # (P, P before)
                total = cost[None, :] + jump_weight * jump
                back[f] = np.argmin(total, axis=1)
                cost = u + total[np.arange(P), back[f]]
            continue
        if cost is not None:   # a stretch of frames with candidates ended at f - 1: trace it back
            k = int(np.argmin(cost))
            for g in range(f - 1, first - 1, -1):
                choice[g] = k
                k = int(back[g, k])
        cost = None
    return choice


def smooth_poses(poses: np.ndarray, sigma_frames: float) -> np.ndarray:
    """Poses (F, 3 + 3J) smoothed over time by a Gaussian of ``sigma_frames`` (zero phase: offline).

    The root translation is filtered as it is; each rotation as a unit quaternion, signs made
    continuous first (q and -q are the same rotation), the filtered quaternion normalised.  Frame
    by frame the fit carries the depth's noise into the joints; a Gaussian of one frame (at 30 fps)
    averages it out without the lag of a wider one (see ``TrackConfig.output_smoothing_frames``).

    Example:
        >>> q = np.zeros((5, 6)); q[:, 4] = [0.0, 0.2, 0.0, 0.2, 0.0]     # a jittering yaw
        >>> smooth_poses(q, 1.0)[:, 4].round(3).tolist()
        [0.049, 0.091, 0.097, 0.091, 0.049]
        >>> bool(np.array_equal(smooth_poses(q, 0.0), q))
        True
    """
    from scipy.ndimage import gaussian_filter1d
    from scipy.spatial.transform import Rotation

    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 2 or (poses.shape[1] - 3) % 3:
        raise ValueError(f"poses must have shape (F, 3 + 3J), got {poses.shape}")
    if not sigma_frames > 0 or len(poses) < 2:
        return poses.copy()
    F = len(poses)
    out = poses.copy()
    out[:, :3] = gaussian_filter1d(poses[:, :3], sigma_frames, axis=0, mode="nearest")
    aa = poses[:, 3:].reshape(F, -1, 3)
    quat = Rotation.from_rotvec(aa.reshape(-1, 3)).as_quat().reshape(F, -1, 4)
    flips = np.sign(np.einsum("fjk,fjk->fj", quat[1:], quat[:-1]))
    flips[flips == 0] = 1.0
    quat[1:] *= np.cumprod(flips, axis=0)[..., None]
    quat = gaussian_filter1d(quat, sigma_frames, axis=0, mode="nearest")
    quat /= np.linalg.norm(quat, axis=-1, keepdims=True)
    out[:, 3:] = Rotation.from_quat(quat.reshape(-1, 4)).as_rotvec().reshape(F, -1)
    return out


def world_from_camera(floor) -> np.ndarray:
    """4x4 transform from depth-camera space to a Y-up world on the floor (for BVH output).

    The world's origin is the floor point below the camera, Y its normal, Z points from the scene
    back to the camera (a person facing the camera faces +Z, as a BVH rest pose does).  Without a
    floor, the camera's frame turned upright (Y = −y_cam).

    Example:
        >>> from hcap.body.depth import FloorPlane
        >>> M = world_from_camera(FloorPlane(np.array([0.0, -1.0, 0.0]), 1.2))
        >>> (M @ [0.0, 0.0, 3.0, 1.0]).round(3).tolist()       # 3 m in front, at camera height
        [0.0, 1.2, -3.0, 1.0]
    """
    if floor is not None:
        y = np.asarray(floor.normal, float)
        origin = -float(floor.offset) * y
    else:
        y = np.array([0.0, -1.0, 0.0])
        origin = np.zeros(3)
    back = np.array([0.0, 0.0, -1.0])
    z = back - (back @ y) * y
    z /= np.linalg.norm(z)
    x = np.cross(y, z)
    M = np.eye(4)
    M[:3, :3] = np.stack([x, y, z])
    M[:3, 3] = -M[:3, :3] @ origin
    return M


def _fingerprint(files, camera: Camera, config: TrackConfig, body_name: str, prior_name: str) -> str:
    import dataclasses
    import hashlib
    import json

    # The frames' names (not their times: a run stopped by a broken frame resumes once it is
    # replaced), the camera, the settings, the body and the prior.
    h = hashlib.sha256()
    for f in files:
        h.update(f"{f.name};".encode())
    h.update(json.dumps(camera.to_dict(), sort_keys=True).encode())
    h.update(json.dumps(dataclasses.asdict(config), sort_keys=True, default=str).encode())
    h.update(f"{body_name}|{prior_name}".encode())
    return h.hexdigest()[:16]


def _read_checkpoint(path, fingerprint: str, pose_dim: int, n_files: int, meta_keys: tuple, n_passes: int,
                     cand_keys: tuple, image_hw: tuple) -> dict | None:
    """The arrays of ``track_folder``'s checkpoint when it can be resumed from, else None with a warning
    saying why (another input or other settings, a truncated or incomplete file, one from an earlier
    version): the run then starts from frame 0 and overwrites it, as an interrupted run must never
    stop a new one."""
    from hcap.errors import InputError
    from hcap.io.arrays import read_npz

    sequence_keys = tuple("sequence_" + k for k in BodySequence.STATE_KEYS)
    try:
        z = read_npz(path, "a body-tracking checkpoint",
                     required=("fingerprint", "q", "q_track", "previous_mask", *meta_keys, *sequence_keys, "cand_q",
                               *("cand_" + k for k in cand_keys)))
    except InputError as exc:
        log.warning("%s; starting from frame 0", exc)
        return None
    if str(z["fingerprint"]) != fingerprint:
        log.warning("%s is from another input or other settings; starting from frame 0", path)
        return None
    n = len(z["q"])
    shapes_ok = (z["q"].shape == (n, pose_dim) and n <= n_files and all(len(z[k]) == n for k in meta_keys)
                 and z["q_track"].shape == (n, pose_dim)
                 and z["cand_q"].shape == (n_passes, n, pose_dim) and all(z["cand_" + k].shape == (n_passes, n)
                                                                          for k in cand_keys))
    if "pass_index" in z:   # a later stage under way: all frames were tracked once
        shapes_ok = shapes_ok and n == n_files and "pass_done" in z and 0 <= int(z["pass_done"]) <= n
    if not shapes_ok:
        log.warning("%s: its arrays disagree in length (an incomplete write?); starting from frame 0", path)
        return None

    def state(prefix):
        return {k: z[prefix + k] for k in BodySequence.STATE_KEYS if prefix + k in z}

    # the first pass's sequence, and a later pass's (before the refinement: TrackConfig.passes)
    why = BodySequence.check_state(state("sequence_"), pose_dim)
    refine_stage = n_passes if n_files > 1 else 1
    if why is None and "pass_index" in z and int(z["pass_index"]) < refine_stage:
        why = BodySequence.check_state(state("pass_"), pose_dim)
    if why is None:
        from hcap.body.depth import saved_silhouette_problem

        why = saved_silhouette_problem(z["previous_mask"], image_hw)
    if why is not None:
        log.warning("%s: %s; starting from frame 0", path, why)
        return None
    return z


def track_folder(depth_dir, intrinsics, out_dir, body="default", prior="default", config_path=None,
                 scale_m: float | None = None, select: str | None = None, fps: float = 30.0,
                 max_frames: int | None = None, restart: bool = False, checkpoint_every: int = 25,
                 passes: int | None = None, realtime: bool = False, pattern: str = "*") -> dict:
    """Track a folder of uint16 depth frames; write ``joints.npy``, ``pose.npz``, ``motion.bvh`` to ``out_dir``.

    Offline: ``TrackConfig.passes`` passes over the frames (forward, backward, forward with another
    seed, ...), then the refinement (``refine_iterations``; with ``refine_every_pass`` of every pass's
    pose of a frame, along its pass, the pass each frame reports chosen over the take by
    :func:`choose_passes`) and the smoothing over time (``output_smoothing_frames``); ``passes``
    overrides the config's; ``pattern`` picks the depth files of the folder (a glob, default all
    images: a folder that also holds the colour images needs one).

    ``realtime``: the live tracker instead, what ``hcap capture`` runs and the frame-rate target is
    measured on: one forward pass, no refinement and no smoothing over time, so each frame's pose
    comes from that frame and the ones before it; a worker process segments the frames ahead of the
    fit (:class:`~hcap.body.depth.SegmentWorker`).  It is ~20x faster and less accurate (see
    docs/body_tracking.md, "Measured").

    A checkpoint (``out_dir/track_checkpoint.npz``, written atomically every ``checkpoint_every``
    frames) lets an interrupted run resume from its last finished frame, when the input, the
    intrinsics, the body, the prior and the settings are the same.
    """
    import dataclasses
    import json
    from pathlib import Path

    from tqdm import tqdm

    from hcap.body.depth import SegmentWorker, previous_person, segment_take
    from hcap.body.fusion import list_depth_files
    from hcap.body.model import SkinnedBody
    from hcap.config import load_config
    from hcap.errors import InputError
    from hcap.io.atomic import atomic_path, save_npz_atomic

    out = Path(out_dir)
    camera = Camera.load(intrinsics)
    files = list_depth_files(depth_dir, pattern)
    if max_frames is not None:
        if max_frames <= 0:
            raise InputError("--frames", f"must be positive, got {max_frames}")
        files = files[:max_frames]
    cfg = load_config(TrackConfig, config_path)
    if scale_m is not None:
        if not scale_m > 0:
            raise InputError("--scale-m", f"must be positive, got {scale_m}")
        cfg.depth.scale_m = float(scale_m)
    if select is not None:
        cfg.depth.select = select
    if passes is not None:
        cfg.passes = passes
    if realtime:
        if passes not in (None, 1):
            raise InputError("--passes", f"--realtime tracks in one forward pass; got --passes {passes}")
        cfg.passes, cfg.refine_iterations, cfg.output_smoothing_frames = 1, 0, 0.0
    if not (isinstance(cfg.passes, int) and cfg.passes >= 1):
        raise InputError("--passes" if passes is not None else (config_path or "passes"),
                         f"passes must be a whole number >= 1, got {cfg.passes!r}")
    if not (isinstance(cfg.refine_iterations, int) and cfg.refine_iterations >= 0):
        raise InputError(config_path or "refine_iterations",
                         f"refine_iterations must be a whole number >= 0, got {cfg.refine_iterations!r}")
    if not fps > 0:
        raise InputError("--fps", f"must be positive, got {fps}")
    skinned = SkinnedBody.load(body)
    prior_energy = None
    if str(prior) != "none":
        from hcap.body.energies import PosePriorEnergy
        from hcap.body.prior import PosePrior

        pp = PosePrior.load(prior)
        pp.check_body(skinned)
        prior_energy = PosePriorEnergy.from_pose_prior(pp)
    try:
        tracker = BodyTracker(skinned, camera, prior_energy, cfg)
    except ValueError as exc:   # settings the body cannot take (a re-seeding limb it does not have)
        raise InputError(config_path if config_path is not None else "the tracker's settings", str(exc)) from None
    D = skinned.pose_dim
    fp = _fingerprint(files, camera, cfg, str(body), str(prior))
    ckpt = out / "track_checkpoint.npz"
    q_done = np.zeros((0, D))
    q_track_done = q_done   # the tracked poses (FrameFit.q) behind the reported ones (see TrackConfig polish)
    sequence_state = None   # the first pass's BodySequence.state when checkpointed
    meta = {"tracked": [], "energy": [], "icp_rms_m": [], "reseeded": [], "unexplained": [], "relocated": [], "head": [],
            "pass": []}   # per frame, of the fit reported: which pass it is from (TrackConfig.passes)
    # Each pass's pose and record of each frame: the refinement's candidates (TrackConfig.refine_every_pass).
    n_passes = max(1, cfg.passes)
    cand_keys = ("tracked", "energy", "icp_rms_m", "reseeded", "unexplained", "relocated")
    cand_q = np.zeros((n_passes, len(files), D))
    cand = {k: np.zeros((n_passes, len(files))) for k in cand_keys}
    # ... and the refinement's score of each pass's refined pose (inf: not refined; choose_passes).
    cand["score"] = np.full((n_passes, len(files)), np.inf)
    floor = None
    # The later stages (TrackConfig.passes, then the refinement): the one under way (1, 2, ...; 0 before
    # them), the frames it finished and (a later pass) its BodySequence.state.
    pass_index, pass_done, pass_state = 0, 0, None
    # The silhouette of the last frame the stage under way read: a resumed stage cuts its next frame
    # with it, as the uninterrupted run did (an empty array: that frame had no person).
    previous_mask = np.zeros((0, 0), bool)
    if ckpt.is_file() and not restart:
        z = _read_checkpoint(ckpt, fp, D, len(files), tuple(meta), n_passes, tuple(cand), camera.size[::-1])
        if z is not None:
            q_done = z["q"]
            q_track_done = z["q_track"]
            sequence_state = {k: z["sequence_" + k] for k in BodySequence.STATE_KEYS}
            previous_mask = z["previous_mask"]
            for k in meta:
                meta[k] = list(z[k])
            if "floor" in z and z["floor"].size == 4:
                from hcap.body.depth import FloorPlane

                floor = FloorPlane(z["floor"][:3].astype(float), float(z["floor"][3]))
            if "pass_index" in z:
                pass_index, pass_done = int(z["pass_index"]), int(z["pass_done"])
                if "pass_history" in z:
                    pass_state = {k: z["pass_" + k] for k in BodySequence.STATE_KEYS}
            n = len(q_done)
            cand_q[:, :n] = z["cand_q"]
            for k in cand:
                cand[k][:, :n] = z["cand_" + k]
            if pass_index:
                stage = f"pass {pass_index + 1} of {cfg.passes}" if pass_index < max(1, cfg.passes) else "the refinement"
                log.info("resuming %s after %d of its frames (%s)", stage, pass_done, ckpt)
            else:
                log.info("resuming from frame %d of %d (%s)", len(q_done), len(files), ckpt)
    start = len(q_done)
    poses = [q for q in q_done]
    tracked_poses = [q for q in q_track_done]
    # (its sampling and re-seeding schedule too: a resumed run gives the uninterrupted one's poses)
    seq = BodySequence(tracker) if sequence_state is None else BodySequence.from_state(tracker, sequence_state)

    def save_checkpoint(last_segment, sequence=None):
        # last_segment: the last frame the stage under way read (PersonSegment or None); sequence: a
        # later pass's BodySequence.
        extra = {"sequence_" + k: v for k, v in seq.state().items()}
        if pass_index:   # a later stage's progress (what it changed is already in poses/meta)
            extra.update(pass_index=np.array(pass_index), pass_done=np.array(pass_done))
            if sequence is not None:
                extra.update({"pass_" + k: v for k, v in sequence.state().items()})
        n = len(poses)
        save_npz_atomic(ckpt, fingerprint=np.array(fp), q=np.asarray(poses).reshape(-1, D),
                        q_track=np.asarray(tracked_poses).reshape(-1, D),
                        floor=np.array([] if floor is None else [*floor.normal, floor.offset]),
                        previous_mask=np.zeros((0, 0), bool) if last_segment is None else last_segment.mask,
                        **{k: np.asarray(v, dtype=np.float64) for k, v in meta.items()}, **extra,
                        cand_q=cand_q[:, :n], **{"cand_" + k: v[:, :n] for k, v in cand.items()})

    def take(order, done: int):
        # The frames order[done:] as segment_take cuts them (the floor found once, each frame from the
        # previous one's segment, None without a person); a resumed stage goes on from the silhouette
        # its checkpoint saved of the frame before them.
        previous = None
        if 0 < done < len(order):
            previous = previous_person(files[order[done - 1]], camera, cfg.depth, previous_mask, order[done - 1])
        if realtime and done < len(order):   # (its one stage: the frames segmented ahead, beside the fit)
            return SegmentWorker(files, camera, cfg.depth, floor, previous, order[done:])
        return segment_take(files, camera, cfg.depth, floor, previous, order[done:])

    first_missing = None   # why the first frame without a person had none
    first_pass = take(range(len(files)), start)
    try:
        for frame in tqdm(first_pass, desc="track", unit="frame", initial=start, total=len(files),
                          disable=None):
            i, seg = frame.index, frame.segment
            if seg is None:
                log.warning("%s; %s", frame.no_person, "holding the previous pose" if seq.q_prev is not None
                            else "the frame will hold the first pose found")
                first_missing = first_missing or frame.no_person
            elif floor is None:
                floor = seg.floor   # (the camera stands still: the floor found once serves every later frame)
            # (a take that starts before the person is in view: no pose yet, filled in after the pass)
            fit = _no_pose(D) if seg is None and seq.q_prev is None else seq.step(seg)
            poses.append(fit.estimate)
            tracked_poses.append(fit.q)
            record = _fit_record(fit, seg, 0)
            for k, v in record.items():
                meta[k].append(v)
            cand_q[0, i] = fit.estimate
            for k in cand_keys:
                cand[k][0, i] = record[k]
            if (i + 1) % checkpoint_every == 0:
                save_checkpoint(seg)
    finally:
        first_pass.close()   # (a worker process, or a generator: stopped either way)
    if not poses:
        raise InputError(depth_dir, "no frames to track")
    # The frames before the first person hold its pose (tracked False; its first pass's until the
    # reported one is known), as frames after it without one hold the pose before them.
    lead = _first_with_person(meta["tracked"])
    if lead == len(poses):
        raise InputError(depth_dir, f"no person found in any of its {len(poses)} frames"
                                    + (f" (the first: {first_missing})" if first_missing is not None else ""))
    if lead and not np.isfinite(poses[0]).all():
        log.info("frames 0-%d have no person: they hold the pose of frame %d", lead - 1, lead)
        for i in range(lead):
            poses[i], tracked_poses[i], cand_q[0, i] = poses[lead].copy(), tracked_poses[lead].copy(), poses[lead]
    save_checkpoint(None)   # (a stage's end: the next starts from its first frame)
    plan = pass_plan(cfg.passes, len(files), cfg.seed) if len(files) > 1 else []
    # (when the passes are chosen over the take after the refinement, comparing a later pass's fit
    # with the pose reported so far would be overwritten: it is not made)
    compare = not tracker._chooses_over_take(n_passes)
    for p, (order, seed) in enumerate(plan, start=1):
        if p < pass_index:
            continue
        resuming = p == pass_index
        later = TrackingPass(pass_tracker(tracker, seed), pass_state if resuming else None)
        pass_index, pass_done = p, pass_done if resuming else 0
        for frame in tqdm(take(order, pass_done), desc=f"track, pass {p + 1} of {cfg.passes}", unit="frame",
                          initial=pass_done, total=len(order), disable=None):
            i, seg = frame.index, frame.segment
            fit = later.step(i, seg, poses[i], meta["tracked"][i] > 0.5, compare)
            cand["tracked"][p, i] = 0.0
            if later.last is not None:   # (fit, when not None, is later.last)
                record = _fit_record(later.last, seg, p)
                cand_q[p, i] = later.last.estimate
                for k in cand_keys:
                    cand[k][p, i] = record[k]
            if fit is not None:
                poses[i] = fit.estimate
                for k, v in record.items():
                    meta[k][i] = v
            pass_done += 1
            if pass_done % checkpoint_every == 0:
                save_checkpoint(seg, later.sequence)
        save_checkpoint(None, later.sequence)
    refine_stage = len(plan) + 1   # its frames in order, each refined against its pass's refined frames before it
    every_pass = tracker._refines_every_pass(n_passes)
    if cfg.refine_iterations > 0 and pass_index <= refine_stage:
        pass_done = pass_done if pass_index == refine_stage else 0
        pass_index = refine_stage
        for frame in tqdm(take(range(len(files)), pass_done), desc="refine", unit="frame", initial=pass_done,
                          total=len(files), disable=None):
            i, seg = frame.index, frame.segment
            if seg is not None and meta["tracked"][i] > 0.5:
                if every_pass:   # each pass's pose refined along its own pass, in place (cand_q)
                    seen = [p for p in range(n_passes) if cand["tracked"][p, i] > 0.5]
                    qs, sc = tracker.refine_candidates(seg, [cand_q[p, i] for p in seen],
                                                       [_own_previous(cand_q[p], cand["score"][p], i) for p in seen],
                                                       key=i)
                    cand_q[seen, i], cand["score"][seen, i] = qs, sc
                else:
                    # (the frames before the first person are no motion to be smooth with)
                    poses[i] = tracker.refine(seg, poses[i], poses[i - 1] if i > lead else None,
                                              poses[i - 2] if i > lead + 1 else None)
            pass_done += 1
            if pass_done % checkpoint_every == 0:
                save_checkpoint(seg)
        if every_pass:
            # The pass each frame reports, chosen over the whole take: its refined pose and its record.
            choice = tracker.choose_passes(cand_q, cand["score"])
            for i in np.flatnonzero(choice >= 0):
                p = int(choice[i])
                poses[i] = cand_q[p, i].copy()
                for key in cand_keys:
                    meta[key][i] = float(cand[key][p, i])
                meta["pass"][i] = float(p)
    for i in range(lead):   # the pose the first frame with a person reports
        poses[i] = poses[lead].copy()
    Q_frames = np.asarray(poses)
    Q = smooth_poses(Q_frames, cfg.output_smoothing_frames)
    joints = tracker.joints(Q).astype(np.float32)
    with atomic_path(out / "joints.npy", suffix=".npy") as tmp:
        np.save(tmp, joints)
    M = world_from_camera(floor)
    save_npz_atomic(out / "pose.npz", q=Q, q_per_frame=Q_frames, tracked=np.asarray(meta["tracked"]) > 0.5,
                    energy=np.asarray(meta["energy"]), icp_rms_m=np.asarray(meta["icp_rms_m"]),
                    reseeded=np.asarray(meta["reseeded"], dtype=np.int64),
                    unexplained=np.asarray(meta["unexplained"], dtype=np.float64),
                    relocated=np.asarray(meta["relocated"]) > 0.5,
                    pass_index=np.asarray(meta["pass"], dtype=np.int64),
                    head_center=np.asarray(meta["head"]).reshape(-1, 3), world_from_camera=M,
                    joint_names=np.array(skinned.joint_names), frames=np.array([f.name for f in files]),
                    K=camera.K, size=np.array(camera.size), fps=np.array(fps),
                    config=np.array(json.dumps(dataclasses.asdict(cfg), default=str)))
    _write_bvh(out / "motion.bvh", skinned, Q, M, fps)
    ckpt.unlink(missing_ok=True)
    n_tracked = int(sum(1 for t in meta["tracked"] if t > 0.5))
    n_reseeded = int(sum(1 for r in meta["reseeded"] if r > 0))
    n_relocated = int(sum(1 for r in meta["relocated"] if r > 0.5))
    from_later = [int(sum(1 for x in meta["pass"] if int(x) == p)) for p in range(1, max(1, cfg.passes))]
    log.info("tracked %d frames (%d with a person; a limb re-seeded on %d, the body found again on %d; "
             "from the later passes: %s) into %s", len(Q), n_tracked, n_reseeded, n_relocated, from_later or "none", out)
    return {"frames": int(len(Q)), "tracked": n_tracked, "reseeded": n_reseeded, "relocated": n_relocated,
            "from_later_passes": from_later, "out": str(out)}


def _first_with_person(tracked) -> int:
    """The index of the first frame a person was tracked in (``tracked``: a flag per frame), or the
    number of frames when none was: the frames before it hold the pose it reports."""
    return next((i for i, t in enumerate(tracked) if t), len(tracked))


def _no_pose(pose_dim: int) -> FrameFit:
    """The fit of a take's frame without a person before any pose (NaN, not tracked)."""
    nan = float("nan")
    return FrameFit(q=np.full(pose_dim, np.nan), energy=nan, iterations=0, icp_rms_m=nan, tracked=False)


def _fit_record(fit: FrameFit, seg: PersonSegment | None, pass_index: int) -> dict:
    """What ``pose.npz`` keeps of a frame's fit besides its pose (``pass_index``: the pass it is from)."""
    return {"tracked": float(fit.tracked), "energy": fit.energy, "icp_rms_m": fit.icp_rms_m, "reseeded": fit.reseeded,
            "unexplained": fit.unexplained, "relocated": float(fit.relocated),
            "head": np.full(3, np.nan) if seg is None else seg.head_center, "pass": float(pass_index)}


def _write_bvh(path, body, Q: np.ndarray, world_from_cam: np.ndarray, fps: float) -> None:
    """The motion in the Y-up floor frame as BVH, with the body model engineer's writer."""
    from hcap.body.bvh import write_bvh
    from hcap.body.retarget import body_motion_to_bvh
    from hcap.body.lbs import pose_in_camera

    rest_root = body.rest_joints[0].double().numpy()
    q_world = pose_in_camera(Q, rest_root, world_from_cam)
    write_bvh(path, body_motion_to_bvh(body, q_world, fps))
