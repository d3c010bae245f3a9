"""Speed of the per-frame depth preprocessing (``hcap.body.depth.segment_person``), old against new.

The tracker's budget is 33 ms a frame (30 frames/s) for the preprocessing and the pose fit together, so the
preprocessing should cost a few ms.  This benchmark times, frame by frame and interleaved in the same run,
the current :func:`hcap.body.depth.segment_person` and a frozen copy of the implementation it replaced
(``old_segment_person`` below, commit c0dc6df: full-image numpy passes per part), on

- synthetic 320x240 renders of a held-out CMU clip (``hcap.synthetic.depth``; the floor found on the first frame
  and then held, as the tracker and the capture do), with the tracker's config (``normals=False``) and the
  default config (``normals=True``, what ``hcap capture`` currently calls);
- the real frames in ``../shared/data/depth`` (Kinect v1 640x480, RealSense D415 640x360; floor searched).

Single thread (OpenCV, BLAS), medians over frames x repeats, ratio old/new.  ``tests/body/test_depth_speedup.py``
checks that the two give the same segmentation.

Run: ``python benchmarks/bench_depth.py [--frames 60] [--repeats 5] [--profile]``
Writes ``benchmarks/results/bench_depth.json``.
"""

from __future__ import annotations

import os

# One thread for BLAS before numpy loads (the per-frame work is small; the other core runs the fit).
for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse
import json
import logging
import math
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from hcap.body.depth import (CAMERA_UP, DepthConfig, FloorPlane, NoPersonError, PersonSegment,
                             fit_floor_plane)
from hcap.camera import Camera
from hcap.errors import InputError

log = logging.getLogger("bench_depth")


# -- the implementation before the speed-up (frozen copy, the reference for speed and output) ------

def old_depth_to_metres(raw: np.ndarray, camera: Camera | None = None, scale_m: float = 0.001,
                    source: str | os.PathLike = "<depth>") -> np.ndarray:
    """Check a raw depth frame and return it in metres, float32 (H, W), 0 = no reading.

    Raises :class:`InputError` naming ``source`` for: float data (metres? NaN?), more than one
    channel, a size that differs from the intrinsics', no readings at all, and integer values too
    small to be millimetres.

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
    valid = a > 0
    if not valid.any():
        raise InputError(source, "depth has no readings (all pixels are 0)")
    depth = a.astype(np.float32) * np.float32(scale_m)
    med = float(np.median(depth[valid]))
    if med < 0.05:
        raise InputError(source, f"median depth is {med * 1000:.1f} mm at scale {scale_m} m/unit: the values look "
                                 "like metres stored as integers; store millimetres (or pass the right scale)")
    return depth


def old_backproject_depth(depth_m: np.ndarray, camera: Camera) -> np.ndarray:
    """Lift a depth image (H, W) in metres to an organised point image (H, W, 3), camera space.

    Lens distortion is ignored (depth cameras deliver rectified images).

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


