"""Spatial calibration of the hybrid rig (Zhang's method with OpenCV).

Plain functions first - :func:`find_corners`, :func:`calibrate_camera`, :func:`stereo_calibrate`,
:func:`pose_spread`, :func:`flag_outliers` - composed by :func:`calibrate_rig`, which turns paired
chessboard views into a :class:`hcap.camera.Rig`.  :mod:`hcap.synthetic.chessboard` draws synthetic views
with known poses for tests.

Example:
    >>> from hcap.calib import Chessboard
    >>> str(Chessboard(9, 6, 0.025))
    '9x6 (25 mm squares)'
"""

from hcap.calib.board import (
    Chessboard,
    DetectionConfig,
    detect_corners,
    find_corners,
    parse_board,
    read_gray,
    resolve_image_paths,
)
from hcap.calib.rig import CalibrationConfig, CalibrationResult, RigCalibrator, ViewResult, calibrate_rig
from hcap.calib.zhang import (
    CameraCalibration,
    PoseSpread,
    StereoCalibration,
    calibrate_camera,
    camera_flags,
    flag_outliers,
    pose_spread,
    pose_views,
    rotation_angle_deg,
    stereo_calibrate,
)

__all__ = [
    "Chessboard",
    "DetectionConfig",
    "detect_corners",
    "find_corners",
    "parse_board",
    "read_gray",
    "resolve_image_paths",
    "CalibrationConfig",
    "CalibrationResult",
    "RigCalibrator",
    "ViewResult",
    "calibrate_rig",
    "CameraCalibration",
    "PoseSpread",
    "StereoCalibration",
    "calibrate_camera",
    "camera_flags",
    "flag_outliers",
    "pose_spread",
    "pose_views",
    "rotation_angle_deg",
    "stereo_calibrate",
]
