"""Synthetic chessboard views with known poses, for testing calibration against ground truth.

The image is rendered analytically: every pixel is split into ``supersample x supersample``
sub-pixels, each is cast onto the board plane through the exact pinhole model (and the camera's
OpenCV distortion, if any), and the square it lands on decides its grey level.  Averaging the
sub-pixels anti-aliases the edges, so corner detection behaves as on a real (sharp) camera image.

Board coordinates follow :mod:`hcap.calib.board`: corner ``(i, j)`` is at ``(i, j) * square_m`` on
the plane ``z = 0``; the square ``[0, s] x [0, s]`` is dark (the canonical first inner square).
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from scipy.interpolate import RectBivariateSpline

from hcap.calib.board import Chessboard
from hcap.camera import Camera


def render_chessboard(
    camera: Camera,
    board: Chessboard,
    board_to_camera: np.ndarray,
    supersample: int = 4,
    margin_squares: float = 1.0,
    dark: float = 30.0,
    light: float = 225.0,
    background: float = 120.0,
    blur_sigma_px: float = 0.0,
    noise_std: float = 0.0,
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """Render ``board`` seen by ``camera`` at pose ``board_to_camera`` as a grey (H, W) uint8 image.

    Args:
        camera: the camera (its ``size`` is the image size; its ``dist`` is applied).
        board: the chessboard; the printed area is the ``(cols+1) x (rows+1)`` squares plus a white
            margin of ``margin_squares`` squares (OpenCV's detector needs that quiet zone).
        board_to_camera: (4, 4) rigid transform from board coordinates to camera space (metres).
        supersample: sub-pixels per pixel side for anti-aliasing.
        blur_sigma_px, noise_std: optional Gaussian optical blur and sensor noise (grey levels).

    Example:
        >>> cam = Camera.from_focal(300.0, (160, 120))
        >>> board = Chessboard(4, 3, 0.03)
        >>> img = render_chessboard(cam, board, board_facing_pose(board, 0.5))
        >>> img.shape, img.dtype.name, int(img.min()) < 60 < 200 < int(img.max())
        ((120, 160), 'uint8', True)
    """
    M = np.asarray(board_to_camera, dtype=np.float64)
    if M.shape != (4, 4):
        raise ValueError(f"board_to_camera must be (4, 4), got {M.shape}")
    if supersample < 1:
        raise ValueError(f"supersample must be >= 1, got {supersample}")
    w, h = camera.size
    ss = int(supersample)
    img = np.full((h, w), background, dtype=np.float64)
    # Only the pixels the printed sheet may cover are supersampled (the rest is background).
    x0, y0, x1, y1 = _paper_bbox(camera, board, M, margin_squares)
    if x1 > x0 and y1 > y0:
        img[y0:y1, x0:x1] = _render_region(camera, board, M, ss, margin_squares, dark, light, background, x0, y0, x1, y1)
    if blur_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_sigma_px)
    if noise_std > 0:
        gen = rng if rng is not None else np.random.default_rng(0)
        img = img + gen.normal(0.0, noise_std, img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def _paper_bbox(camera: Camera, board: Chessboard, M: np.ndarray, margin_squares: float) -> tuple[int, int, int, int]:
    """Pixel bounding box ``(x0, y0, x1, y1)`` (end exclusive) of the printed sheet, clipped to the image."""
    w, h = camera.size
    lo_u, hi_u = -1 - margin_squares, board.cols + margin_squares
    lo_v, hi_v = -1 - margin_squares, board.rows + margin_squares
    # Dense outline: distortion bends the sheet's edges, so its corners alone do not bound it.
    t = np.linspace(0.0, 1.0, 64)
    edges = np.concatenate([
        np.stack([lo_u + (hi_u - lo_u) * t, np.full_like(t, lo_v)], 1),
        np.stack([lo_u + (hi_u - lo_u) * t, np.full_like(t, hi_v)], 1),
        np.stack([np.full_like(t, lo_u), lo_v + (hi_v - lo_v) * t], 1),
        np.stack([np.full_like(t, hi_u), lo_v + (hi_v - lo_v) * t], 1),
    ]) * board.square_m
    P = np.concatenate([edges, np.zeros((len(edges), 1))], 1) @ M[:3, :3].T + M[:3, 3]
    if np.any(P[:, 2] <= 1e-6):
        return (0, 0, w, h)  # the sheet crosses the camera plane: render everything
    rvec = np.zeros(3)
    uv = cv2.projectPoints(P, rvec, rvec, camera.K, camera.dist if camera.dist.size else None)[0].reshape(-1, 2)
    if not np.all(np.isfinite(uv)):
        return (0, 0, w, h)
    pad = 3  # blur-free analytic edges need no more than a pixel; 3 for safety
    x0 = int(np.clip(np.floor(uv[:, 0].min()) - pad, 0, w))
    x1 = int(np.clip(np.ceil(uv[:, 0].max()) + pad + 1, 0, w))
    y0 = int(np.clip(np.floor(uv[:, 1].min()) - pad, 0, h))
    y1 = int(np.clip(np.ceil(uv[:, 1].max()) + pad + 1, 0, h))
    return (x0, y0, x1, y1)


def _render_region(
    camera: Camera, board: Chessboard, M: np.ndarray, ss: int, margin_squares: float,
    dark: float, light: float, background: float, x0: int, y0: int, x1: int, y1: int,
) -> np.ndarray:
    """The anti-aliased grey levels of pixels ``[y0:y1, x0:x1]``.

    A pixel whose four corners land on the same square (or margin, or background) is taken as
    uniform; only the pixels an edge crosses are supersampled (a small fraction of them), which
    makes fine supersampling affordable.
    """
    levels = np.array([background, light, dark])
    rays = _RayMap(camera, x0, y0, x1, y1)
    # Classes at the pixel corners (x - 0.5, y - 0.5).
    xs, ys = np.arange(x0, x1 + 1) - 0.5, np.arange(y0, y1 + 1) - 0.5
    grx, gry = rays.grid(xs, ys)
    cls = _classify((grx, gry), board, M, margin_squares).reshape(len(ys), len(xs))
    key = cls[:-1, :-1]
    uniform = (key == cls[:-1, 1:]) & (key == cls[1:, :-1]) & (key == cls[1:, 1:])
    out = levels[np.minimum(key, 2)].astype(np.float64)
    ey, ex = np.nonzero(~uniform)
    if ey.size:
        # Sub-sample rays by bilinear interpolation of the pixel's corner rays: over one pixel the
        # distortion map is linear to ~1e-7 px.
        f = (np.arange(ss) + 0.5) / ss
        fx, fy = (a.ravel()[None, :] for a in np.meshgrid(f, f))
        def interp(g: np.ndarray) -> np.ndarray:
            g00, g01 = g[ey, ex][:, None], g[ey, ex + 1][:, None]
            g10, g11 = g[ey + 1, ex][:, None], g[ey + 1, ex + 1][:, None]
            return ((1 - fy) * ((1 - fx) * g00 + fx * g01) + fy * ((1 - fx) * g10 + fx * g11)).ravel()

        sub = levels[np.minimum(_classify((interp(grx), interp(gry)), board, M, margin_squares), 2)]
        out[ey, ex] = sub.reshape(ey.size, ss * ss).mean(axis=1)
    return out


def _classify(rays: tuple[np.ndarray, np.ndarray], board: Chessboard, M: np.ndarray, margin: float) -> np.ndarray:
    """What each ray (flat normalised ``(rx, ry)``) sees: 0 background, 1 paper, 2 + k the k-th dark square.

    Dark squares are told apart by index so that a pixel over the point where two dark squares
    touch is not taken as uniform.
    """
    rx, ry = (np.asarray(r, dtype=np.float64).reshape(-1) for r in rays)
    # Intersect each ray (rx, ry, 1) with the board plane n . (lambda d - t) = 0, then board
    # coordinates R^T (lambda d - t), in squares.
    R, t = M[:3, :3], M[:3, 3]
    n = R[:, 2]
    denom = n[0] * rx + n[1] * ry + n[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = (n @ t) / denom
    hit = np.isfinite(lam) & (lam > 0)
    lam = np.where(hit, lam, 0.0)
    s = board.square_m
    u = (lam * (R[0, 0] * rx + R[1, 0] * ry + R[2, 0]) - R[:, 0] @ t) / s
    v = (lam * (R[0, 1] * rx + R[1, 1] * ry + R[2, 1]) - R[:, 1] @ t) / s
    # Squares span [-1, cols] x [-1, rows] in units of squares; the white margin lies around them.
    on_squares = hit & (u >= -1) & (u < board.cols) & (v >= -1) & (v < board.rows)
    on_paper = hit & (u >= -1 - margin) & (u < board.cols + margin) & (v >= -1 - margin) & (v < board.rows + margin)
    fu, fv = np.floor(u), np.floor(v)
    is_dark = on_squares & ((fu + fv) % 2 == 0)
    cls = on_paper.astype(np.int64)
    cls[is_dark] = (2 + (fu[is_dark] + 1) * (board.rows + 2) + (fv[is_dark] + 1)).astype(np.int64)
    return cls


class _RayMap:
    """Normalised undistorted ray coordinates ``(rx, ry)`` of pixel positions in a region.

    With distortion, rays are undistorted exactly on a 4-pixel grid and interpolated with bicubic
    splines: the distortion map is smooth (round-trip error below 1e-6 px), and undistorting
    millions of sub-pixel samples one by one would be slow.
    """

    def __init__(self, camera: Camera, x0: int, y0: int, x1: int, y1: int):
        self.camera = camera
        self.splines = None
        if camera.dist.size and np.any(camera.dist):
            step = 4.0
            xc = np.arange(x0 - 2 * step, x1 + 3 * step, step)
            yc = np.arange(y0 - 2 * step, y1 + 3 * step, step)
            gx, gy = np.meshgrid(xc, yc)
            pts = np.stack([gx.reshape(-1), gy.reshape(-1)], axis=1).reshape(-1, 1, 2)
            # Many iterations: OpenCV's default 5 leaves ~0.01 px of error at the image corners.
            crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
            und = cv2.undistortPoints(pts, camera.K, camera.dist, R=np.eye(3), P=np.eye(3), criteria=crit)
            und = und.reshape(gx.shape + (2,))
            self.splines = (RectBivariateSpline(yc, xc, und[..., 0]), RectBivariateSpline(yc, xc, und[..., 1]))

    def grid(self, xs: np.ndarray, ys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rays on the grid ``xs`` x ``ys``, each (len(ys), len(xs))."""
        if self.splines is None:
            return np.meshgrid((xs - self.camera.cx) / self.camera.fx, (ys - self.camera.cy) / self.camera.fy)
        return self.splines[0](ys, xs), self.splines[1](ys, xs)

    def __call__(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rays of scattered positions (flat arrays)."""
        if self.splines is None:
            return (x - self.camera.cx) / self.camera.fx, (y - self.camera.cy) / self.camera.fy
        return self.splines[0].ev(y, x), self.splines[1].ev(y, x)


def project_corners(camera: Camera, board: Chessboard, board_to_camera: np.ndarray) -> np.ndarray:
    """True pixel positions (N, 2) of the board's inner corners, with the camera's distortion.

    Example:
        >>> cam = Camera.from_focal(300.0, (161, 121))
        >>> board = Chessboard(3, 3, 0.03)
        >>> project_corners(cam, board, board_facing_pose(board, 0.5))[4].round(6).tolist()
        [80.0, 60.0]
    """
    M = np.asarray(board_to_camera, dtype=np.float64)
    rvec = cv2.Rodrigues(M[:3, :3])[0]
    pts, _ = cv2.projectPoints(board.object_points(), rvec, M[:3, 3], camera.K, camera.dist if camera.dist.size else None)
    return pts.reshape(-1, 2)


def rotation(axis: np.ndarray | list[float], degrees: float) -> np.ndarray:
    """(3, 3) rotation by ``degrees`` about ``axis``.

    Example:
        >>> (rotation([0, 0, 1], 90) @ [1.0, 0, 0]).round(6).tolist()
        [0.0, 1.0, 0.0]
    """
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    th = math.radians(degrees)
    Kx = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(th) * Kx + (1 - math.cos(th)) * Kx @ Kx


def board_facing_pose(
    board: Chessboard,
    distance_m: float,
    tilt_deg: tuple[float, float, float] = (0.0, 0.0, 0.0),
    centre_m: tuple[float, float] = (0.0, 0.0),
) -> np.ndarray:
    """Board-to-camera (4, 4) pose: the board's centre at ``(x, y, distance_m)``, facing the camera.

    ``tilt_deg`` rotates the board about its own x, y and z axes (in that order) around its centre.

    Example:
        >>> board = Chessboard(3, 3, 0.1)
        >>> M = board_facing_pose(board, 2.0)
        >>> (M[:3, :3] @ [0.1, 0.1, 0.0] + M[:3, 3]).round(6).tolist()
        [0.0, 0.0, 2.0]
    """
    R = rotation([0, 0, 1], tilt_deg[2]) @ rotation([0, 1, 0], tilt_deg[1]) @ rotation([1, 0, 0], tilt_deg[0])
    centre = np.array([(board.cols - 1) / 2 * board.square_m, (board.rows - 1) / 2 * board.square_m, 0.0])
    M = np.eye(4)
    M[:3, :3] = R
    M[:3, 3] = np.array([centre_m[0], centre_m[1], distance_m]) - R @ centre
    return M


def corners_inside(camera: Camera, board: Chessboard, board_to_camera: np.ndarray, margin_px: float) -> bool:
    """Whether the whole printed board (squares plus one square of margin) lies in the image."""
    s = board.square_m
    outline = np.array([[-2 * s, -2 * s, 0], [(board.cols + 1) * s, -2 * s, 0], [(board.cols + 1) * s, (board.rows + 1) * s, 0], [-2 * s, (board.rows + 1) * s, 0]])
    M = np.asarray(board_to_camera, dtype=np.float64)
    P = outline @ M[:3, :3].T + M[:3, 3]
    if np.any(P[:, 2] <= 0):
        return False
    uv = camera.project(P)
    w, h = camera.size
    return bool(np.all((uv[:, 0] >= margin_px) & (uv[:, 0] <= w - 1 - margin_px) & (uv[:, 1] >= margin_px) & (uv[:, 1] <= h - 1 - margin_px)))


def random_rig_poses(
    color: Camera,
    depth: Camera,
    depth_from_color: np.ndarray,
    board: Chessboard,
    n_views: int,
    distance_m: tuple[float, float] = (0.5, 1.0),
    max_tilt_deg: float = 35.0,
    rng: np.random.Generator | None = None,
    margin_px: float = 4.0,
) -> list[np.ndarray]:
    """Board-to-colour-camera poses (4, 4) with the whole board visible in both cameras.

    Draws random distances, tilts and in-plane offsets and keeps poses that both cameras see whole;
    tilts are large enough (up to ``max_tilt_deg``) to make the focal length observable.
    """
    gen = rng if rng is not None else np.random.default_rng(0)
    M = np.asarray(depth_from_color, dtype=np.float64)
    poses: list[np.ndarray] = []
    for _ in range(200 * n_views):
        if len(poses) == n_views:
            break
        d = gen.uniform(*distance_m)
        tilt = (gen.uniform(-max_tilt_deg, max_tilt_deg), gen.uniform(-max_tilt_deg, max_tilt_deg), gen.uniform(-20, 20))
        # Offsets up to a third of the colour camera's field at that distance.
        ox = gen.uniform(-1, 1) * d * color.size[0] / (6 * color.fx)
        oy = gen.uniform(-1, 1) * d * color.size[1] / (6 * color.fy)
        pose = board_facing_pose(board, d, tilt, (ox, oy))
        if corners_inside(color, board, pose, margin_px) and corners_inside(depth, board, M @ pose, margin_px):
            poses.append(pose)
    if len(poses) < n_views:
        raise ValueError(f"found only {len(poses)} of {n_views} poses visible in both cameras; widen distance_m")
    return poses
