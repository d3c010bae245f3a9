"""Zhang's calibration of one camera, stereo calibration with fixed intrinsics, and the checks on it.

Small pure functions over corner lists (each view's corners (N, 2) in canonical order, see
:mod:`hcap.calib.board`); :func:`hcap.calib.rig.calibrate_rig` composes them.  The solvers are
OpenCV's (``calibrateCameraExtended`` is Zhang's closed form followed by Levenberg-Marquardt over all
parameters; ``stereoCalibrateExtended`` with ``CALIB_FIX_INTRINSIC`` refines only the relative pose).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

from hcap.calib.board import Chessboard
from hcap.camera import Camera, invert_rigid

# OpenCV calibration flags accepted by name in configs (``camera_flags = ["FIX_K3"]``).
CAMERA_FLAG_NAMES = (
    "FIX_K1", "FIX_K2", "FIX_K3", "FIX_K4", "FIX_K5", "FIX_K6", "ZERO_TANGENT_DIST", "FIX_ASPECT_RATIO",
    "FIX_PRINCIPAL_POINT", "RATIONAL_MODEL", "THIN_PRISM_MODEL", "FIX_FOCAL_LENGTH",
)


def camera_flags(names: Sequence[str]) -> int:
    """OR of OpenCV ``CALIB_*`` flags given by name.

    Example:
        >>> import cv2
        >>> camera_flags(["FIX_K3", "ZERO_TANGENT_DIST"]) == cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST
        True
        >>> camera_flags([])
        0
    """
    out = 0
    for n in names:
        key = str(n).upper().removeprefix("CALIB_")
        if key not in CAMERA_FLAG_NAMES:
            raise ValueError(f"unknown calibration flag {n!r} (known: {', '.join(CAMERA_FLAG_NAMES)})")
        out |= getattr(cv2, "CALIB_" + key)
    return out


@dataclass
class CameraCalibration:
    """One camera calibrated (or posed, when its intrinsics were given) from V views.

    Attributes:
        camera: the intrinsics, with ``rms_px`` set.
        per_view_rms_px: (V,) reprojection RMS of each view.
        board_to_camera: (V, 4, 4) board poses in this camera.
        calibrated: False when the intrinsics were given and only the poses were estimated.
    """

    camera: Camera
    per_view_rms_px: np.ndarray
    board_to_camera: np.ndarray
    calibrated: bool = True


@dataclass
class StereoCalibration:
    """The relative pose of two calibrated cameras.

    Attributes:
        depth_from_color: (4, 4) rigid transform, metres: ``X_depth = M @ X_color``.
        rms_px: reprojection RMS over both cameras and all views.
        per_view_rms_px: (V, 2) per-view RMS in the colour and depth image.
    """

    depth_from_color: np.ndarray
    rms_px: float
    per_view_rms_px: np.ndarray

    @property
    def baseline_m(self) -> float:
        return float(np.linalg.norm(self.depth_from_color[:3, 3]))

    @property
    def rotation_deg(self) -> float:
        return rotation_angle_deg(self.depth_from_color[:3, :3])


def _as_cv_points(corners: Sequence[np.ndarray], board: Chessboard) -> list[np.ndarray]:
    out = []
    for c in corners:
        a = np.asarray(c, dtype=np.float32).reshape(-1, 2)
        if a.shape[0] != board.n_corners:
            raise ValueError(f"expected {board.n_corners} corners per view, got {a.shape[0]}")
        out.append(a.reshape(-1, 1, 2))
    return out


def _pose(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    M = np.eye(4)
    M[:3, :3] = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))[0]
    M[:3, 3] = np.asarray(tvec, dtype=np.float64).reshape(3)
    return M


def calibrate_camera(
    corners: Sequence[np.ndarray], board: Chessboard, size: tuple[int, int], flags: int = 0
) -> CameraCalibration:
    """Zhang's method on V >= 3 views of ``board``; ``corners`` is a list of (N, 2) pixel arrays.

    ``flags`` are OpenCV ``CALIB_*`` flags; 0 estimates fx, fy, cx, cy and k1, k2, p1, p2, k3.

    Example:
        >>> from hcap.synthetic.chessboard import board_facing_pose, project_corners
        >>> cam = Camera.from_focal(500.0, (640, 480))
        >>> board = Chessboard(6, 5, 0.03)
        >>> poses = [board_facing_pose(board, 0.6, (a, b, 0)) for a, b in [(-25, 0), (25, 5), (0, -25), (5, 25)]]
        >>> cal = calibrate_camera([project_corners(cam, board, p) for p in poses], board, cam.size)
        >>> round(cal.camera.fx, 3), cal.camera.rms_px < 1e-3, cal.board_to_camera.shape
        (500.0, True, (4, 4, 4))
    """
    pts = _as_cv_points(corners, board)
    if len(pts) < 3:
        raise ValueError(f"Zhang's method needs at least 3 views, got {len(pts)}")
    obj = [board.object_points().astype(np.float32)] * len(pts)
    # Tighter than OpenCV's default (30 iterations, eps DBL_EPSILON): the default stops early on some
    # synthetic sets; results on real data are unchanged.
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    rms, K, dist, rvecs, tvecs, _, _, per_view = cv2.calibrateCameraExtended(
        obj, pts, tuple(int(s) for s in size), None, None, flags=int(flags), criteria=crit
    )
    cam = Camera(K=K, dist=np.asarray(dist).reshape(-1), size=size, rms_px=float(rms))
    poses = np.stack([_pose(r, t) for r, t in zip(rvecs, tvecs)])
    return CameraCalibration(cam, np.asarray(per_view, dtype=np.float64).reshape(-1), poses, True)


def pose_views(corners: Sequence[np.ndarray], board: Chessboard, camera: Camera) -> CameraCalibration:
    """Board poses and per-view RMS in a camera with known intrinsics (solvePnP per view).

    Example:
        >>> from hcap.synthetic.chessboard import board_facing_pose, project_corners
        >>> cam = Camera.from_focal(500.0, (640, 480))
        >>> board = Chessboard(6, 5, 0.03)
        >>> P = board_facing_pose(board, 0.7, (10, -15, 5))
        >>> res = pose_views([project_corners(cam, board, P)], board, cam)
        >>> bool(np.allclose(res.board_to_camera[0], P, atol=1e-6))
        True
    """
    pts = _as_cv_points(corners, board)
    obj = board.object_points()
    dist = camera.dist if camera.dist.size else None
    poses, errs, sq = [], [], 0.0
    for p in pts:
        ok, rvec, tvec = cv2.solvePnP(obj, p.astype(np.float64), camera.K, dist, flags=cv2.SOLVEPNP_ITERATIVE)
        if not ok:  # pragma: no cover - solvePnP on a full chessboard does not fail in practice
            raise ValueError("solvePnP failed on a view")
        rvec, tvec = cv2.solvePnPRefineLM(obj, p.astype(np.float64), camera.K, dist, rvec, tvec)
        proj, _ = cv2.projectPoints(obj, rvec, tvec, camera.K, dist)
        r2 = np.sum((proj.reshape(-1, 2) - p.reshape(-1, 2)) ** 2, axis=1)
        errs.append(math.sqrt(r2.mean()))
        sq += float(r2.sum())
        poses.append(_pose(rvec, tvec))
    n = len(pts) * board.n_corners
    cam = Camera(K=camera.K.copy(), dist=camera.dist.copy(), size=camera.size, rms_px=math.sqrt(sq / n) if n else None)
    return CameraCalibration(cam, np.asarray(errs), np.stack(poses) if poses else np.zeros((0, 4, 4)), False)


def stereo_calibrate(
    color_corners: Sequence[np.ndarray],
    depth_corners: Sequence[np.ndarray],
    board: Chessboard,
    color: Camera,
    depth: Camera,
    initial_depth_from_color: np.ndarray | None = None,
) -> StereoCalibration:
    """Relative pose of two calibrated cameras from the same V views (intrinsics held fixed).

    The two cameras may have different image sizes: with fixed intrinsics OpenCV uses the size only
    for its initial guess, which is not made.

    Example:
        >>> from hcap.synthetic.chessboard import board_facing_pose, project_corners, rotation
        >>> c, d = Camera.from_focal(900.0, (1280, 720)), Camera.from_focal(500.0, (640, 576))
        >>> M = np.eye(4); M[:3, :3] = rotation([0, 1, 0], 2.0); M[:3, 3] = [-0.05, 0.0, 0.0]
        >>> board = Chessboard(6, 5, 0.03)
        >>> poses = [board_facing_pose(board, 0.8, (a, b, 0)) for a, b in [(-20, 0), (20, 5), (0, -20)]]
        >>> st = stereo_calibrate([project_corners(c, board, p) for p in poses],
        ...                       [project_corners(d, board, M @ p) for p in poses], board, c, d)
        >>> round(st.baseline_m, 5), round(st.rotation_deg, 3)
        (0.05, 2.0)
    """
    pc = _as_cv_points(color_corners, board)
    pd = _as_cv_points(depth_corners, board)
    if len(pc) != len(pd):
        raise ValueError(f"colour and depth views differ in number: {len(pc)} and {len(pd)}")
    if len(pc) < 1:
        raise ValueError("stereo calibration needs at least one view")
    obj = [board.object_points().astype(np.float32)] * len(pc)
    flags = cv2.CALIB_FIX_INTRINSIC
    R0 = T0 = None
    if initial_depth_from_color is not None:
        M0 = np.asarray(initial_depth_from_color, dtype=np.float64)
        R0, T0 = M0[:3, :3].copy(), M0[:3, 3].reshape(3, 1).copy()
        flags |= cv2.CALIB_USE_EXTRINSIC_GUESS
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    dc = color.dist if color.dist.size else np.zeros(5)
    dd = depth.dist if depth.dist.size else np.zeros(5)
    out = cv2.stereoCalibrateExtended(
        obj, pc, pd, color.K, dc, depth.K, dd, tuple(color.size), R0, T0, flags=flags, criteria=crit
    )
    rms, R, T, per_view = out[0], out[5], out[6], out[-1]
    M = np.eye(4)
    M[:3, :3] = R
    M[:3, 3] = np.asarray(T).reshape(3)
    return StereoCalibration(M, float(rms), np.asarray(per_view, dtype=np.float64).reshape(-1, 2))


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a (3, 3) rotation in degrees.

    Example:
        >>> from hcap.synthetic.chessboard import rotation
        >>> round(rotation_angle_deg(rotation([1, 2, 3], 0.31)), 6)
        0.31
    """
    R = np.asarray(R, dtype=np.float64)
    # atan2 of the axis part and the trace part: accurate for small angles, where acos is not.
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return math.degrees(math.atan2(0.5 * np.linalg.norm(axis), 0.5 * (np.trace(R) - 1.0)))


