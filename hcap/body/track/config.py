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
    """How frames are fitted: the defaults with their reasons (docs/body_tracking.md has the figures)."""

    weights: EnergyWeights = field(default_factory=EnergyWeights)
    # The depth preprocessing; its normals are not computed, the energy uses the model's.
    depth: DepthConfig = field(default_factory=lambda: DepthConfig(normals=False))
    # Depth points a frame for the data->model half of E_icp: ~1k cover every limb at 320x240 (a
    # forearm at 3 m is ~150 px) and keep the normal equations cheap.
    n_points: int = 1000
    # Model vertices the energy is evaluated on (a fixed, spread-out subset): ~1000 of the default
    # body's 3500 leave ~4 cm between samples; the Jacobian's cost grows with it.
    n_model_vertices: int = 1000
    # Gauss-Newton iterations on a warm-started frame, at most max_iterations while an iteration
    # still lowers the energy by more than min_decrease of it (slow motion costs two, a kick more);
    # the first frame, from the rest pose, gets first_iterations.
    iterations: int = 2
    max_iterations: int = 6
    min_decrease: float = 0.03
    first_iterations: int = 40
    # The reported pose (FrameFit.estimate) is moved to the optimum of the energy with the prior at
    # this weight: at the method's weight the prior pulls the optimum off the true pose, while the
    # tracked pose (FrameFit.q, the next frame's start) keeps it, which holds spinning dancers.  The
    # last linearisation is solved again (one small solve), then polish_iterations full iterations.
    # A negative weight, or one at least the prior's, turns the polish off.
    polish_prior_weight: float = 0.03
    polish_iterations: int = 0
    # Offline (a whole take): the reported poses smoothed over time by a Gaussian of this many frames
    # (0: off): each frame's fit carries the depth's noise; wider lags.
    output_smoothing_frames: float = 0.7
    # Offline: passes over the take, alternately backward and forward, a new seed every two; each
    # frame reports the pass chosen over the take (choice_jump_weight).  A limb lost in one pass is
    # usually held in another.  1: the plain forward tracker.
    passes: int = 5
    # Offline: Gauss-Newton iterations refining each reported pose with the prior at
    # polish_prior_weight and the smoothness to the refined frames before it (0: off).
    refine_iterations: int = 8
    # ... with the data->model half at this tangent weight (see data_tangent_weight): the refinement
    # starts where the passes left the limbs, so the plane's weaker hold on a sliding limb matters less.
    refine_tangent_weight: float = 0.3
    # ... of every pass's pose of a frame, each along its own pass (False: only the pose the data
    # terms chose among the passes).
    refine_every_pass: bool = True
    # The pass each frame reports, chosen over the whole take (choose_passes, Viterbi): the refined
    # poses' scores plus this weight times the mean squared joint displacement (cm²) between
    # consecutive frames' poses; a wrong limb's score is within noise of the right one's, but it jumps
    # by decimetres from the frames around it.  0: each frame's lowest score on its own.
    choice_jump_weight: float = 0.03
    # Joints held at the prior's mean: at 320x240 a hand is ~6x12 pixels (finger and thumb angles are
    # not observable), and the zero-length hip bones and the second neck bone duplicate their neighbours.
    held_joints: tuple[str, ...] = ("LHipJoint", "RHipJoint", "Neck1", "LeftFingerBase", "LFingers", "LThumb",
                                    "RightFingerBase", "RFingers", "RThumb")
    # The silhouette term's mask grows by this many pixels into the pixels without a reading: a
    # Kinect loses the readings beside depth edges (edge dropout, flying pixels cut away), which
    # erodes the person's silhouette by ~1 px, a third of a forearm's width at 4 m; the silhouette
    # then pushed a far dancer's forearms behind the torso (docs/decisions/silhouette-holes.md).
    # A missing reading is no evidence that the body is not there.  0: the segment's mask as it is.
    silhouette_hole_px: int = 1
    # ... where a pixel spans at least this at the person's (median) depth: a forearm (~8 cm) is then
    # under 10 px wide and the eroded pixel a fifth of it (320x240 beyond 2.1 m).  On 640x480 real
    # frames at 1-2 m (2-4 mm a pixel) the erosion is nothing to the data terms, and the grown mask
    # only loosened the fit (a still frame repeated moved 6-7 mm a frame instead of 3-4).
    silhouette_hole_min_pixel_m: float = 0.008
    # Correspondences farther apart than this are not the same surface (after the first frame).
    max_match_m: float = 0.25
    # The first frame starts far from the person: far matches, tightened as it converges.
    first_max_match_m: float = 0.6
    # Gate of the data->model half (wider: unexplained depth must reach the model).
    data_match_m: float = 0.6
    # Residuals beyond this are down-weighted (Huber): segmentation leftovers must not drag a limb,
    # and a Kinect's noise at 4 m (sigma ~2.7 cm) must not count as an outlier.
    huber_m: float = 0.10
    # A model vertex is visible when no other vertex splats this much nearer into its z-buffer cell
    # (cells of ~3 cm at the person's depth): about an arm's thickness in front of the torso.
    visibility_m: float = 0.05
    # The data->model half: the offset along the vertex normal in full, along the tangent plane
    # scaled by this (1: point-to-point, 0: point-to-plane).  Point-to-plane alone lets a limb slide
    # sideways off its data.
    data_tangent_weight: float = 1.0
    # "chain": the skinning's Jacobian by the product rule over the tree times the terms' closed-form
    # point derivatives, folded into the normal equations per vertex; "autograd": torch.func.jacfwd of
    # the whole residual vector (the reference, ~4x slower).  Both give the same step (tested).
    jacobian: str = "chain"
    # Model vertices within the floor clearance plus this have no data (the floor cut took it): left
    # out of the model->data and silhouette terms, which would pull the feet up.
    floor_margin_m: float = 0.03
    # Levenberg-Marquardt: initial damping (relative to the diagonal).
    damping: float = 1e-3
    # Predict each frame from the last two (constant velocity) rather than repeating the last pose.
    predict_velocity: bool = True
    # ... except where the person's depth did not move since the frame before (a still person, a
    # repeated frame): then the fit starts from the last pose and E_smooth holds it there.  On still
    # input the last two poses differ by the fit's own progress, not by motion, and extrapolating it
    # crept a person cut by the image edge out of view (one real frame repeated 30 times: 14 mm a
    # frame; 3 mm held).  Still (:func:`~hcap.body.track.sequence.depth_is_still`): at most
    # still_changed_share of the blocks (still_block_px square) the person covers changed, by
    # still_coverage of their area or still_depth_m of their mean depth (at 2.5 m; x depth² beyond).
    # Block means: the Kinect noise model's quantisation and edge flicker on a still body change 0 of
    # them at 2.5-4 m; the held-out clip's slowest frame pair changes 4 %.  0 turns it off.
    still_changed_share: float = 0.02
    still_block_px: int = 16
    still_coverage: float = 0.1
    still_depth_m: float = 0.01
    # Limb re-seeding (BodyTracker.reseed_limbs): a limb lost in a fast move stays lost (the prior
    # holds it, and its points are a few percent of the data term's mean).  It shows in the depth: the
    # share of sampled points farther than reseed_distance_m from the posed mesh is under 1 % while
    # tracking and 2-5 % with a limb lost.  Above reseed_unexplained, each limb of reseed_limbs (three
    # joints from the one named) nearest the unexplained points is tried at reseed_candidates draws
    # from the prior's marginal and at angles aimed at those points, scored by a batched approximation
    # of the data terms; the best are refitted, and a refit replaces the fit when it lowers the data
    # terms by reseed_min_gain.  0 turns it off.
    reseed_unexplained: float = 0.012
    reseed_distance_m: float = 0.08
    reseed_candidates: int = 100
    reseed_refits: int = 2          # candidates refitted, best across the limbs (first frame: see first_reseed_draws)
    reseed_min_gain: float = 0.05   # a refit must lower the data terms by this share to replace the fit
    reseed_limbs: tuple[str, ...] = ("LeftShoulder", "RightShoulder", "LeftUpLeg", "RightUpLeg")
    reseed_nearest_limbs: int = 2   # only the limbs nearest the most unexplained points are tried
    # After a vain try (a limb hidden behind the body leaves the data ambiguous) the next comes this
    # many frames later (reseed_due): a try costs ~50 ms.
    reseed_retry_every: int = 3
    # The first frame starts from the rest pose, far from a dancer's: its lost limbs are re-seeded up
    # to this many rounds while a round still explains more of the depth ...
    first_reseed_rounds: int = 3
    # ... each round refitting, per limb tried, the best first_reseed_draws prior draws and aimed
    # candidates (the approximate score ranks a raised leg's right angles below wrong ones).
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
    # Which way the person faces where a take starts and where the body is found again (relocate):
    # "toward" the camera, "away" from it, or "auto": both fitted, the one that leaves less of the
    # depth unexplained kept (by more than facing_unexplained_margin; else the lower energy).  From
    # there on the facing follows the motion (each frame starts from the last).  Depth alone tells
    # front from back by the shape (a knee bends one way, the face and chest against the back): on
    # the five real Kinect people, all walking away, the wrong facing leaves 0.4-3 % of the depth
    # unexplained, the right one 0-1.8 %; a weak signal (docs/decisions/facing-from-depth.md).  With
    # "auto", a frame whose segment carries a facing another sensor saw (PersonSegment.facing:
    # capture's face camera sees the face, "toward") is fitted in that facing only.
    facing: str = "auto"
    facing_unexplained_margin: float = 0.003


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
    facing: str = ""                    # "toward"/"away" where the fit started afresh (a take's start, relocate)
    facing_margin: float = float("nan")  # the other facing's unexplained share minus this one's (auto)

    @property
    def estimate(self) -> np.ndarray:
        """The pose to report: ``q_polished`` when made, else ``q`` (``q`` is what the next frame starts from)."""
        return self.q if self.q_polished is None else self.q_polished
