"""Synthetic Kinect-like depth of the body, for ground truth: z-buffer rendering, sensor model, a room.

:func:`rasterize_depth` is a plain z-buffer rasteriser of a triangle mesh in camera space (numpy,
vectorised over triangle-pixel pairs, perspective-correct depth).  :func:`render_depth` poses the body,
adds a room (a floor at ``y = 0`` and a wall behind the person, in the model frame) and the sensor
model of :class:`SensorModel`:

* axial noise growing with depth squared, ``σ(z) = 1.2 mm + 1.9 mm · (z − 0.4 m)²`` (Nguyen, Izadi and
  Lovell 2012, measured on a Kinect v1 for surfaces below 60° incidence);
* holes at grazing angles (a reading is lost with a probability rising from 0 at 70° to 1 at 85°
  incidence, where the projected IR pattern spreads too thin to decode), at silhouette edges
  (pixels beside a depth jump of 5 cm are lost with probability 0.5) and in the projector's shadow
  (the IR projector 7.5 cm to the camera's +x cannot light the band of wall or body just left of a
  nearer surface, :func:`projector_shadow`);
* the working range 0.5–6 m (nothing outside it) and quantisation to whole millimetres (uint16 PNGs).

:func:`synthesize` renders a retargeted BVH clip into a folder with ``depth/*.png`` (uint16 mm),
``mask/*.png`` (person pixels), ``intrinsics.json``, ``gt_joints.npy`` (F, J, 3, metres, depth-camera
space) and ``gt_pose.npz``.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np
import torch
from tqdm import tqdm

from hcap.body.bvh import read_bvh
from hcap.body.lbs import joint_positions, pose_in_camera
from hcap.body.model import SkinnedBody
from hcap.body.retarget import retarget_to_body
from hcap.camera import Camera
from hcap.errors import InputError
from hcap.io.atomic import atomic_path, save_npz_atomic

log = logging.getLogger(__name__)

KINECT_V1_FOCAL_640 = 525.0  # Kinect v1 depth focal length at 640x480 (the PCL/OpenNI default)
GROUND_PERCENTILE = 5.0  # of the frames' lowest skin points: the ground under a motion (ground_height)


@dataclass(frozen=True)
class SensorModel:
    """Kinect v1-like depth errors (defaults and reasons in the module doc)."""

    sigma0_m: float = 0.0012
    sigma2_m: float = 0.0019  # per (z - z0)^2, z in metres
    z0_m: float = 0.4
    grazing_start_deg: float = 70.0
    grazing_end_deg: float = 85.0
    edge_jump_m: float = 0.05
    edge_drop: float = 0.5
    min_range_m: float = 0.5
    max_range_m: float = 6.0
    quantum_m: float = 0.001
    # The IR projector sits 7.5 cm beside the IR camera (Kinect v1), on the camera's +x side: surfaces
    # it cannot light behind a near object give no reading (the shadow band left of a person).
    projector_baseline_m: float = 0.075
    shadow_margin_m: float = 0.02

    def sigma(self, z: np.ndarray) -> np.ndarray:
        """Axial noise standard deviation (metres) at depth ``z`` (metres)."""
        return self.sigma0_m + self.sigma2_m * (z - self.z0_m) ** 2


@dataclass(frozen=True)
class Room:
    """A floor (model ``y = floor_y``) and a wall facing the camera (model ``z = wall_z``)."""

    floor_y: float = 0.0
    wall_z: float | None = -1.5  # None: no wall


class RasterOutput(NamedTuple):
    depth: np.ndarray  # (H, W) float64 z in metres, 0 where no triangle
    face_id: np.ndarray  # (H, W) int64 triangle index, -1 where none


class DepthRender(NamedTuple):
    depth_m: np.ndarray  # (H, W) float32 metres after the sensor model, 0 = no reading
    clean_m: np.ndarray  # (H, W) float32 metres without noise or holes, 0 = nothing within range
    person_mask: np.ndarray  # (H, W) bool, pixels where the body is the nearest surface


def rasterize_depth(vertices: np.ndarray, faces: np.ndarray, camera: Camera, near: float = 0.05) -> RasterOutput:
    """Z-buffer a mesh in camera space (OpenCV axes, metres) at pixel centres (0-based).

    Args:
        vertices: (V, 3) camera-space vertices. faces: (F, 3) triangles. camera: intrinsics and size.
        near: triangles with a vertex nearer than this are dropped.

    Example:
        >>> cam = Camera.from_focal(100.0, (64, 48))
        >>> quad = np.array([[-1, -1, 2.0], [1, -1, 2.0], [1, 1, 2.0], [-1, 1, 2.0]])
        >>> r = rasterize_depth(quad, np.array([[0, 1, 2], [0, 2, 3]]), cam)
        >>> float(r.depth[24, 32]), bool((r.depth > 0).all())
        (2.0, True)
    """
    V = np.asarray(vertices, dtype=np.float64)
    Fc = np.asarray(faces, dtype=np.int64)
    if V.ndim != 2 or V.shape[1] != 3:
        raise ValueError(f"vertices must be (V, 3), got {V.shape}")
    if Fc.ndim != 2 or Fc.shape[1] != 3:
        raise ValueError(f"faces must be (F, 3), got {Fc.shape}")
    W, H = camera.size
    depth = np.zeros((H, W))
    fid = -np.ones((H, W), dtype=np.int64)
    z = V[:, 2]
    ok = (z[Fc] > near).all(1)
    Fc_idx = np.nonzero(ok)[0]
    if len(Fc_idx) == 0:
        return RasterOutput(depth, fid)
    uv = np.empty((len(V), 2))
    zs = np.where(z > near, z, 1.0)
    uv[:, 0] = camera.fx * V[:, 0] / zs + camera.cx
    uv[:, 1] = camera.fy * V[:, 1] / zs + camera.cy
    tri = uv[Fc[Fc_idx]]  # (T, 3, 2)
    x0 = np.clip(np.ceil(tri[..., 0].min(1)), 0, W).astype(np.int64)
    x1 = np.clip(np.floor(tri[..., 0].max(1)), -1, W - 1).astype(np.int64)
    y0 = np.clip(np.ceil(tri[..., 1].min(1)), 0, H).astype(np.int64)
    y1 = np.clip(np.floor(tri[..., 1].max(1)), -1, H - 1).astype(np.int64)
    nw, nh = x1 - x0 + 1, y1 - y0 + 1
    has = (nw > 0) & (nh > 0)
    Fc_idx, tri, x0, y0, nw, nh = Fc_idx[has], tri[has], x0[has], y0[has], nw[has], nh[has]
    n = nw * nh
    if n.sum() == 0:
        return RasterOutput(depth, fid)
    t_of = np.repeat(np.arange(len(n)), n)
    k = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
    px = x0[t_of] + k % nw[t_of]
    py = y0[t_of] + k // nw[t_of]
    a, b, c = tri[t_of, 0], tri[t_of, 1], tri[t_of, 2]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    nondeg = np.abs(area) > 1e-12
    area = np.where(nondeg, area, 1.0)
    w0 = ((b[:, 0] - px) * (c[:, 1] - py) - (b[:, 1] - py) * (c[:, 0] - px)) / area
    w1 = ((c[:, 0] - px) * (a[:, 1] - py) - (c[:, 1] - py) * (a[:, 0] - px)) / area
    w2 = 1.0 - w0 - w1
    eps = -1e-9
    inside = nondeg & (w0 >= eps) & (w1 >= eps) & (w2 >= eps)
    if not inside.any():
        return RasterOutput(depth, fid)
    tz = z[Fc[Fc_idx]][t_of]  # (N, 3)
    inv_z = w0 / tz[:, 0] + w1 / tz[:, 1] + w2 / tz[:, 2]  # perspective-correct: 1/z is affine in screen space
    zz = 1.0 / inv_z[inside]
    pix = (py * W + px)[inside]
    face = Fc_idx[t_of[inside]]
    order = np.lexsort((zz, pix))  # by pixel, nearest first
    pix, zz, face = pix[order], zz[order], face[order]
    first = np.ones(len(pix), dtype=bool)
    first[1:] = pix[1:] != pix[:-1]
    depth.reshape(-1)[pix[first]] = zz[first]
    fid.reshape(-1)[pix[first]] = face[first]
    return RasterOutput(depth, fid)


def pixel_rays(camera: Camera) -> np.ndarray:
    """(H, W, 3) camera-space rays through pixel centres with z = 1."""
    W, H = camera.size
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    return np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones_like(u)], -1)


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 1.0, 0.0])) -> np.ndarray:
    """4x4 ``camera_from_model`` of an OpenCV camera at ``eye`` looking at ``target`` (model Y up).

    Example:
        >>> M = look_at(np.array([0.0, 1.0, 3.0]), np.array([0.0, 1.0, 0.0]))
        >>> (M @ [0.0, 1.0, 0.0, 1.0]).round(6).tolist()
        [0.0, 0.0, 3.0, 1.0]
    """
    zc = np.asarray(target, float) - np.asarray(eye, float)
    zc /= np.linalg.norm(zc)
    xc = np.cross(zc, up)
    xc /= np.linalg.norm(xc)
    yc = np.cross(zc, xc)
    M = np.eye(4)
    M[:3, :3] = np.stack([xc, yc, zc])
    M[:3, 3] = -M[:3, :3] @ np.asarray(eye, float)
    return M


def _room_depth(camera: Camera, camera_from_model: np.ndarray, room: Room, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Depth (H, W) of the room's planes (0 where none) and their normals (H, W, 3), camera space."""
    R, t = camera_from_model[:3, :3], camera_from_model[:3, 3]
    C = -R.T @ t  # camera centre in the model frame
    d = rays @ R  # ray directions in the model frame (z_cam = 1 along them)
    best = np.full(rays.shape[:2], np.inf)
    normal = np.zeros(rays.shape)
    planes = [(1, room.floor_y, np.array([0.0, 1.0, 0.0]))]
    if room.wall_z is not None:
        planes.append((2, room.wall_z, np.array([0.0, 0.0, 1.0])))
    for axis, value, n_model in planes:
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (value - C[axis]) / d[..., axis]
        hit = np.isfinite(s) & (s > 0) & (s < best)
        best = np.where(hit, s, best)
        normal[hit] = R @ n_model
    return np.where(np.isfinite(best), best, 0.0), normal