@dataclass
class PoseSpread:
    """How the per-view transforms M_depth · M_color⁻¹ scatter around the stereo transform.

    Attributes:
        per_view_depth_from_color: (V, 4, 4) the transforms of single views.
        translation_mm: (V,) distance of each view's translation from the stereo one, millimetres.
        rotation_deg: (V,) angle between each view's rotation and the stereo one, degrees.
    """

    per_view_depth_from_color: np.ndarray
    translation_mm: np.ndarray
    rotation_deg: np.ndarray

    def summary(self) -> dict[str, float]:
        t, r = self.translation_mm, self.rotation_deg
        return {
            "translation_rms_mm": float(np.sqrt(np.mean(t**2))),
            "translation_max_mm": float(t.max()),
            "translation_median_mm": float(np.median(t)),
            "rotation_rms_deg": float(np.sqrt(np.mean(r**2))),
            "rotation_max_deg": float(r.max()),
            "rotation_median_deg": float(np.median(r)),
        }


def pose_spread(color_poses: np.ndarray, depth_poses: np.ndarray, depth_from_color: np.ndarray) -> PoseSpread:
    """Per-view M_depth · M_color⁻¹ from (V, 4, 4) board poses in each camera, against the stereo M.

    Example:
        >>> P = np.eye(4)[None].repeat(2, 0); P[:, 2, 3] = 1.0
        >>> M = np.eye(4); M[0, 3] = -0.08
        >>> s = pose_spread(P, M @ P, M)
        >>> s.translation_mm.round(9).tolist(), s.rotation_deg.round(9).tolist()
        ([0.0, 0.0], [0.0, 0.0])
    """
    C = np.asarray(color_poses, dtype=np.float64).reshape(-1, 4, 4)
    D = np.asarray(depth_poses, dtype=np.float64).reshape(-1, 4, 4)
    M = np.asarray(depth_from_color, dtype=np.float64)
    views = np.stack([d @ invert_rigid(c) for c, d in zip(C, D)]) if len(C) else np.zeros((0, 4, 4))
    t = np.linalg.norm(views[:, :3, 3] - M[:3, 3], axis=1) * 1000.0
    r = np.array([rotation_angle_deg(v[:3, :3] @ M[:3, :3].T) for v in views])
    return PoseSpread(views, t, r)


def flag_outliers(values: np.ndarray, k: float = 3.0, min_ratio: float = 1.5) -> np.ndarray:
    """Boolean mask of values far above the rest: above median + k·σ (σ = 1.4826·MAD, robust) and
    above ``min_ratio`` · median (with a handful of views the MAD can be tiny, and a uniform set of
    good views must not get flagged for differences of a few hundredths of a pixel).

    Example:
        >>> flag_outliers(np.array([0.30, 0.32, 0.29, 0.31, 0.95])).tolist()
        [False, False, False, False, True]
    """
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    if v.size < 3:
        return np.zeros(v.shape, dtype=bool)
    med = float(np.median(v))
    sigma = 1.4826 * float(np.median(np.abs(v - med)))
    return (v > med + k * sigma) & (v > min_ratio * med)
