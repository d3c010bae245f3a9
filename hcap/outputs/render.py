"""Drawing a mesh over an image (the overlay videos): flat-shaded triangles, far to near, blended.

A small painter's-algorithm rasteriser on OpenCV (no GPU, no extra dependency): per triangle a
Lambert shade from its normal against the viewing direction, drawn from the farthest to the nearest,
then mixed with the image by ``alpha`` where the mesh covers it.  Good for a few thousand triangles
at video sizes (the demo's ~8 k face triangles at 640x480: ~15 ms a frame).
"""

from __future__ import annotations

import numpy as np


def shade_mesh(img: np.ndarray, points_cam: np.ndarray, triangles: np.ndarray, camera, colour_bgr,
               alpha: float = 0.55, edges: bool = False) -> np.ndarray:
    """``img`` (H, W, 3) uint8 with the mesh drawn over it (a new array).

    Args:
        points_cam: (V, 3) vertices in the camera's frame (z forward, metres).
        triangles: (T, 3) vertex indices.
        camera: a :class:`hcap.camera.Camera` (``project``).
        colour_bgr: the mesh's base colour.
        alpha: opacity of the mesh over the image.
        edges: also draw the triangle edges (darker), for a wireframe look.
    """
    import cv2

    P = np.asarray(points_cam, dtype=np.float64)
    T = np.asarray(triangles)
    front = np.all(P[T][:, :, 2] > 1e-3, axis=1)
    T = T[front]
    if len(T) == 0:
        return img.copy()
    uv = camera.project(P)
    v = P[T]
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    view = -v.mean(1)
    view /= np.maximum(np.linalg.norm(view, axis=1, keepdims=True), 1e-12)
    lambert = np.abs(np.einsum("ij,ij->i", n, view))  # both sides lit: no dependence on winding
    order = np.argsort(-v[:, :, 2].mean(1))
    layer = np.zeros_like(img)
    mask = np.zeros(img.shape[:2], np.uint8)
    base = np.asarray(colour_bgr, dtype=np.float64)
    pts = np.round(uv[T] * 16).astype(np.int32)  # 4 bits of sub-pixel precision
    h, w = img.shape[:2]
    for k in order:
        p = pts[k]
        if p[:, 0].max() < 0 or p[:, 1].max() < 0 or p[:, 0].min() >= w * 16 or p[:, 1].min() >= h * 16:
            continue
        c = tuple(float(x) for x in base * (0.35 + 0.65 * lambert[k]))
        cv2.fillConvexPoly(layer, p, c, cv2.LINE_AA, 4)
        cv2.fillConvexPoly(mask, p, 255, cv2.LINE_8, 4)
        if edges:
            cv2.polylines(layer, [p], True, tuple(0.6 * x for x in c), 1, cv2.LINE_AA, 4)
    m = (mask[..., None] / 255.0) * alpha
    return (img * (1 - m) + layer * m).astype(np.uint8)
