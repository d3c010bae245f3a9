"""The calibration target: a chessboard, its 3-D corner grid, and corner detection in images.

A board is described by its number of *inner* corners (``cols x rows``, OpenCV's pattern size) and
its square side in metres.  Board coordinates: corner ``(i, j)`` (column ``i``, row ``j``) is at
``(i * square_m, j * square_m, 0)``; corners are ordered row by row, as OpenCV returns them.

Orientation: OpenCV may return the corners of the same board in either of two orders (the second
one rotated by 180 degrees).  Stereo calibration needs the same order in both cameras, so
:func:`find_corners` puts them in a canonical order: the square between corners 0, 1, ``cols`` and
``cols + 1`` is the dark one.  That decides the order whenever ``cols + rows`` is odd (9x6, 7x6 ...);
for boards with ``cols + rows`` even both orders look the same and a warning says so.
"""

from __future__ import annotations

import glob
import logging
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from hcap.errors import InputError

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")


@dataclass(frozen=True)
class Chessboard:
    """A planar chessboard target.

    Args:
        cols: inner corners along a row (OpenCV's pattern width), at least 2.
        rows: inner corners along a column (pattern height), at least 2.
        square_m: side of one square in metres.

    Example:
        >>> board = Chessboard(9, 6, 0.025)
        >>> board.object_points().shape
        (54, 3)
        >>> board.object_points()[10].tolist()
        [0.025, 0.025, 0.0]
    """

    cols: int
    rows: int
    square_m: float

    def __post_init__(self) -> None:
        if int(self.cols) < 2 or int(self.rows) < 2:
            raise ValueError(f"a chessboard needs at least 2x2 inner corners, got {self.cols}x{self.rows}")
        if not (self.square_m > 0 and np.isfinite(self.square_m)):
            raise ValueError(f"square size must be positive, got {self.square_m}")

    @property
    def pattern_size(self) -> tuple[int, int]:
        """``(cols, rows)`` as OpenCV's ``patternSize``."""
        return (int(self.cols), int(self.rows))

    @property
    def n_corners(self) -> int:
        return int(self.cols) * int(self.rows)

    @property
    def orientation_is_unique(self) -> bool:
        """Whether the colours of the squares tell the two corner orders apart (``cols + rows`` odd)."""
        return (self.cols + self.rows) % 2 == 1

    def object_points(self) -> np.ndarray:
        """Corner positions on the board plane, (N, 3) float64 metres, row by row."""
        j, i = np.mgrid[0 : self.rows, 0 : self.cols]
        pts = np.zeros((self.n_corners, 3))
        pts[:, 0] = i.reshape(-1) * self.square_m
        pts[:, 1] = j.reshape(-1) * self.square_m
        return pts

    def __str__(self) -> str:
        return f"{self.cols}x{self.rows} ({self.square_m * 1000:g} mm squares)"


def parse_board(text: str, square_m: float, source: str = "--board") -> Chessboard:
    """Parse ``"9x6"`` (inner corners) into a :class:`Chessboard`.

    Example:
        >>> parse_board("9x6", 0.025)
        Chessboard(cols=9, rows=6, square_m=0.025)
        >>> parse_board("9", 0.025)
        Traceback (most recent call last):
        ...
        hcap.errors.InputError: --board: expected COLSxROWS of inner corners such as 9x6, got '9'
    """
    m = re.fullmatch(r"\s*(\d+)\s*[xX*,]\s*(\d+)\s*", str(text))
    if not m:
        raise InputError(source, f"expected COLSxROWS of inner corners such as 9x6, got {text!r}")
    try:
        return Chessboard(int(m.group(1)), int(m.group(2)), float(square_m))
    except ValueError as exc:
        raise InputError(source, str(exc)) from None


# -- images -----------------------------------------------------------------------------------


def resolve_image_paths(items: Sequence[str | os.PathLike], source: str) -> list[Path]:
    """Expand PATHS (folders, globs, files) into a sorted list of image files.

    Each item may be a folder (all images in it), a glob pattern (``"calib/left*.jpg"``) or a file.
    The result is sorted by file name, which is how colour and depth views are paired.
    """
    out: list[Path] = []
    for item in items:
        s = os.fspath(item)
        p = Path(s)
        if p.is_dir():
            found = [f for f in p.iterdir() if f.is_file() and f.suffix.lower() in IMAGE_SUFFIXES]
            if not found:
                raise InputError(p, "folder holds no images (" + ", ".join(IMAGE_SUFFIXES) + ")")
            out.extend(found)
        elif any(ch in s for ch in "*?["):
            found = [Path(f) for f in glob.glob(s) if Path(f).is_file()]
            if not found:
                raise InputError(s, "pattern matches no files")
            out.extend(found)
        elif p.is_file():
            out.append(p)
        else:
            raise InputError(p, "file not found")
    if not out:
        raise InputError(source, "no images given")
    # Sort by file name (the pairing key), then by full path so equal names in two folders are stable.
    unique = sorted(set(out), key=lambda f: (f.name, str(f)))
    return unique


