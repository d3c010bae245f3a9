"""SO(3): every rotation conversion of hcap in one place (plain functions, shapes documented).

Axis-angle vectors (rotation vectors, radians) are the pose parameters throughout; matrices act on
column vectors; quaternions are scalar-last ``(x, y, z, w)`` as glTF and scipy store them.

* axis-angle <-> matrix, batched torch and differentiable: :func:`axis_angle_to_matrix`,
  :func:`matrix_to_axis_angle`; one vector (3,) for the face fit's per-frame solver:
  :func:`rodrigues` (autograd-safe), :func:`rodrigues_fast` (no autograd, fewer ops) and
  :func:`rotation_to_axis_angle` (plain Python log map);
* derivatives: :func:`so3_left_jacobian` (closed form) and :func:`rotation_derivatives` (its
  forward-mode autograd reference);
* the 2π ambiguity of axis-angles: :func:`wrap_axis_angle`, :func:`nearest_equivalent_axis_angle`,
  :func:`unwrap_axis_angle` (numpy);
* Euler angles (BVH channels) and quaternions (glTF, smoothing over time) by scipy's ``Rotation``:
  :func:`euler_to_matrix`, :func:`matrix_to_euler`, :func:`axis_angle_to_quaternion`,
  :func:`quaternion_to_axis_angle`, :func:`quaternion_to_matrix`.

kornia has these conversions too; hcap keeps its own (see docs/decisions/so3-conversions.md): its
outputs are tested bit for bit against their earlier versions, and kornia's round differently.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.autograd.forward_ad as fwAD
from scipy.spatial.transform import Rotation
from torch import Tensor

# so(3) generators: skew(v) = einsum("ijk,k->ij", GENERATORS, v).
GENERATORS = torch.zeros(3, 3, 3)
GENERATORS[2, 1, 0], GENERATORS[1, 2, 0], GENERATORS[0, 2, 1] = 1, -1, 1
GENERATORS[2, 0, 1], GENERATORS[1, 0, 2], GENERATORS[0, 1, 2] = -1, 1, -1
_GEN9 = GENERATORS.reshape(9, 3)
_EYE3 = torch.eye(3)


# -- axis-angle <-> matrix ----------------------------------------------------------------------------
def axis_angle_to_matrix(axis_angle: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula: axis-angle vectors (..., 3) -> rotation matrices (..., 3, 3).

    Smooth at zero (a Taylor expansion below 1e-4 rad), so autograd Jacobians are finite at the
    rest pose, where every tracker starts.

    Example:
        >>> import math
        >>> R = axis_angle_to_matrix(torch.tensor([[0.0, 0.0, math.pi / 2]]))
        >>> (R[0] @ torch.tensor([1.0, 0.0, 0.0])).round(decimals=6).tolist()
        [0.0, 1.0, 0.0]
    """
    if axis_angle.shape[-1] != 3:
        raise ValueError(f"axis_angle must have shape (..., 3), got {tuple(axis_angle.shape)}")
    theta2 = (axis_angle * axis_angle).sum(-1, keepdim=True)[..., None]  # (..., 1, 1)
    small = theta2 < 1e-8
    # Safe theta: the large-angle branch must not see 0 (its gradient would be NaN even when unused).
    theta2_safe = torch.where(small, torch.ones_like(theta2), theta2)
    theta = theta2_safe.sqrt()
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)  # sin(t)/t
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / theta2_safe)  # (1-cos t)/t^2
    x, y, z = axis_angle.unbind(-1)
    zero = torch.zeros_like(x)
    K = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(axis_angle.shape[:-1] + (3, 3))
    eye = torch.eye(3, dtype=axis_angle.dtype, device=axis_angle.device).expand_as(K)
    return eye + a * K + b * (K @ K)