def apply_sensor_model(clean: np.ndarray, normals: np.ndarray, rays: np.ndarray, sensor: SensorModel,
                       rng: np.random.Generator, shadow: np.ndarray | None = None) -> np.ndarray:
    """Noise, holes, range and quantisation applied to a clean depth image (metres, 0 = none).

    ``shadow`` (H, W) bool marks pixels the projector cannot light (:func:`projector_shadow`).
    """
    z = clean.copy()
    valid = (z >= sensor.min_range_m) & (z <= sensor.max_range_m)
    if shadow is not None:
        valid &= ~shadow
    # Incidence angle between the surface normal and the viewing ray.
    ray_n = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    cos = np.abs((normals * ray_n).sum(-1)).clip(0, 1)
    ang = np.degrees(np.arccos(cos))
    p_loss = ((ang - sensor.grazing_start_deg) / (sensor.grazing_end_deg - sensor.grazing_start_deg)).clip(0, 1)
    valid &= rng.random(z.shape) >= p_loss
    # Edges: a pixel beside a jump in depth (or beside nothing) loses its reading half the time.
    zf = np.where(clean > 0, clean, np.inf)
    jump = np.zeros(z.shape, dtype=bool)
    for dy, dx in ((0, 1), (1, 0)):
        a = zf[: zf.shape[0] - dy, : zf.shape[1] - dx]
        b = zf[dy:, dx:]
        with np.errstate(invalid="ignore"):
            j = ~(np.abs(a - b) <= sensor.edge_jump_m)
        jump[: zf.shape[0] - dy, : zf.shape[1] - dx] |= j
        jump[dy:, dx:] |= j
    valid &= ~(jump & (rng.random(z.shape) < sensor.edge_drop))
    noisy = z + rng.normal(size=z.shape) * sensor.sigma(z)
    noisy = np.round(noisy / sensor.quantum_m) * sensor.quantum_m
    return np.where(valid & (noisy > 0), noisy, 0.0)


