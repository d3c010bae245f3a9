"""Calibrating the hybrid rig: paired chessboard views in, a :class:`~hcap.camera.Rig` out.

The steps, each a function of :mod:`hcap.calib.board` or :mod:`hcap.calib.zhang`:

1. find the board in every colour and depth image (sub-pixel corners, canonical order);
2. pair the views by sorted file name and drop, with a warning naming the file, every pair whose
   board is missing in one of the two images;
3. Zhang's method for each camera alone (or, for the depth camera, given intrinsics);
4. stereo calibration with both intrinsics fixed: the relative pose ``depth_from_color``;
5. checks: each view's own M_depth · M_color⁻¹ against the stereo transform (the spread, in mm and
   degrees), per-view reprojection errors, and views flagged as outliers (optionally dropped and
   the calibration redone without them).
"""

from __future__ import annotations

import logging
import os
from dataclasses import asdict, dataclass, field
from typing import Any, Sequence

import cv2
import numpy as np
from tqdm import tqdm

from hcap.calib.board import LARGER_BOARD, Chessboard, DetectionConfig, detect_corners, read_gray, to_gray8
from hcap.calib.zhang import (
    CameraCalibration,
    PoseSpread,
    StereoCalibration,
    calibrate_camera,
    camera_flags,
    flag_outliers,
    pose_spread,
    pose_views,
    stereo_calibrate,
)
from hcap.camera import Camera, Rig
from hcap.errors import InputError

log = logging.getLogger(__name__)

ImageLike = str | os.PathLike | np.ndarray


@dataclass
class CalibrationConfig:
    """Options of :func:`calibrate_rig` (``configs/calibrate.toml`` overrides them)."""

    detection: DetectionConfig = field(default_factory=DetectionConfig)
    # OpenCV CALIB_* flags by name for each camera's own calibration.  None (flags 0): fx, fy, cx, cy,
    # k1, k2, p1, p2, k3 - OpenCV's default model, and the one the published reference figures use.
    camera_flags: tuple[str, ...] = ()
    # Zhang's method needs 3 views of a plane for a full K; fewer is an error, not a guess.
    min_pairs: int = 3
    # A view is an outlier when its stereo reprojection RMS is above median + k·(robust sigma) and
    # above min_ratio · median (see hcap.calib.zhang.flag_outliers).  3 sigma: ~0.1 % false alarms
    # on Gaussian errors; the ratio 2 keeps sets of uniformly good views (rendered ones: 0.03-0.09 px
    # per view) from being flagged for the natural spread of a few views.
    outlier_k: float = 3.0
    outlier_min_ratio: float = 2.0
    # A single view's M_depth · M_color⁻¹ is much less certain than the stereo fit of all views, and
    # unequally so (far or oblique boards; on rendered views with uniform noise single views are off
    # by up to 4x the median): flag a view's pose only when it is off by more than this many times
    # the median offset - gross failures such as a board found in mirrored order.
    outlier_pose_min_ratio: float = 5.0
    # Flag only, by default: with few views, dropping one changes the result more than it helps; set
    # true to recalibrate once without the flagged views.
    drop_outliers: bool = False

    def __post_init__(self) -> None:
        if isinstance(self.detection, dict):
            self.detection = DetectionConfig(**self.detection)
        self.camera_flags = tuple(self.camera_flags)
        camera_flags(self.camera_flags)  # unknown names are an error now, not at the end of a run
        if self.min_pairs < 3:
            raise ValueError(f"min_pairs must be at least 3 (Zhang's method), got {self.min_pairs}")


@dataclass
class ViewResult:
    """One colour/depth pair used in the calibration."""

    color: str
    depth: str
    color_rms_px: float
    depth_rms_px: float
    stereo_rms_px: tuple[float, float]
    translation_delta_mm: float
    rotation_delta_deg: float
    outlier: bool = False
    used: bool = True

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["stereo_rms_px"] = list(self.stereo_rms_px)
        return d