def old_depth_components(depth_m: np.ndarray, mask: np.ndarray, jump_rel: float = 0.04,
                     bridge_px: int = 0, bridge_jump_rel: float = 0.10) -> tuple[np.ndarray, int]:
    """Label the 4-connected parts of ``mask`` whose neighbouring depths differ by < ``jump_rel`` · depth.

    Gaps without readings up to ``bridge_px`` wide between surfaces within ``bridge_jump_rel`` are bridged
    (a stereo camera leaves such rings of holes, e.g. between the head and the shoulders), so the
    labels may cover pixels outside ``mask``; intersect with ``mask`` for the measured ones.

    Returns (labels (H, W) int32 with 0 = none, number of labels).

    """
    import cv2

    d = np.where(mask, depth_m, 0).astype(np.float32)
    if bridge_px > 1:
        d, mask = old_bridge_holes(depth_m, mask, bridge_px, bridge_jump_rel)
        # The filled gap's edges then link with the looser tolerance too.
        jump_rel = np.where(mask & ~(depth_m > 0), bridge_jump_rel, jump_rel)[:, :]
        jump_rel = np.maximum(jump_rel, np.roll(jump_rel, 1, 0))
        jump_rel = np.maximum(jump_rel, np.roll(jump_rel, 1, 1))
    h, w = d.shape
    # Links to the right and down neighbours that lie on the same surface.
    tol = np.broadcast_to(np.asarray(jump_rel, np.float32), d.shape) * d
    right = mask[:, :-1] & mask[:, 1:] & (np.abs(d[:, 1:] - d[:, :-1]) < np.maximum(tol[:, :-1], tol[:, 1:]))
    down = mask[:-1, :] & mask[1:, :] & (np.abs(d[1:, :] - d[:-1, :]) < np.maximum(tol[:-1, :], tol[1:, :]))
    # A pixel is interior when all of its links inside the mask hold; label the interiors, then give
    # each border pixel the label of a neighbour it links to (so the silhouette keeps its edge pixels).
    broken = np.zeros((h, w), bool)
    broken[:, :-1] |= mask[:, 1:] & ~right
    broken[:, 1:] |= mask[:, :-1] & ~right
    broken[:-1, :] |= mask[1:, :] & ~down
    broken[1:, :] |= mask[:-1, :] & ~down
    interior = mask & ~broken
    n, labels = cv2.connectedComponents(interior.astype(np.uint8), connectivity=4)
    labels = labels.astype(np.int32)
    for _ in range(2):  # two passes reach border pixels one step from an interior pixel
        lab = labels
        todo = mask & (lab == 0)
        if not todo.any():
            break
        new = lab.copy()
        new[:, :-1] = np.where(todo[:, :-1] & right & (lab[:, 1:] > 0), lab[:, 1:], new[:, :-1])
        new[:, 1:] = np.where(todo[:, 1:] & right & (lab[:, :-1] > 0) & (new[:, 1:] == 0), lab[:, :-1], new[:, 1:])
        new[:-1, :] = np.where(todo[:-1, :] & down & (lab[1:, :] > 0) & (new[:-1, :] == 0), lab[1:, :], new[:-1, :])
        new[1:, :] = np.where(todo[1:, :] & down & (lab[:-1, :] > 0) & (new[1:, :] == 0), lab[:-1, :], new[1:, :])
        labels = new
    return labels, int(n - 1)


def old_bridge_holes(depth_m: np.ndarray, mask: np.ndarray, k: int, jump_rel: float) -> tuple[np.ndarray, np.ndarray]:
    """Fill the pixels without a reading whose k x k neighbourhood holds readings of one surface only
    (max - min below ``jump_rel`` of the depth, counting every reading, also those outside ``mask``)
    and whose nearest reading is in ``mask``; they take that nearest depth."""
    import cv2

    kernel = np.ones((k, k), np.uint8)
    d_all = np.asarray(depth_m, np.float32)
    big = np.float32(1e6)
    far = cv2.dilate(d_all, kernel)
    near_all = cv2.erode(np.where(d_all > 0, d_all, big), kernel)
    near_fg = cv2.erode(np.where(mask, d_all, big), kernel)
    fill = (d_all <= 0) & (near_fg < 1e5) & (near_fg <= near_all) & (far - near_all < jump_rel * near_all)
    d = np.where(mask, d_all, 0).astype(np.float32)
    d[fill] = near_fg[fill]
    return d, mask | fill


