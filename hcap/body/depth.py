"""Depth frames: uint16 depth -> the person's points, normals, silhouette, contour and head centre.

The pipeline for one frame (each step a plain function; :func:`segment_person` composes them):

1. :func:`depth_to_metres` checks the raw frame (uint16 units, size of the intrinsics, not empty)
   and scales it to metres;
2. :func:`backproject_depth` lifts every pixel to camera space with the depth camera's intrinsics;
3. :func:`fit_floor_plane` finds the floor by RANSAC among near-horizontal planes (the camera is
   assumed roughly upright, within ``floor_max_tilt_deg``);
4. foreground = readings in the depth range and off the floor;
5. :func:`depth_components` splits the foreground at depth discontinuities into connected parts;
   the person is the nearest (or the largest) part of plausible human size, with its fragments
   (:func:`attach_fragments`) and, when tracking, the parts that lie where it was in the previous
   frame at its depth then (:func:`join_previous`);
6. :func:`depth_normals` from cross products of neighbouring points, :func:`silhouette_contour`,
   and :func:`head_center` (the top of the person's segment), which gives the face fit's
   translation prior through :func:`face_translation_prior` (``T_g = M⁻¹ · P_depth``).

A take's frames in order, as a tracker reads them: :func:`segment_take` (each frame cut with the
previous frame's segment, the floor held once found) and :class:`SegmentWorker` (the same in a
worker process, ahead of the caller: one core fits while the other segments).

Conventions: camera space is OpenCV's (x right, y down, z forward, metres); pixels are (x, y), 0-based.

Example:
    >>> cam = Camera.from_focal(50.0, (64, 48))
    >>> raw = np.zeros((48, 64), np.uint16); raw[:] = 4000      # a wall 4 m away
    >>> raw[4:44, 28:36] = 2000                                  # a 1.6 m x 0.32 m "person" at 2 m
    >>> seg = segment_person(raw, cam, DepthConfig(floor=False))
    >>> int(seg.mask.sum()), round(seg.height_m, 2), round(float(seg.points[:, 2].mean()), 2)
    (320, 1.56, 2.0)
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass, field
from typing import Iterator, NamedTuple

import numpy as np

from hcap.camera import Camera, Rig
from hcap.errors import InputError

log = logging.getLogger(__name__)

class NoPersonError(InputError):
    """A valid depth frame in which no person-sized part was found (a tracker may skip the frame)."""


# The camera's "up" in its own frame when it stands upright: OpenCV y points down.
CAMERA_UP = np.array([0.0, -1.0, 0.0])


@dataclass
class DepthConfig:
    """How a depth frame is cut down to the person (defaults with their reasons)."""

    # Metres per depth unit: Kinect and RealSense PNGs store millimetres.
    scale_m: float = 0.001
    # Working range of Kinect-class sensors (0.4-6 m): nearer readings are invalid or a hand over the
    # lens; the room beyond is rejected by size (walls are wider than any person), not by range.
    min_depth_m: float = 0.4
    max_depth_m: float = 6.0
    # Remove the floor (RANSAC) so that the feet do not join the person to the ground.
    floor: bool = True
    # A floor point lies within this of the plane: about 3 sigma of Kinect noise at 3 m.
    floor_inlier_m: float = 0.04
    # Points this close above the floor are cut with it (feet's soles; noise at the contact).
    floor_clearance_m: float = 0.05
    # The floor normal must lie within this angle of the camera's up (-y): cameras stand upright or
    # look down at the floor (a camera on a shelf); walls are 90 degrees off.
    floor_max_tilt_deg: float = 60.0
    # RANSAC: hypotheses and the points they are scored on (enough for a 99.9% hit when the floor
    # holds >= 10% of the points; scoring on a subsample keeps it a few milliseconds).
    floor_ransac_iters: int = 200
    floor_ransac_points: int = 4000
    # The floor must hold at least this share of the valid points to be believed, and it is the
    # lowest surface: at most this share of the points may lie below it.
    floor_min_fraction: float = 0.03
    floor_max_below: float = 0.02
    # Neighbouring pixels belong to one surface when their depths differ by less than this share
    # of the depth: both a pixel's footprint and the sensor's depth step grow with distance.
    jump_rel: float = 0.04
    # Plausible size of a (possibly cut-off or crouching) person, metres; the tests check the
    # real frames against a tighter human range.
    min_height_m: float = 0.5
    max_height_m: float = 2.4
    # A T-pose spans about 1.8 m; wider parts are walls and furniture.
    max_width_m: float = 2.2
    # Smallest metric area (m^2) of a person seen from the front, about a crouching child.
    min_area_m2: float = 0.08
    # A part that is a flat horizontal sheet (thickness below this, metres, normal within 45 degrees
    # of up) is floor or a table, not a person, whose front alone is ~10 cm deep.
    min_thickness_m: float = 0.03
    # Which person when there are several: "nearest" (median depth) or "largest" (metric area).
    select: str = "nearest"
    # Gaps without readings up to this wide (px at 640 wide; scaled with the image) are bridged
    # between surfaces at one depth: stereo cameras leave rings of holes around the head and arms.
    bridge_px: int = 15
    # ... when the readings around the gap differ by less than this share of the depth: across a
    # gap the surface is unseen, and a chin stands ~8 cm in front of the chest at 1 m.
    bridge_jump_rel: float = 0.10
    # Parts smaller than this share of the person, within bridge_px of it at its depth, join it:
    # edge holes cut thin limbs off at a distance (both shins of a person 4 m away, at 320x240).
    fragment_max_share: float = 0.6
    # Tracking (segment_person's ``previous``): parts of a frame lying mostly (this share of their
    # pixels) where the person was in the previous frame, grown by previous_reach_px (at 640 wide;
    # a kicking foot moves ~15 cm, ~20 px at 640 and 3.5 m, in a frame), join the person ...
    previous_share: float = 0.5
    previous_reach_px: int = 16
    # ... when, where they overlap it, their depth changed by less than this since (a limb moves
    # ~15 cm a frame; the wall seen between the legs where a leg was lies a metre behind it).
    previous_change_m: float = 0.3
    # Compute the normals at all (a tracker that uses its model's normals can skip them).
    normals: bool = True
    # Normals from neighbours this many pixels apart on a box-smoothed point image: at 320x240 and
    # 3 m, adjacent pixels are 1 cm apart and noise of a few mm would swamp their cross product.
    normal_step_px: int = 2
    normal_smooth_px: int = 5
    # Head: the person's points within this of the top (a head is ~23 cm tall; the shoulders start lower).
    head_band_m: float = 0.20
    # The visible points cover the front of the head, whose centroid lies in front of its centre:
    # push the centroid back along the ray by this much.  A sphere of radius 9 cm would give r/2 =
    # 4.5 cm, but a head's face protrudes: on hcap demo's MakeHuman head 4.5 cm left P_depth 22 mm in
    # front of the head's centre (the face fit's T_g with it), 6.7 cm leaves 2 mm.
    head_depth_offset_m: float = 0.067


@dataclass
class FloorPlane:
    """A plane ``normal · x + offset = 0`` in camera space; ``normal`` is unit and points up (to the camera's side)."""

    normal: np.ndarray
    offset: float
    inlier_fraction: float = 0.0

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Signed height (N,) of points (N, 3) above the plane, metres."""
        return np.asarray(points, dtype=np.float64) @ self.normal + self.offset


@dataclass
class PersonSegment:
    """One depth frame cut down to the person.

    Attributes:
        mask: (H, W) bool silhouette of the person (small holes between its surfaces bridged).
        points: (N, 3) float32 camera-space points of the mask's pixels that have readings, row-major order.
        pixels: (N, 2) float32 pixel coordinates (x, y) of those points.
        normals: (N, 3) float32 unit normals facing the camera; NaN where the neighbourhood is incomplete.
        contour: (M, 2) int32 outer contour of the silhouette, pixels (x, y).
        head_center: (3,) P_depth, the head region's centre in camera space (metres).
        floor: the floor plane, or None when there was none (or it was not searched for).
        up: (3,) unit up direction used for heights (the floor normal, else the camera's -y).
        height_m: extent of the person along ``up``.
        width_m: horizontal extent of the person (perpendicular to ``up``, along the camera's x).
        depth_m: (H, W) float32 depth image in metres (0 = no reading).
    """

    mask: np.ndarray
    points: np.ndarray
    pixels: np.ndarray
    normals: np.ndarray
    contour: np.ndarray
    head_center: np.ndarray
    floor: FloorPlane | None
    up: np.ndarray
    height_m: float
    width_m: float
    depth_m: np.ndarray = field(repr=False)


# -- step 1: checking and scaling ------------------------------------------------------------
def depth_to_metres(raw: np.ndarray, camera: Camera | None = None, scale_m: float = 0.001,
                    source: str | os.PathLike = "<depth>") -> np.ndarray:
    """Check a raw depth frame and return it in metres, float32 (H, W), 0 = no reading.

    Raises :class:`InputError` naming ``source`` for: float data (metres? NaN?), more than one
    channel, a size that differs from the intrinsics', no readings at all, and integer values too
    small to be millimetres.

    Example:
        >>> depth_to_metres(np.full((2, 3), 1500, np.uint16)).astype(float).round(3).tolist()[0]
        [1.5, 1.5, 1.5]
    """
    a = np.asarray(raw)
    if a.ndim != 2:
        raise InputError(source, f"depth must be a single-channel (H, W) image, got shape {list(a.shape)}")
    if np.issubdtype(a.dtype, np.floating):
        if not np.all(np.isfinite(a)):
            raise InputError(source, "depth contains NaN or infinite values; hcap reads uint16 depth units (0 = no reading)")
        raise InputError(source, f"depth is {a.dtype} (metres?); hcap reads uint16 depth units, "
                                 "convert with (depth_m * 1000).astype(np.uint16) and scale 0.001")
    if a.dtype != np.uint16:
        raise InputError(source, f"depth is {a.dtype}; expected uint16 depth units")
    h, w = a.shape
    if camera is not None and tuple(camera.size) != (w, h):
        raise InputError(source, f"depth image is {w}x{h} but the intrinsics are for "
                                 f"{camera.size[0]}x{camera.size[1]}; give the depth camera's intrinsics at this size")
    n_valid = int(np.count_nonzero(a))
    if n_valid == 0:
        raise InputError(source, "depth has no readings (all pixels are 0)")
    depth = np.multiply(a, np.float32(scale_m), dtype=np.float32)
    # The median reading is at least the lower middle one, so it can only be under 5 cm when more
    # than half of the readings are (the usual frame is decided by one count, without a sort).
    n_small = int(np.count_nonzero(depth < np.float32(0.05))) - (a.size - n_valid)
    med = 1.0
    if n_small > (n_valid - 1) // 2:
        med = float(np.median(depth[a > 0]))
    if med < 0.05:
        raise InputError(source, f"median depth is {med * 1000:.1f} mm at scale {scale_m} m/unit: the values look "
                                 "like metres stored as integers; store millimetres (or pass the right scale)")
    return depth


# -- step 2: points --------------------------------------------------------------------------
def backproject_depth(depth_m: np.ndarray, camera: Camera) -> np.ndarray:
    """Lift a depth image (H, W) in metres to an organised point image (H, W, 3), camera space.

    Lens distortion is ignored (depth cameras deliver rectified images).

    Example:
        >>> cam = Camera.from_focal(100.0, (4, 2))
        >>> backproject_depth(np.full((2, 4), 2.0, np.float32), cam)[0, 0].astype(float).round(3).tolist()
        [-0.03, -0.01, 2.0]
    """
    d = np.asarray(depth_m, dtype=np.float32)
    if d.ndim != 2:
        raise ValueError(f"depth must be (H, W), got {d.shape}")
    h, w = d.shape
    xs = (np.arange(w, dtype=np.float32) - np.float32(camera.cx)) / np.float32(camera.fx)
    ys = (np.arange(h, dtype=np.float32) - np.float32(camera.cy)) / np.float32(camera.fy)
    pts = np.empty((h, w, 3), dtype=np.float32)
    pts[..., 0] = xs[None, :] * d
    pts[..., 1] = ys[:, None] * d
    pts[..., 2] = d
    return pts


# -- step 3: floor -------------------------------------------------------------------------
def fit_floor_plane(points: np.ndarray, inlier_m: float = 0.04, max_tilt_deg: float = 60.0,
                    iters: int = 200, n_score: int = 4000, min_fraction: float = 0.03,
                    max_below: float = 0.02, min_height_m: float = 0.3, seed: int = 0) -> FloorPlane | None:
    """RANSAC for the floor: the near-horizontal plane below the camera with the most inliers.

    Args:
        points: (N, 3) camera-space points (valid readings only).
        inlier_m: distance of an inlier from the plane.
        max_tilt_deg: largest angle between the plane's normal and the camera's up (-y).
        iters: hypotheses; n_score: points each hypothesis is scored on.
        min_fraction: the plane must hold at least this share of the points, else None.
        max_below: at most this share of the points may lie below the plane (it is the lowest surface).
        min_height_m: the camera stands at least this high above the floor (a plane closer under
            it is a seat or a lap; body-tracking cameras stand at 0.5-2 m).

    Returns:
        The plane refined by least squares on its inliers (normal pointing up), or None.

    Example:
        >>> rng = np.random.default_rng(0)
        >>> xz = rng.uniform([-1, 1], [1, 4], (500, 2))
        >>> floor = np.stack([xz[:, 0], np.full(500, 1.2), xz[:, 1]], 1)      # 1.2 m below the camera
        >>> plane = fit_floor_plane(floor)
        >>> plane.normal.round(3).tolist(), round(plane.offset, 3)
        ([0.0, -1.0, 0.0], 1.2)
    """
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(P) < 3:
        return None
    rng = np.random.default_rng(seed)
    score_pts = P[rng.choice(len(P), min(n_score, len(P)), replace=False)]
    # Hypotheses from local triplets (a point and two of its 32 nearest neighbours): three points
    # drawn from one neighbourhood lie on one surface far more often than three drawn anywhere, so a
    # floor holding 10% of the scene is hit in ~10% of the hypotheses instead of 0.1%.
    from scipy.spatial import cKDTree

    k = min(32, len(score_pts))
    seeds = rng.integers(0, len(score_pts), size=iters)
    _, nbr = cKDTree(score_pts).query(score_pts[seeds], k=k)
    nbr = np.asarray(nbr).reshape(iters, k)
    pick = nbr[np.arange(iters)[:, None], rng.integers(1, max(k, 2), size=(iters, 2)) % k]
    tri = np.concatenate([score_pts[seeds][:, None], score_pts[pick]], axis=1)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 1e-9
    n = n[ok] / norm[ok, None]
    p0 = tri[ok, 0]
    # Orient every normal up (towards -y) and keep the near-horizontal ones below the camera.
    n *= np.where(n @ CAMERA_UP < 0, -1.0, 1.0)[:, None]
    d = -np.einsum("ij,ij->i", n, p0)
    keep = (n @ CAMERA_UP >= math.cos(math.radians(max_tilt_deg))) & (d > min_height_m)
    if not keep.any():
        return None
    n, d = n[keep], d[keep]
    signed = score_pts @ n.T + d
    counts = (np.abs(signed) < inlier_m).sum(axis=0)
    # The floor is the lowest surface: a plane with much of the scene below it is a table, a seat
    # or a crouching person's thighs.
    below = (signed < -3 * inlier_m).sum(axis=0)
    counts = np.where(below <= max_below * len(score_pts), counts, 0)
    best = int(np.argmax(counts))
    if counts[best] < min_fraction * len(score_pts):
        return None
    # Least-squares refinement (two rounds) on all inliers of the best hypothesis.
    normal, offset = n[best], d[best]
    for _ in range(2):
        inl = P[np.abs(P @ normal + offset) < inlier_m]
        if len(inl) < 3:
            break
        c = inl.mean(axis=0)
        _, _, vt = np.linalg.svd(inl - c, full_matrices=False)
        cand = vt[2] * (1.0 if vt[2] @ CAMERA_UP >= 0 else -1.0)
        if cand @ CAMERA_UP < math.cos(math.radians(max_tilt_deg)):
            break
        normal, offset = cand, float(-cand @ c)
    frac = float(np.mean(np.abs(P @ normal + offset) < inlier_m))
    return FloorPlane(normal=normal.astype(np.float64), offset=float(offset), inlier_fraction=frac)


# -- step 5: connected parts ---------------------------------------------------------------
def depth_components(depth_m: np.ndarray, mask: np.ndarray, jump_rel: float = 0.04,
                     bridge_px: int = 0, bridge_jump_rel: float = 0.10) -> tuple[np.ndarray, int]:
    """Label the 4-connected parts of ``mask`` whose neighbouring depths differ by < ``jump_rel`` · depth.

    Gaps without readings up to ``bridge_px`` wide between surfaces within ``bridge_jump_rel`` are bridged
    (a stereo camera leaves such rings of holes, e.g. between the head and the shoulders), so the
    labels may cover pixels outside ``mask``; intersect with ``mask`` for the measured ones.

    Returns (labels (H, W) int32 with 0 = none, number of labels).

    Example:
        >>> d = np.array([[1.0, 1.0, 2.0, 2.0]], np.float32)
        >>> depth_components(d, d > 0)[0].tolist()
        [[1, 1, 2, 2]]
    """
    labels, n, _, _ = _depth_components(depth_m, mask, jump_rel, bridge_px, bridge_jump_rel)
    return labels, n


def _depth_components(depth_m, mask, jump_rel, bridge_px, bridge_jump_rel):
    """:func:`depth_components`, each label's bounding box, (n + 1, 4) int ``y0, y1, x0, x1`` (end
    exclusive; row 0 unused): the box of the label's interior pixels grown by the two steps in which
    the border pixels join, so it holds every pixel of the label; and (n + 1,) the number of each
    label's pixels inside ``mask`` (the measured ones; 0 for label 0)."""
    import cv2

    depth_m = np.asarray(depth_m, np.float32)
    measured = mask
    if bridge_px > 1:
        d, mask = _bridge_holes(depth_m, mask, bridge_px, bridge_jump_rel)
        # The filled gap's edges then link with the looser tolerance too: a filled pixel, the pixel
        # below it and the pixels right of those (np.roll's wrap-around at the last row and column
        # kept, so the labels do not change from the earlier implementation).
        loose = mask & ~(depth_m > 0)
        lo2 = loose.copy()
        lo2[1:] |= loose[:-1]
        lo2[0] |= loose[-1]
        lo3 = lo2.copy()
        lo3[:, 1:] |= lo2[:, :-1]
        lo3[:, 0] |= lo2[:, -1]
        tol = np.where(lo3, np.float32(bridge_jump_rel), np.float32(jump_rel)) * d
    else:
        d = np.where(mask, depth_m, np.float32(0))
        tol = np.float32(jump_rel) * d
    h, w = d.shape
    # Links to the right and down neighbours that lie on the same surface (|d1 - d0| and the larger
    # tolerance by OpenCV on the image views: the same floats, half the time of numpy's temporaries).
    right = mask[:, :-1] & mask[:, 1:] & _same_surface(d[:, :-1], d[:, 1:], tol[:, :-1], tol[:, 1:])
    down = mask[:-1, :] & mask[1:, :] & _same_surface(d[:-1, :], d[1:, :], tol[:-1, :], tol[1:, :])
    # A pixel is interior when all of its links inside the mask hold; label the interiors, then give
    # each border pixel the label of a neighbour it links to (so the silhouette keeps its edge pixels).
    broken = np.zeros((h, w), bool)
    broken[:, :-1] |= mask[:, 1:] & ~right
    broken[:, 1:] |= mask[:, :-1] & ~right
    broken[:-1, :] |= mask[1:, :] & ~down
    broken[1:, :] |= mask[:-1, :] & ~down
    interior = mask & ~broken
    n, labels, stats, _ = cv2.connectedComponentsWithStats(interior.astype(np.uint8), connectivity=4,
                                                            ltype=cv2.CV_32S)
    # Border pixels are few (a part's outline): work on their index list, not on whole-image passes.
    # Two passes reach border pixels one step from an interior pixel; within a pass every pixel reads
    # the labels as the pass began, preferring its right, left, lower, then upper neighbour.
    # Pixels of each label inside ``measured`` (the caller's mask): the interiors' areas, less the
    # bridged pixels among them, plus the measured border pixels that join below.
    counts = stats[:, cv2.CC_STAT_AREA].astype(np.int64)
    if measured is not mask:
        uy, ux = np.nonzero(interior & ~measured)
        counts -= np.bincount(labels[uy, ux], minlength=n)
    ty, tx = np.nonzero(mask & broken)  # the border pixels: in the mask, not interior, so unlabelled
    for _ in range(2):
        if len(ty) == 0:
            break
        got = np.zeros(len(ty), np.int32)
        for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
            inside = (got == 0) & (ty + dy >= 0) & (ty + dy < h) & (tx + dx >= 0) & (tx + dx < w)
            i = np.flatnonzero(inside)
            yy, xx = ty[i], tx[i]
            link = right[yy, np.minimum(xx, xx + dx)] if dy == 0 else down[np.minimum(yy, yy + dy), xx]
            lab = labels[yy + dy, xx + dx]
            ok = link & (lab > 0)
            got[i[ok]] = lab[ok]
        done = got > 0
        labels[ty[done], tx[done]] = got[done]
        counts += np.bincount(got[done & measured[ty, tx]], minlength=n)
        ty, tx = ty[~done], tx[~done]
    x0, y0, bw, bh = stats[:, 0], stats[:, 1], stats[:, 2], stats[:, 3]
    boxes = np.stack([np.maximum(y0 - 2, 0), np.minimum(y0 + bh + 2, h),
                      np.maximum(x0 - 2, 0), np.minimum(x0 + bw + 2, w)], axis=1).astype(np.int64)
    counts[0] = 0
    return labels, int(n - 1), boxes, counts


def _same_surface(d0, d1, t0, t1) -> np.ndarray:
    """``|d1 - d0| < max(t0, t1)`` of float32 image views (OpenCV when the views are not empty)."""
    import cv2

    if d0.size == 0:
        return np.zeros(d0.shape, bool)
    return cv2.absdiff(d1, d0) < cv2.max(t0, t1)


def _bridge_holes(depth_m: np.ndarray, mask: np.ndarray, k: int, jump_rel: float) -> tuple[np.ndarray, np.ndarray]:
    """Fill the pixels without a reading whose k x k neighbourhood holds readings of one surface only
    (max - min below ``jump_rel`` of the depth, counting every reading, also those outside ``mask``)
    and whose nearest reading is in ``mask``; they take that nearest depth."""
    import cv2

    kernel = np.ones((k, k), np.uint8)
    d_all = np.asarray(depth_m, np.float32)
    big = np.float32(1e6)
    pos = d_all > 0
    far = cv2.dilate(d_all, kernel)
    near_all = cv2.erode(np.where(pos, d_all, big), kernel)
    near_fg = cv2.erode(np.where(mask, d_all, big), kernel)
    fill = ~pos & (near_fg < 1e5) & (near_fg <= near_all) & (far - near_all < jump_rel * near_all)
    d = np.where(mask, d_all, np.float32(0))
    d[fill] = near_fg[fill]
    return d, mask | fill


def _median(v: np.ndarray) -> float:
    """``float(np.median(v))`` of a non-empty 1-D array without NaN, the same value (the middle element,
    or the two middle ones averaged in ``v``'s dtype) without np.median's per-call overhead, which
    dominates for the small parts it is called on several times a frame."""
    k = len(v)
    p = np.partition(v, ((k - 1) // 2, k // 2))
    return float((p[(k - 1) // 2] + p[k // 2]) / 2)


def _label_boxes(labels: np.ndarray) -> np.ndarray:
    """Bounding boxes (L + 1, 4) ``y0, y1, x0, x1`` of the labels 1..L of an int image (empty ones 0, 0, 0, 0)."""
    ys, xs = np.nonzero(labels > 0)
    lab = labels[ys, xs]
    m = int(labels.max()) + 1 if labels.size else 1
    boxes = np.zeros((m, 4), np.int64)
    if len(lab):
        boxes[:, 0], boxes[:, 2] = labels.shape[0], labels.shape[1]
        np.minimum.at(boxes[:, 0], lab, ys)
        np.maximum.at(boxes[:, 1], lab, ys + 1)
        np.minimum.at(boxes[:, 2], lab, xs)
        np.maximum.at(boxes[:, 3], lab, xs + 1)
        empty = boxes[:, 1] == 0
        boxes[empty] = 0
    return boxes


def attach_fragments(labels: np.ndarray, person: int, depth_m: np.ndarray, reach_px: int,
                     jump_rel: float = 0.10, max_share: float = 0.6, passes: int = 2,
                     boxes: np.ndarray | None = None) -> np.ndarray:
    """The person's mask (H, W) with the small parts that lie within ``reach_px`` of it at its depth.

    Edge holes cut thin limbs at a distance (a hand at 4 m is two pixels wide, and the sensor drops
    pixels beside depth jumps), leaving a hand, a foot or both shins as fragments of their own.  A
    part joins when it is smaller than ``max_share`` of the person and some of the person's pixels
    next to it lie within ``jump_rel`` of its median depth; ``passes`` rounds reach fragments of fragments.
    ``boxes`` (L + 1, 4) ``y0, y1, x0, x1``: boxes holding each label (found when not given); each part
    is examined in its box grown by ``reach_px``, not over the whole image.

    Example:
        >>> lab = np.zeros((1, 12), np.int32); lab[0, :6] = 1; lab[0, 8] = 2; lab[0, 7] = 3
        >>> d = np.full((1, 12), 2.0, np.float32); d[0, 7] = 3.0       # part 3 is a metre behind
        >>> attach_fragments(lab, 1, d, 3).astype(int).tolist()
        [[1, 1, 1, 1, 1, 1, 0, 0, 1, 0, 0, 0]]
    """
    import cv2

    mask = labels == person
    if reach_px < 1:
        return mask
    if boxes is None:
        boxes = _label_boxes(labels)
    h, w = labels.shape
    r = int(reach_px)
    k = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
    n_person = int(np.count_nonzero(mask))
    out = mask.copy()
    done = {int(person)}

    def grow(b):  # a box y0, y1, x0, x1 grown by the reach, inside the image
        return max(int(b[0]) - r, 0), min(int(b[1]) + r, h), max(int(b[2]) - r, 0), min(int(b[3]) + r, w)

    ob = tuple(int(v) for v in boxes[person])  # the box of `out`
    for _ in range(passes):
        # Parts within reach of the mask: looked for in the mask's box grown by the reach.
        y0, y1, x0, x1 = grow(ob)
        o, lb = out[y0:y1, x0:x1], labels[y0:y1, x0:x1]
        near = cv2.dilate(np.ascontiguousarray(o).view(np.uint8), k).view(bool)
        cand = [int(c) for c in np.unique(lb[near & ~o & (lb > 0)]) if int(c) not in done]
        grown = False
        for lab in cand:
            y0, y1, x0, x1 = grow(boxes[lab])
            part = labels[y0:y1, x0:x1] == lab
            if int(np.count_nonzero(part)) > max_share * n_person:
                continue
            done.add(lab)
            d = depth_m[y0:y1, x0:x1]
            o = out[y0:y1, x0:x1]
            touch = cv2.dilate(part.view(np.uint8), k).view(bool) & o & (d > 0)
            part_z = part & (d > 0)
            if not touch.any() or not part_z.any():
                continue
            # Joined when some of the person's pixels next to it lie at its depth (a raised knee
            # beside a standing shin is nearer; the thigh the shin belongs to is not).
            z_part = _median(d[part_z])
            same = np.abs(d[touch] - z_part) < jump_rel * z_part
            if int(same.sum()) >= min(3, int(touch.sum())):
                o |= part
                b = boxes[lab]
                ob = (min(ob[0], int(b[0])), max(ob[1], int(b[1])), min(ob[2], int(b[2])), max(ob[3], int(b[3])))
                grown = True
        if not grown:
            break
    return out


# -- step 6: normals, contour, head ---------------------------------------------------------
def depth_normals(points_img: np.ndarray, mask: np.ndarray, step: int = 2, smooth: int = 5,
                  jump_rel: float = 0.04) -> np.ndarray:
    """Unit normals (H, W, 3) from cross products of neighbouring points, facing the camera.

    The point image is first box-averaged inside ``mask`` (``smooth`` px), then
    ``n = (P[x+s] - P[x-s]) × (P[y+s] - P[y-s])``.  Pixels whose four neighbours are not all in the
    mask on the same surface get NaN.

    Example:
        >>> cam = Camera.from_focal(100.0, (9, 9))
        >>> P = backproject_depth(np.full((9, 9), 2.0, np.float32), cam)
        >>> (depth_normals(P, np.ones((9, 9), bool))[4, 4].astype(float).round(3) + 0.0).tolist()
        [0.0, 0.0, -1.0]
    """
    import cv2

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
    import cv2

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
    import cv2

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
        >>> M = np.eye(4); M[:3, 3] = [0.05, 0.0, 0.0]                  # colour camera 5 cm to the left
        >>> rig = Rig(Camera.from_focal(1800, (1280, 720)), Camera.from_focal(525, (640, 480)), M)
        >>> face_translation_prior(np.array([0.0, -0.5, 2.0]), rig).round(3).tolist()
        [-0.05, -0.5, 2.0]
    """
    p = np.asarray(p_depth, dtype=np.float64).reshape(3)
    return (rig.color_from_depth @ np.append(p, 1.0))[:3]


# -- composition ---------------------------------------------------------------------------
def join_previous(labels: np.ndarray, mask: np.ndarray, depth_m: np.ndarray, previous_mask: np.ndarray,
                  previous_depth_m: np.ndarray, reach_px: int, share: float = 0.5, max_change_m: float = 0.3,
                  boxes: np.ndarray | None = None, min_pixels: int = 20) -> np.ndarray:
    """``mask`` (H, W) with the parts of ``labels`` that lie where the person was, at the depth it was.

    A part of at least ``min_pixels`` (smaller ones are sensor speckle or fragments, which
    :func:`attach_fragments` judges by depth) joins when at least ``share`` of its pixels lie in
    ``previous_mask`` (the last frame's person) grown by ``reach_px``, and on the pixels it shares
    with that person its depth (``depth_m`` (H, W) metres, 0 = none) differs from the person's then
    (``previous_depth_m``) by less than ``max_change_m`` in the median: the wall seen between the
    legs lies where a leg was, but a metre behind it.  Returns ``mask`` itself when nothing joins.

    Example:
        >>> lab = np.zeros((1, 12), np.int32); lab[0, :4] = 1; lab[0, 5:8] = 2; lab[0, 9] = 3; lab[0, 6] = 4
        >>> d = np.full((1, 12), 2.0); d[0, 6] = 3.5                    # part 4: the wall, seen now
        >>> prev = np.zeros((1, 12), bool); prev[0, :8] = True           # the person was over 0-7, at 2 m
        >>> join_previous(lab, lab == 1, d, prev, np.full((1, 12), 2.0), 1, min_pixels=1).astype(int).tolist()
        [[1, 1, 1, 1, 0, 1, 0, 1, 0, 0, 0, 0]]
    """
    import cv2

    rows, cols = np.flatnonzero(previous_mask.any(axis=1)), np.flatnonzero(previous_mask.any(axis=0))
    if not len(rows):
        return mask
    if boxes is None:
        boxes = _label_boxes(labels)
    r = int(reach_px)
    k = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
    # Where the person was, grown by the reach: dilated in the previous person's box grown by it
    # (nothing outside it is within reach), not over the whole image.
    h, w = labels.shape
    wy0, wy1 = max(int(rows[0]) - r, 0), min(int(rows[-1]) + 1 + r, h)
    wx0, wx1 = max(int(cols[0]) - r, 0), min(int(cols[-1]) + 1 + r, w)
    was = np.zeros((h, w), bool)
    win = np.ascontiguousarray(previous_mask[wy0:wy1, wx0:wx1]).view(np.uint8)
    was[wy0:wy1, wx0:wx1] = cv2.dilate(win, k, borderType=cv2.BORDER_CONSTANT, borderValue=0).view(bool)
    lw = labels[wy0:wy1, wx0:wx1]
    cand = np.unique(lw[was[wy0:wy1, wx0:wx1] & ~mask[wy0:wy1, wx0:wx1] & (lw > 0)])
    out = mask
    for lab in cand:
        y0, y1, x0, x1 = (int(v) for v in boxes[lab])
        part = labels[y0:y1, x0:x1] == lab
        n = np.count_nonzero(part)
        if n < min_pixels or mask[y0:y1, x0:x1][part].any():
            continue
        if np.count_nonzero(part & was[y0:y1, x0:x1]) < share * n:
            continue
        z, zp = depth_m[y0:y1, x0:x1], previous_depth_m[y0:y1, x0:x1]
        both = part & previous_mask[y0:y1, x0:x1] & (z > 0) & (zp > 0)
        if not both.any() or _median(np.abs(z[both] - zp[both])) >= max_change_m:
            continue
        out = out.copy() if out is mask else out
        out[y0:y1, x0:x1] |= part
    return out


def segment_person(raw: np.ndarray, camera: Camera, config: DepthConfig | None = None,
                   floor: FloorPlane | None = None, source: str | os.PathLike = "<depth>",
                   previous: "PersonSegment | PreviousPerson | None" = None) -> PersonSegment:
    """Cut one raw depth frame (H, W) uint16 down to the person; see the module docstring.

    Whole-image work is kept to a few vectorised passes (range and floor test, the depth-aware
    labelling); everything after it runs on the parts' bounding boxes, and the points are lifted
    only where they are needed (the whole point image only when a floor is searched for).

    Args:
        raw: (H, W) uint16 depth units (``config.scale_m`` metres each), 0 = no reading.
        camera: the depth camera's intrinsics at this image size.
        floor: a floor found earlier (a static camera); searched for when None and ``config.floor``.
        source: the file name for error messages.
        previous: the previous frame's segment (tracking).  A depth jump can cut the person in two
            (a hand before the hips at 3.5 m parted the legs from the body, and the legs, nearer and
            tall enough, were taken for the person; a leg stretched back parted from the other);
            parts lying where the person was, at its depth then (:func:`join_previous`), join the
            part picked.  Only its ``mask`` and ``depth_m`` are read (:class:`PreviousPerson`).

    Raises:
        InputError: bad frame (see :func:`depth_to_metres`) or no person-sized part in it.
    """
    cfg = config or DepthConfig()
    if cfg.select not in ("nearest", "largest"):
        raise InputError("select", f"must be 'nearest' or 'largest', got {cfg.select!r}")
    depth = depth_to_metres(raw, camera, cfg.scale_m, source)
    h, w = depth.shape
    rx, ry = _pixel_rays(camera, w, h)
    fg = (depth >= cfg.min_depth_m) & (depth <= cfg.max_depth_m)
    if floor is None and cfg.floor:
        floor = fit_floor_plane(backproject_depth(depth, camera)[fg], cfg.floor_inlier_m, cfg.floor_max_tilt_deg,
                                cfg.floor_ransac_iters, cfg.floor_ransac_points, cfg.floor_min_fraction,
                                cfg.floor_max_below)
    if floor is not None:
        fg &= depth * _floor_height_per_metre(rx, ry, floor) + floor.offset > cfg.floor_clearance_m
    up = floor.normal if floor is not None else CAMERA_UP
    bridge = max(1, int(round(cfg.bridge_px * camera.size[0] / 640)))
    labels, n, boxes, counts = _depth_components(depth, fg, cfg.jump_rel, bridge, cfg.bridge_jump_rel)
    if n == 0:
        raise NoPersonError(source, "no person found: nothing in the depth range "
                                 f"{cfg.min_depth_m}-{cfg.max_depth_m} m apart from the floor/background")
    # Bridged pixels (holes between surfaces of one part) count for the silhouette, not for points.
    best, best_key, _ = _pick_person(labels, fg, counts, depth, rx, ry, boxes, camera, up, cfg)
    if best < 0:
        raise NoPersonError(source, f"no person found: no part of plausible human size (height {cfg.min_height_m}-"
                                 f"{cfg.max_height_m} m, width <= {cfg.max_width_m} m, area >= {cfg.min_area_m2} m^2) "
                                 f"in the depth range {cfg.min_depth_m}-{cfg.max_depth_m} m")
    mask = attach_fragments(labels, best, depth, bridge, cfg.bridge_jump_rel, cfg.fragment_max_share, boxes=boxes)
    if previous is not None:
        if previous.mask.shape != depth.shape:
            raise InputError(source, f"the previous frame is {list(previous.mask.shape)}, this one {[h, w]}")
        reach = max(1, int(round(cfg.previous_reach_px * camera.size[0] / 640)))
        joined = join_previous(labels, mask, depth, previous.mask, previous.depth_m, reach, cfg.previous_share,
                               cfg.previous_change_m, boxes)
        if joined is not mask:
            # kept only while the whole stays person-sized (the previous mask may have held a neighbour)
            ys, xs = np.nonzero(joined & fg)
            hj, wj = _extents(_points_at(depth, rx, ry, ys, xs), up, _horizontal(up))
            if hj <= cfg.max_height_m and wj <= cfg.max_width_m:
                mask = joined
    # The person's box: the points (row-major, as over the whole image) are taken from it.
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    y0, y1, x0, x1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
    ys, xs = np.nonzero(mask[y0:y1, x0:x1] & fg[y0:y1, x0:x1])
    ys += y0
    xs += x0
    points = _points_at(depth, rx, ry, ys, xs)
    pixels = np.stack([xs, ys], axis=1).astype(np.float32)
    if cfg.normals:
        # On the box grown by the normals' reach (step + smoothing): outside it the mask is empty.
        m = cfg.normal_step_px + cfg.normal_smooth_px
        b0, b1, a0, a1 = max(y0 - m, 0), min(y1 + m, h), max(x0 - m, 0), min(x1 + m, w)
        d = depth[b0:b1, a0:a1]
        P = np.stack([rx[None, a0:a1] * d, ry[b0:b1, None] * d, d], axis=-1)
        meas = mask[b0:b1, a0:a1] & fg[b0:b1, a0:a1]
        normals = depth_normals(P, meas, cfg.normal_step_px, cfg.normal_smooth_px, cfg.jump_rel)[ys - b0, xs - a0]
    else:
        normals = np.full((len(ys), 3), np.nan, np.float32)
    # Size of the final silhouette (fragments attached), as _pick_person measures it.
    horiz = _horizontal(up)
    height, width = _extents(points, up, horiz)
    head = head_center(points, pixels, up, camera.size, cfg.head_band_m, cfg.head_depth_offset_m)
    log.debug("person: %d px, %.2f m tall, %.2f m wide, %s %.3f", len(points), height, width, cfg.select, best_key)
    return PersonSegment(mask=mask, points=points, pixels=pixels, normals=normals, contour=silhouette_contour(mask),
                         head_center=head, floor=floor, up=np.asarray(up, float), height_m=height, width_m=width,
                         depth_m=depth)


class PreviousPerson(NamedTuple):
    """What :func:`segment_person` reads of the previous frame's person (its ``previous``): the
    silhouette and that frame's depth.  A :class:`PersonSegment` serves as it is; a resumed run
    rebuilds this from the silhouette it saved (:func:`previous_person`), so that the frame it goes
    on from is cut as the uninterrupted run cut it."""

    mask: np.ndarray      # (H, W) bool
    depth_m: np.ndarray   # (H, W) float32 metres, 0 = no reading


def saved_silhouette_problem(mask: np.ndarray, image_hw: tuple) -> str | None:
    """Why ``mask`` cannot be a frame's saved silhouette (:func:`previous_person`) for frames of
    ``image_hw`` (height, width), or None when it can (an empty array: the frame had no person)."""
    mask = np.asarray(mask)
    if mask.size and (mask.shape != tuple(image_hw) or mask.dtype != bool):
        return f"the saved silhouette is {mask.dtype} {list(mask.shape)}, the frames {list(image_hw)}"
    return None


def previous_person(file: str | os.PathLike, camera: Camera, config: DepthConfig | None, mask: np.ndarray,
                    index: int | None = None) -> PreviousPerson | None:
    """The person of depth ``file`` (frame ``index``) as :func:`segment_take`'s ``previous``, from its
    saved silhouette ``mask`` ((H, W) bool; an empty array: the frame had no person, None).

    Raises:
        InputError: the file cannot be read as depth, or the mask is not of its size.
    """
    from hcap.io.frames import read_raw_depth

    mask = np.asarray(mask)
    if mask.size == 0:
        return None
    depth = depth_to_metres(read_raw_depth(file, index), camera, (config or DepthConfig()).scale_m, file)
    why = saved_silhouette_problem(mask, depth.shape)
    if why is not None:
        raise InputError(file, why)
    return PreviousPerson(mask, depth)


class TakeFrame(NamedTuple):
    """One frame of :func:`segment_take`: its index, its person (None: none found, and ``no_person`` is
    the :class:`NoPersonError` that says why) and the seconds its segmentation took."""

    index: int
    segment: PersonSegment | None
    seconds: float
    no_person: NoPersonError | None = None


def segment_take(files, camera: Camera, config: DepthConfig | None = None, floor: FloorPlane | None = None,
                 previous: PersonSegment | PreviousPerson | None = None, frames=None) -> Iterator[TakeFrame]:
    """The person in each of a take's depth files (raw uint16 images), frame after frame as a tracker
    reads them: ``frames`` (indices into ``files``, in the order read; default all of them), each cut
    with the previous one's segment (``previous`` before the first; None after a frame without a
    person), and a floor, once found (or given), held fixed.

    A frame without a person comes out with ``segment`` None (a tracker skips it); any other bad
    frame raises :class:`~hcap.errors.InputError` naming its file.
    """
    import time

    from hcap.io.frames import read_raw_depth

    for k in range(len(files)) if frames is None else frames:
        t0 = time.perf_counter()
        try:
            seg = segment_person(read_raw_depth(files[k], k), camera, config, floor=floor, source=files[k],
                                 previous=previous)
            why = None
        except NoPersonError as exc:
            seg, why = None, exc
        if seg is not None and seg.floor is not None:
            floor = seg.floor
        previous = seg
        yield TakeFrame(int(k), seg, time.perf_counter() - t0, why)


def _segment_take_worker(jobs, out) -> None:
    """:class:`SegmentWorker`'s process: its take from ``jobs`` (the arguments of :func:`segment_take`),
    the frames into the queue ``out``, then its error if any.  It ends with its parent, however the
    parent ends (SIGKILL too: :func:`_exit_with_parent`)."""
    import pickle

    _exit_with_parent()
    try:
        for frame in segment_take(*jobs.get()):
            out.put(("frame", frame))
    except Exception as exc:   # reaches the caller, who raises it at that frame
        try:
            pickle.dumps(exc)
        except Exception:
            exc = RuntimeError(f"{type(exc).__name__}: {exc}")
        out.put(("error", exc))


def _exit_with_parent() -> None:
    """End this (spawned) process when its parent ends: a daemon thread waits on the parent's
    sentinel (a pipe the parent holds open, which closes with it however it ends, SIGKILL too) and
    exits at once.  Without it a killed ``hcap capture`` left its worker (~100 MB) blocked on a full
    queue for good, and with it the multiprocessing resource tracker, whose pipe the worker holds."""
    import multiprocessing
    import multiprocessing.connection
    import threading

    parent = multiprocessing.parent_process()
    if parent is None or getattr(parent, "sentinel", None) is None:
        return

    def watch() -> None:
        multiprocessing.connection.wait([parent.sentinel])
        os._exit(0)

    threading.Thread(target=watch, name="hcap-parent-watch", daemon=True).start()


class SegmentWorker:
    """:func:`segment_take` in a worker process, up to ``ahead`` frames ahead of the caller: the two
    cores of a live rig, one fitting the body while the other cuts the next frames' person out.

    The frames are those :func:`segment_take` gives in the caller's process, in the same order (the
    same floor and previous segments: the same arrays).  A thread does not serve here: the fit's many
    small torch ops hold the GIL between them (a thread made the forward tracker's frames slower
    than segmenting in turn, the worker faster; benchmarks/bench_body_track.py).
    The worker is spawned (a fresh interpreter: safe beside torch's and OpenCV's thread pools), so a
    script using it needs the usual ``if __name__ == "__main__":`` guard.  Its start (~0.3-0.6 s of
    interpreter and imports) can be paid early: make it without ``files`` and :meth:`submit` the take
    when it is known (``hcap capture`` does so before its sync and calibration).

    Iterate it for the take's frames (:class:`TakeFrame`); a bad frame's :class:`~hcap.errors.InputError`
    is raised at that frame, after the frames before it.  Close it (or use ``with``) to stop the worker
    early.

    Args:
        files: the take's depth image paths (or None: :meth:`submit` them later).
        camera, config, floor, previous, frames: as :func:`segment_take`.
        ahead: how many segmented frames may wait for the caller (each ~0.5 MB in the queue).
    """

    def __init__(self, files=None, camera: Camera | None = None, config: DepthConfig | None = None,
                 floor: FloorPlane | None = None, previous: PersonSegment | PreviousPerson | None = None, frames=None,
                 ahead: int = 2):
        import multiprocessing

        ctx = multiprocessing.get_context("spawn")
        self._jobs = ctx.Queue(maxsize=1)
        self._queue = ctx.Queue(maxsize=max(1, int(ahead)))
        self._left = 0                # frames still to come
        self._submitted = False
        self._process = ctx.Process(target=_segment_take_worker, name="hcap-segment", daemon=True,
                                    args=(self._jobs, self._queue))
        self._process.start()
        if files is not None:
            self.submit(files, camera, config, floor, previous, frames)

    def submit(self, files, camera: Camera, config: DepthConfig | None = None, floor: FloorPlane | None = None,
               previous: PersonSegment | PreviousPerson | None = None, frames=None) -> "SegmentWorker":
        """Hand the worker its take (once): the arguments of :func:`segment_take`.  Returns the worker."""
        if self._submitted:
            raise RuntimeError("a SegmentWorker segments one take; make another for the next")
        if not isinstance(camera, Camera):
            raise TypeError(f"SegmentWorker.submit: camera must be a hcap.camera.Camera, got {type(camera).__name__}")
        files = [os.fspath(f) for f in files]
        frames = range(len(files)) if frames is None else [int(k) for k in frames]
        self._left = len(frames)
        self._jobs.put((files, camera, config, floor, previous, frames))
        self._submitted = True
        return self

    def __iter__(self) -> "SegmentWorker":
        return self

    def __next__(self) -> TakeFrame:
        import queue

        if not self._submitted:
            raise RuntimeError("SegmentWorker: submit() a take before reading its frames")
        if self._left <= 0 or getattr(self, "_process", None) is None:
            self.close()
            raise StopIteration
        while True:
            try:
                kind, payload = self._queue.get(timeout=0.5)
                break
            except queue.Empty:
                if not self._process.is_alive():
                    code = self._process.exitcode
                    self.close()
                    raise RuntimeError(f"the depth segmentation worker stopped (exit code {code}) with "
                                       f"{self._left} frames to go; its error is printed above (the worker is "
                                       "spawned: a script that starts one, as hcap.capture.capture and "
                                       "track_folder(realtime=True) do, must run under "
                                       "if __name__ == '__main__', and not from standard input)") from None
        if kind == "error":
            self.close()
            raise payload
        self._left -= 1
        return payload

    def close(self) -> None:
        """Stop the worker (it may be waiting to hand over frames no one will read)."""
        if getattr(self, "_process", None) is not None:
            self._process.terminate()
            self._process.join()
            self._process = None
            self._queue.close()
            self._jobs.close()
            self._jobs.cancel_join_thread()   # (a take the worker never read must not hold up the exit)

    def __enter__(self) -> "SegmentWorker":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        self.close()


def _pixel_rays(camera: Camera, w: int, h: int) -> tuple[np.ndarray, np.ndarray]:
    """(W,), (H,) float32 ray slopes ``(x - cx) / fx``, ``(y - cy) / fy``: a point is ``(rx·z, ry·z, z)``,
    bit for bit as :func:`backproject_depth` computes it."""
    rx = (np.arange(w, dtype=np.float32) - np.float32(camera.cx)) / np.float32(camera.fx)
    ry = (np.arange(h, dtype=np.float32) - np.float32(camera.cy)) / np.float32(camera.fy)
    return rx, ry


def _points_at(depth: np.ndarray, rx: np.ndarray, ry: np.ndarray, ys: np.ndarray, xs: np.ndarray) -> np.ndarray:
    """Camera-space points (N, 3) float32 of the pixels (ys, xs): the rows of the point image there."""
    z = depth[ys, xs]
    out = np.empty((len(z), 3), np.float32)
    np.multiply(rx[xs], z, out=out[:, 0])
    np.multiply(ry[ys], z, out=out[:, 1])
    out[:, 2] = z
    return out


def _horizontal(up: np.ndarray) -> np.ndarray:
    """(3,) unit ``up × z``: the horizontal direction across the image (np.cross written out; its
    per-call overhead is several times the arithmetic)."""
    h = np.array([up[1], -up[0], 0.0], dtype=np.float64)
    return h / max(float(np.sqrt(h @ h)), 1e-9)


# The floor's height per metre of depth on the last pixel grid and floor (one camera, one floor in a
# run): a static floor then costs one multiply-add a pixel and a frame.
_FLOOR_GRID: list = [None, None]


def _floor_height_per_metre(rx: np.ndarray, ry: np.ndarray, floor: FloorPlane) -> np.ndarray:
    """(H, W) float64 ``normal · (rx, ry, 1)``: a pixel's height above ``floor`` is ``z ·`` this ``+ offset``."""
    key = (rx.tobytes(), ry.tobytes(), np.asarray(floor.normal, np.float64).tobytes())
    cached_key, grid = _FLOOR_GRID
    if cached_key != key:
        nx, ny, nz = np.asarray(floor.normal, np.float64)
        grid = (rx.astype(np.float64)[None, :] * nx + ry.astype(np.float64)[:, None] * ny) + nz
        _FLOOR_GRID[:] = [key, grid]
    return grid


def _extents(points: np.ndarray, up: np.ndarray, horiz: np.ndarray) -> tuple[float, float]:
    """Height along ``up`` and width along ``horiz`` of points (N, 3): the 0.5-99.5 percentile ranges
    (robust to a few stray pixels at depth edges)."""
    q = _percentiles(np.stack([points @ up, points @ horiz], axis=1), (0.5, 99.5))
    return float(q[1, 0] - q[0, 0]), float(q[1, 1] - q[0, 1])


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


# Points of a large part looked at first (below) to rule it out without the full percentiles.
_BOUND_SAMPLE = 2000


def _surely_too_big(depth, rx, ry, ys, xs, n, up, horiz, cfg) -> bool:
    """True when a part of ``n`` pixels is certainly taller than ``cfg.max_height_m`` or wider than
    ``cfg.max_width_m`` by the measure of :func:`_pick_person` (0.5-99.5 percentile range), from a
    subset (ys, xs) of its pixels: walls hold tens of thousands of points, and their full
    percentiles cost milliseconds a frame.

    The bound is exact, not statistical: the k-th smallest of a subset is at least the k-th smallest of
    the whole set (and the j-th largest at most), so the subset's order statistics at the whole set's
    ranks bound the percentiles from inside; the range can only be wider than the bound.
    """
    pts = _points_at(depth, rx, ry, ys, xs)
    m = len(pts)
    # np.percentile (linear): p(0.5) <= x_(f0 + 1) and p(99.5) >= x_(f1), f = floor(q (n - 1)); one rank
    # of slack each way covers numpy's own rounding of q (n - 1).
    f0 = math.floor(0.005 * (n - 1)) + 1
    f1 = math.floor(0.995 * (n - 1)) - 1
    lo_rank, hi_rank = f0 + 1, m - 1 - (n - 1 - f1)   # subset ranks bounding x_(f0 + 1) and x_(f1)
    if lo_rank > m - 1 or hi_rank < 0 or hi_rank <= lo_rank:
        return False
    for axis, limit in ((up, cfg.max_height_m), (horiz, cfg.max_width_m)):
        v = np.partition(pts @ axis, (lo_rank, hi_rank))
        if v[hi_rank] - v[lo_rank] > limit:
            return True
    return False


def _pick_person(labels, measured, counts, depth, rx, ry, boxes, camera, up, cfg):
    """Index of the nearest/largest part of plausible human size, its key, and its (height, width).

    A part is its label's pixels in ``measured`` (``counts`` of them, taken from its box in ``boxes``
    (n + 1, 4) ``y0, y1, x0, x1``).  Its metric area (a pixel at depth z covers z^2 / (fx fy)) is
    summed only when the depth range cannot decide the area test by itself.
    """
    fxfy = camera.fx * camera.fy
    # Every measured pixel lies in the depth range: area bounds from the count alone (a hair of slack
    # for the float rounding of the sum).
    lo_m2, hi_m2 = cfg.min_depth_m ** 2 * (1 - 1e-9) / fxfy, cfg.max_depth_m ** 2 * (1 + 1e-9) / fxfy
    horiz = _horizontal(up)
    best, best_key, best_size = -1, None, (0.0, 0.0)
    min_px = 20
    for lab in np.flatnonzero(counts >= min_px):
        if lab == 0:
            continue
        c = int(counts[lab])
        if c * hi_m2 < cfg.min_area_m2:
            continue
        y0, y1, x0, x1 = boxes[lab]
        area = None
        if c * lo_m2 < cfg.min_area_m2:
            area = _part_area(labels, measured, depth, lab, boxes[lab], fxfy)
            if not area >= cfg.min_area_m2:
                continue
        if c > 4 * _BOUND_SAMPLE:
            # A subset: the part's pixels on a grid of every s-th row and column of its box.
            st = max(1, int(math.sqrt(c / _BOUND_SAMPLE)))
            ys, xs = np.nonzero((labels[y0:y1:st, x0:x1:st] == lab) & measured[y0:y1:st, x0:x1:st])
            if _surely_too_big(depth, rx, ry, ys * st + y0, xs * st + x0, c, up, horiz, cfg):
                continue
        ys, xs = np.nonzero((labels[y0:y1, x0:x1] == lab) & measured[y0:y1, x0:x1])
        ys += y0
        xs += x0
        pts = _points_at(depth, rx, ry, ys, xs)
        height, width = _extents(pts, up, horiz)
        if not (cfg.min_height_m <= height <= cfg.max_height_m and width <= cfg.max_width_m):
            continue
        sub = pts[:: max(1, len(pts) // 2000)].astype(np.float64)
        evals, evecs = np.linalg.eigh(np.cov((sub - sub.mean(0)).T))
        if math.sqrt(max(evals[0], 0.0)) < cfg.min_thickness_m and abs(evecs[:, 0] @ up) > math.cos(math.radians(45)):
            continue
        if cfg.select == "nearest":
            key = _median(pts[:, 2])
        else:
            area = _part_area(labels, measured, depth, lab, boxes[lab], fxfy) if area is None else area
            key = -float(area)
        if best_key is None or key < best_key:
            best, best_key, best_size = int(lab), key, (height, width)
    return best, (best_key if best_key is not None else 0.0), best_size


def _part_area(labels, measured, depth, lab, box, fxfy) -> float:
    """Metric area (m^2) of label ``lab``'s measured pixels: sum of z^2 / (fx fy), summed in row-major
    order one term after the other as a whole-image np.bincount with weights does (the same value)."""
    y0, y1, x0, x1 = box
    sel = (labels[y0:y1, x0:x1] == lab) & measured[y0:y1, x0:x1]
    z2 = np.square(depth[y0:y1, x0:x1][sel], dtype=np.float64)
    return float(np.bincount(np.zeros(len(z2), np.intp), weights=z2, minlength=1)[0] / fxfy)


def overlay_image(seg: PersonSegment, camera: Camera) -> np.ndarray:
    """A BGR uint8 picture of the segmentation for eyeballing: depth in grey, person in colour,
    the contour in green, the head centre as a red dot."""
    import cv2

    d = seg.depth_m
    vis = np.zeros(d.shape + (3,), np.uint8)
    if np.any(d > 0):
        g = (255 * (1.0 - np.clip(d / max(float(d.max()), 1e-6), 0, 1))).astype(np.uint8)
        g[d == 0] = 0
        vis[:] = g[..., None]
    vis[seg.mask] = (0.4 * vis[seg.mask] + 0.6 * np.array([255, 120, 0])).astype(np.uint8)
    if len(seg.contour):
        cv2.polylines(vis, [seg.contour.reshape(-1, 1, 2)], True, (0, 255, 0), 1)
    u, v = camera.project(seg.head_center[None])[0]
    cv2.circle(vis, (int(round(u)), int(round(v))), 4, (0, 0, 255), -1)
    return vis