@dataclass
class CalibrationResult:
    """Everything :func:`calibrate_rig` measured; ``rig`` is what the rest of hcap uses.

    Attributes:
        rig: the calibrated rig (``rig.extra`` holds the report below as plain JSON values).
        board: the chessboard.
        color, depth: each camera's calibration (for the depth camera ``calibrated`` is False when
            its intrinsics were given).
        stereo: the relative pose and its reprojection errors.
        spread: per-view M_depth · M_color⁻¹ against the stereo transform.
        views: one :class:`ViewResult` per pair kept.
        dropped: files of pairs dropped because the board was not found in both images.
        color_corners, depth_corners: (N, 2) corners of the kept views (for reports).
    """

    rig: Rig
    board: Chessboard
    color: CameraCalibration
    depth: CameraCalibration
    stereo: StereoCalibration
    spread: PoseSpread
    views: list[ViewResult]
    dropped: list[str]
    color_corners: list[np.ndarray]
    depth_corners: list[np.ndarray]

    @property
    def outliers(self) -> list[str]:
        return [v.color for v in self.views if v.outlier]

    def report(self) -> dict[str, Any]:
        """The calibration report as JSON values (what goes into ``Rig.extra``)."""
        return {
            "board": {"cols": self.board.cols, "rows": self.board.rows, "square_m": self.board.square_m},
            "baseline_mm": self.stereo.baseline_m * 1000.0,
            "rotation_deg": self.stereo.rotation_deg,
            "depth_intrinsics": "calibrated" if self.depth.calibrated else "given",
            "spread": self.spread.summary(),
            "views": [v.to_dict() for v in self.views],
            "outliers": self.outliers,
            "dropped": list(self.dropped),
        }


def _load_all(images: Sequence[ImageLike], label: str) -> tuple[list[str], list[np.ndarray]]:
    names, grays = [], []
    for i, im in enumerate(images):
        if isinstance(im, (str, os.PathLike)):
            names.append(os.fspath(im))
            grays.append(read_gray(im))
        else:
            names.append(f"{label}[{i}]")
            grays.append(to_gray8(np.asarray(im), names[-1]))
    return names, grays


def _common_size(names: list[str], grays: list[np.ndarray]) -> tuple[int, int]:
    h0, w0 = grays[0].shape
    for n, g in zip(names, grays):
        if g.shape != (h0, w0):
            raise InputError(n, f"image is {g.shape[1]}x{g.shape[0]} but {names[0]} is {w0}x{h0}; one camera, one size")
    return (w0, h0)


def detect_all(
    grays: Sequence[np.ndarray], board: Chessboard, config: DetectionConfig, desc: str = "corners"
) -> list[tuple[np.ndarray | None, str | None]]:
    """``(corners (N, 2), None)`` or ``(None, reason)`` for each grey image, with a progress bar on a terminal."""
    return [detect_corners(g, board, config) for g in tqdm(grays, desc=desc, unit="img", disable=None, leave=False)]