def old_attach_fragments(labels: np.ndarray, person: int, depth_m: np.ndarray, reach_px: int,
                     jump_rel: float = 0.10, max_share: float = 0.6, passes: int = 2) -> np.ndarray:
    """The person's mask (H, W) with the small parts that lie within ``reach_px`` of it at its depth.

    Edge holes cut thin limbs at a distance (a hand at 4 m is two pixels wide, and the sensor drops
    pixels beside depth jumps), leaving a hand, a foot or both shins as fragments of their own.  A
    part joins when it is smaller than ``max_share`` of the person and some of the person's pixels
    next to it lie within ``jump_rel`` of its median depth; ``passes`` rounds reach fragments of fragments.

    """
    import cv2

    mask = labels == person
    if reach_px < 1:
        return mask
    k = np.ones((2 * reach_px + 1, 2 * reach_px + 1), np.uint8)
    n_person = int(mask.sum())
    out = mask.copy()
    done = {int(person)}
    for _ in range(passes):
        near = cv2.dilate(out.astype(np.uint8), k).astype(bool)
        cand = [int(c) for c in np.unique(labels[near & ~out & (labels > 0)]) if int(c) not in done]
        grown = False
        for lab in cand:
            part = labels == lab
            if int(part.sum()) > max_share * n_person:
                continue
            done.add(lab)
            touch = cv2.dilate(part.astype(np.uint8), k).astype(bool) & out & (depth_m > 0)
            part_z = part & (depth_m > 0)
            if not touch.any() or not part_z.any():
                continue
            # Joined when some of the person's pixels next to it lie at its depth (a raised knee
            # beside a standing shin is nearer; the thigh the shin belongs to is not).
            z_part = float(np.median(depth_m[part_z]))
            same = np.abs(depth_m[touch] - z_part) < jump_rel * z_part
            if int(same.sum()) >= min(3, int(touch.sum())):
                out |= part
                grown = True
        if not grown:
            break
    return out