def matrix_to_axis_angle(R: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) -> axis-angle vectors (..., 3) with angle in [0, pi].

    Uses the quaternion route, stable near 0 and pi.

    Example:
        >>> v = torch.tensor([[0.3, -0.2, 0.5]])
        >>> torch.allclose(matrix_to_axis_angle(axis_angle_to_matrix(v)), v, atol=1e-6)
        True
    """
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"R must have shape (..., 3, 3), got {tuple(R.shape)}")
    m = R
    tr = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    # Four candidate quaternions; pick the best-conditioned per matrix (Shepperd's method).
    qw = torch.stack([1 + tr, 1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
                      1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2], 1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2]], -1)
    k = qw.argmax(-1)
    c0 = torch.stack([1 + tr, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1)
    c1 = torch.stack([m[..., 2, 1] - m[..., 1, 2], 1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
                      m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0]], -1)
    c2 = torch.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0],
                      1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2], m[..., 1, 2] + m[..., 2, 1]], -1)
    c3 = torch.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1],
                      1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2]], -1)
    cand = torch.stack([c0, c1, c2, c3], -2)  # (..., 4, 4)
    q = torch.gather(cand, -2, k[..., None, None].expand(k.shape + (1, 4))).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True)
    q = torch.where(q[..., :1] < 0, -q, q)  # w >= 0 -> angle in [0, pi]
    w, xyz = q[..., 0], q[..., 1:]
    s = xyz.norm(dim=-1)
    angle = 2 * torch.atan2(s, w)
    scale = torch.where(s > 1e-8, angle / s.clamp_min(1e-12), 2.0 / w.clamp_min(1e-12))
    return xyz * scale[..., None]


def rodrigues(v: Tensor) -> Tensor:
    """Rotation matrix (3, 3) of an axis-angle vector (3,); smooth at 0 (safe under autograd)."""
    t2 = v @ v
    small = t2 < 1e-8
    t2s = torch.where(small, torch.ones_like(t2), t2)
    t = t2s.sqrt()
    a = torch.where(small, 1 - t2 / 6, torch.sin(t) / t)
    b = torch.where(small, 0.5 - t2 / 24, (1 - torch.cos(t)) / t2s)
    z = torch.zeros_like(v[0])
    K = torch.stack([torch.stack([z, -v[2], v[1]]), torch.stack([v[2], z, -v[0]]), torch.stack([-v[1], v[0], z])])
    return torch.eye(3, dtype=v.dtype) + a * K + b * (K @ K)


def rodrigues_fast(v: Tensor) -> Tensor:
    """:func:`rodrigues` in fewer tensor ops (the coefficients as Python floats): not for autograd."""
    K = torch.mv(_GEN9, v).view(3, 3)
    t2 = float(v @ v)
    if t2 < 1e-8:
        a, b = 1 - t2 / 6, 0.5 - t2 / 24
    else:
        t = math.sqrt(t2)
        a, b = math.sin(t) / t, (1 - math.cos(t)) / t2
    return torch.addmm(torch.add(_EYE3, K, alpha=a), K, K, alpha=b)      # I + a·K + b·K²


def rotation_to_axis_angle(R) -> np.ndarray:
    """Axis-angle (3,) of a rotation matrix (3, 3): the log map via the unit quaternion (robust near 0 and π).

    Plain Python on the nine numbers: this runs once per tracked frame and numpy's per-call
    overhead would cost more than the arithmetic.

    Example:
        >>> v = torch.tensor([0.3, -0.2, 0.1])
        >>> bool(np.allclose(rotation_to_axis_angle(rodrigues(v)), v.numpy(), atol=1e-6))
        True
    """
    m = R.tolist() if isinstance(R, Tensor) else np.asarray(R, dtype=np.float64).tolist()   # exact float32 -> float
    tr = m[0][0] + m[1][1] + m[2][2]
    # Shepperd: build the quaternion (w, x, y, z) from the largest of w², x², y², z² for accuracy.
    diag = [tr, m[0][0], m[1][1], m[2][2]]
    k = diag.index(max(diag))
    if k == 0:
        w = math.sqrt(max(1.0 + tr, 0.0)) / 2
        q = [w, (m[2][1] - m[1][2]) / (4 * w), (m[0][2] - m[2][0]) / (4 * w), (m[1][0] - m[0][1]) / (4 * w)]
    else:
        i, j, l = k - 1, k % 3, (k + 1) % 3
        x = math.sqrt(max(1.0 + m[i][i] - m[j][j] - m[l][l], 0.0)) / 2
        q = [0.0] * 4
        q[1 + i] = x
        q[0] = (m[l][j] - m[j][l]) / (4 * x)
        q[1 + j] = (m[j][i] + m[i][j]) / (4 * x)
        q[1 + l] = (m[l][i] + m[i][l]) / (4 * x)
    if q[0] < 0:
        q = [-c for c in q]
    s = math.sqrt(q[1] ** 2 + q[2] ** 2 + q[3] ** 2)
    scale = 2 * math.atan2(s, q[0]) / s if s > 1e-12 else 2.0
    return np.array([q[1] * scale, q[2] * scale, q[3] * scale])


# -- derivatives ---------------------------------------------------------------------------------------
def rotation_derivatives(axis_angles: torch.Tensor) -> torch.Tensor:
    """dR/dθ (J, 3, 3, 3) of :func:`axis_angle_to_matrix` at axis-angles (J, 3), by
    forward-mode autograd: one pass with the three unit tangents batched (``[j, r, c, a]`` = ∂R_j[r, c]/∂θ_ja).

    Example:
        >>> d = rotation_derivatives(torch.zeros(1, 3))          # at rest: the generators of so(3)
        >>> d[0, :, :, 2].tolist()
        [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
    """
    J = axis_angles.shape[0]
    x = axis_angles.detach()[None].expand(3, J, 3).contiguous()
    tangent = torch.eye(3, dtype=x.dtype)[:, None, :].expand(3, J, 3).contiguous()
    with fwAD.dual_level():
        out = axis_angle_to_matrix(fwAD.make_dual(x, tangent))
        d = fwAD.unpack_dual(out).tangent
    return d.permute(1, 2, 3, 0)


def so3_left_jacobian(axis_angles: torch.Tensor) -> torch.Tensor:
    """The left Jacobian J_l (..., 3, 3) of SO(3) at axis-angles (..., 3): turning the axis-angle by
    ``dθ`` turns its rotation by the global angular velocity ``J_l dθ``, i.e.
    ``∂R/∂θ_a = [J_l e_a]× R`` — :func:`rotation_derivatives` in closed form, a handful of batched ops.

    ``J_l = I + (1 − cos t)/t² K + (t − sin t)/t³ K²`` with ``K = [θ]×`` and ``t = |θ|``
    (a Taylor expansion below 1e-4 rad).

    Example:
        >>> so3_left_jacobian(torch.zeros(1, 3))[0].tolist()
        [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    """
    t2 = (axis_angles * axis_angles).sum(-1, keepdim=True)[..., None]
    small = t2 < 1e-8
    t2s = torch.where(small, torch.ones_like(t2), t2)
    t = t2s.sqrt()
    b = torch.where(small, 0.5 - t2 / 24.0, (1.0 - torch.cos(t)) / t2s)
    c = torch.where(small, 1.0 / 6.0 - t2 / 120.0, (t - torch.sin(t)) / (t2s * t))
    x, y, z = axis_angles.unbind(-1)
    zero = torch.zeros_like(x)
    K = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(axis_angles.shape[:-1] + (3, 3))
    return torch.eye(3, dtype=axis_angles.dtype).expand_as(K) + b * K + c * (K @ K)


# -- the 2π ambiguity of axis-angles -----------------------------------------------------------------
def wrap_axis_angle(aa: np.ndarray) -> np.ndarray:
    """The same rotation (3,) with angle at most π: a spinning root's axis-angle grows past 2π, where
    its limits hold it and the parametrisation degenerates.

    Example:
        >>> wrap_axis_angle(np.array([0.0, 1.5 * np.pi, 0.0]))[1].round(4)
        np.float64(-1.5708)
    """
    t = float(np.linalg.norm(aa))
    if t <= math.pi:
        return np.asarray(aa, float).copy()
    k = math.floor((t + math.pi) / (2 * math.pi))
    return np.asarray(aa, float) * (1.0 - 2 * math.pi * k / t)


def nearest_equivalent_axis_angle(aa: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Of the axis-angles ``aa + 2πk·axis`` (k integer, all one rotation), the one closest to ``ref``
    (3,): keeps the previous poses continuous across a wrap (velocity prediction, E_smooth).

    Example:
        >>> nearest_equivalent_axis_angle(np.array([0.0, -3.0, 0.0]), np.array([0.0, 3.1, 0.0])).round(4).tolist()
        [0.0, 3.2832, 0.0]
    """
    aa = np.asarray(aa, float)
    t = float(np.linalg.norm(aa))
    if t < 1e-9:
        return aa.copy()
    axis = aa / t
    cands = [aa + 2 * math.pi * k * axis for k in range(-2, 3)]
    return min(cands, key=lambda c: float(np.linalg.norm(c - ref)))


def unwrap_axis_angle(aa: np.ndarray) -> np.ndarray:
    """Make axis-angle tracks (F, J, 3) continuous in time.

    ``v`` and ``v − 2π·v/|v|`` are the same rotation; per frame the one nearer the previous frame is kept.
    """
    out = aa.copy()
    for f in range(1, len(out)):
        v = out[f]
        n = np.linalg.norm(v, axis=-1, keepdims=True)
        alt = v - 2 * np.pi * v / np.maximum(n, 1e-12)
        prev = out[f - 1]
        use = (np.linalg.norm(alt - prev, axis=-1) < np.linalg.norm(v - prev, axis=-1)) & (n[..., 0] > 1e-6)
        out[f] = np.where(use[..., None], alt, v)
    return out


# -- Euler angles and quaternions (scipy) ------------------------------------------------------------
def euler_to_matrix(angles_deg: np.ndarray, seq: str) -> np.ndarray:
    """Rotation matrices (N, 3, 3) of Euler angles (N, len(seq)) in degrees, ``seq`` as scipy reads it
    (upper case: intrinsic, e.g. "ZYX" for BVH channels listed Z, Y, X).

    Example:
        >>> euler_to_matrix(np.array([[90.0, 0.0, 0.0]]), "ZYX").round(6).tolist()[0][0]
        [0.0, -1.0, 0.0]
    """
    return Rotation.from_euler(seq, angles_deg, degrees=True).as_matrix()


def matrix_to_euler(R: np.ndarray, order: str = "ZYX") -> np.ndarray:
    """Euler angles in degrees (..., 3), in the channel order ``order`` (e.g. "ZYX", intrinsic), of
    rotations (..., 3, 3).

    Example:
        >>> matrix_to_euler(euler_to_matrix(np.array([[30.0, -20.0, 10.0]]), "ZYX")).round(6).tolist()
        [[30.0, -20.0, 10.0]]
    """
    shape = R.shape[:-2]
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_euler(order.upper(), degrees=True).reshape(shape + (3,))


def axis_angle_to_quaternion(aa: np.ndarray) -> np.ndarray:
    """Unit quaternions (N, 4), ``(x, y, z, w)`` with w >= 0, of axis-angles (N, 3).

    Example:
        >>> axis_angle_to_quaternion(np.array([[0.0, 0.0, np.pi]])).round(6).tolist()
        [[0.0, 0.0, 1.0, 0.0]]
    """
    return Rotation.from_rotvec(aa).as_quat()


def quaternion_to_axis_angle(quat: np.ndarray) -> np.ndarray:
    """Axis-angles (N, 3), angle in [0, π], of quaternions (N, 4) ``(x, y, z, w)`` (normalised first)."""
    return Rotation.from_quat(quat).as_rotvec()


def quaternion_to_matrix(quat: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of quaternions (..., 4) ``(x, y, z, w)`` (normalised first).

    Example:
        >>> quaternion_to_matrix(np.array([0.0, 0.0, 0.0, 1.0])).tolist()
        [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    """
    return Rotation.from_quat(quat).as_matrix()
