"""Body tracking: the skinned body posed to each depth frame by Gauss–Newton, a take tracked live
(one forward pass) or offline (more passes, the refinement, the choice of pass over the take, the
smoothing), and a folder of depth frames tracked into joints, poses and BVH.

Modules, from the bottom up: :mod:`~hcap.body.track.config` (settings, a frame's data and fit),
:mod:`~hcap.body.track.skinning` (posing and its Jacobian), :mod:`~hcap.body.track.energy` (a
frame's energy and normal equations), :mod:`~hcap.body.track.recovery` (limb re-seeding,
relocation), :mod:`~hcap.body.track.frame_fit` (:class:`BodyTracker`), :mod:`~hcap.body.track.sequence`
(:class:`BodySequence`), :mod:`~hcap.body.track.offline` (the passes and their one driver,
:func:`run_passes`), :mod:`~hcap.body.track.checkpoint` and :mod:`~hcap.body.track.folder`
(:func:`track_folder`).
"""

from hcap.body.track.config import FrameData, FrameFit, TrackConfig
from hcap.body.track.energy import FrameEnergy, vertex_normals, visible_vertices
from hcap.body.track.folder import track_files, track_folder, world_from_camera
from hcap.body.track.frame_fit import BodyTracker, facing_camera_rotation, predict_pose
from hcap.body.track.offline import (TakeProgress, TrackingPass, choose_passes, pass_plan, pass_tracker, run_passes,
                                     smooth_poses)
from hcap.body.track.recovery import (LimbCandidates, LimbRecovery, limb_chain, person_depth_image,
                                      prior_marginal_samples, robust_square_cm)
from hcap.body.track.sequence import BodySequence, RecentFit, reseed_due
from hcap.body.track.skinning import (SkinningJacobian, forward_kinematics_by_doubling, pose_transforms,
                                      skinning_design_matrix, sparse_design)
from hcap.optim.lm import lm_solve, lm_step
from hcap.so3 import nearest_equivalent_axis_angle, rotation_derivatives, so3_left_jacobian, wrap_axis_angle

__all__ = [
    "BodySequence", "BodyTracker", "FrameData", "FrameEnergy", "FrameFit", "LimbCandidates", "LimbRecovery",
    "RecentFit", "SkinningJacobian", "TakeProgress", "TrackConfig", "TrackingPass", "choose_passes",
    "facing_camera_rotation", "forward_kinematics_by_doubling", "limb_chain", "lm_solve", "lm_step",
    "nearest_equivalent_axis_angle", "pass_plan", "pass_tracker", "person_depth_image", "pose_transforms",
    "predict_pose", "prior_marginal_samples", "reseed_due", "robust_square_cm", "rotation_derivatives", "run_passes",
    "skinning_design_matrix", "smooth_poses", "so3_left_jacobian", "sparse_design", "track_files", "track_folder",
    "vertex_normals", "visible_vertices", "world_from_camera", "wrap_axis_angle",
]