def projector_shadow(clean: np.ndarray, rays: np.ndarray, occluder_vertices: np.ndarray, occluder_faces: np.ndarray,
                     camera: Camera, baseline_m: float, margin_m: float = 0.02) -> np.ndarray:
    """(H, W) bool: pixels whose surface point the projector (at ``+baseline_m`` along the camera's x)
    sees behind the occluder mesh (camera-space vertices), i.e. in its shadow."""
    offset = np.array([baseline_m, 0.0, 0.0])
    zp = rasterize_depth(occluder_vertices - offset, occluder_faces, camera).depth
    P = rays * clean[..., None] - offset  # surface points in the projector's frame
    W, H = camera.size
    ok = (clean > 0) & (P[..., 2] > 0.05)
    z = np.where(ok, P[..., 2], 1.0)
    u = np.round(camera.fx * P[..., 0] / z + camera.cx).astype(np.int64)
    v = np.round(camera.fy * P[..., 1] / z + camera.cy).astype(np.int64)
    ok &= (u >= 0) & (u < W) & (v >= 0) & (v < H)
    blocker = np.where(ok, zp[v.clip(0, H - 1), u.clip(0, W - 1)], 0.0)
    return ok & (blocker > 0) & (blocker < P[..., 2] - margin_m)


def render_depth(body, q: torch.Tensor | np.ndarray, camera: Camera, camera_from_model: np.ndarray | None = None,
                 room: Room | None = Room(), sensor: SensorModel | None = SensorModel(),
                 rng: np.random.Generator | int | None = 0) -> DepthRender:
    """Render one Kinect-like depth image of the body in pose ``q``.

    Args:
        body: a :class:`hcap.body.SkinnedBody`.
        q: (3 + 3J,) or (1, 3 + 3J) pose vector in the model frame.
        camera: the depth camera (intrinsics, size).
        camera_from_model: (4, 4) model -> camera transform; identity means ``q`` is already in
            camera space.  Default: 3 m in front of the body at 1 m height, looking at its hips.
        room: floor and wall (None: the body alone in empty space).
        sensor: the sensor model (None: clean depth, rounded to nothing).
        rng: a generator or a seed for the noise and holes.

    Returns:
        :class:`DepthRender` (noisy depth, clean depth, person mask).

    Example:
        >>> from hcap.body import SkinnedBody
        >>> body = SkinnedBody.load("default")
        >>> cam = Camera.from_focal(262.5, (160, 120))
        >>> r = render_depth(body, body.zero_pose(), cam)
        >>> bool(r.person_mask.sum() > 500), 2.7 < float(np.median(r.clean_m[r.person_mask])) < 3.1
        (True, True)
    """
    q_t = torch.as_tensor(np.asarray(q.detach().cpu().numpy() if isinstance(q, torch.Tensor) else q, dtype=np.float32))
    q_t = q_t.reshape(1, -1).to(body.rest_vertices.dtype)
    if camera_from_model is None:
        hips = body.rest_joints[0].detach().cpu().numpy().astype(np.float64) + q_t[0, :3].double().numpy()
        camera_from_model = look_at(np.array([hips[0], 1.0, hips[2] + 3.0]), hips)
    M = np.asarray(camera_from_model, dtype=np.float64)
    with torch.no_grad():
        verts = body(q_t).vertices[0].double().numpy()
    verts_c = verts @ M[:3, :3].T + M[:3, 3]
    faces = body.faces.cpu().numpy()
    ras = rasterize_depth(verts_c, faces, camera)
    rays = pixel_rays(camera)
    fn = np.cross(verts_c[faces[:, 1]] - verts_c[faces[:, 0]], verts_c[faces[:, 2]] - verts_c[faces[:, 0]])
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-12)
    normals = np.where((ras.face_id >= 0)[..., None], fn[ras.face_id.clip(0)], 0.0)
    clean = ras.depth
    person = ras.face_id >= 0
    if room is not None:
        rd, rn = _room_depth(camera, M, room, rays)
        use_room = (rd > 0) & (~person | (rd < clean))
        clean = np.where(use_room, rd, clean)
        normals = np.where(use_room[..., None], rn, normals)
        person &= ~use_room
    if sensor is not None:
        rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        shadow = None
        if sensor.projector_baseline_m:
            shadow = projector_shadow(clean, rays, verts_c, faces, camera, sensor.projector_baseline_m,
                                      sensor.shadow_margin_m)
        noisy = apply_sensor_model(clean, normals, rays, sensor, rng, shadow)
        clean = np.where((clean >= sensor.min_range_m) & (clean <= sensor.max_range_m), clean, 0.0)
    else:
        noisy = clean.copy()
    return DepthRender(noisy.astype(np.float32), clean.astype(np.float32), person)