def read_gray(path: str | os.PathLike) -> np.ndarray:
    """Read an image as 8-bit grey; 16-bit images (infrared streams) are stretched to 8 bits."""
    p = Path(path)
    if not p.is_file():
        raise InputError(p, "file not found")
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(p, "cannot decode image")
    return to_gray8(img, p)


def to_gray8(img: np.ndarray, source: str | os.PathLike = "<image>") -> np.ndarray:
    """An image (H, W), (H, W, 3) or (H, W, 4), uint8/uint16/float, as (H, W) uint8."""
    a = np.asarray(img)
    if a.ndim == 3 and a.shape[2] in (3, 4):
        a = cv2.cvtColor(a, cv2.COLOR_BGR2GRAY if a.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    elif a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    if a.ndim != 2:
        raise InputError(source, f"expected a grey or colour image, got shape {list(a.shape)}")
    if a.dtype == np.uint8:
        return a
    # Infrared frames of depth cameras are 16-bit with most of the range unused: stretch the 0.5-99.5
    # percentile range to 0..255 so the board has contrast (robust to a few saturated pixels).
    f = a.astype(np.float32)
    finite = f[np.isfinite(f)]
    if finite.size == 0:
        raise InputError(source, "image has no finite pixels")
    lo, hi = np.percentile(finite, [0.5, 99.5])
    if hi <= lo:
        return np.zeros(a.shape, np.uint8)
    return np.clip((f - lo) * (255.0 / (hi - lo)), 0, 255).astype(np.uint8)


# -- detection --------------------------------------------------------------------------------


@dataclass(frozen=True)
class DetectionConfig:
    """How chessboard corners are found and refined."""

    # cornerSubPix half-window in pixels (the search window is 2*w+1 wide).  11 is OpenCV's
    # stereo_calib sample and calibration tutorial, and reproduces the published RMS figures of the
    # opencv_stereo pairs (0.41 / 0.46 px); 5 gives lower RMS there (0.196 px) - see docs/calibrate.md.
    subpix_window: int = 11
    # OpenCV sample's termination: 30 iterations or a step under 0.01 px.
    subpix_iterations: int = 30
    subpix_eps: float = 0.01
    # Find the board on a copy no larger than this (pixels, longest side), refine at full resolution:
    # findChessboardCorners slows down sharply on multi-megapixel images; 0 = always full size.
    detect_max_side: int = 1600
    # Shrink the window on views whose squares are small, so that it never reaches the neighbouring
    # corners (half-window <= half the smallest corner spacing, less one pixel for the gradient).  A
    # fixed 11 px window drifts by pixels onto neighbouring edges when squares are ~15 px (measured on
    # rendered depth-camera views), the usual case for a depth camera's infrared image.
    adaptive_window: bool = True

    def __post_init__(self) -> None:
        if self.subpix_window < 0:
            raise ValueError(f"subpix_window must be >= 0, got {self.subpix_window}")
        if self.subpix_iterations < 1 or self.subpix_eps <= 0:
            raise ValueError("subpix_iterations must be >= 1 and subpix_eps > 0")


def find_corners(image: np.ndarray, board: Chessboard, config: DetectionConfig | None = None) -> np.ndarray | None:
    """Find the inner corners of ``board``; see :func:`detect_corners` (this returns only the corners)."""
    return detect_corners(image, board, config)[0]


# Why a board was not detected (second value of detect_corners).
NOT_FOUND = "not found"
LARGER_BOARD = "larger board"


def detect_corners(
    image: np.ndarray, board: Chessboard, config: DetectionConfig | None = None
) -> tuple[np.ndarray | None, str | None]:
    """Find the inner corners of ``board`` in a grey (H, W) uint8 image, refined to sub-pixel.

    Returns:
        ``(corners, None)`` with (N, 2) float64 pixel coordinates in canonical order (see the module
        docstring), or ``(None, reason)``: :data:`NOT_FOUND`, or :data:`LARGER_BOARD` when the
        pattern found is part of a larger checkerboard (OpenCV finds 8x6 inside a 9x6 board).

    Example:
        >>> from hcap.camera import Camera
        >>> from hcap.synthetic.chessboard import render_chessboard, board_facing_pose
        >>> cam = Camera.from_focal(400.0, (320, 240))
        >>> board = Chessboard(5, 4, 0.03)
        >>> img = render_chessboard(cam, board, board_facing_pose(board, 0.6))
        >>> detect_corners(img, board)[0].shape
        (20, 2)
        >>> detect_corners(img, Chessboard(7, 7, 0.03))[1]
        'not found'
    """
    cfg = config or DetectionConfig()
    gray = to_gray8(image)
    h, w = gray.shape
    scale = 1.0
    small = gray
    if cfg.detect_max_side and max(h, w) > cfg.detect_max_side:
        scale = cfg.detect_max_side / max(h, w)
        small = cv2.resize(gray, (round(w * scale), round(h * scale)), interpolation=cv2.INTER_AREA)
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    found, corners = cv2.findChessboardCorners(small, board.pattern_size, None, flags)
    if not found or corners is None:
        return None, NOT_FOUND
    # OpenCV 5 returns (N, 2), OpenCV 4 (N, 1, 2): reshape explicitly.
    c = np.asarray(corners, dtype=np.float32).reshape(-1, 2)
    if c.shape[0] != board.n_corners:
        return None, NOT_FOUND
    if continues_beyond(c, small, board):
        # OpenCV also finds an 8x6 part of a 9x6 board; pairs of such parts disagree between
        # cameras and calibrate to a wrong rig, so a part of a larger board is no detection.
        log.debug("a %dx%d pattern was found but the checkerboard continues beyond it", board.cols, board.rows)
        return None, LARGER_BOARD
    if scale != 1.0:
        c = (c + 0.5) / scale - 0.5
    win_px = cfg.subpix_window
    if cfg.adaptive_window:
        win_px = min(win_px, max(2, int(min_corner_spacing(c, board) / 2) - 1))
    if win_px > 0:
        crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, cfg.subpix_iterations, cfg.subpix_eps)
        win = (win_px, win_px)
        c = cv2.cornerSubPix(gray, c.reshape(-1, 1, 2).copy(), win, (-1, -1), crit).reshape(-1, 2)
    c = c.astype(np.float64)
    return canonical_order(c, gray, board), None


