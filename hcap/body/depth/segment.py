"""One depth frame cut into the person: checking and scaling, points, the floor, picking the person
among the connected parts, the composition (:func:`segment_person`)."""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass, field
from typing import NamedTuple

import cv2
import numpy as np
from scipy.spatial import cKDTree

from hcap.body.segment_check import check_segment
from hcap.camera import Camera
from hcap.errors import InputError

from hcap.body.depth.components import _depth_components, _label_boxes, _median, attach_fragments
from hcap.body.depth.features import _percentiles, depth_normals, head_center, silhouette_contour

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
    # ... and its inliers spread over at least this much depth (5-95 percentile): a floor recedes
    # from the camera.  Real floors: 0.8-2.3 m (Kinect five people, RealSense, the object scans);
    # the foot of the wall behind the turntable person and the Skeltrack people: 0.1-0.17 m, tilted
    # 50-60 degrees, and taken for the floor they cut the person in two.
    floor_min_depth_spread_m: float = 0.3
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
        problems: why the segment is not a person (:func:`hcap.body.segment_check.check_segment`: a
            flat board, cluttered furniture); empty for a plausible person.
        facing: which way the person faces as a sensor other than the depth saw it ("toward": capture's
            face camera sees the face), "" when nothing else knows; the body tracker's fresh fits
            follow it unless its ``TrackConfig.facing`` is set.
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
    problems: list = field(default_factory=list)
    facing: str = ""

    @property
    def is_person(self) -> bool:
        """False when the segment is surely no person (see ``problems``)."""
        return not self.problems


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
                    max_below: float = 0.02, min_height_m: float = 0.3, seed: int = 0,
                    min_depth_spread_m: float = 0.0) -> FloorPlane | None:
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
        min_depth_spread_m: the plane's inliers must spread over at least this much depth (5-95
            percentile): a floor recedes from the camera, while a steep plane whose inliers form a
            band at one depth is the foot of a wall or a bench, and extended towards the camera it
            cuts through the person.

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
    if min_depth_spread_m > 0:
        # The best hypotheses in turn until one recedes from the camera (few are ever looked at).
        for cand in np.argsort(-counts, kind="stable")[:20]:
            if counts[cand] < min_fraction * len(score_pts):
                break
            z = score_pts[np.abs(signed[:, cand]) < inlier_m, 2]
            if np.subtract(*np.percentile(z, [95, 5])) >= min_depth_spread_m:
                best = int(cand)
                break
        else:
            return None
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
    inl = np.abs(P @ normal + offset) < inlier_m
    frac = float(np.mean(inl))
    if min_depth_spread_m > 0 and np.subtract(*np.percentile(P[inl, 2], [95, 5])) < min_depth_spread_m:
        return None   # the refinement slid onto a band at one depth (see min_depth_spread_m)
    return FloorPlane(normal=normal.astype(np.float64), offset=float(offset), inlier_fraction=frac)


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
                                cfg.floor_max_below, min_depth_spread_m=cfg.floor_min_depth_spread_m)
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
    problems = check_segment(points, mask).problems
    if problems:
        log.warning("%s: the segment picked as the person (%s) is not one: %s", source, cfg.select, "; ".join(problems))
    return PersonSegment(mask=mask, points=points, pixels=pixels, normals=normals, contour=silhouette_contour(mask),
                         head_center=head, floor=floor, up=np.asarray(up, float), height_m=height, width_m=width,
                         depth_m=depth, problems=problems)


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


class PreviousPerson(NamedTuple):
    """What :func:`segment_person` reads of the previous frame's person (its ``previous``): the
    silhouette and that frame's depth.  A :class:`PersonSegment` serves as it is; a resumed run
    rebuilds this from the silhouette it saved (:func:`previous_person`), so that the frame it goes
    on from is cut as the uninterrupted run cut it."""

    mask: np.ndarray      # (H, W) bool
    depth_m: np.ndarray   # (H, W) float32 metres, 0 = no reading
