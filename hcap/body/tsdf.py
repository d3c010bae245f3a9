"""A truncated signed distance volume of the subject: fusing depth frames into it and ray-casting it."""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch

from hcap.camera import Camera
from hcap.io.arrays import read_npz
from hcap.io.atomic import save_npz_atomic

log = logging.getLogger(__name__)


# -- the volume --------------------------------------------------------------------------------
@dataclass
class TSDFVolume:
    """A truncated signed distance volume, axis-aligned in the body frame.

    Attributes:
        tsdf: (X, Y, Z) float32 in [-1, 1], SDF / truncation; +1 where never observed.
        weight: (X, Y, Z) float32 observation weights (0 = never observed).
        behind: (X, Y, Z) int16 occlusion votes: frames in which the voxel lay behind the subject's
            surface (beyond the band) minus frames in which it lay at or in front of another surface.
        origin: (3,) body-frame position of voxel (0, 0, 0)'s centre.
        voxel_m, truncation_m: voxel edge and truncation distance, metres.
    """

    tsdf: torch.Tensor
    weight: torch.Tensor
    behind: torch.Tensor
    origin: np.ndarray
    voxel_m: float
    truncation_m: float

    @classmethod
    def empty(cls, origin, shape: tuple[int, int, int], voxel_m: float, truncation_m: float) -> "TSDFVolume":
        """A volume of ``shape`` voxels, nothing observed.

        Example:
            >>> v = TSDFVolume.empty([0, 0, 0], (4, 5, 6), 0.01, 0.03)
            >>> tuple(v.tsdf.shape), float(v.tsdf.max()), float(v.weight.sum())
            ((4, 5, 6), 1.0, 0.0)
        """
        shape = tuple(int(s) for s in shape)
        return cls(torch.ones(shape), torch.zeros(shape), torch.zeros(shape, dtype=torch.int16),
                   np.asarray(origin, dtype=np.float64).reshape(3), float(voxel_m), float(truncation_m))

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.tsdf.shape)  # type: ignore[return-value]

    def axes(self) -> list[np.ndarray]:
        """Body-frame coordinates of the voxel centres along x, y and z."""
        return [self.origin[a] + self.voxel_m * np.arange(n) for a, n in enumerate(self.shape)]

    def save(self, path: str | os.PathLike, **extra: np.ndarray) -> None:
        """Write the volume (and extra arrays such as the poses) to an .npz atomically."""
        save_npz_atomic(path, tsdf=self.tsdf.numpy(), weight=self.weight.numpy(), behind=self.behind.numpy(),
                        origin=self.origin, voxel_m=np.array(self.voxel_m), truncation_m=np.array(self.truncation_m),
                        **extra)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "TSDFVolume":
        z = read_npz(path, "a TSDF volume", required=("tsdf", "weight", "behind", "origin", "voxel_m", "truncation_m"))
        return cls(torch.from_numpy(z["tsdf"]), torch.from_numpy(z["weight"]), torch.from_numpy(z["behind"]),
                   z["origin"], float(z["voxel_m"]), float(z["truncation_m"]))


def _rays_norm(camera: Camera) -> torch.Tensor:
    """(H, W) length of the camera ray through each pixel with z = 1 (turns z-differences into distances)."""
    W, H = camera.size
    u = (torch.arange(W, dtype=torch.float32) - camera.cx) / camera.fx
    v = (torch.arange(H, dtype=torch.float32) - camera.cy) / camera.fy
    return torch.sqrt(1.0 + u[None, :] ** 2 + v[:, None] ** 2)


