"""The head-pose merge: the face camera's head rotation replaces the body's, and lost frames are filled.

The depth camera sees the whole body but only a blob for a head; the long-focus colour camera sees
the face in detail.  The method therefore takes the head's *rotation* from the face fit and keeps
everything else (including the head's position, which the body's neck chain fixes) from the body:

    R_depth = R_c→d · R_color                           (the face's rotation in depth-camera space)
    G_head  = R_depth · A⁻¹                             (the head joint's global rotation)
    R_head_local = G_parent(head)ᵀ · G_head             (what the pose vector stores)

where ``R_c→d`` is the rotation block of ``Rig.depth_from_color`` and ``A`` maps face-model axes to
the body's rest-aligned head axes.  Face models in hcap use the camera convention (x right, y down,
nose towards -z: :mod:`hcap.face.model`); the body uses Y up, facing +Z (:mod:`hcap.body.model`), and
its rest frames are axis aligned, so ``A = diag(1, -1, -1)`` (:data:`FACE_TO_HEAD`): a face looking
straight at a camera (``R_color = I``) is a head whose forward axis points at that camera.  No head
translation is taken from the face: a translation would stretch the neck.

Lost frames (no face or no body) are never dropped: :func:`fill_rotations` and :func:`fill_vectors`
interpolate across gaps (spherical for rotations, linear for vectors), hold the nearest value at the
ends, and return which frames were filled so every output can flag them.

Example:
    >>> import numpy as np
    >>> from hcap.body.lbs import axis_angle_to_matrix
    >>> rot = axis_angle_to_matrix(torch.tensor([[0.0, 0.3, 0.0]])).numpy()
    >>> G = head_global_from_face(rot, np.eye(4))          # colour camera = depth camera
    >>> bool(np.allclose(G[0], rot[0] @ FACE_TO_HEAD.T))
    True
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial.transform import Rotation, Slerp

from hcap.body.lbs import axis_angle_to_matrix, forward_kinematics, matrix_to_axis_angle, pose_in_camera, split_pose

log = logging.getLogger(__name__)

#: Face-model axes (OpenCV camera convention, nose towards -z) -> the body's rest head axes (Y up, facing +Z).
FACE_TO_HEAD = np.diag([1.0, -1.0, -1.0])


def _as_matrices(rot: np.ndarray, name: str) -> np.ndarray:
    """(F, 3) axis-angle or (F, 3, 3) matrices -> (F, 3, 3) float64."""
    r = np.asarray(rot, dtype=np.float64)
    if r.ndim == 2 and r.shape[1] == 3:
        return axis_angle_to_matrix(torch.from_numpy(r)).numpy()
    if r.ndim == 3 and r.shape[1:] == (3, 3):
        return r
    raise ValueError(f"{name} must be (F, 3) axis-angle or (F, 3, 3) matrices, got {r.shape}")


def head_global_from_face(face_rotation: np.ndarray, depth_from_color: np.ndarray,
                          face_to_head: np.ndarray = FACE_TO_HEAD) -> np.ndarray:
    """The head joint's global rotation (F, 3, 3) in depth-camera space from the face's rotation.

    Args:
        face_rotation: (F, 3) axis-angle or (F, 3, 3): the face fit's R (face model -> colour camera).
        depth_from_color: (4, 4) the rig's transform; only its rotation R_c→d is used.
        face_to_head: (3, 3) face-model axes -> body head axes (see the module doc).

    Returns:
        ``R_c→d · R_color · face_to_headᵀ`` for every frame.
    """
    R = _as_matrices(face_rotation, "face_rotation")
    M = np.asarray(depth_from_color, dtype=np.float64)
    if M.shape != (4, 4):
        raise ValueError(f"depth_from_color must be (4, 4), got {M.shape}")
    A = np.asarray(face_to_head, dtype=np.float64)
    return M[:3, :3] @ R @ A.T


def global_rotations(body, q: np.ndarray) -> np.ndarray:
    """Global joint rotations (F, J, 3, 3) of pose vectors ``q`` (F, 3 + 3J) of ``body``."""
    qt = torch.as_tensor(np.asarray(q, dtype=np.float64))
    t, aa = split_pose(qt, body.num_joints)
    with torch.no_grad():
        G = forward_kinematics(axis_angle_to_matrix(aa), body.rest_joints.double(), body.parents, t)
    return G[..., :3, :3].numpy()


@dataclass
class MergeResult:
    """The body's poses with the face camera's head rotation."""

    q: np.ndarray                 # (F, 3 + 3J) merged pose vectors (same frame as the input poses)
    head_global: np.ndarray       # (F, 3, 3) the head joint's global rotation after the merge
    head_global_body: np.ndarray  # (F, 3, 3) ... before it (the body fit alone)
    merged: np.ndarray            # (F,) bool, frames whose head rotation came from the face


def merge_head_rotation(body, q: np.ndarray, face_rotation: np.ndarray, depth_from_color: np.ndarray,
                        valid: np.ndarray | None = None, head: str = "Head",
                        face_to_head: np.ndarray = FACE_TO_HEAD) -> MergeResult:
    """Replace the head joint's rotation in body poses by the face camera's.

    Args:
        body: a :class:`hcap.body.SkinnedBody` (its skeleton gives the head's parent chain).
        q: (F, 3 + 3J) body poses in depth-camera space (the root carries model -> camera).
        face_rotation: (F, 3) axis-angle or (F, 3, 3), the face fit's R per frame (colour camera).
        depth_from_color: (4, 4) the rig's ``depth_from_color``.
        valid: (F,) bool, frames with a face fit to use; others keep the body's head.
        head: the head joint's name.
        face_to_head: face-model axes -> body head axes.

    Returns:
        :class:`MergeResult`.  Only the head's local rotation changes (and with it the global
        rotations of any joints below the head); no translation is touched.
    """
    q = np.asarray(q, dtype=np.float64)
    F = len(q)
    if q.ndim != 2 or q.shape[1] != body.pose_dim:
        raise ValueError(f"q must be (F, {body.pose_dim}), got {q.shape}")
    G_face = head_global_from_face(face_rotation, depth_from_color, face_to_head)
    if len(G_face) != F:
        raise ValueError(f"{len(G_face)} face rotations for {F} body poses")
    valid = np.ones(F, bool) if valid is None else np.asarray(valid, bool).reshape(F)
    h = body.joint_index(head)
    p = int(body.parents[h])
    G = global_rotations(body, q)
    before = G[:, h].copy()
    local = np.swapaxes(G[:, p], -1, -2) @ G_face if p >= 0 else G_face
    aa = matrix_to_axis_angle(torch.from_numpy(local)).numpy()
    out = q.copy()
    sl = slice(3 + 3 * h, 6 + 3 * h)
    out[valid, sl] = aa[valid]
    after = before.copy()
    after[valid] = G_face[valid]
    return MergeResult(q=out, head_global=after, head_global_body=before, merged=valid)


# -- lost frames ----------------------------------------------------------------------------
def _gaps(valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each frame the index of the previous and next valid frame (-1 where none)."""
    F = len(valid)
    idx = np.arange(F)
    prev = np.where(valid, idx, -1)
    prev = np.maximum.accumulate(prev)
    nxt = np.where(valid, idx, F)
    nxt = np.minimum.accumulate(nxt[::-1])[::-1]
    nxt = np.where(nxt >= F, -1, nxt)
    return prev, nxt


