"""Body scan: fuse a depth sequence of a person turning (or a camera moving around them) into one mesh.

KinectFusion (Newcombe et al. 2011) for a person, in plain torch:

1. frame 0 is cut down to the person by :func:`hcap.body.depth.segment_person` (floor RANSAC, nearest
   person-sized part); the floor and the person's extent place the *body frame* (metres, Y up, the floor
   at ``y = 0``, +Z towards the first camera, so a person who starts facing the camera faces +Z as the
   default body does) and a voxel box around the person in it (:func:`place_volume`);
2. every later frame is cut by that box (readings that land in the box, above the floor, under the
   predicted pose): the person turns *inside* the box while the room stays outside, and this costs a
   few vector operations instead of a full segmentation;
3. tracking: the volume is raycast from the previous camera pose (:func:`raycast_tsdf`: vertex and
   normal maps of the zero crossing) and the frame is aligned to it by point-to-plane ICP with projective
   data association, coarse to fine over point subsamplings (:func:`track_frame`; Gauss-Newton steps with
   autograd Jacobians of :class:`PointToPlaneEnergy`), started from a constant-velocity prediction;
4. fusion: projective TSDF integration (:func:`integrate_tsdf`, vectorised) of every voxel on every
   third frame and of the voxels near the fused surface in between; readings that are not the person
   still carve free space in front of them;
5. extraction: :func:`tsdf_to_field` closes what no camera saw (voxels that were only ever *behind* the
   person are inside, the rest outside; below the floor is outside), scikit-image's marching cubes, the
   largest connected part, the remaining holes filled (:func:`extract_mesh`).

Why not Open3D: its ScalableTSDFVolume does steps 4-5 well, but its wheel is ~400 MB with a web-dashboard
dependency tree (dash, flask, ipywidgets) -- larger than all of hcap's other dependencies together. The
TSDF integration here is ~15 lines of vectorised torch, and the one part a library does much better,
marching cubes (Lewiner's topology-correct tables), comes from scikit-image.

Conventions: camera space is OpenCV's (x right, y down, z forward, metres).  Poses are 4x4
``body_from_camera`` matrices (a camera-space point ``p`` is at ``R p + t`` in the body frame).
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
import trimesh
from skimage.measure import marching_cubes
from torch import nn
from tqdm import tqdm

from hcap.body.depth import DepthConfig, FloorPlane, backproject_depth, depth_to_metres, fit_floor_plane, segment_person
from hcap.body.lbs import axis_angle_to_matrix
from hcap.camera import Camera, write_json
from hcap.errors import InputError
from hcap.io.frames import list_depth_files, read_raw_depth

from hcap.body.tsdf import RaycastMaps, TSDFVolume, _rays_norm, integrate_tsdf, raycast_tsdf
from hcap.io.atomic import atomic_path

log = logging.getLogger(__name__)


class TrackingLostError(InputError):
    """Camera tracking failed at a frame; ``frame`` is its index and the partial scan was kept."""

    def __init__(self, source, problem: str, frame: int):
        super().__init__(source, problem)
        self.frame = frame


@dataclass
class ScanConfig:
    """``hcap body scan`` settings (configs/body_scan.toml mirrors them); defaults and their reasons."""

    # Voxel edge: a Kinect v1 pixel covers ~1 cm at 2.5 m (320x240) and marching cubes interpolates
    # below a voxel.  Measured on the synthetic turn-around (benchmarks/bench_body_scan.py): 1.5 cm
    # gives the same accuracy as 1 cm (surface 2.0 vs 2.0-2.4 mm, joints 3.5 vs 3.1-4.2 mm) with a
    # third of the voxels, 16.9 instead of 7.5 frames/s; 1 cm remains a config choice for detail.
    voxel_m: float = 0.015
    # Truncation band: 3-4 sigma of Kinect v1 noise at 2.5-3 m (~1 cm), and >= 3 voxels.
    truncation_m: float = 0.04
    # Free space left around the person's extent in frame 0; the arms of a turning A-pose swing
    # through a disc as wide as the person is wide, so the box is square in x-z.
    margin_m: float = 0.12
    # Smallest half-width of the box in x-z: a person seen from the side is narrow in frame 0.
    min_half_width_m: float = 0.35
    # Running-average cap: old observations fade after ~this many frames (KinectFusion's W_max).
    max_weight: float = 64.0
    # A turnaround needs frames from all sides; fewer than this is refused (a single frame fuses to
    # a front shell extruded backwards, not a body).
    min_frames: int = 10
    # ICP: data points subsampled every 4th, 2nd, 1st pixel (coarse to fine), iterations per level.
    icp_strides: tuple[int, ...] = (4, 2, 1)
    icp_iterations: tuple[int, ...] = (6, 4, 3)
    # Correspondences farther than this (after the prediction) or with normals more than this apart are outliers.
    icp_max_distance_m: float = 0.06
    # Huber scale of the point-to-plane residuals: ~2 sigma of the noise at 2.5 m.
    icp_huber_m: float = 0.01
    # The model is raycast at the image size divided by this: projective association does not need
    # every pixel, and the raycast is the costliest part of tracking.
    raycast_downsample: int = 2
    # Tracking is lost when fewer than this share of the frame's points find a correspondence, or
    # their RMS point-to-plane residual exceeds lost_rms_m, or a step jumps more than these bounds.
    lost_inlier_fraction: float = 0.35
    lost_rms_m: float = 0.02
    max_step_rotation_deg: float = 20.0
    max_step_translation_m: float = 0.15
    # Every voxel is integrated on every full_every-th frame; in between only the voxels near the
    # fused surface (|tsdf| < 1), ~10% of the box: the body is static in its frame, so the band stays
    # where it was, and a newly seen part is fused at the next full frame (this halves the cost).
    full_every: int = 3
    # Predict each pose from the last two (a turning person turns steadily).
    constant_velocity: bool = True
    # Readings this close above the floor are the floor (Kinect noise at 3 m is ~1.5 cm).
    floor_clearance_m: float = 0.03
    # Which readings are the subject: "person" (segment_person on frame 0) or "scene" (everything in
    # range above the floor: objects on a table, or a scene without anyone in it).
    subject: str = "person"
    # Largest volume: a box needing more voxels (a scene, not a person) is coarsened to fit; 4 M
    # voxels of float32 TSDF + weight + int16 votes are ~40 MB and integrate in tens of ms.
    max_voxels: int = 4_000_000
    # Frame 0's person cut (floor RANSAC, the depth range, person selection).
    depth: DepthConfig = field(default_factory=DepthConfig)

    def __post_init__(self):
        if not (self.voxel_m > 0 and self.truncation_m >= 2 * self.voxel_m):
            raise ValueError(f"need voxel_m > 0 and truncation_m >= 2 voxels, got {self.voxel_m}, {self.truncation_m}")
        if len(self.icp_strides) != len(self.icp_iterations) or not self.icp_strides:
            raise ValueError("icp_strides and icp_iterations must be equally long and not empty")
        if self.subject not in ("person", "scene"):
            raise ValueError(f"subject must be 'person' or 'scene', got {self.subject!r}")
        if self.full_every < 1:
            raise ValueError(f"full_every must be >= 1, got {self.full_every}")
        if self.min_frames < 1:
            raise ValueError(f"min_frames must be >= 1, got {self.min_frames}")


# -- tracking ----------------------------------------------------------------------------------
def se3_exp(xi: torch.Tensor) -> torch.Tensor:
    """Rotation (3, 3) and translation of a twist ``xi`` (6,) = (omega, v), as one (3, 4) matrix.

    The translation is applied after the rotation (``x -> R x + v``), which is all an ICP step needs.

    Example:
        >>> se3_exp(torch.zeros(6)).tolist()[0]
        [1.0, 0.0, 0.0, 0.0]
    """
    return torch.cat([axis_angle_to_matrix(xi[:3]), xi[3:, None]], -1)


class PointToPlaneEnergy(nn.Module):
    """Point-to-plane residuals ``n_i · ((I + [omega]x) p_i + v − q_i)`` of data points against model points.

    Linearised about the current estimate (``R = I + [omega]x``): ICP steps are small and the exact
    ``exp(xi)`` is applied to the pose afterwards.  Then ``r_i = n_i · (p_i − q_i) + (p_i × n_i) · omega
    + n_i · v``, so the module keeps ``(p_i × n_i, n_i)`` as one (N, 6) buffer and a residual costs one
    matrix-vector product (its autograd Jacobian is that buffer).

    Buffers: ``points`` (N, 3) data in the current estimate's frame, ``targets`` (N, 3) model points,
    ``normals`` (N, 3) model normals, ``weights`` (N,) robust weights; the variable is the twist ``xi`` (6,).
    """

    def __init__(self, points: torch.Tensor, targets: torch.Tensor, normals: torch.Tensor, weights: torch.Tensor):
        super().__init__()
        for name, x in (("points", points), ("targets", targets), ("normals", normals)):
            if x.ndim != 2 or x.shape[1] != 3 or x.shape[0] != points.shape[0]:
                raise ValueError(f"{name} must be (N, 3) with N = {points.shape[0]}, got {tuple(x.shape)}")
        self.register_buffer("points", points)
        self.register_buffer("targets", targets)
        self.register_buffer("normals", normals)
        self.register_buffer("weights", weights)
        sw = weights.sqrt()[:, None]
        self.register_buffer("lever", sw * torch.cat([torch.linalg.cross(points, normals), normals], 1))  # (N, 6)
        self.register_buffer("offset", sw[:, 0] * ((points - targets) * normals).sum(-1))  # (N,)

    def residuals(self, xi: torch.Tensor) -> torch.Tensor:
        return self.lever @ xi + self.offset

    def forward(self, xi: torch.Tensor) -> torch.Tensor:
        return (self.residuals(xi) ** 2).sum()


def gauss_newton_step(energy: PointToPlaneEnergy, damping: float = 1e-6) -> torch.Tensor:
    """One Gauss-Newton step (6,) of a residual module at ``xi = 0`` with an autograd (forward-mode) Jacobian."""
    xi0 = torch.zeros(6, dtype=energy.points.dtype)
    r = energy.residuals(xi0)
    J = torch.func.jacfwd(energy.residuals)(xi0)  # (N, 6): six tangents, cheaper than N reverse passes
    A = J.T @ J + damping * torch.eye(6, dtype=J.dtype)
    return -torch.linalg.solve(A, J.T @ r)


class TrackResult(NamedTuple):
    body_from_camera: np.ndarray  # (4, 4)
    inlier_fraction: float
    rms_m: float


def _associate(points_b: torch.Tensor, maps: RaycastMaps, camera_from_body_ref: torch.Tensor, max_dist: float):
    """Projective association: data points (N, 3, body frame) -> model points and normals seen from the reference camera."""
    cam = maps.camera
    W, H = cam.size
    pc = points_b @ camera_from_body_ref[:3, :3].T + camera_from_body_ref[:3, 3]
    z = pc[:, 2].clamp_min(1e-6)
    u = torch.round(pc[:, 0] / z * cam.fx + cam.cx).long()
    v = torch.round(pc[:, 1] / z * cam.fy + cam.cy).long()
    ok = (pc[:, 2] > 1e-6) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    idx = (v.clamp(0, H - 1) * W + u.clamp(0, W - 1))
    q = maps.vertices.reshape(-1, 3)[idx]
    n = maps.normals.reshape(-1, 3)[idx]
    ok &= ~torch.isnan(q[:, 0])
    ok &= ((points_b - torch.nan_to_num(q)).norm(dim=-1) < max_dist)
    return q, n, ok


def track_frame(points_c: torch.Tensor, pixels_index: torch.Tensor, image_size: tuple[int, int], maps: RaycastMaps,
                reference_pose: np.ndarray, initial_pose: np.ndarray, config: ScanConfig) -> TrackResult:
    """Align one frame's subject points to the raycast model by point-to-plane ICP, coarse to fine.

    Args:
        points_c: (N, 3) camera-space points of the frame (its subject's readings).
        pixels_index: (N,) their pixel index ``y * W + x`` (for the strided subsampling).
        image_size: (W, H) of the frame.
        maps: raycast of the model from ``reference_pose``.
        reference_pose, initial_pose: (4, 4) body_from_camera of the raycast and the prediction.

    Returns:
        :class:`TrackResult` with the refined pose and the inlier share and RMS residual at the finest level.
    """
    W = image_size[0]
    Tref = torch.from_numpy(np.linalg.inv(reference_pose).astype(np.float32))
    T = torch.from_numpy(np.asarray(initial_pose, dtype=np.float32)).clone()
    xs, ys = pixels_index % W, pixels_index // W
    frac, rms = 0.0, float("inf")
    for stride, iters in zip(config.icp_strides, config.icp_iterations):
        sel = (xs % stride == 0) & (ys % stride == 0)
        P = points_c[sel]
        if len(P) < 30:
            P = points_c
        for _ in range(iters):
            Pb = P @ T[:3, :3].T + T[:3, 3]
            q, n, ok = _associate(Pb, maps, Tref, config.icp_max_distance_m)
            if int(ok.sum()) < 6:
                return TrackResult(T.double().numpy(), 0.0, float("inf"))
            r = ((Pb[ok] - q[ok]) * n[ok]).sum(-1)
            w = torch.where(r.abs() <= config.icp_huber_m, torch.ones_like(r), config.icp_huber_m / r.abs())
            energy = PointToPlaneEnergy(Pb[ok], q[ok], n[ok], w)
            xi = gauss_newton_step(energy)
            M = se3_exp(xi)
            T = torch.cat([torch.cat([M[:, :3] @ T[:3, :3], (M[:, :3] @ T[:3, 3] + M[:, 3])[:, None]], 1), T[3:]], 0)
            frac = float(ok.float().mean())
            rms = float(r.pow(2).mean().sqrt())
            if float(xi.norm()) < 1e-4:  # 0.1 mm and 0.006 degrees: converged
                break
    return TrackResult(T.double().numpy(), frac, rms)


# -- placing the volume --------------------------------------------------------------------------
def body_frame(floor: FloorPlane | None, points_c: np.ndarray) -> np.ndarray:
    """(4, 4) body_from_camera of frame 0: Y up (the floor normal), +Z towards the camera, floor at y = 0.

    Without a floor the camera's up (-y) is used and the lowest subject point is the floor.

    Example:
        >>> pts = np.array([[0.0, 1.0, 3.0], [0.0, -0.6, 3.0]])           # a 1.6 m pole 3 m ahead
        >>> M = body_frame(FloorPlane(np.array([0.0, -1.0, 0.0]), 1.0), pts)
        >>> (M @ [0.0, 1.0, 3.0, 1.0]).round(6).tolist()                  # its foot on the floor
        [0.0, 0.0, 0.0, 1.0]
    """
    P = np.asarray(points_c, dtype=np.float64).reshape(-1, 3)
    if floor is not None:
        up, off = np.asarray(floor.normal, float), float(floor.offset)
    else:
        up = np.array([0.0, -1.0, 0.0])
        off = -float(np.min(P @ up))
    fwd = -np.array([0.0, 0.0, 1.0])  # towards the camera
    fwd = fwd - (fwd @ up) * up
    fwd /= np.linalg.norm(fwd)
    x = np.cross(up, fwd)
    R = np.stack([x, up, fwd])  # rows: body axes in camera coordinates
    # Origin on the floor below the subject's centre (x-z of its median point).
    c = np.median(P, axis=0)
    c_floor = c - (c @ up + off) * up
    M = np.eye(4)
    M[:3, :3] = R
    M[:3, 3] = -R @ c_floor
    return M


def place_volume(points_b: np.ndarray, config: ScanConfig) -> TSDFVolume:
    """An empty volume around frame 0's subject points (body frame): a square x-z box about their
    vertical axis pushed back by half their visible thickness, from the floor to above their top.

    Example:
        >>> pts = np.array([[-0.2, 0.0, 0.0], [0.2, 1.7, 0.1]])
        >>> v = place_volume(pts, ScanConfig(voxel_m=0.01))
        >>> v.shape, [round(float(x), 2) for x in v.origin]
        ((95, 188, 95), [-0.47, -0.05, -0.52])
    """
    P = np.asarray(points_b, dtype=np.float64)
    lo, hi = np.percentile(P, 0.5, axis=0), np.percentile(P, 99.5, axis=0)
    cx = 0.5 * (lo[0] + hi[0])
    cz = float(np.median(P[:, 2]))  # the visible front; the body extends behind it
    half = max(0.5 * (hi[0] - lo[0]), config.min_half_width_m) + config.margin_m
    cz_axis = cz - 0.1  # a torso is ~0.2 m deep: its vertical axis lies ~0.1 m behind the visible front
    vox = config.voxel_m
    y0 = -0.05  # a little below the floor, so the soles close on the floor clip
    y1 = hi[1] + config.margin_m
    n_xz = int(math.ceil(2 * half / vox)) + 1
    n_y = int(math.ceil((y1 - y0) / vox)) + 1
    origin = np.array([cx - half, y0, cz_axis - half])
    return TSDFVolume.empty(origin, (n_xz, n_y, n_xz), vox, config.truncation_m)


# -- extraction --------------------------------------------------------------------------------
def tsdf_to_field(volume: TSDFVolume) -> np.ndarray:
    """(X, Y, Z) float32 field for marching cubes: the TSDF where observed; unobserved voxels inside (-1)
    if seen behind the subject, outside (+1) otherwise; outside below the floor (y < 0)."""
    f = torch.where(volume.weight > 0, volume.tsdf, torch.where(volume.behind > 0, -torch.ones(()), torch.ones(())))
    y = torch.from_numpy(volume.axes()[1].astype(np.float32))
    f = torch.where(y[None, :, None] < 0, torch.ones(()), f)
    return f.numpy()


def extract_mesh(volume: TSDFVolume, keep: str = "largest"):
    """Marching cubes (scikit-image) on :func:`tsdf_to_field`, padded with +1 so the surface closes at
    the box; the largest connected part kept (``keep="all"``: every part); holes filled.

    Returns:
        a ``trimesh.Trimesh`` in the body frame (metres), or None when the volume holds no surface.
    """
    f = np.pad(tsdf_to_field(volume), 1, constant_values=1.0)
    if not (f.min() < 0 < f.max()):
        return None
    verts, faces, _, _ = marching_cubes(f, level=0.0, spacing=(volume.voxel_m,) * 3, allow_degenerate=False)
    verts = verts - volume.voxel_m + volume.origin  # undo the padding
    mesh = trimesh.Trimesh(verts, faces, process=True)
    if keep == "largest" and len(mesh.faces):
        parts = mesh.split(only_watertight=False)
        if len(parts) > 1:
            mesh = max(parts, key=lambda m: len(m.faces))
    trimesh.repair.fill_holes(mesh)
    trimesh.repair.fix_normals(mesh)
    return mesh


# -- the pipeline --------------------------------------------------------------------------------
class ScanResult(NamedTuple):
    mesh: object  # trimesh.Trimesh in the body frame, or None
    volume: TSDFVolume
    poses: np.ndarray  # (F, 4, 4) body_from_camera of every fused frame; poses[0] places the body frame
    floor: FloorPlane | None  # frame 0's floor, camera space
    track: list  # per frame (inlier fraction, RMS residual m) of the ICP, (1, 0) for frame 0


def _subject_mask(depth: torch.Tensor, points_c: torch.Tensor, pose: np.ndarray, volume: TSDFVolume,
                  config: ScanConfig) -> torch.Tensor:
    """(H, W) readings that land inside the volume's box, above the floor, under ``pose``."""
    T = torch.from_numpy(np.asarray(pose, dtype=np.float32))
    Pb = points_c.reshape(-1, 3) @ T[:3, :3].T + T[:3, 3]
    lo = torch.from_numpy(volume.origin.astype(np.float32))
    hi = lo + volume.voxel_m * (torch.tensor(volume.shape, dtype=torch.float32) - 1)
    inside = ((Pb >= lo) & (Pb <= hi)).all(-1) & (Pb[:, 1] > config.floor_clearance_m)
    d = depth.reshape(-1)
    inside &= (d >= config.depth.min_depth_m) & (d <= config.depth.max_depth_m)
    return inside.reshape(depth.shape)


def _backproject_t(depth: torch.Tensor, camera: Camera) -> torch.Tensor:
    H, W = depth.shape
    u = (torch.arange(W, dtype=torch.float32) - camera.cx) / camera.fx
    v = (torch.arange(H, dtype=torch.float32) - camera.cy) / camera.fy
    return torch.stack([u[None, :] * depth, v[:, None] * depth, depth], -1)


def _motion(a: np.ndarray, b: np.ndarray, centre: np.ndarray) -> tuple[float, float]:
    """Rotation (degrees) between two body_from_camera poses and how far the body-frame point ``centre``
    moves in the camera (an orbit about the subject moves the camera far but the subject little)."""
    D = np.linalg.inv(a) @ b
    ang = math.degrees(math.acos(float(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1))))
    c = np.append(centre, 1.0)
    return ang, float(np.linalg.norm((np.linalg.inv(a) @ c - np.linalg.inv(b) @ c)[:3]))