def integrate_tsdf(volume: TSDFVolume, depth_m: torch.Tensor, subject: torch.Tensor, camera: Camera,
                   body_from_camera: np.ndarray, max_weight: float = 64.0,
                   ray_norm: torch.Tensor | None = None, voxels: torch.Tensor | None = None) -> None:
    """Projective TSDF integration of one depth frame into ``volume`` (in place).

    Every voxel is projected into the image (nearest pixel).  Where the pixel is the subject's, the
    signed distance along the ray ``(d - z) · |ray|`` updates the running average if it is above
    ``-truncation`` (voxels farther behind are only marked ``behind``); any other reading marks the
    voxels more than a truncation in front of it as free (+1).

    Args:
        volume: the TSDF, updated in place.
        depth_m: (H, W) float32 metres, 0 = no reading.
        subject: (H, W) bool, pixels of the person (the others only carve free space).
        camera: intrinsics at (W, H).
        body_from_camera: (4, 4) pose of the camera in the body frame.
        voxels: (M,) flat indices of the voxels to update (all when None): the scan updates every
            voxel on some frames and only the voxels near the fused surface on the others.

    Example:
        >>> cam = Camera.from_focal(20.0, (16, 16))
        >>> vol = TSDFVolume.empty([-0.2, -0.2, 0.8], (21, 21, 21), 0.02, 0.06)
        >>> d = torch.full((16, 16), 1.0); integrate_tsdf(vol, d, d > 0, cam, np.eye(4))
        >>> [round(float(vol.tsdf[10, 10, k]), 2) for k in (7, 10, 12)]   # z = 0.94, 1.0, 1.04
        [1.0, 0.0, -0.67]
    """
    H, W = depth_m.shape
    if (W, H) != tuple(camera.size):
        raise ValueError(f"depth is {W}x{H} but the camera is {camera.size[0]}x{camera.size[1]}")
    T = np.linalg.inv(np.asarray(body_from_camera, dtype=np.float64))  # camera_from_body
    K = np.array([[camera.fx, 0, camera.cx], [0, camera.fy, camera.cy], [0, 0, 1.0]])
    P = K @ T[:3]  # (3, 4): voxel -> (u z, v z, z)
    ax = volume.axes()
    # The map is affine, so each of u z, v z, z is a sum of three per-axis terms (2 ops a voxel each).
    if voxels is None:
        def affine(row):
            return (torch.from_numpy((P[row, 0] * ax[0] + P[row, 3]).astype(np.float32))[:, None, None]
                    + torch.from_numpy((P[row, 1] * ax[1]).astype(np.float32))[None, :, None]
                    + torch.from_numpy((P[row, 2] * ax[2]).astype(np.float32))[None, None, :])
        tsdf, weight, behind = volume.tsdf, volume.weight, volume.behind
    else:
        X, Y, Z = volume.shape
        vi, vj, vk = voxels // (Y * Z), (voxels // Z) % Y, voxels % Z

        def affine(row):
            return (torch.from_numpy((P[row, 0] * ax[0] + P[row, 3]).astype(np.float32))[vi]
                    + torch.from_numpy((P[row, 1] * ax[1]).astype(np.float32))[vj]
                    + torch.from_numpy((P[row, 2] * ax[2]).astype(np.float32))[vk])
        tsdf = volume.tsdf.view(-1)[voxels]
        weight = volume.weight.view(-1)[voxels]
        behind = volume.behind.view(-1)[voxels]
    z = affine(2)
    inv_z = torch.reciprocal(z.clamp_min(1e-3))
    # Pixel lookup in tables padded by one "no reading" pixel all round: voxels outside the image
    # (or behind the camera) land on the border and are left alone.
    u = (affine(0) * inv_z).add_(1.5).clamp_(0, W + 1).to(torch.int32)
    v = (affine(1) * inv_z).add_(1.5).clamp_(0, H + 1).to(torch.int32)
    corners = np.array(np.meshgrid(*[[a[0], a[-1]] for a in ax], indexing="ij")).reshape(3, -1)
    if (P[2, :3] @ corners + P[2, 3]).min() <= 1e-3:  # part of the box behind the camera
        u.masked_fill_(z <= 1e-3, 0)
    pix = v.mul_(W + 2).add_(u).long()
    # Signed depth (+ the subject's readings, - others, 0 none) and ray length per pixel.
    rn = ray_norm if ray_norm is not None else _rays_norm(camera)
    pad = torch.nn.functional.pad
    val = torch.take(pad(torch.where(subject, depth_m, -depth_m), (1, 1, 1, 1)), pix)
    rn_v = torch.take(pad(rn, (1, 1, 1, 1)), pix)
    trunc = volume.truncation_m
    subj = val > 0
    other = val < 0
    sdf_t = val.abs_().sub_(z).mul_(rn_v.mul_(1.0 / trunc))  # signed distance along the ray / truncation
    band = subj & (sdf_t >= -1.0)
    upd = band | (other & (sdf_t > 1.0))
    obs = torch.where(band, sdf_t.clamp(max=1.0), 1.0)
    updf = upd.float()
    w_new = weight + updf
    # Running average: tsdf += (obs - tsdf) / w_new where updated.
    tsdf.add_(obs.sub_(tsdf).mul_(updf).div_(w_new.clamp_min(1.0)))
    torch.clamp(w_new, max=max_weight, out=weight)
    # Occlusion votes for the voxels no band reaches: +1 behind the subject, -1 at or in front of
    # another surface (the floor behind the feet is occluded in a few views only).
    vote = torch.where(other & (sdf_t > -1.0), -1, (subj & ~band).to(torch.int16))
    behind += vote.to(torch.int16)
    if voxels is not None:
        volume.tsdf.view(-1)[voxels] = tsdf
        volume.weight.view(-1)[voxels] = weight
        volume.behind.view(-1)[voxels] = behind