def fill_vectors(values: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation of invalid frames of (F, ...) values; ends hold the nearest valid value.

    Returns the filled values and the (F,) bool mask of filled frames.

    Example:
        >>> v, filled = fill_vectors(np.array([[0.0], [9.0], [2.0], [9.0]]), np.array([1, 0, 1, 0], bool))
        >>> v.ravel().tolist(), filled.tolist()
        ([0.0, 1.0, 2.0, 2.0], [False, True, False, True])
    """
    v = np.array(values, dtype=np.float64, copy=True)
    valid = np.asarray(valid, bool).reshape(len(v))
    if not valid.any():
        raise ValueError("no valid frame to interpolate from")
    prev, nxt = _gaps(valid)
    for f in np.flatnonzero(~valid):
        a, b = prev[f], nxt[f]
        if a < 0:
            v[f] = v[b]
        elif b < 0:
            v[f] = v[a]
        else:
            s = (f - a) / (b - a)
            v[f] = (1 - s) * v[a] + s * v[b]
    return v, ~valid


def fill_rotations(rotations: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Spherical interpolation (slerp) of invalid frames of rotations (F, 3, 3) or axis-angles (F, 3).

    Returns rotations in the input's form and the (F,) mask of filled frames.

    Example:
        >>> aa = np.array([[0.0, 0.0, 0.0], [5.0, 5.0, 5.0], [0.0, 0.0, 1.0]])
        >>> out, filled = fill_rotations(aa, np.array([True, False, True]))
        >>> out[1].round(6).tolist(), filled.tolist()
        ([0.0, 0.0, 0.5], [False, True, False])
    """
    r = np.asarray(rotations, dtype=np.float64)
    as_aa = r.ndim == 2
    R = Rotation.from_rotvec(r) if as_aa else Rotation.from_matrix(r)
    valid = np.asarray(valid, bool).reshape(len(r))
    if not valid.any():
        raise ValueError("no valid frame to interpolate from")
    idx = np.flatnonzero(valid)
    out = R.as_quat()
    if len(idx) == 1:
        out[~valid] = out[idx[0]]
    else:
        slerp = Slerp(idx.astype(float), R[idx])
        t = np.clip(np.arange(len(r), dtype=float), idx[0], idx[-1])
        out[~valid] = slerp(t[~valid]).as_quat()
    Q = Rotation.from_quat(out)
    filled = Q.as_rotvec() if as_aa else Q.as_matrix()
    filled[valid] = r[valid]
    return filled, ~valid


def rotation_error_deg(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """Angle (F,) in degrees of ``Raᵀ Rb`` for rotation matrices (F, 3, 3).

    Example:
        >>> rotation_error_deg(np.eye(3)[None], np.diag([1.0, -1.0, -1.0])[None]).round(3).tolist()
        [180.0]
    """
    Ra = np.asarray(Ra, dtype=np.float64)
    Rb = np.asarray(Rb, dtype=np.float64)
    c = (np.trace(np.swapaxes(Ra, -1, -2) @ Rb, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


# -- the world frame and the face on the head --------------------------------------------------
def world_from_camera(up: np.ndarray, height_hint_m: float | None = None, floor=None) -> np.ndarray:
    """(4, 4) rigid map from depth-camera space to a Y-up world: y along the floor's normal, z
    towards the camera (horizontal), the origin on the floor below the camera (or at the camera when
    there is no floor).  BVH and glTF consumers expect Y up.

    Example:
        >>> M = world_from_camera(np.array([0.0, -1.0, 0.0]))
        >>> (M[:3, :3] @ [0.0, -1.0, 0.0]).round(6).tolist(), (M[:3, :3] @ [0.0, 0.0, 1.0]).round(6).tolist()
        ([0.0, 1.0, 0.0], [0.0, 0.0, -1.0])
    """
    y = np.asarray(up, dtype=np.float64)
    y = y / np.linalg.norm(y)
    fwd = np.array([0.0, 0.0, 1.0])
    z = -(fwd - (fwd @ y) * y)
    if np.linalg.norm(z) < 1e-6:
        z = np.array([0.0, 1.0, 0.0]) - y[1] * y
    z /= np.linalg.norm(z)
    x = np.cross(y, z)
    M = np.eye(4)
    M[:3, :3] = np.stack([x, y, z])
    if floor is not None:
        # The camera centre (origin) is floor.offset above the plane n·x + d = 0.
        M[:3, 3] = [0.0, float(floor.offset), 0.0]
    elif height_hint_m is not None:
        M[:3, 3] = [0.0, float(height_hint_m), 0.0]
    return M


def world_poses(body, q_camera: np.ndarray, world_from_cam: np.ndarray) -> np.ndarray:
    """Poses (F, D) re-expressed from depth-camera space in the world frame (only the root changes)."""
    return pose_in_camera(q_camera, body.rest_joints[0].double().numpy(), world_from_cam)


def face_in_head(body, q: np.ndarray, face_rotation: np.ndarray, face_translation: np.ndarray, valid: np.ndarray,
                 depth_from_color: np.ndarray, head: str = "Head") -> np.ndarray:
    """(4, 4) the face model's placement in the head joint's frame: the face axes turned by
    :data:`FACE_TO_HEAD`, at the median over the ``valid`` frames of where the fitted face (colour
    camera, axis-angle ``face_rotation`` (F, 3) and ``face_translation`` (F, 3)) sits in the head of
    the body poses ``q`` (F, D) (depth-camera space)."""
    with torch.no_grad():
        tq, aa = split_pose(torch.from_numpy(q), body.num_joints)
        Gh = forward_kinematics(axis_angle_to_matrix(aa), body.rest_joints.double(), body.parents,
                                tq)[:, body.joint_index(head)].numpy()
    F = len(q)
    M_color = np.tile(np.eye(4), (F, 1, 1))
    M_color[:, :3, :3] = Rotation.from_rotvec(face_rotation).as_matrix()
    M_color[:, :3, 3] = face_translation
    fih = np.linalg.inv(Gh) @ depth_from_color @ M_color
    out = np.eye(4)
    out[:3, :3] = FACE_TO_HEAD
    out[:3, 3] = np.median(fih[valid, :3, 3], axis=0)
    return out
