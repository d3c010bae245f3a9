"""Drawing a mesh over an image (the overlay videos): flat-shaded triangles, blended.

A small rasteriser on OpenCV (no GPU, no extra dependency): the triangles facing the camera (the
mesh's winding is taken outward on the whole), each with a Lambert shade from its normal against the
viewing direction quantised to ``levels`` greys, drawn one ``fillPoly`` a level from the farthest level
to the nearest, then mixed with the image by ``alpha`` where the mesh covers it.  Without depth
sorting inside a level, a fold of the mesh in front of another part can show through it: right for
an overlay that shows where the model is, not a renderer.
"""

from __future__ import annotations

import cv2
import numpy as np


def shade_mesh(img: np.ndarray, points_cam: np.ndarray, triangles: np.ndarray, camera, colour_bgr,
               alpha: float = 0.55, edges: bool = False, levels: int = 24) -> np.ndarray:
    """``img`` (H, W, 3) uint8 with the mesh drawn over it (a new array).

    Args:
        points_cam: (V, 3) vertices in the camera's frame (z forward, metres).
        triangles: (T, 3) vertex indices.
        camera: a :class:`hcap.camera.Camera` (``project``).
        colour_bgr: the mesh's base colour.
        alpha: opacity of the mesh over the image.
        edges: also draw the triangle edges (darker), for a wireframe look.
        levels: grey levels of the shading.
    """
    P = np.asarray(points_cam, dtype=np.float64)
    T = np.asarray(triangles)
    T = T[np.all(P[T][:, :, 2] > 1e-3, axis=1)]
    if len(T) == 0:
        return img.copy()
    v = P[T]
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    if np.sum(np.einsum("ij,ij->i", n, v.mean(1) - P.mean(0))) < 0:
        n = -n                                   # wound inward: turn the normals out
    view = -v.mean(1)
    view /= np.maximum(np.linalg.norm(view, axis=1, keepdims=True), 1e-12)
    facing = np.einsum("ij,ij->i", n, view)
    keep = facing > 0
    T, v, facing = T[keep], v[keep], facing[keep]
    uv = camera.project(P)
    pts = np.round(uv[T] * 16).astype(np.int32)  # 4 bits of sub-pixel precision
    level = np.minimum((facing * levels).astype(int), levels - 1)
    depth = v[:, :, 2].mean(1)
    layer = np.zeros_like(img)
    mask = np.zeros(img.shape[:2], np.uint8)
    base = np.asarray(colour_bgr, dtype=np.float64)
    present = np.unique(level)
    for lv in present[np.argsort([-depth[level == x].mean() for x in present])]:
        polys = list(pts[level == lv])
        c = tuple(float(x) for x in base * (0.35 + 0.65 * (lv + 0.5) / levels))
        cv2.fillPoly(layer, polys, c, cv2.LINE_8, 4)
        cv2.fillPoly(mask, polys, 255, cv2.LINE_8, 4)
        if edges:
            cv2.polylines(layer, polys, True, tuple(0.6 * x for x in c), 1, cv2.LINE_AA, 4)
    out = img.copy()
    ys, xs = np.nonzero(mask)
    if len(ys) == 0:
        return out
    win = np.s_[ys.min():ys.max() + 1, xs.min():xs.max() + 1]   # blend where the mesh is only
    m = (mask[win][..., None] / 255.0) * alpha
    out[win] = (img[win] * (1 - m) + layer[win] * m).astype(np.uint8)
    return out