def calibrate_rig(
    color_images: Sequence[ImageLike],
    depth_images: Sequence[ImageLike],
    board: Chessboard | tuple[int, int] = (9, 6),
    square_m: float = 0.025,
    depth_camera: Camera | None = None,
    config: CalibrationConfig | None = None,
    *,
    color_source: str = "color",
    depth_source: str = "depth",
    depth_camera_source: str = "depth camera",
) -> CalibrationResult:
    """Calibrate the colour camera, the depth camera and their relative pose from paired board views.

    Args:
        color_images, depth_images: the views, as image files or arrays (grey or BGR; 16-bit
            infrared is stretched).  Element i of one is paired with element i of the other.
        board: a :class:`Chessboard`, or ``(cols, rows)`` inner corners with ``square_m``.
        square_m: square side in metres (ignored when ``board`` is a :class:`Chessboard`).
        depth_camera: known intrinsics of the depth camera; then only its poses are estimated.
        config: options; defaults are :class:`CalibrationConfig`'s.
        color_source, depth_source, depth_camera_source: names used in error messages.

    Returns:
        :class:`CalibrationResult`; ``.rig`` is the :class:`~hcap.camera.Rig`.

    Raises:
        InputError: counts differ, images unreadable or of mixed sizes, the board is found nowhere
            (wrong ``board``?), fewer than ``config.min_pairs`` usable pairs, or given depth
            intrinsics that do not fit the depth images.
    """
    cfg = config or CalibrationConfig()
    if not isinstance(board, Chessboard):
        board = Chessboard(int(board[0]), int(board[1]), float(square_m))
    if len(color_images) != len(depth_images):
        raise InputError(
            depth_source,
            f"{len(depth_images)} depth images but {len(color_images)} colour images; views are paired by sorted file name",
        )
    if not color_images:
        raise InputError(color_source, "no images given")

    color_names, color_grays = _load_all(color_images, color_source)
    depth_names, depth_grays = _load_all(depth_images, depth_source)
    color_size = _common_size(color_names, color_grays)
    depth_size = _common_size(depth_names, depth_grays)
    if depth_camera is not None and tuple(depth_camera.size) != depth_size:
        raise InputError(
            depth_camera_source,
            f"intrinsics are for {depth_camera.size[0]}x{depth_camera.size[1]} images but the depth images are {depth_size[0]}x{depth_size[1]}",
        )

    det_c = detect_all(color_grays, board, cfg.detection, "colour corners")
    det_d = detect_all(depth_grays, board, cfg.detection, "depth corners")
    del color_grays, depth_grays
    found_c = [c for c, _ in det_c]
    found_d = [c for c, _ in det_d]
    n_larger = sum(why == LARGER_BOARD for _, why in det_c + det_d)
    n_found = sum(c is not None for c in found_c + found_d)
    if n_larger and n_larger >= n_found:
        raise InputError(
            color_source,
            f"the chessboard is larger than {board.cols}x{board.rows}: in {n_larger} of {len(det_c) + len(det_d)} images the "
            f"pattern continues past the corners found; --board counts inner corners (a board of 10x7 squares is 9x6)",
        )
    n_c = sum(c is not None for c in found_c)
    n_d = sum(c is not None for c in found_d)
    if n_c == 0 and n_d == 0:
        raise InputError(
            color_source,
            f"no {board.cols}x{board.rows} chessboard found in any of the {len(found_c)} colour and {len(found_d)} depth images "
            f"(--board counts inner corners: a board of 10x7 squares is 9x6)",
        )

    keep: list[int] = []
    dropped: list[str] = []
    for i, (c, d) in enumerate(zip(found_c, found_d)):
        if c is not None and d is not None:
            keep.append(i)
            continue
        missing = [n for n, x in ((color_names[i], c), (depth_names[i], d)) if x is None]
        log.warning("dropping view %s + %s: board not found in %s", color_names[i], depth_names[i], " and ".join(missing))
        dropped.append(missing[0])
    if len(keep) < cfg.min_pairs:
        where = color_source if n_c <= n_d else depth_source
        raise InputError(
            where,
            f"only {len(keep)} usable pairs (board {board.cols}x{board.rows} found in both images), need at least {cfg.min_pairs}; "
            f"board found in {n_c} of {len(found_c)} colour and {n_d} of {len(found_d)} depth images"
            + ("; is --board right? it counts inner corners (a board of 10x7 squares is 9x6)" if n_c + n_d < len(found_c) else ""),
        )

    views = [(color_names[i], depth_names[i], found_c[i], found_d[i]) for i in keep]
    result = _calibrate_views(views, board, color_size, depth_size, depth_camera, cfg, dropped)
    if cfg.drop_outliers and result.outliers:
        kept = [v for v, r in zip(views, result.views) if not r.outlier]
        if len(kept) >= cfg.min_pairs:
            log.info("recalibrating without %d outlier views: %s", len(views) - len(kept), ", ".join(result.outliers))
            again = _calibrate_views(kept, board, color_size, depth_size, depth_camera, cfg, dropped)
            # Report the outliers as views that were flagged and not used.
            removed = [r for r in result.views if r.outlier]
            for r in removed:
                r.used = False
            again.views.extend(removed)
            again.rig.extra = again.report()
            return again
        log.warning("not dropping outliers: only %d views would remain (need %d)", len(kept), cfg.min_pairs)
    return result


