"""``hcap capture SESSION --out OUT``: a recorded session -> an animated avatar.

The pipeline (each stage a plain function or a call into its part of hcap, composed by :func:`capture`):

1. **sync** (:func:`hcap.sync.synchronize`): the face video and the Kinect's colour stream by their
   flashes, giving ``t_kinect = rate · t_face + offset`` (or a known map from ``session.toml``);
2. **calibration** (:func:`hcap.calib.calibrate_rig` on the chessboard pairs, or a ready ``rig.json``);
   the rig's cameras are rescaled to the recordings' image sizes when the views were taken at another;
3. per depth frame (**pass 1**, checkpointed frame by frame): the person and the head centre
   P_depth (:func:`hcap.body.depth.segment_person`; the floor found once), the body fit
   (:class:`hcap.body.track.BodyTracker`, warm-started), and the face frame closest in time: its
   68 landmarks (:class:`hcap.face.landmarks.LandmarkDetector`) tracked from the previous frame's
   shape, re-detected on loss in the region where the depth head centre projects into the colour
   camera (the mean face placed at T_g = M⁻¹ · P_depth, turned as the body's head);
4. **face fit** (pass 2, :class:`hcap.face.fitting.FaceTracker`): the identity from keyframes, then each
   frame warm-started with the depth translation prior T_g;
5. lost frames (no person, no face, a failed fit) are **flagged and interpolated**
   (:mod:`hcap.merge`), never dropped;
6. **merge**: the head joint's rotation becomes R_c→d · R_color (:func:`hcap.merge.merge_head_rotation`);
7. **exports** (:mod:`hcap.outputs`): ``capture.bvh``, ``expressions.csv``, ``params.npz``,
   ``capture.glb``, ``report.html`` with overlay videos, ``frames.csv`` (the per-frame flags).

A stopped run resumes from its last finished frame: pass 1 writes one small npz per frame into
``OUT/.state`` (atomically), and ``sync.json``/``rig.json`` are reused.  The face fit and the exports
are cheap and are redone.
"""

from hcap.capture.config import CaptureConfig, LandmarkTrackConfig
from hcap.capture.frame_pass import FRAME_STAGES
from hcap.capture.landmarks import HeadGuidedLandmarks, boxes_in_roi
from hcap.capture.pipeline import CaptureResult, capture
from hcap.capture.state import STATE_KEYS, STATE_VERSION, read_states, state_path
from hcap.capture.streams import KnownClock, face_frame_index, fit_rig_to_images

__all__ = ["CaptureConfig", "LandmarkTrackConfig", "FRAME_STAGES", "HeadGuidedLandmarks", "boxes_in_roi",
           "CaptureResult", "capture", "STATE_KEYS", "STATE_VERSION", "read_states", "state_path", "KnownClock",
           "face_frame_index", "fit_rig_to_images"]
