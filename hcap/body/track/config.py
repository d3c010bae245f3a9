"""The body tracker's settings (:class:`TrackConfig`) and what one frame's fit reads and returns
(:class:`FrameData`, :class:`FrameFit`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import torch

from hcap.body.depth import DepthConfig, PersonSegment
from hcap.body.energies import EnergyWeights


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
    # ... that fresh fit's Gauss-Newton iterations (it starts from the first frame's rest pose).
    relocate_iterations: int = 15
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