def _calibrate_views(
    views: list[tuple[str, str, np.ndarray, np.ndarray]],
    board: Chessboard,
    color_size: tuple[int, int],
    depth_size: tuple[int, int],
    depth_camera: Camera | None,
    cfg: CalibrationConfig,
    dropped: list[str],
) -> CalibrationResult:
    cc = [v[2] for v in views]
    dc = [v[3] for v in views]
    flags = camera_flags(cfg.camera_flags)
    try:
        color = calibrate_camera(cc, board, color_size, flags)
        depth = calibrate_camera(dc, board, depth_size, flags) if depth_camera is None else pose_views(dc, board, depth_camera)
        stereo = stereo_calibrate(cc, dc, board, color.camera, depth.camera)
    except cv2.error as exc:
        # Degenerate view sets (all boards parallel, ...) make OpenCV's solvers fail.
        msg = str(exc).strip().splitlines()[-1]
        raise InputError(views[0][0], f"calibration failed on these {len(views)} views ({msg}); vary the board's tilt") from None
    # Poses of each view with the final intrinsics (the spread check of the stereo transform).
    cpose = pose_views(cc, board, color.camera).board_to_camera
    dpose = pose_views(dc, board, depth.camera).board_to_camera
    spread = pose_spread(cpose, dpose, stereo.depth_from_color)
    per_view_stereo = stereo.per_view_rms_px
    outlier = (
        flag_outliers(per_view_stereo.max(axis=1), cfg.outlier_k, cfg.outlier_min_ratio)
        | flag_outliers(spread.translation_mm, cfg.outlier_k, cfg.outlier_pose_min_ratio)
        | flag_outliers(spread.rotation_deg, cfg.outlier_k, cfg.outlier_pose_min_ratio)
    )
    results = [
        ViewResult(
            color=cn,
            depth=dn,
            color_rms_px=float(color.per_view_rms_px[i]),
            depth_rms_px=float(depth.per_view_rms_px[i]),
            stereo_rms_px=(float(per_view_stereo[i, 0]), float(per_view_stereo[i, 1])),
            translation_delta_mm=float(spread.translation_mm[i]),
            rotation_delta_deg=float(spread.rotation_deg[i]),
            outlier=bool(outlier[i]),
        )
        for i, (cn, dn, _, _) in enumerate(views)
    ]
    for r in results:
        if r.outlier:
            log.warning(
                "outlier view %s + %s: stereo RMS %.3f / %.3f px, off the stereo pose by %.2f mm and %.3f deg",
                r.color, r.depth, *r.stereo_rms_px, r.translation_delta_mm, r.rotation_delta_deg,
            )
    rig = Rig(color=color.camera, depth=depth.camera, depth_from_color=stereo.depth_from_color, stereo_rms_px=stereo.rms_px)
    res = CalibrationResult(rig, board, color, depth, stereo, spread, results, list(dropped), cc, dc)
    rig.extra = res.report()
    return res


class RigCalibrator:
    """Estimator-style wrapper of :func:`calibrate_rig`: options in the constructor, ``fit`` on views.

    Example:
        >>> calib = RigCalibrator(board=(9, 6), square_m=0.025)
        >>> calib.board
        Chessboard(cols=9, rows=6, square_m=0.025)
    """

    def __init__(self, board: Chessboard | tuple[int, int] = (9, 6), square_m: float = 0.025,
                 depth_camera: Camera | None = None, config: CalibrationConfig | None = None):
        self.board = board if isinstance(board, Chessboard) else Chessboard(int(board[0]), int(board[1]), float(square_m))
        self.depth_camera = depth_camera
        self.config = config or CalibrationConfig()

    def fit(self, color_images: Sequence[ImageLike], depth_images: Sequence[ImageLike]) -> "RigCalibrator":
        """Calibrate from paired views; sets ``result_`` (:class:`CalibrationResult`) and ``rig_``."""
        self.result_ = calibrate_rig(color_images, depth_images, self.board, depth_camera=self.depth_camera, config=self.config)
        self.rig_ = self.result_.rig
        return self