def _first_frame(raw: np.ndarray, camera: Camera, config: ScanConfig, source) -> tuple[np.ndarray, FloorPlane | None, np.ndarray]:
    """Frame 0: the subject's mask, the floor and the subject's camera-space points."""
    dc = config.depth
    if config.subject == "person":
        seg = segment_person(raw, camera, dc, source=source)
        return seg.mask & (seg.depth_m > 0), seg.floor, seg.points
    depth = depth_to_metres(raw, camera, dc.scale_m, source)
    P = backproject_depth(depth, camera)
    valid = (depth >= dc.min_depth_m) & (depth <= dc.max_depth_m)
    if not valid.any():
        raise InputError(source, f"nothing in the depth range {dc.min_depth_m}-{dc.max_depth_m} m")
    floor = fit_floor_plane(P[valid], dc.floor_inlier_m, dc.floor_max_tilt_deg, dc.floor_ransac_iters,
                            dc.floor_ransac_points, dc.floor_min_fraction, dc.floor_max_below) if dc.floor else None
    mask = valid
    if floor is not None:
        mask = mask & ((P.reshape(-1, 3) @ floor.normal + floor.offset).reshape(depth.shape) > config.floor_clearance_m)
    if mask.sum() < 50:
        raise InputError(source, "nothing in range above the floor to scan")
    return mask, floor, P[mask]