def min_corner_spacing(corners: np.ndarray, board: Chessboard) -> float:
    """Smallest distance in pixels between neighbouring corners (along rows and columns) of (N, 2) corners."""
    g = np.asarray(corners, dtype=np.float64).reshape(board.rows, board.cols, 2)
    along_rows = np.linalg.norm(np.diff(g, axis=1), axis=2).min()
    along_cols = np.linalg.norm(np.diff(g, axis=0), axis=2).min()
    return float(min(along_rows, along_cols))


def continues_beyond(corners: np.ndarray, gray: np.ndarray, board: Chessboard) -> bool:
    """Whether the checker pattern goes on past one side of the detected (N, 2) corners.

    The squares of the outer ring (half a square outside the outermost corners) are part of the
    board.  One square further out, a complete board has its white margin or the background; a
    part of a larger board has more squares there, alternating in step with the checker parity.
    Positions beyond the corners are extrapolated quadratically from the last three corners of each
    grid line, which follows the foreshortening and lens distortion that a homography misses.
    """
    if board.cols < 3 or board.rows < 3:
        return False
    g = np.asarray(corners, dtype=np.float64).reshape(board.rows, board.cols, 2)
    h, w = gray.shape

    def sample(p: np.ndarray) -> np.ndarray:
        out = np.full(len(p), np.nan)
        ok = np.isfinite(p).all(axis=1) & (p[:, 0] >= 1) & (p[:, 0] < w - 2) & (p[:, 1] >= 1) & (p[:, 1] < h - 2)
        xi, yi = np.round(p[ok, 0]).astype(int), np.round(p[ok, 1]).astype(int)
        out[ok] = sum(gray[yi + dy, xi + dx].astype(np.float64) for dy in (-1, 0, 1) for dx in (-1, 0, 1)) / 9.0
        return out

    def beyond(lines: np.ndarray, s: float) -> np.ndarray:
        # lines: (L, 3, 2) the last three corners of L grid lines, outermost last.  A homography
        # fitted to these corners alone (local perspective; lens distortion is nearly constant over
        # them) gives the points s squares past the outermost corner of each line.

        L = lines.shape[0]
        src = np.stack(np.meshgrid(np.arange(3.0), np.arange(L), indexing="xy"), -1).reshape(-1, 2)
        H, _ = cv2.findHomography(np.ascontiguousarray(src), np.ascontiguousarray(lines.reshape(-1, 2)))
        if H is None:
            return np.full((L, 2), np.nan)
        q = np.stack([np.full(L, 2.0 + s), np.arange(L, dtype=np.float64)], 1)
        return cv2.perspectiveTransform(q.reshape(-1, 1, 2), H).reshape(-1, 2)

    # Grey levels of the inner squares; which parity is dark is read from the image (OpenCV's order
    # may start on either colour).
    centres = 0.25 * (g[:-1, :-1] + g[:-1, 1:] + g[1:, :-1] + g[1:, 1:])
    level = sample(centres.reshape(-1, 2)).reshape(board.rows - 1, board.cols - 1)
    jj, ii = np.mgrid[0 : board.rows - 1, 0 : board.cols - 1]
    even = (ii + jj) % 2 == 0
    a, b = np.nanmean(level[even]), np.nanmean(level[~even])
    if not (np.isfinite(a) and np.isfinite(b)) or abs(a - b) < 10:
        return False
    even_is_dark = a < b
    # For each side: the grid lines ending there (outermost corner last), and the square indices
    # (i, j) of the squares one ring beyond the outer ring, beside line pairs k, k+1.
    k_r, k_c = np.arange(board.rows - 1), np.arange(board.cols - 1)
    sides = [
        (g[:, -3:], board.cols + 0 * k_r, k_r),  # right: squares at i = cols
        (g[:, 2::-1], -2 + 0 * k_r, k_r),  # left: i = -2
        (g[-3:, :].transpose(1, 0, 2), k_c, board.rows + 0 * k_c),  # bottom: j = rows
        (g[2::-1, :].transpose(1, 0, 2), k_c, -2 + 0 * k_c),  # top: j = -2
    ]
    contrast = abs(a - b)
    for lines, si, sj in sides:
        # The outer ring (half a square out) belongs to the board: if it does not read as a checker
        # row here, the extrapolation is off (or the image ends) and this side tells nothing.
        ring = sample(_midpoints(beyond(lines, 0.5)))
        ring_dark = ((si + sj + 1) % 2 == 0) == even_is_dark
        if not _alternates(ring, ring_dark, contrast):
            continue
        val = sample(_midpoints(beyond(lines, 1.5)))
        if _alternates(val, ~ring_dark, contrast):
            return True
    return False