def old_depth_normals(points_img: np.ndarray, mask: np.ndarray, step: int = 2, smooth: int = 5,
                  jump_rel: float = 0.04) -> np.ndarray:
    """Unit normals (H, W, 3) from cross products of neighbouring points, facing the camera.

    The point image is first box-averaged inside ``mask`` (``smooth`` px), then
    ``n = (P[x+s] - P[x-s]) × (P[y+s] - P[y-s])``.  Pixels whose four neighbours are not all in the
    mask on the same surface get NaN.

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


def old_silhouette_contour(mask: np.ndarray) -> np.ndarray:
    """The outer contour (M, 2) int32 of the largest blob in ``mask``, pixels (x, y).

    """
    import cv2

    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return np.zeros((0, 2), np.int32)
    best = max(contours, key=cv2.contourArea)
    return best.reshape(-1, 2).astype(np.int32)


def old_head_center(points: np.ndarray, pixels: np.ndarray, up: np.ndarray, image_size: tuple[int, int],
                band_m: float = 0.20, depth_offset_m: float = 0.045) -> np.ndarray:
    """The head region's centre P_depth (3,): the top of the person's segment, pushed back along the ray.

    The head band is the person's points within ``band_m`` of the highest point (along ``up``); of
    its connected blobs in the image (a raised hand makes a second one) the largest is the head.

    """
    import cv2

    P = np.asarray(points, dtype=np.float64)
    heights = P @ up
    top = np.percentile(heights, 99.5) if len(P) > 200 else heights.max()
    band = heights > top - band_m
    w, h = image_size
    px = np.asarray(pixels).astype(np.int64)
    img = np.zeros((h, w), np.uint8)
    img[px[band, 1], px[band, 0]] = 1
    # Close one-pixel gaps (noise holes) before splitting the band into blobs.
    img = cv2.dilate(img, np.ones((3, 3), np.uint8))
    n, lab = cv2.connectedComponents(img, connectivity=8)
    sel = band
    if n > 2:
        band_lab = lab[px[:, 1], px[:, 0]] * band
        counts = np.bincount(band_lab, minlength=n)
        counts[0] = 0
        sel = band_lab == int(np.argmax(counts))
    c = P[sel].mean(axis=0)
    ray = c / max(np.linalg.norm(c), 1e-9)
    return c + depth_offset_m * ray


def old_segment_person(raw: np.ndarray, camera: Camera, config: DepthConfig | None = None,
                   floor: FloorPlane | None = None,
                   source: str | os.PathLike = "<depth>") -> PersonSegment:
    """Cut one raw depth frame (H, W) uint16 down to the person; see the module docstring.

    Args:
        raw: (H, W) uint16 depth units (``config.scale_m`` metres each), 0 = no reading.
        camera: the depth camera's intrinsics at this image size.
        floor: a floor found earlier (a static camera); searched for when None and ``config.floor``.
        source: the file name for error messages.

    Raises:
        InputError: bad frame (see :func:`depth_to_metres`) or no person-sized part in it.
    """
    cfg = config or DepthConfig()
    if cfg.select not in ("nearest", "largest"):
        raise InputError("select", f"must be 'nearest' or 'largest', got {cfg.select!r}")
    depth = old_depth_to_metres(raw, camera, cfg.scale_m, source)
    P = old_backproject_depth(depth, camera)
    valid = (depth >= cfg.min_depth_m) & (depth <= cfg.max_depth_m)
    if floor is None and cfg.floor:
        floor = fit_floor_plane(P[valid], cfg.floor_inlier_m, cfg.floor_max_tilt_deg, cfg.floor_ransac_iters,
                                cfg.floor_ransac_points, cfg.floor_min_fraction, cfg.floor_max_below)
    fg = valid.copy()
    if floor is not None:
        fg &= (P.reshape(-1, 3) @ floor.normal + floor.offset).reshape(depth.shape) > cfg.floor_clearance_m
    up = floor.normal if floor is not None else CAMERA_UP
    bridge = max(1, int(round(cfg.bridge_px * camera.size[0] / 640)))
    labels, n = old_depth_components(depth, fg, cfg.jump_rel, bridge, cfg.bridge_jump_rel)
    # Bridged pixels (holes between surfaces of one part) count for the silhouette, not for points.
    labels_measured = np.where(fg, labels, 0)
    if n == 0:
        raise NoPersonError(source, "no person found: nothing in the depth range "
                                 f"{cfg.min_depth_m}-{cfg.max_depth_m} m apart from the floor/background")
    best, best_key, sizes = old_pick_person(labels_measured, n, P, depth, camera, up, cfg)
    if best < 0:
        raise NoPersonError(source, f"no person found: no part of plausible human size (height {cfg.min_height_m}-"
                                 f"{cfg.max_height_m} m, width <= {cfg.max_width_m} m, area >= {cfg.min_area_m2} m^2) "
                                 f"in the depth range {cfg.min_depth_m}-{cfg.max_depth_m} m")
    mask = old_attach_fragments(labels, best, depth, bridge, cfg.bridge_jump_rel, cfg.fragment_max_share)
    measured = mask & fg
    ys, xs = np.nonzero(measured)
    points = P[ys, xs]
    pixels = np.stack([xs, ys], axis=1).astype(np.float32)
    if cfg.normals:
        normals = old_depth_normals(P, measured, cfg.normal_step_px, cfg.normal_smooth_px, cfg.jump_rel)[ys, xs]
    else:
        normals = np.full((len(ys), 3), np.nan, np.float32)
    # Size of the final silhouette (fragments attached), as _pick_person measures it.
    horiz = np.cross(up, [0.0, 0.0, 1.0])
    horiz = horiz / max(np.linalg.norm(horiz), 1e-9)
    hgt, wid = points @ up, points @ horiz
    height = float(np.percentile(hgt, 99.5) - np.percentile(hgt, 0.5))
    width = float(np.percentile(wid, 99.5) - np.percentile(wid, 0.5))
    head = old_head_center(points, pixels, up, camera.size, cfg.head_band_m, cfg.head_depth_offset_m)
    log.debug("person: %d px, %.2f m tall, %.2f m wide, %s %.3f", len(points), height, width, cfg.select, best_key)
    return PersonSegment(mask=mask, points=points, pixels=pixels, normals=normals, contour=old_silhouette_contour(mask),
                         head_center=head, floor=floor, up=np.asarray(up, float), height_m=height, width_m=width,
                         depth_m=depth)


def old_pick_person(labels, n, P, depth, camera, up, cfg):
    """Index of the nearest/largest part of plausible human size, its key, and its (height, width)."""
    flat = labels.ravel()
    z = depth.ravel()
    counts = np.bincount(flat, minlength=n + 1)
    # Metric area of a pixel at depth z is z^2 / (fx fy).
    area = np.bincount(flat, weights=z.astype(np.float64) ** 2, minlength=n + 1) / (camera.fx * camera.fy)
    horiz = np.cross(up, [0.0, 0.0, 1.0])
    horiz = horiz / max(np.linalg.norm(horiz), 1e-9)
    best, best_key, best_size = -1, None, (0.0, 0.0)
    min_px = 20
    for lab in np.flatnonzero((counts >= min_px) & (area >= cfg.min_area_m2)):
        if lab == 0:
            continue
        pts = P.reshape(-1, 3)[flat == lab]
        hgt = pts @ up
        wid = pts @ horiz
        height = float(np.percentile(hgt, 99.5) - np.percentile(hgt, 0.5))
        width = float(np.percentile(wid, 99.5) - np.percentile(wid, 0.5))
        if not (cfg.min_height_m <= height <= cfg.max_height_m and width <= cfg.max_width_m):
            continue
        sub = pts[:: max(1, len(pts) // 2000)].astype(np.float64)
        evals, evecs = np.linalg.eigh(np.cov((sub - sub.mean(0)).T))
        if math.sqrt(max(evals[0], 0.0)) < cfg.min_thickness_m and abs(evecs[:, 0] @ up) > math.cos(math.radians(45)):
            continue
        key = float(np.median(pts[:, 2])) if cfg.select == "nearest" else -float(area[lab])
        if best_key is None or key < best_key:
            best, best_key, best_size = int(lab), key, (height, width)
    return best, (best_key if best_key is not None else 0.0), best_size


# -- the benchmark ---------------------------------------------------------------------------
def _time_pair(frames, camera, cfg, repeats, floor_once=True):
    """Per-call seconds of the old and the new ``segment_person`` over ``frames`` x ``repeats``, interleaved
    (old, new, new, old, ...) so that the machine's load hits both alike; the floor found on the first
    frame and held when ``floor_once`` (the tracker's and the capture's use)."""
    from hcap.body.depth import segment_person

    floor = segment_person(frames[0], camera, cfg).floor if floor_once else None
    timed = frames[1:] if floor_once and len(frames) > 1 else frames
    t = {0: [], 1: []}
    for rep in range(repeats):
        for i, raw in enumerate(timed):
            order = (0, 1) if (rep + i) % 2 == 0 else (1, 0)
            for which in order:
                fn = old_segment_person if which == 0 else segment_person
                w0, c0 = time.perf_counter(), time.thread_time()
                fn(raw, camera, cfg, floor=floor)
                t[which].append((time.perf_counter() - w0, time.thread_time() - c0))
    return np.array(t[0]), np.array(t[1])


def _summary(t_old, t_new):
    """Medians of wall-clock time and of the thread's CPU time (the machine is shared: under load the
    wall clock also counts the time the thread waited for a core, CPU time does not)."""
    old_ms, new_ms = float(np.median(t_old[:, 0]) * 1000), float(np.median(t_new[:, 0]) * 1000)
    old_cpu, new_cpu = float(np.median(t_old[:, 1]) * 1000), float(np.median(t_new[:, 1]) * 1000)
    return {"old_ms": old_ms, "new_ms": new_ms, "ratio": old_ms / new_ms,
            "old_cpu_ms": old_cpu, "new_cpu_ms": new_cpu, "ratio_cpu": old_cpu / new_cpu, "calls": len(t_new),
            "new_p90_ms": float(np.percentile(t_new[:, 0], 90) * 1000),
            "old_p90_ms": float(np.percentile(t_old[:, 0], 90) * 1000)}


def _profile(fn, frames, camera, cfg, top=12):
    """The top functions by own time (cProfile) over one pass of ``frames``, floor held."""
    import cProfile
    import io
    import pstats

    from hcap.body.depth import segment_person

    floor = segment_person(frames[0], camera, cfg).floor
    pr = cProfile.Profile()
    pr.enable()
    for raw in frames[1:]:
        fn(raw, camera, cfg, floor=floor)
    pr.disable()
    s = io.StringIO()
    pstats.Stats(pr, stream=s).sort_stats("tottime").print_stats(top)
    return s.getvalue()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--clip", default="mocap/cmu_3dsmax/bvh11_131_03.bvh", help="held out from the prior")
    ap.add_argument("--start", type=int, default=120, help="first source frame (skips the T-pose frames)")
    ap.add_argument("--profile", action="store_true", help="print cProfile tables of old and new")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")

    import cv2

    cv2.setNumThreads(1)
    from hcap._shared import REPO_ROOT, shared_data_dir
    from hcap.synthetic.depth import SynthConfig, synthesize

    data = shared_data_dir()
    with tempfile.TemporaryDirectory() as tmp:
        synthesize(data / args.clip, tmp, frames=args.frames, config=SynthConfig(size=(320, 240), start=args.start))
        cam = Camera.load(Path(tmp) / "intrinsics.json")
        files = sorted((Path(tmp) / "depth").glob("*.png"))
        raws = [cv2.imread(str(f), cv2.IMREAD_UNCHANGED) for f in files]
        # What the capture's "depth: person + head" stage also times: reading the frame's PNG.
        t_png = []
        for _ in range(args.repeats):
            for f in files:
                t0 = time.perf_counter()
                cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
                t_png.append(time.perf_counter() - t0)
    results = {"png_decode_320x240_ms": float(np.median(t_png) * 1000)}
    log.info("%-30s %.2f ms (median of %d)", "PNG decode 320x240 uint16", results["png_decode_320x240_ms"], len(t_png))
    load_before = os.getloadavg()
    for name, cfg in (("synth_320x240_tracker_config", DepthConfig(normals=False)),
                      ("synth_320x240_default_config", DepthConfig())):
        results[name] = _summary(*_time_pair(raws, cam, cfg, args.repeats))
        r = results[name]
        log.info("%-30s wall: old %6.2f ms  new %5.2f ms  %.1fx | CPU: old %6.2f ms  new %5.2f ms  %.1fx  (medians of %d)",
                 name, r["old_ms"], r["new_ms"], r["ratio"], r["old_cpu_ms"], r["new_cpu_ms"], r["ratio_cpu"], r["calls"])
    # Real frames: each its own scene, the floor searched every call (RANSAC included).
    kinect = Camera(np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]]), size=(640, 480))
    devices = json.loads((data / "depth/realsense_d415_person/device_repository.json").read_text())
    dev = next(d for d in devices if d["Device"] == "M11")
    k = next(v for e in dev["Depth Intrinsics"] for key, v in e.items() if key == "1280x720")
    realsense = Camera(np.array(k).reshape(3, 3), size=(1280, 720)).scaled((640, 360))
    real = {"kinect_v1_five_people_640x480": ([data / "depth/kinect_v1_five_people/five_people_depth_mm.png"], kinect),
            "realsense_d415_640x360": (sorted((data / "depth/realsense_d415_person").glob("*_depth_*.png")), realsense)}
    for name, (files, camera) in real.items():
        frames = [cv2.imread(str(f), cv2.IMREAD_UNCHANGED) for f in files]
        results[name] = _summary(*_time_pair(frames, camera, DepthConfig(), 3 * args.repeats, floor_once=False))
        r = results[name]
        log.info("%-30s wall: old %6.2f ms  new %5.2f ms  %.1fx | CPU: old %6.2f ms  new %5.2f ms  %.1fx  (medians of %d, "
                 "floor searched)", name, r["old_ms"], r["new_ms"], r["ratio"], r["old_cpu_ms"], r["new_cpu_ms"],
                 r["ratio_cpu"], r["calls"])
    load_after = os.getloadavg()
    if args.profile:
        from hcap.body.depth import segment_person

        cfg = DepthConfig(normals=False)
        print("== old (cProfile, tracker config) ==\n" + _profile(old_segment_person, raws, cam, cfg))
        print("== new (cProfile, tracker config) ==\n" + _profile(segment_person, raws, cam, cfg))
    out = {"clip": args.clip, "start": args.start, "frames": args.frames, "repeats": args.repeats, "threads": 1,
           "load_average_before": load_before, "load_average_after": load_after, "cpus": os.cpu_count(),
           "machine": platform.platform(), "results": results, "target_ms_320x240": 4.0,
           "command": "python benchmarks/bench_depth.py"}
    from hcap.io.atomic import write_text_atomic

    path = REPO_ROOT / "benchmarks" / "results" / "bench_depth.json"
    write_text_atomic(path, json.dumps(out, indent=2) + "\n")
    log.info("wrote %s (load average %s -> %s)", path, load_before, load_after)


if __name__ == "__main__":
    main()
