"""Where the exported character stands: at the world origin, on the floor, its feet never under it.

The capture's world frame (:func:`hcap.capture.world_from_camera`) is Y up with the floor found in the
depth at ``y = 0``.  Two things are done to the poses before they are written (BVH and glb alike):

* :func:`centre_on_origin`: the world is shifted along the floor so that the root's ground point at
  the take's first frame is the origin (clients frame the origin; a character 3 m away from it opens
  off screen).  Heights and the facing direction are unchanged: the person faces the camera along +Z,
  which is glTF's front.
* :func:`keep_feet_above_floor`: a foot whose lowest vertex would go through the floor is turned about
  its ankle, by the least angle that puts that vertex on the floor (the toes of a crouch pitched down,
  the commonest case); what a turn cannot fix (a heel under the floor) lifts the whole body by the rest.
  The body fit has no floor term, so this is where the floor is enforced; the figures it returns say
  by how much (:class:`FloorContact`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from hcap.body.lbs import matrix_to_axis_angle
from hcap.body.retarget import rotation_aligning
from hcap.merge import global_rotations

FOOT_JOINTS = (("LeftFoot", "LeftToeBase"), ("RightFoot", "RightToeBase"))


def centre_on_origin(world_from_cam: np.ndarray, body, q_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The world frame (4, 4) and poses (F, D) shifted along the floor (x, z) so the root at frame 0 is
    above the origin.

    Example:
        >>> from hcap.body.model import SkinnedBody
        >>> body = SkinnedBody.load("default")
        >>> q = np.zeros((2, body.pose_dim)); q[:, :3] = [1.0, 0.0, -3.0]
        >>> W, q2 = centre_on_origin(np.eye(4), body, q)
        >>> (body.rest_joints[0].numpy() + q2[0, :3]).round(6).tolist()[::2], W[:3, 3].round(6).tolist()
        ([0.0, 0.0], [-1.0, 0.0, 2.98555])
    """
    q = np.array(q_world, dtype=np.float64, copy=True)
    root0 = body.rest_joints[0].double().numpy() + q[0, :3]
    shift = np.array([-root0[0], 0.0, -root0[2]])
    q[:, :3] += shift
    W = np.array(world_from_cam, dtype=np.float64, copy=True)
    W[:3, 3] += shift
    return W, q


@dataclass
class FloorContact:
    """What :func:`keep_feet_above_floor` did, per frame."""

    lowest_before_m: np.ndarray   # (F,) the body's lowest vertex height before
    lowest_after_m: np.ndarray    # (F,) ... after
    foot_turn_deg: np.ndarray     # (F, 2) left, right foot turned up about the ankle
    lift_m: np.ndarray            # (F,) whole-body lift where turning was not enough

    def summary(self) -> dict:
        return {"frames_below_floor_before": int((self.lowest_before_m < -1e-4).sum()),
                "lowest_before_mm": float(self.lowest_before_m.min() * 1000),
                "lowest_after_mm": float(self.lowest_after_m.min() * 1000),
                "frames_feet_turned": int((self.foot_turn_deg > 0).any(1).sum()),
                "max_foot_turn_deg": float(self.foot_turn_deg.max(initial=0.0)),
                "frames_lifted": int((self.lift_m > 1e-4).sum()), "max_lift_mm": float(self.lift_m.max(initial=0.0) * 1000)}


def _posed(body, q: np.ndarray):
    with torch.no_grad():
        out = body(torch.from_numpy(q).to(body.rest_vertices.dtype))
    return out.vertices.double().numpy(), out.joints.double().numpy()