def _alternates(values: np.ndarray, dark: np.ndarray, contrast: float) -> bool:
    """Whether neighbouring samples step down and up as the predicted dark/light pattern says: at
    least 3 neighbour pairs seen, 90 % of them darker on the predicted side by 15 % of the
    board's contrast (a white margin or smooth background does not step; clutter steps at random).
    """
    ok = np.isfinite(values[:-1]) & np.isfinite(values[1:])
    if ok.sum() < 3:
        return False
    step = (values[1:] - values[:-1])[ok]
    # +1 where the second of the pair is predicted light (so it should be brighter).
    sign = np.where(dark[:-1][ok] & ~dark[1:][ok], 1.0, -1.0)
    return bool(np.mean(step * sign > 0.15 * contrast) >= 0.9)


def _midpoints(p: np.ndarray) -> np.ndarray:
    return 0.5 * (p[:-1] + p[1:])


def canonical_order(corners: np.ndarray, gray: np.ndarray, board: Chessboard) -> np.ndarray:
    """Reverse the (N, 2) corner list if its first inner square is light (see module docstring)."""
    if not board.orientation_is_unique:
        log.debug("board %s looks the same rotated by 180 degrees; corner order is OpenCV's", board)
        return corners
    first = _square_brightness(corners, gray, board, 0, 0)
    last = _square_brightness(corners, gray, board, board.cols - 2, board.rows - 2)
    # The first and last inner squares have opposite colours on these boards: the darker is "first".
    return corners[::-1].copy() if first > last else corners


def _square_brightness(corners: np.ndarray, gray: np.ndarray, board: Chessboard, i: int, j: int) -> float:
    """Mean grey level near the centre of the inner square whose top-left corner is (i, j)."""
    g = corners.reshape(board.rows, board.cols, 2)
    quad = np.stack([g[j, i], g[j, i + 1], g[j + 1, i + 1], g[j + 1, i]])
    centre = quad.mean(axis=0)
    # Sample a small patch, a quarter of the square's size, around the centre.
    r = max(1, int(0.15 * np.linalg.norm(quad[2] - quad[0])))
    x, y = int(round(centre[0])), int(round(centre[1]))
    h, w = gray.shape
    patch = gray[max(0, y - r) : min(h, y + r + 1), max(0, x - r) : min(w, x + r + 1)]
    return float(patch.mean()) if patch.size else 128.0
