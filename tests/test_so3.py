"""hcap.so3: the rotation conversions against scipy's (an independent implementation), round trips
near the singular angles 0 and π, the 2π ambiguity, and the derivatives against finite differences
and autograd."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from hcap.so3 import (axis_angle_to_matrix, axis_angle_to_quaternion, euler_to_matrix, matrix_to_axis_angle,
                      matrix_to_euler, nearest_equivalent_axis_angle, quaternion_to_axis_angle, quaternion_to_matrix,
                      rodrigues, rodrigues_fast, rotation_derivatives, rotation_to_axis_angle, so3_left_jacobian,
                      unwrap_axis_angle, wrap_axis_angle)


def _axis_angles(n: int = 200, seed: int = 0) -> np.ndarray:
    """Random rotations, then the hard cases: 0, tiny angles, and angles just below and at π."""
    rng = np.random.default_rng(seed)
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([rng.uniform(0, math.pi, n - 6), [0.0, 1e-9, 1e-5, 1e-3, math.pi - 1e-6, math.pi]])
    return axes * angles[:, None]


def test_axis_angle_and_matrix_agree_with_scipy_and_invert_each_other():
    aa = _axis_angles()
    R = axis_angle_to_matrix(torch.from_numpy(aa))
    assert np.allclose(R.numpy(), Rotation.from_rotvec(aa).as_matrix(), atol=1e-12)
    back = matrix_to_axis_angle(R).numpy()
    assert np.allclose(Rotation.from_rotvec(back).as_matrix(), R.numpy(), atol=1e-9)   # the same rotation
    assert (np.linalg.norm(back, axis=1) <= math.pi + 1e-9).all()
    assert np.allclose(back[:-2], aa[:-2], atol=1e-7)     # below π the vector itself (at π, v and -v are one)
    with pytest.raises(ValueError, match="shape"):
        axis_angle_to_matrix(torch.zeros(2, 4))
    with pytest.raises(ValueError, match="shape"):
        matrix_to_axis_angle(torch.zeros(2, 3, 4))


def test_single_vector_rodrigues_and_its_log_map_agree_with_the_batched_ones():
    for v in _axis_angles(40, seed=1):
        t = torch.tensor(v)
        R = rodrigues(t)
        assert torch.allclose(R, axis_angle_to_matrix(t[None])[0], atol=1e-12)
        assert torch.allclose(rodrigues_fast(t.float()), R.float(), atol=1e-6)
        back = rotation_to_axis_angle(R)
        assert np.allclose(Rotation.from_rotvec(back).as_matrix(), R.numpy(), atol=1e-9)
    x = torch.zeros(3, dtype=torch.float64, requires_grad=True)     # smooth at zero: finite gradients
    rodrigues(x).sum().backward()
    assert torch.isfinite(x.grad).all()


def test_rotation_derivatives_match_finite_differences():
    aa = torch.tensor([[0.3, -0.7, 1.1], [1e-6, 0.0, 0.0], [2.9, 0.5, -0.4]], dtype=torch.float64)
    d = rotation_derivatives(aa)
    h = 1e-6
    for a in range(3):
        e = torch.zeros(3, dtype=torch.float64)
        e[a] = h
        fd = (axis_angle_to_matrix(aa + e) - axis_angle_to_matrix(aa - e)) / (2 * h)
        assert torch.allclose(d[..., a], fd, atol=1e-6)


def test_left_jacobian_gives_the_autograd_rotation_derivatives():
    aa = torch.tensor([[0.3, -0.7, 1.1], [1e-6, 0.0, 0.0], [2.9, 0.5, -0.4], [0.0, 0.0, 0.0]])
    d = rotation_derivatives(aa)                                     # (J, 3, 3, 3) by forward-mode autograd
    Jl = so3_left_jacobian(aa)
    R = axis_angle_to_matrix(aa)
    for a in range(3):
        w = Jl[:, :, a]
        skew = torch.zeros(len(aa), 3, 3)
        skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
        skew = skew - skew.transpose(1, 2)
        assert torch.allclose(skew @ R, d[..., a], atol=1e-6)


def test_the_two_pi_ambiguity():
    v = np.array([0.0, 0.0, 1.5 * math.pi])
    w = wrap_axis_angle(v)
    assert np.linalg.norm(w) <= math.pi and np.allclose(Rotation.from_rotvec(w).as_matrix(),
                                                         Rotation.from_rotvec(v).as_matrix(), atol=1e-12)
    near = nearest_equivalent_axis_angle(np.array([0.0, -3.0, 0.0]), np.array([0.0, 3.1, 0.0]))
    assert np.allclose(near, [0.0, 2 * math.pi - 3.0, 0.0])
    # a turn past π folded into [-π, π] comes out continuous again, frame by frame
    spin = np.linspace(0, 1.9 * math.pi, 30)[:, None, None] * np.array([0.0, 1.0, 0.0])
    folded = np.stack([[wrap_axis_angle(s[0])] for s in spin])
    assert np.abs(np.diff(folded, axis=0)).max() > 5.0                # (folded, it jumps by ~2π)
    assert np.abs(np.diff(unwrap_axis_angle(folded), axis=0)).max() < 0.4


def test_euler_and_quaternion_conversions_follow_the_conventions():
    aa = _axis_angles(50, seed=2)[:-1]          # (π itself: its quaternion's sign is arbitrary)
    R = Rotation.from_rotvec(aa).as_matrix()
    # BVH channels "Zrotation Yrotation Xrotation": intrinsic Z, then Y, then X, in degrees
    eul = matrix_to_euler(R, "ZYX")
    z, y, x = np.radians(eul.T)
    Rz = Rotation.from_rotvec(np.outer(z, [0, 0, 1])).as_matrix()
    Ry = Rotation.from_rotvec(np.outer(y, [0, 1, 0])).as_matrix()
    Rx = Rotation.from_rotvec(np.outer(x, [1, 0, 0])).as_matrix()
    assert np.allclose(Rz @ Ry @ Rx, R, atol=1e-9)
    assert np.allclose(euler_to_matrix(eul, "ZYX"), R, atol=1e-9)
    q = axis_angle_to_quaternion(aa)                                  # (x, y, z, w), w >= 0
    half = np.linalg.norm(aa, axis=1) / 2
    assert np.allclose(q[:, 3], np.cos(half), atol=1e-12) and (q[:, 3] >= 0).all()
    assert np.allclose(quaternion_to_matrix(q), R, atol=1e-12)
    assert np.allclose(quaternion_to_axis_angle(-q), aa, atol=1e-9)  # q and -q: one rotation