def fit_volume_budget(volume: TSDFVolume, config: ScanConfig, max_voxels: int = 8_000_000) -> TSDFVolume:
    """Coarsen a box that would exceed ``max_voxels`` (a scene rather than a person) to fit, keeping its extent."""
    n = int(np.prod(volume.shape))
    if n <= max_voxels:
        return volume
    f = (n / max_voxels) ** (1 / 3)
    vox = volume.voxel_m * f
    shape = tuple(int(math.ceil(s / f)) for s in volume.shape)
    log.warning("scan: the subject's box needs %d voxels; coarsened to %.1f mm voxels", n, vox * 1000)
    return TSDFVolume.empty(volume.origin, shape, vox, max(volume.truncation_m, 2 * vox))


def scan_frames(frames, camera: Camera, config: ScanConfig | None = None, progress: bool = True,
                extract: bool = True) -> ScanResult:
    """Fuse raw depth frames into a scan (see the module doc).

    Args:
        frames: a sequence of ``(source, raw)`` pairs: a name for messages and the (H, W) uint16 frame.
        camera: the depth camera's intrinsics at the frames' size.
        config: the settings.
        extract: run marching cubes at the end (False: ``mesh`` is None, the volume is fused only).

    Raises:
        InputError: too few frames, a bad frame, nothing in range / no person in frame 0.
        TrackingLostError: tracking failed at a frame; its ``partial`` attribute is the
            :class:`ScanResult` of the frames fused before it.
    """
    cfg = config or ScanConfig()
    frames = list(frames)
    if len(frames) < cfg.min_frames:
        src = frames[0][0] if frames else "<frames>"
        raise InputError(Path(str(src)).parent if frames else src,
                         f"too few frames: {len(frames)} (a scan needs at least {cfg.min_frames}: the person turning "
                         "once in front of the camera; min_frames in the config lowers this)")
    W, H = camera.size
    ray_norm = _rays_norm(camera)
    ds = max(1, int(cfg.raycast_downsample))
    cam_rc = camera.scaled((W // ds, H // ds)) if ds > 1 else camera
    poses: list[np.ndarray] = []
    track: list[tuple[float, float]] = []
    volume: TSDFVolume | None = None
    floor = None
    for k, (source, raw) in enumerate(tqdm(frames, desc="scan", unit="frame", disable=not progress or None)):
        depth_np = depth_to_metres(raw, camera, cfg.depth.scale_m, source)
        depth = torch.from_numpy(depth_np)
        Pc = _backproject_t(depth, camera)
        if k == 0:
            mask0, floor, pts = _first_frame(raw, camera, cfg, source)
            pose = body_frame(floor, pts)
            pb = pts @ pose[:3, :3].T + pose[:3, 3]
            volume = fit_volume_budget(place_volume(pb, cfg), cfg, cfg.max_voxels)
            centre = volume.origin + 0.5 * volume.voxel_m * (np.array(volume.shape) - 1)
            subject = torch.from_numpy(mask0) & _subject_mask(depth, Pc, pose, volume, cfg)
            track.append((1.0, 0.0))
        else:
            assert volume is not None
            prev = poses[-1]
            pred = prev @ (np.linalg.inv(poses[-2]) @ prev) if (cfg.constant_velocity and len(poses) >= 2) else prev
            subject = _subject_mask(depth, Pc, pred, volume, cfg)
            n_sub = int(subject.sum())
            partial = ScanResult(None, volume, np.stack(poses), floor, track)
            if n_sub < 100:
                raise _lost(source, k, f"tracking lost: {n_sub} readings in the scan box", partial)
            maps = raycast_tsdf(volume, cam_rc, prev, pixel_mask=prev_mask, start_z=prev_start)
            idx = torch.nonzero(subject.reshape(-1)).squeeze(-1)
            res = track_frame(Pc.reshape(-1, 3)[idx], idx, camera.size, maps, prev, pred, cfg)
            rot, trans = _motion(prev, res.body_from_camera, centre)
            why = None
            if res.inlier_fraction < cfg.lost_inlier_fraction:
                why = f"{res.inlier_fraction:.0%} of the points matched the model (< {cfg.lost_inlier_fraction:.0%})"
            elif res.rms_m > cfg.lost_rms_m:
                why = f"RMS point-to-plane residual {res.rms_m * 1000:.1f} mm (> {cfg.lost_rms_m * 1000:.0f} mm)"
            elif rot > cfg.max_step_rotation_deg or trans > cfg.max_step_translation_m:
                why = f"a jump of {rot:.1f} deg / {trans * 100:.1f} cm from the previous frame"
            if why:
                raise _lost(source, k, f"tracking lost: {why}", partial)
            pose = res.body_from_camera
            track.append((res.inlier_fraction, res.rms_m))
            subject = _subject_mask(depth, Pc, pose, volume, cfg)
        if k % cfg.full_every == 0:
            integrate_tsdf(volume, depth, subject, camera, pose, cfg.max_weight, ray_norm)
            near = torch.nonzero(((volume.weight > 0) & (volume.tsdf.abs() < 1.0)).view(-1)).squeeze(-1)
        else:
            integrate_tsdf(volume, depth, subject, camera, pose, cfg.max_weight, ray_norm, voxels=near)
        poses.append(pose)
        prev_mask, prev_start = _raycast_hints(depth, subject, ds, cfg.truncation_m)
    assert volume is not None
    return ScanResult(extract_mesh(volume) if extract else None, volume, np.stack(poses), floor, track)


def _raycast_hints(depth: torch.Tensor, subject: torch.Tensor, ds: int, truncation_m: float,
                   dilate_px: int = 4) -> tuple[torch.Tensor, torch.Tensor]:
    """The next raycast's pixel mask (this frame's subject, downsampled by ``ds`` and dilated by
    ``dilate_px`` so newly seen parts are cast too) and start depths (3 truncations before the
    nearest reading of each block)."""
    H, W = depth.shape
    h, w = H // ds, W // ds
    m = subject[: h * ds, : w * ds].float()[None, None]
    z = torch.where(subject, depth, torch.full_like(depth, float("inf")))[: h * ds, : w * ds][None, None]
    mask = F.max_pool2d(m, ds) if ds > 1 else m
    zmin = -F.max_pool2d(-z, ds) if ds > 1 else z
    k = 2 * dilate_px + 1
    mask = F.max_pool2d(mask, k, stride=1, padding=dilate_px)[0, 0] > 0
    # Pixels of the dilated rim start from their neighbourhood's nearest reading.
    zmin = torch.where(torch.isfinite(zmin), zmin, -F.max_pool2d(-zmin, k, stride=1, padding=dilate_px))[0, 0]
    start = torch.where(torch.isfinite(zmin), (zmin - 3 * truncation_m).clamp_min(0.0), torch.zeros(()))
    return mask, start


def _lost(source, k: int, problem: str, partial: ScanResult) -> TrackingLostError:
    err = TrackingLostError(source, f"frame {k}: {problem}", k)
    err.partial = partial  # type: ignore[attr-defined]
    return err


def partial_paths(out: str | os.PathLike) -> tuple[Path, Path]:
    """Where a scan that lost tracking keeps its partial mesh and volume: ``X.partial.ply``, ``X.partial.tsdf.npz``."""
    out = Path(out)
    return out.with_name(out.stem + ".partial.ply"), out.with_name(out.stem + ".partial.tsdf.npz")


def write_scan(result: ScanResult, out: str | os.PathLike, extra: dict | None = None) -> dict:
    """Write the mesh (PLY, atomically) and a JSON beside it (``X.json``: poses, volume, counts)."""
    out = Path(out)
    if result.mesh is None or len(result.mesh.faces) == 0:
        raise InputError(out, "the fused volume holds no surface (nothing of the subject was seen)")
    with atomic_path(out, suffix=out.suffix or ".ply") as tmp:
        result.mesh.export(tmp, file_type=(out.suffix.lstrip(".") or "ply").lower())
    v = result.volume
    info = {
        "format": "hcap.body.scan", "version": 1, "frames": int(len(result.poses)),
        "vertices": int(len(result.mesh.vertices)), "faces": int(len(result.mesh.faces)),
        "watertight": bool(result.mesh.is_watertight),
        "frame": "body: metres, Y up, floor at y=0, +Z towards the first camera",
        "body_from_camera": np.asarray(result.poses).tolist(),
        "volume": {"origin": v.origin.tolist(), "shape": list(v.shape), "voxel_m": v.voxel_m, "truncation_m": v.truncation_m},
        "track_inlier_fraction": [float(a) for a, _ in result.track],
        "track_rms_m": [float(b) for _, b in result.track],
        **(extra or {}),
    }
    write_json(out.with_suffix(".json"), info)
    return {"out": str(out), "frames": info["frames"], "vertices": info["vertices"], "faces": info["faces"],
            "watertight": info["watertight"]}


def scan_depth(depth_dir: str | os.PathLike, camera: Camera, out: str | os.PathLike, config: ScanConfig | None = None,
               pattern: str = "*", progress: bool = True) -> dict:
    """``hcap body scan``: fuse the depth images of a folder into ``out`` (PLY) and ``out.json``.

    When tracking is lost the frames fused so far are kept in :func:`partial_paths` (written
    atomically) and the :class:`TrackingLostError` is raised again, naming the frame.
    """
    files = list_depth_files(depth_dir, pattern)
    cfg = config or ScanConfig()
    if len(files) < cfg.min_frames:
        raise InputError(depth_dir, f"too few frames: {len(files)} (a scan needs at least {cfg.min_frames}: the person "
                                    "turning once in front of the camera; --min-frames lowers this)")
    frames = ((str(f), read_raw_depth(f)) for f in files)
    try:
        result = scan_frames(_LazyFrames(frames, len(files)), camera, cfg, progress)
    except TrackingLostError as err:
        part: ScanResult = err.partial  # type: ignore[attr-defined]
        mesh_path, vol_path = partial_paths(out)
        part.volume.save(vol_path, body_from_camera=part.poses)
        mesh = extract_mesh(part.volume)
        kept = str(vol_path)
        if mesh is not None and len(mesh.faces):
            write_scan(part._replace(mesh=mesh), mesh_path)
            kept = f"{mesh_path} and {vol_path}"
        raise TrackingLostError(err.source, f"{err.problem}; the {len(part.poses)} frames before it are kept in {kept}",
                                err.frame) from None
    return write_scan(result, out)


class _LazyFrames:
    """A sized iterable over frames read one at a time (the scan never holds the whole recording)."""

    def __init__(self, it, n: int):
        self.it, self.n = it, n

    def __len__(self) -> int:
        return self.n

    def __iter__(self):
        return iter(self.it)