def _sample(volume: TSDFVolume, grid_vol: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Trilinear TSDF values at body-frame points (N, 3); +1 outside the volume."""
    n = torch.tensor(volume.shape, dtype=torch.float32)
    idx = (points - torch.from_numpy(volume.origin.astype(np.float32))) / volume.voxel_m
    g = 2.0 * idx / (n - 1) - 1.0  # align_corners=True coordinates, x y z
    # grid_sample's grid is (x -> last dim, y -> middle, z -> first) of the (D, H, W) input = (X, Y, Z).
    out = torch.nn.functional.grid_sample(grid_vol, g.flip(-1).reshape(1, 1, 1, -1, 3), mode="bilinear",
                                          padding_mode="border", align_corners=True)
    vals = out.reshape(-1)
    outside = ((idx < 0) | (idx > n - 1)).any(-1)
    return torch.where(outside, torch.ones_like(vals), vals)


class RaycastMaps(NamedTuple):
    vertices: torch.Tensor  # (h, w, 3) body-frame surface points, NaN where the ray missed
    normals: torch.Tensor  # (h, w, 3) body-frame unit normals (outward), NaN where missed
    camera: Camera  # the (downsampled) camera the maps are in


def raycast_tsdf(volume: TSDFVolume, camera: Camera, body_from_camera: np.ndarray, max_steps: int = 200,
                 normal_step_m: float | None = None, pixel_mask: torch.Tensor | None = None,
                 start_z: torch.Tensor | None = None) -> RaycastMaps:
    """Vertex and normal maps of the volume's first + to - zero crossing seen from a camera.

    Rays march from where they enter the box, by 0.8 of the truncation times the TSDF value (never
    less than a voxel): in free space (+1) that skips most of the band, near the surface it slows.
    Normals are central differences of the TSDF ``normal_step_m`` either side (default: half the
    truncation): a one-voxel stencil sees the single-frame noise and the pixel footprints' steps.

    ``pixel_mask`` (h, w) limits the rays cast (the tracker casts only around the last frame's
    subject) and ``start_z`` (h, w, 0 = none) starts rays at that depth instead of the box: both
    are the previous frame's, which is where the model's surface was just fused.

    Example:
        >>> cam = Camera.from_focal(20.0, (16, 16))
        >>> vol = TSDFVolume.empty([-0.2, -0.2, 0.8], (21, 21, 21), 0.02, 0.06)
        >>> integrate_tsdf(vol, torch.full((16, 16), 1.0), torch.ones(16, 16, dtype=torch.bool), cam, np.eye(4))
        >>> m = raycast_tsdf(vol, cam, np.eye(4))
        >>> round(float(m.vertices[8, 8, 2]), 3), [round(float(x), 2) for x in m.normals[8, 8]]
        (1.0, [0.0, 0.0, -1.0])
    """
    W, H = camera.size
    T = torch.from_numpy(np.asarray(body_from_camera, dtype=np.float32))
    u = (torch.arange(W, dtype=torch.float32) - camera.cx) / camera.fx
    v = (torch.arange(H, dtype=torch.float32) - camera.cy) / camera.fy
    dirs_c = torch.stack([u[None, :].expand(H, W), v[:, None].expand(H, W), torch.ones(H, W)], -1).reshape(-1, 3)
    dirs = dirs_c @ T[:3, :3].T
    dirs = dirs / dirs.norm(dim=-1, keepdim=True)
    o = T[:3, 3]
    lo = torch.from_numpy(volume.origin.astype(np.float32))
    hi = lo + volume.voxel_m * (torch.tensor(volume.shape, dtype=torch.float32) - 1)
    with torch.no_grad():
        inv = 1.0 / torch.where(dirs.abs() < 1e-9, torch.full_like(dirs, 1e-9), dirs)
        t0 = (lo - o) * inv
        t1 = (hi - o) * inv
        t_near = torch.minimum(t0, t1).amax(-1).clamp_min(0.0)
        t_far = torch.maximum(t0, t1).amin(-1)
        if start_z is not None:
            # z along a pixel's ray -> distance along the unit ray: z * |(x, y, 1)|.  A hinted ray
            # looks for the surface within 12 truncations (~0.5 m) of its start, not through the box.
            t_start = start_z.reshape(-1) * dirs_c.norm(dim=-1)
            hinted = start_z.reshape(-1) > 0
            t_near = torch.where(hinted, torch.maximum(t_near, t_start), t_near)
            t_far = torch.where(hinted, torch.minimum(t_far, t_near + 12 * volume.truncation_m), t_far)
        grid_vol = volume.tsdf[None, None]
        go_ray = t_near < t_far
        if pixel_mask is not None:
            go_ray &= pixel_mask.reshape(-1)
        active = torch.nonzero(go_ray).squeeze(-1)
        t = t_near[active].clone()
        f_prev = torch.ones_like(t)
        t_prev = t.clone()
        hit_t = torch.full((H * W,), float("nan"))
        trunc, vox = volume.truncation_m, volume.voxel_m
        for _ in range(max_steps):
            if len(active) == 0:
                break
            p = o + t[:, None] * dirs[active]
            f = _sample(volume, grid_vol, p)
            cross = (f_prev > 0) & (f < 0)
            if cross.any():
                tc = t_prev[cross] + (t[cross] - t_prev[cross]) * f_prev[cross] / (f_prev[cross] - f[cross])
                hit_t[active[cross]] = tc
            # A ray leaving the box or crossing stops; a ray entering from behind (- to +) goes on.
            go = ~cross & (t < t_far[active])
            step = (0.8 * trunc * f.abs()).clamp_min(vox)
            active, t_prev, f_prev, t = active[go], t[go], f[go], (t + step)[go]
        hit = ~torch.isnan(hit_t)
        verts = torch.full((H * W, 3), float("nan"))
        normals = torch.full((H * W, 3), float("nan"))
        if hit.any():
            p = o + hit_t[hit][:, None] * dirs[hit]
            g = torch.zeros_like(p)
            e = 0.5 * trunc if normal_step_m is None else normal_step_m
            for a in range(3):
                dp = torch.zeros(3)
                dp[a] = e
                g[:, a] = _sample(volume, grid_vol, p + dp) - _sample(volume, grid_vol, p - dp)
            nn_ = g / g.norm(dim=-1, keepdim=True).clamp_min(1e-9)
            good = g.norm(dim=-1) > 1e-6
            idx = torch.nonzero(hit).squeeze(-1)
            verts[idx[good]] = p[good]
            normals[idx[good]] = nn_[good]
    return RaycastMaps(verts.reshape(H, W, 3), normals.reshape(H, W, 3), camera)


