"""Settings of ``hcap capture`` (``configs/capture.toml`` is generated from these defaults)."""

from __future__ import annotations

from dataclasses import dataclass, field

from hcap.body.track import TrackConfig
from hcap.face.fitting import FitConfig


@dataclass
class LandmarkTrackConfig:
    """How capture tracks the 68 landmarks through the face video, checked against the depth head."""

    # A tracked shape is kept while its similarity-aligned residual to the mean shape stays below
    # this: a correct shape of a head turned 30 degrees scores up to ~0.25 on simulated sessions.
    max_residual: float = 0.25
    # ... and while its centre stays within this many face sizes of the mean face placed at the depth
    # head centre (good to a few mm) and turned as the body's head: that rotation is off by up to
    # ~20 degrees when the head turns on its own, which moves the mean face's landmarks (8 cm in front
    # of the head centre) by up to ~0.4 face sizes in a long-focus view ...
    max_offset: float = 0.5
    # ... at a size within this factor of that face's: a shape that drifted off the head is lost.
    max_scale: float = 1.4
    # Grey-level standard deviation the landmarks' region must show: a blank wall has ~2, a face > 15.
    min_face_contrast: float = 8.0
    # Also re-detect every this many frames (0: only when the tracked shape is lost).
    redetect_every: int = 0
    # Re-detection runs the model's face detector in the ROI grown this many times (0: ROI box only).
    roi_search: float = 3.0
    # ... on a copy scaled so the expected face is this many pixels wide (0: full resolution): above
    # the HOG detector's 80 px window, and a search costs a third of one at full size.
    roi_face_px: float = 96.0


@dataclass
class CaptureConfig:
    """Settings of ``hcap capture``; every stage's own settings are reachable as a nested table."""

    face_model: str = "default"          # "default", "ict:PATH", "facewarehouse:PATH" or a model .npz
    body_model: str = "default"          # "default" or a body .npz (hcap body import)
    landmark_model: str = "default"      # "default" or an exported landmark .onnx
    pose_prior: str = "default"          # the CMU pose prior of E_prior; "" for none
    # The landmark tracking through the face video ([landmarks] in TOML).
    landmarks: LandmarkTrackConfig = field(default_factory=LandmarkTrackConfig)
    # 68 points per face frame from this file (the points JSON of hcap landmarks detect, entries with
    # "frame" indices; hcap.capture.landmark_file) instead of the detector: your own face tracker's.
    landmarks_file: str = ""
    # A face fit whose reprojection RMSE exceeds this fraction of its landmarks' inter-ocular distance
    # (outer eye corners) is treated as lost: the old 6 px at the 55 px eyes of a 140 px face; a
    # size-free threshold holds for a 300 px face, where the same detector is ~10 px off.
    face_max_rmse_iod: float = 0.11
    # Refits with the depth prior re-placed by the fitted rotation: the default model's origin lies
    # far from its head centre, so the prior's point depends on R (3 refits: 11 -> 4.5 degrees).
    prior_refits: int = 3
    # Also fit every face without the depth prior (colour only), for the method's comparison.
    compare_color_only: bool = False
    # The face fit's weights and solver ([face_fit] in TOML: hcap.face.fitting.FitConfig).
    face_fit: FitConfig = field(default_factory=FitConfig)
    # The body: false tracks it offline after the first pass, as hcap body track does (its passes
    # over the take, the refinement and the choice of pass: the accurate mode); true keeps the live
    # forward tracker's poses of the first pass (~5x faster, twice the joint error).  The face likewise:
    # false refines the tracked take offline (FaceTracker.smooth), true keeps the causal fits.
    realtime: bool = False
    # The body tracker's weights, depth preprocessing and solver ([body] in TOML:
    # hcap.body.track.TrackConfig).
    body: TrackConfig = field(default_factory=TrackConfig)
    # Segment the depth frames in a worker process ahead of the body fit (the same segments; ~10 %
    # faster than a thread, whose segmenting holds the GIL against the fit's small torch ops).
    prefetch_depth: bool = True
    # Limb re-seeding on every frame (the first frame is always re-seeded): a better body (demo
    # 57 -> 46 mm) at ~100 ms a try, ~30 % slower capture.
    body_reseed: bool = False
    # The live (realtime) body poses smoothed over time before the merge (Gaussian, frames; 0: off);
    # the offline tracker smooths its own ([body] output_smoothing_frames).
    body_smoothing_frames: float = 1.0
    # Write the overlay videos (face landmarks + model on the face video, body model on depth).
    overlays: bool = True
    # onnxruntime threads of the landmark detector.
    threads: int = 1
    # Processes the offline body passes run on (0: one per core, at most 2; any number gives the same
    # result bit for bit).  1, because a second one keeps capture within 600 MB: on the demo 2 run the
    # passes 1.9x faster on 2 cores, but the worker's torch adds 320 MB RSS (110 MB PSS; 865 MB in all).
    body_pass_workers: int = 1