# -- whole clips --------------------------------------------------------------------------------
@dataclass
class SynthConfig:
    """``hcap body synth`` settings (configs/synth.toml may override them)."""

    size: tuple[int, int] = (320, 240)
    fps: float = 30.0  # Kinect v1 frame rate; the clip is subsampled to it
    start: int = 0  # first source frame
    camera_height_m: float = 1.0  # a Kinect on a table or tripod
    margin_m: float = 0.3  # free space around the motion's extent in the image
    min_distance_m: float = 2.5  # Kinect v1 sees a whole standing person from about 2.5 m
    wall_behind_m: float = 1.0  # wall this far behind the farthest joint
    face_camera: bool = True  # turn the clip about the vertical so the first frame faces the camera
    # Stand the clip on the floor (its soles' ground, measured over the whole clip, at y = 0):
    # retargeting keeps the source's root height (scaled by hip height),
    # and the source's own ground is not y = 0 on every skeleton: on the CMU DAZ clips the default
    # body's soles sank ~9 cm into the floor (feet hidden in it), on the MotionBuilder and 3dsMax
    # clips they floated 7-9 cm above it.  False keeps the retargeted height.
    ground: bool = True
    seed: int = 0
    sensor: SensorModel = field(default_factory=SensorModel)


def _heading_rotation(q: np.ndarray, body) -> np.ndarray:
    """Rotation about Y (3x3) turning the first frame's facing direction to +Z."""
    P = joint_positions(torch.from_numpy(q[:1]), body.rest_joints.double(), body.parents)[0].numpy()
    left = P[body.joint_index("LeftUpLeg")] - P[body.joint_index("RightUpLeg")]
    fwd = np.cross(left, [0.0, 1.0, 0.0])  # left x up = forward for a Y-up body with +X its left
    ang = np.arctan2(fwd[0], fwd[2])
    c, s = np.cos(-ang), np.sin(-ang)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def ground_height(body, q: np.ndarray, percentile: float = GROUND_PERCENTILE, chunk: int = 256) -> float:
    """Height (model y, metres) of the ground the motion ``q`` (F, 3 + 3J) stands on.

    Each frame's lowest skin point is a sole on the ground, except while both feet are in the air;
    a low percentile of it over the frames is the ground, robust to jumps and to a few frames of
    retargeted feet dipping lower.

    >>> from hcap.body.model import SkinnedBody
    >>> body = SkinnedBody.load("default")
    >>> abs(ground_height(body, body.zero_pose().numpy())) < 1e-3  # the rest pose stands on y = 0
    True
    """
    q = np.asarray(q, dtype=np.float64)
    if q.ndim != 2 or len(q) == 0:
        raise ValueError(f"q must be (F, D) with F > 0, got {q.shape}")
    lows = []
    with torch.no_grad():
        for k in range(0, len(q), chunk):
            v = body(torch.from_numpy(q[k:k + chunk]).to(body.rest_vertices.dtype)).vertices
            lows.append(v[..., 1].amin(dim=1).double().numpy())
    return float(np.percentile(np.concatenate(lows), percentile))