def _rotation(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rodrigues: (..., 3) unit axes and (...) angles -> (..., 3, 3)."""
    x, y, z = axis[..., 0], axis[..., 1], axis[..., 2]
    K = np.zeros(axis.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 0], K[..., 1, 2], K[..., 2, 0], K[..., 2, 1] = -z, y, z, -x, -y, x
    s, c = np.sin(angle)[..., None, None], np.cos(angle)[..., None, None]
    return np.eye(3) + s * K + (1 - c) * (K @ K)


def _leg_ik(G: np.ndarray, P: np.ndarray, hip: int, knee: int, ankle: int, target: np.ndarray) -> float:
    """Two-bone IK in place on one frame's global rotations G (J, 3, 3) and positions P (J, 3): the
    ankle moves to ``target`` (as near as the leg reaches), the knee stays in its plane, the foot keeps
    its global rotation.  Returns how far short of the target the ankle stays (metres)."""
    H, K, A = P[hip], P[knee], P[ankle]
    l1, l2 = np.linalg.norm(K - H), np.linalg.norm(A - K)
    to = target - H
    D = float(np.clip(np.linalg.norm(to), abs(l1 - l2) + 1e-6, l1 + l2 - 1e-6))
    u = to / np.linalg.norm(to)
    bend = (K - H) - ((K - H) @ u) * u
    n = bend / np.linalg.norm(bend) if np.linalg.norm(bend) > 1e-9 else np.cross(u, [1.0, 0.0, 0.0])
    cos_a = (l1 ** 2 + D ** 2 - l2 ** 2) / (2 * l1 * D)
    K2 = H + l1 * (cos_a * u + np.sqrt(max(0.0, 1 - cos_a ** 2)) * n)
    A2 = H + D * u
    Ra = rotation_aligning((K - H)[None], (K2 - H)[None])
    Rb = rotation_aligning((Ra @ (A - K))[None], (A2 - K2)[None])
    G[hip] = Ra @ G[hip]
    G[knee] = Rb @ Ra @ G[knee]
    return float(np.linalg.norm(target - A2))


def keep_feet_above_floor(body, q_world: np.ndarray, floor_y: float = 0.0, max_turn_deg: float = 15.0,
                          step_deg: float = 0.25, tol_m: float = 1e-4) -> tuple[np.ndarray, FloorContact]:
    """Poses (F, D) whose mesh stays on or above ``y = floor_y``, and what was changed.

    Per frame and foot whose vertices (those the foot and toe joints move most) go under the floor:
    the foot is turned rigidly about its ankle by the least angle (``step_deg`` steps, at most
    ``max_turn_deg``) that lifts them above it; what the turn leaves is taken off by raising the
    ankle (two-bone IK of hip, knee, ankle: the knee bends, the foot keeps its orientation).  The mesh
    is then posed again and any remaining depth (a straight leg) lifts the whole body.  Depths under
    ``tol_m`` (0.1 mm: the rest mesh's soles sit 0.06 mm under y = 0) are left alone.

    ``max_turn_deg`` 15: on the demo session's crouch (15 frames, toes to 92 mm under the floor) the
    changed frames' MPJPE against the truth goes 57.0 -> 54.0 mm with the IK alone, 53.9 with turns up
    to 15 degrees, 55.6 up to 30 and 60.3 up to 60 (a foot turned far is a foot turned wrong); lifting
    the whole body instead gave 83.7 mm (the root was right, the legs were not).
    """
    q = np.array(q_world, dtype=np.float64, copy=True)
    F = len(q)
    V, Jp = _posed(body, q)
    before = V[..., 1].min(1)
    dominant = body.skin_weights.numpy().argmax(1)
    parents = body.parents.numpy()
    turns = np.zeros((F, 2))
    G = global_rotations(body, q)
    changed: set[tuple[int, int]] = set()
    angles = np.radians(np.arange(0.0, max_turn_deg + 1e-9, step_deg))
    for side, (foot, toe) in enumerate(FOOT_JOINTS):
        a, t = body.joint_index(foot), body.joint_index(toe)
        knee = int(parents[a])
        hip = int(parents[knee])
        verts = np.flatnonzero(np.isin(dominant, [a, t]))
        for f in np.flatnonzero(V[:, verts, 1].min(1) < floor_y - tol_m):
            P = V[f, verts] - Jp[f, a]                       # the foot about its ankle
            low = P[np.argmin(P[:, 1])]
            axis = np.cross(low, [0.0, 1.0, 0.0])            # turning about it raises the lowest vertex
            k, short = 0, floor_y - V[f, verts, 1].min()
            if np.linalg.norm(axis) > 1e-9 and max_turn_deg > 0:
                axis /= np.linalg.norm(axis)
                R = _rotation(np.broadcast_to(axis, (len(angles), 3)), angles)       # (A, 3, 3)
                lowest = (np.einsum("aj,vj->av", R[:, 1], P) + Jp[f, a, 1]).min(1)  # (A,)
                ok = np.flatnonzero(lowest >= floor_y)
                k = int(ok[0]) if len(ok) else len(angles) - 1
                short = max(0.0, floor_y - lowest[k])
                G[f, a] = R[k] @ G[f, a]
                G[f, t] = R[k] @ G[f, t]
                turns[f, side] = np.degrees(angles[k])
            if short > 0:
                _leg_ik(G[f], Jp[f], hip, knee, a, Jp[f, a] + [0.0, short, 0.0])
            changed.add((f, side))
            for j in (hip, knee, a, t):
                local = G[f, parents[j]].T @ G[f, j]
                q[f, 3 + 3 * j:6 + 3 * j] = matrix_to_axis_angle(torch.from_numpy(local[None]))[0].numpy()
    V2 = _posed(body, q)[0] if changed else V
    lift = np.where(V2[..., 1].min(1) < floor_y - tol_m, floor_y - V2[..., 1].min(1), 0.0)
    q[:, 1] += lift
    after = V2[..., 1].min(1) + lift
    return q, FloorContact(before, after, turns, lift)
