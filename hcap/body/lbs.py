"""Pure functions of the skinned body: forward kinematics, linear blend skinning (rotations: :mod:`hcap.so3`).

Kept apart from :class:`hcap.body.model.SkinnedBody` as smplx keeps ``lbs`` apart from its models,
so energies, the renderer and the retargeting can call them on any skeleton.

Conventions
-----------
* A skeleton is a parent array ``parents`` (J,) with ``-1`` for the root, listed so that every parent
  comes before its children (``parents[j] < j``).
* Rest frames are aligned with the model axes (no rest rotations, as in SMPL): joint ``j`` sits at
  ``rest_joints[j]`` and its local rotation ``R_j`` turns its subtree about that point, expressed in the
  model axes once the parent's rotation is undone.  So the global transform of joint ``j`` is
  ``G_j = G_parent(j) · T(rest_joints[j] − rest_joints[parent(j)]) · R_j``, and of the root
  ``G_0 = T(rest_joints[0] + t) · R_0`` for the root translation ``t``.
* The pose vector ``q`` (B, 3 + 3J) is the root translation ``t`` (metres) then one axis-angle vector per
  joint (radians), joint 0 being the root's rotation.  ``q = 0`` is the rest pose.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from hcap.so3 import axis_angle_to_matrix, matrix_to_axis_angle


def _check(name: str, x: torch.Tensor, shape: tuple) -> None:
    """Raise ValueError unless ``x`` has ``shape`` (``None`` matches any size)."""
    if x.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, x.shape)):
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name} must have shape {want}, got {tuple(x.shape)}")


def forward_kinematics(rotations: torch.Tensor, rest_joints: torch.Tensor, parents: torch.Tensor,
                       root_translation: torch.Tensor | None = None) -> torch.Tensor:
    """Global joint transforms of a posed skeleton.

    Args:
        rotations: (B, J, 3, 3) local rotations (model axes, see the module doc).
        rest_joints: (J, 3) rest joint positions.
        parents: (J,) parent index of each joint, ``-1`` for the root, parents before children.
        root_translation: (B, 3) offset of the root from its rest position; zero if omitted.

    Returns:
        (B, J, 4, 4) transforms ``G_j`` mapping joint ``j``'s rest-aligned local frame (origin at the
        joint) to the model frame; ``G[:, j, :3, 3]`` is the posed position of joint ``j``.

    Example:
        >>> rest = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
        >>> R = axis_angle_to_matrix(torch.tensor([[[0.0, 0.0, 1.5707963], [0.0, 0.0, 0.0]]]))
        >>> G = forward_kinematics(R, rest, torch.tensor([-1, 0]))
        >>> G[0, 1, :3, 3].round(decimals=5).abs().tolist()
        [0.0, 1.0, 0.0]
    """
    _check("rotations", rotations, (None, None, 3, 3))
    B, J = rotations.shape[:2]
    _check("rest_joints", rest_joints, (J, 3))
    _check("parents", parents, (J,))
    par = [int(p) for p in parents.tolist()]
    if par[0] != -1 or any(not (-1 <= p < j) or (p == -1 and j > 0) for j, p in enumerate(par)):
        raise ValueError("parents must have -1 at the root (index 0) only and each parent before its child")
    rest_joints = rest_joints.to(rotations.dtype)
    offsets = rest_joints.clone()
    offsets[1:] = rest_joints[1:] - rest_joints[par[1:]]
    root_t = offsets[0].expand(B, 3)
    if root_translation is not None:
        _check("root_translation", root_translation, (B, 3))
        root_t = root_t + root_translation
    # Chain rotation and position separately: cheaper than 4x4 products and keeps autograd graphs small.
    glob_R: list[torch.Tensor] = [rotations[:, 0]]
    glob_t: list[torch.Tensor] = [root_t]
    for j in range(1, J):
        p = par[j]
        glob_R.append(glob_R[p] @ rotations[:, j])
        glob_t.append(glob_t[p] + (glob_R[p] @ offsets[j][:, None]).squeeze(-1))
    Rg = torch.stack(glob_R, 1)
    tg = torch.stack(glob_t, 1)
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=rotations.dtype, device=rotations.device).expand(B, J, 1, 4)
    return torch.cat([torch.cat([Rg, tg[..., None]], -1), bottom], -2)


def skinning_transforms(transforms: torch.Tensor, rest_joints: torch.Tensor) -> torch.Tensor:
    """Transforms (B, J, 4, 4) that carry rest-pose points to posed points: ``G_j · T(−rest_joints[j])``."""
    _check("transforms", transforms, (None, None, 4, 4))
    J = transforms.shape[1]
    _check("rest_joints", rest_joints, (J, 3))
    A = transforms.clone()
    A[..., :3, 3] = transforms[..., :3, 3] - (transforms[..., :3, :3] @ rest_joints.to(transforms.dtype)[..., None]).squeeze(-1)
    return A


def linear_blend_skinning(rest_vertices: torch.Tensor, skin_weights: torch.Tensor, transforms: torch.Tensor,
                          rest_joints: torch.Tensor) -> torch.Tensor:
    """Pose a mesh by linear blend skinning.

    Args:
        rest_vertices: (V, 3) vertices in the rest pose.
        skin_weights: (V, J) non-negative weights, each row summing to 1.
        transforms: (B, J, 4, 4) global joint transforms from :func:`forward_kinematics`.
        rest_joints: (J, 3) rest joint positions.

    Returns:
        (B, V, 3) posed vertices ``v' = Σ_j w_vj · G_j · (v − rest_joints[j])``.

    Example:
        >>> rest = torch.zeros(1, 3); G = torch.eye(4).expand(1, 1, 4, 4).clone(); G[0, 0, :3, 3] = 1.0
        >>> linear_blend_skinning(torch.tensor([[0.0, 1.0, 0.0]]), torch.ones(1, 1), G, rest).tolist()
        [[[1.0, 2.0, 1.0]]]
    """
    _check("rest_vertices", rest_vertices, (None, 3))
    V = rest_vertices.shape[0]
    _check("transforms", transforms, (None, None, 4, 4))
    J = transforms.shape[1]
    _check("skin_weights", skin_weights, (V, J))
    A = skinning_transforms(transforms, rest_joints)  # (B, J, 4, 4)
    dtype = transforms.dtype
    B = A.shape[0]
    # Blend the 3x4 affine parts per vertex with one matrix product (as smplx), then apply: (B, V, 3, 4).
    M = (skin_weights.to(dtype) @ A[..., :3, :].reshape(B, J, 12)).reshape(B, V, 3, 4)
    v = rest_vertices.to(dtype)
    return (M[..., :3] @ v[None, :, :, None]).squeeze(-1) + M[..., 3]


class PoseSplit(NamedTuple):
    """A pose vector split into its parts."""

    root_translation: torch.Tensor  # (B, 3) metres
    axis_angles: torch.Tensor  # (B, J, 3) radians, joint 0 the root rotation


def split_pose(q: torch.Tensor, num_joints: int) -> PoseSplit:
    """Split ``q`` (B, 3 + 3J) into root translation (B, 3) and axis-angles (B, J, 3).

    Example:
        >>> split_pose(torch.zeros(2, 3 + 3 * 4), 4).axis_angles.shape
        torch.Size([2, 4, 3])
    """
    _check("q", q, (None, 3 + 3 * num_joints))
    return PoseSplit(q[:, :3], q[:, 3:].reshape(q.shape[0], num_joints, 3))


def joint_positions(q: torch.Tensor, rest_joints: torch.Tensor, parents: torch.Tensor) -> torch.Tensor:
    """Posed joint positions (B, J, 3) for pose vectors ``q`` (B, 3 + 3J): FK without the mesh."""
    t, aa = split_pose(q, rest_joints.shape[0])
    return forward_kinematics(axis_angle_to_matrix(aa), rest_joints, parents, t)[..., :3, 3]

def pose_in_camera(q: torch.Tensor | np.ndarray, rest_root: np.ndarray, camera_from_model: np.ndarray) -> np.ndarray:
    """Re-express model-frame pose vectors (F, 3 + 3J) so the body comes out in camera space.

    Only the root changes: its rotation becomes ``R_cm · R_root`` and its joint lands at
    ``R_cm · (rest_root + t) + t_cm``.
    """
    q = np.array(q.detach().cpu().numpy() if isinstance(q, torch.Tensor) else q, dtype=np.float64)
    M = np.asarray(camera_from_model, dtype=np.float64)
    R_root = axis_angle_to_matrix(torch.from_numpy(q[:, 3:6])).numpy()
    q[:, 3:6] = matrix_to_axis_angle(torch.from_numpy(M[:3, :3] @ R_root)).numpy()
    p = (rest_root + q[:, :3]) @ M[:3, :3].T + M[:3, 3]
    q[:, :3] = p - rest_root
    return q