def stand_on_floor(q: np.ndarray, body, ground_q: np.ndarray | None = None,
                   percentile: float = GROUND_PERCENTILE) -> np.ndarray:
    """The motion ``q`` (F, 3 + 3J) moved vertically so that it stands on ``y = 0``.

    ``ground_q``: the motion whose :func:`ground_height` is the ground (default ``q`` itself); pass
    the whole clip when ``q`` is a window of it, so that every window stands on the same floor.
    """
    q = np.array(q, dtype=np.float64)
    q[:, 1] -= ground_height(body, q if ground_q is None else ground_q, percentile)
    return q


def rotate_motion(q: np.ndarray, rest_root: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Pose vectors of the same motion turned by ``R`` about the model origin."""
    M = np.eye(4)
    M[:3, :3] = R
    return pose_in_camera(q, rest_root, M)


def synthesize(bvh_path: str | os.PathLike, out_dir: str | os.PathLike, frames: int | None = None,
               config: SynthConfig = SynthConfig(), body=None, joint_map: dict[str, str] | None = None) -> dict:
    """Render a BVH clip on the body into ``out_dir`` (see the module doc); returns a summary dict."""
    body = SkinnedBody.load("default") if body is None else body
    bvh = read_bvh(bvh_path)
    if bvh.num_frames == 0:
        raise InputError(bvh_path, "the BVH has no frames")
    step = max(1, int(round(bvh.fps / config.fps)))
    clip = bvh.frames(config.start, None, step)
    if clip.num_frames == 0:
        raise InputError(bvh_path, f"no frames from --start {config.start} (the clip has {bvh.num_frames})")
    if frames is not None:
        if frames <= 0:
            raise InputError("--frames", f"must be positive, got {frames}")
        clip = clip.frames(0, frames)
    rt = retarget_to_body(clip, body, joint_map)
    q = rt.q
    rest_root = body.rest_joints[0].double().numpy()
    if config.face_camera:
        q = rotate_motion(q, rest_root, _heading_rotation(q, body))
    if config.ground:  # the ground of the whole clip (turning about the vertical keeps heights)
        q = stand_on_floor(q, body, retarget_to_body(bvh.frames(0, None, step), body, joint_map).q)
    P = joint_positions(torch.from_numpy(q), body.rest_joints.double(), body.parents).numpy()  # (F, J, 3)
    W, H = config.size
    camera = Camera.from_focal(KINECT_V1_FOCAL_640, (640, 480)).scaled((W, H))
    lo, hi = P.reshape(-1, 3).min(0), P.reshape(-1, 3).max(0)
    lo[1] = min(lo[1], 0.0)
    hi[1] = max(hi[1], 1.75)  # the head top is above the head joint
    centre = (lo + hi) / 2
    half_w = (hi[0] - lo[0]) / 2 + config.margin_m
    half_h = (hi[1] - lo[1]) / 2 + config.margin_m
    tx = np.tan(np.radians(camera.fov_deg[0] / 2))
    ty = np.tan(np.radians(camera.fov_deg[1] / 2))
    dist = max(config.min_distance_m, half_w / tx, half_h / ty)
    eye = np.array([centre[0], config.camera_height_m, hi[2] + dist])
    M = look_at(eye, centre)
    room = Room(floor_y=0.0, wall_z=float(lo[2] - config.wall_behind_m))
    # The camera frames the whole clip's extent; a clip that travels far along the view leaves the
    # person beyond the sensor's range at one end: those frames show no person (said, not hidden).
    gt_cam = P @ M[:3, :3].T + M[:3, 3]
    beyond = np.flatnonzero((gt_cam[..., 2] > config.sensor.max_range_m).any(axis=1))
    if len(beyond):
        log.warning("%s: %d of %d frames put part of the person beyond the sensor's %.1f m range (frames %d-%d, "
                    "joints up to %.2f m away): those frames show the person in part or not at all", bvh_path,
                    len(beyond), len(q), config.sensor.max_range_m, beyond[0], beyond[-1], gt_cam[..., 2].max())
    out = Path(out_dir)
    (out / "depth").mkdir(parents=True, exist_ok=True)
    (out / "mask").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(config.seed)
    for f in tqdm(range(len(q)), desc="synth", unit="frame", disable=None):
        r = render_depth(body, q[f], camera, M, room, config.sensor, rng)
        mm = np.round(r.depth_m * 1000.0).clip(0, 65535).astype(np.uint16)
        for sub, img in (("depth", mm), ("mask", r.person_mask.astype(np.uint8) * 255)):
            with atomic_path(out / sub / f"{f:06d}.png", suffix=".png") as tmp:
                if not cv2.imwrite(str(tmp), img):
                    raise OSError(f"cannot write {out / sub / f'{f:06d}.png'}")
    camera.save(out / "intrinsics.json")
    with atomic_path(out / "gt_joints.npy", suffix=".npy") as tmp:
        np.save(tmp, gt_cam.astype(np.float32))
    save_npz_atomic(out / "gt_pose.npz", q=q, q_camera=pose_in_camera(q, rest_root, M), camera_from_model=M,
                    joint_names=np.array(body.joint_names), parents=body.parents.numpy(),
                    source_frames=np.arange(config.start, config.start + step * len(q), step),
                    fps=np.array(bvh.fps / step), source=np.array(str(bvh_path)))
    summary = {"frames": int(len(q)), "size": [W, H], "fps": bvh.fps / step, "distance_m": float(dist),
               "frames_beyond_range": int(len(beyond)), "out": str(out)}
    log.info("synth: %s", summary)
    return summary

# -- ground truth ------------------------------------------------------------------------------
def render_turnaround(body, camera: Camera, frames: int = 60, turns: float = 1.0, distance_m: float = 2.6,
                      camera_height_m: float = 1.0, seed: int = 0, sensor=None, room=None) -> tuple[list[np.ndarray], np.ndarray]:
    """Kinect-like uint16 depth frames (mm) of ``body`` turning about its vertical axis in front of a static camera.

    The body stands in its rest pose and turns by its root rotation (about the hips' vertical), so
    the floor and the wall stay put; frame 0 faces the camera.  Returns the frames and the (4, 4)
    camera_from_model of the camera.
    """
    sensor = SensorModel() if sensor is None else sensor
    room = Room(floor_y=0.0, wall_z=-1.3) if room is None else room
    hips = body.rest_joints[0].detach().double().numpy()
    M = look_at(np.array([hips[0], camera_height_m, hips[2] + distance_m]), np.array([hips[0], 0.85, hips[2]]))
    rng = np.random.default_rng(seed)
    out = []
    for f in range(frames):
        q = body.zero_pose()[0].detach().numpy().astype(np.float64)
        q[4] = 2 * math.pi * turns * f / frames
        r = render_depth(body, q, camera, M, room, sensor, rng)
        out.append(np.round(r.depth_m * 1000.0).clip(0, 65535).astype(np.uint16))
    return out, M
