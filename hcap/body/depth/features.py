"""The person's normals, silhouette contour and head centre, and the face fit's translation prior."""

from __future__ import annotations

import logging
import math

import cv2
import numpy as np

from hcap.camera import Rig

log = logging.getLogger(__name__)


# -- step 6: normals, contour, head ---------------------------------------------------------
def depth_normals(points_img: np.ndarray, mask: np.ndarray, step: int = 2, smooth: int = 5,
                  jump_rel: float = 0.04) -> np.ndarray:
    """Unit normals (H, W, 3) from cross products of neighbouring points, facing the camera.

    The point image is first box-averaged inside ``mask`` (``smooth`` px), then
    ``n = (P[x+s] - P[x-s]) × (P[y+s] - P[y-s])``.  Pixels whose four neighbours are not all in the
    mask on the same surface get NaN.

    Example:
        >>> from hcap.body.depth import backproject_depth
        >>> from hcap.camera import Camera
        >>> cam = Camera.from_focal(100.0, (9, 9))
        >>> P = backproject_depth(np.full((9, 9), 2.0, np.float32), cam)
        >>> (depth_normals(P, np.ones((9, 9), bool))[4, 4].astype(float).round(3) + 0.0).tolist()
        [0.0, 0.0, -1.0]
    """
    P = np.asarray(points_img, dtype=np.float32)
    m = mask.astype(np.float32)
    if smooth > 1:
        k = (smooth, smooth)
        wsum = cv2.boxFilter(m, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
        Ps = cv2.boxFilter(P * m[..., None], -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
        Ps = Ps / np.maximum(wsum, 1e-6)[..., None]
    else:
        Ps = P
    s = int(step)
    h, w = mask.shape
    out = np.full((h, w, 3), np.nan, np.float32)
    if h <= 2 * s or w <= 2 * s:
        return out
    c = Ps[s:-s, s:-s]
    dx = Ps[s:-s, 2 * s:] - Ps[s:-s, :-2 * s]
    dy = Ps[2 * s:, s:-s] - Ps[:-2 * s, s:-s]
    n = np.cross(dx, dy)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    z = P[s:-s, s:-s, 2]
    ok = (mask[s:-s, s:-s] & mask[s:-s, 2 * s:] & mask[s:-s, :-2 * s] & mask[2 * s:, s:-s] & mask[:-2 * s, s:-s]
          & (norm[..., 0] > 1e-12))
    for nb in (P[s:-s, 2 * s:, 2], P[s:-s, :-2 * s, 2], P[2 * s:, s:-s, 2], P[:-2 * s, s:-s, 2]):
        ok &= np.abs(nb - z) < 2 * s * jump_rel * z
    n = n / np.maximum(norm, 1e-12)
    # Face the camera: the normal and the ray to the point point opposite ways.
    flip = np.einsum("ijk,ijk->ij", n, c) > 0
    n[flip] *= -1
    n[~ok] = np.nan
    out[s:-s, s:-s] = n
    return out


def silhouette_contour(mask: np.ndarray) -> np.ndarray:
    """The outer contour (M, 2) int32 of the largest blob in ``mask``, pixels (x, y).

    Example:
        >>> m = np.zeros((5, 5), bool); m[1:4, 1:4] = True
        >>> silhouette_contour(m).tolist()
        [[1, 1], [1, 3], [3, 3], [3, 1]]
    """
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    if len(rows) == 0:
        return np.zeros((0, 2), np.int32)
    # The mask's box with a pixel of zeros around it (or the image edge, as for the whole image):
    # the same contours, traced over the person instead of the whole frame.
    h, w = mask.shape
    y0, y1 = max(int(rows[0]) - 1, 0), min(int(rows[-1]) + 2, h)
    x0, x1 = max(int(cols[0]) - 1, 0), min(int(cols[-1]) + 2, w)
    contours, _ = cv2.findContours(np.ascontiguousarray(mask[y0:y1, x0:x1]).view(np.uint8), cv2.RETR_EXTERNAL,
                                   cv2.CHAIN_APPROX_SIMPLE, offset=(x0, y0))
    if not contours:
        return np.zeros((0, 2), np.int32)
    best = max(contours, key=cv2.contourArea)
    return best.reshape(-1, 2).astype(np.int32)


def head_center(points: np.ndarray, pixels: np.ndarray, up: np.ndarray, image_size: tuple[int, int],
                band_m: float = 0.20, depth_offset_m: float = 0.045) -> np.ndarray:
    """The head region's centre P_depth (3,): the top of the person's segment, pushed back along the ray.

    The head band is the person's points within ``band_m`` of the highest point (along ``up``); of
    its connected blobs in the image (a raised hand makes a second one) the largest is the head.

    Example:
        >>> pts = np.array([[0.0, -0.8, 2.0], [0.02, -0.75, 2.0], [0.0, 0.5, 2.0]])
        >>> px = np.array([[10, 2], [11, 2], [10, 30]])
        >>> head_center(pts, px, np.array([0.0, -1.0, 0.0]), (20, 40), depth_offset_m=0.0).round(3).tolist()
        [0.01, -0.775, 2.0]
    """
    P = np.asarray(points, dtype=np.float64)
    heights = P @ up
    top = _percentiles(heights, (99.5,))[0] if len(P) > 200 else heights.max()
    band = heights > top - band_m
    w, h = image_size
    px = np.asarray(pixels).astype(np.int64)
    bx, by = px[band, 0], px[band, 1]
    # The band's blobs in its box grown by the dilation's pixel (blobs, and their raster-order
    # numbering, are those of the whole image).
    x0, y0 = max(int(bx.min()) - 1, 0), max(int(by.min()) - 1, 0)
    x1, y1 = min(int(bx.max()) + 2, w), min(int(by.max()) + 2, h)
    img = np.zeros((y1 - y0, x1 - x0), np.uint8)
    img[by - y0, bx - x0] = 1
    # Close one-pixel gaps (noise holes) before splitting the band into blobs.
    img = cv2.dilate(img, np.ones((3, 3), np.uint8))
    n, lab = cv2.connectedComponents(img, connectivity=8)
    sel = band
    if n > 2:
        band_lab = np.zeros(len(P), lab.dtype)
        band_lab[band] = lab[by - y0, bx - x0]
        counts = np.bincount(band_lab, minlength=n)
        counts[0] = 0
        sel = band_lab == int(np.argmax(counts))
    c = P[sel].mean(axis=0)
    ray = c / max(np.linalg.norm(c), 1e-9)
    return c + depth_offset_m * ray


def face_translation_prior(p_depth: np.ndarray, rig: Rig) -> np.ndarray:
    """The face fit's translation prior T_g = M⁻¹ · P_depth: the head centre in colour-camera space (3,).

    ``M = rig.depth_from_color``; the colour camera sees the face, so its fit starts from where the
    depth camera found the head.

    Example:
        >>> from hcap.camera import Camera, Rig
        >>> M = np.eye(4); M[:3, 3] = [0.05, 0.0, 0.0]                  # colour camera 5 cm to the left
        >>> rig = Rig(Camera.from_focal(1800, (1280, 720)), Camera.from_focal(525, (640, 480)), M)
        >>> face_translation_prior(np.array([0.0, -0.5, 2.0]), rig).round(3).tolist()
        [-0.05, -0.5, 2.0]
    """
    p = np.asarray(p_depth, dtype=np.float64).reshape(3)
    return (rig.color_from_depth @ np.append(p, 1.0))[:3]


def _percentiles(v: np.ndarray, qs: tuple[float, ...]) -> np.ndarray:
    """``np.percentile(v, qs, axis=0)`` (linear method) of v (N,) or (N, K) float64, the same values:
    numpy's virtual index, partition and interpolation done once for all columns, without its
    per-call overhead (~0.1 ms, several calls a frame).  Falls back to numpy at the ends."""
    n = v.shape[0]
    idx = []
    for q in qs:
        q = q / 100
        vi = (n - 1) * q                                    # numpy's virtual index for 'linear'
        if not (0 <= vi < n - 1):
            return np.percentile(v, qs, axis=0)
        idx.append((vi, math.floor(vi)))
    p = np.partition(v, sorted({k for _, f in idx for k in (f, f + 1)}), axis=0)
    out = []
    for vi, f in idx:
        a, b = p[f], p[f + 1]
        t = vi - f
        diff = b - a
        # numpy's _lerp: from the nearer end, so that the result is exact at t = 0 and t = 1.
        out.append(b - diff * (1 - t) if t >= 0.5 else a + diff * t)
    return np.array(out)
