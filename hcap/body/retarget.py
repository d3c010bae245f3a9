"""Retargeting BVH motion onto a body's rig, and writing a body's motion as BVH.

Method (joint-name maps and rest-pose alignment):

1. A joint map names, for each body joint, the source joint it follows (unmapped body joints keep the
   rest rotation relative to their parent).
2. For each limb joint ``j`` (:data:`LIMB_ALIGN`) an alignment rotation ``C_j`` is fitted once, in the
   rest poses: the minimal rotation turning the body's rest bone direction onto the source's.  This
   absorbs the difference between the source's rest pose (a T-pose for the CMU files) and the body's
   (MakeHuman's A-pose).  Other joints keep their parent's ``C`` (the torso, neck and head copy the
   source's rotations; fingers and toes follow their hand or foot).
3. Per frame, the body joint's global rotation is the source joint's global rotation times ``C_j``,
   so every limb bone of the body points where the source's bone points; local rotations follow from the
   parents' and become axis-angle (angle at most π; the root's unwrapped over time, so turning round
   does not jump by 2π).
4. The root follows the source root's position scaled by the ratio of leg lengths (rest hip heights
   over the lowest joint), so the feet stay near the floor whatever the file's units.

All three kinds of CMU files in the shared data (MotionBuilder 31-joint, DAZ 42-joint, 3dsMax names)
have a map here; :func:`guess_joint_map` picks one from the joint names.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch

from hcap.body.bvh import Bvh
from hcap.errors import InputError
from hcap.so3 import axis_angle_to_matrix, matrix_to_axis_angle, matrix_to_euler, unwrap_axis_angle

CMU_MB_NAMES = [
    "Hips", "LHipJoint", "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase",
    "RHipJoint", "RightUpLeg", "RightLeg", "RightFoot", "RightToeBase",
    "LowerBack", "Spine", "Spine1", "Neck", "Neck1", "Head",
    "LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand", "LeftFingerBase", "LFingers", "LThumb",
    "RightShoulder", "RightArm", "RightForeArm", "RightHand", "RightFingerBase", "RFingers", "RThumb",
]

#: body joint (CMU MotionBuilder names, as the default body) -> source joint, per skeleton kind.
JOINT_MAPS: dict[str, dict[str, str]] = {
    "cmu_mb": {n: n for n in CMU_MB_NAMES},
    "cmu_3dsmax": {
        "Hips": "Hips", "LHipJoint": "LHipJoint", "LeftUpLeg": "LeftHip", "LeftLeg": "LeftKnee",
        "LeftFoot": "LeftAnkle", "LeftToeBase": "LeftToe", "RHipJoint": "RHipJoint", "RightUpLeg": "RightHip",
        "RightLeg": "RightKnee", "RightFoot": "RightAnkle", "RightToeBase": "RightToe",
        "LowerBack": "lowerback", "Spine": "Chest", "Spine1": "Chest2", "Neck": "lowerneck", "Neck1": "Neck",
        "Head": "Head", "LeftShoulder": "LeftCollar", "LeftArm": "LeftShoulder", "LeftForeArm": "LeftElbow",
        "LeftHand": "LeftWrist", "LeftFingerBase": "lhand", "LFingers": "LFingers", "LThumb": "LThumb",
        "RightShoulder": "RightCollar", "RightArm": "RightShoulder", "RightForeArm": "RightElbow",
        "RightHand": "RightWrist", "RightFingerBase": "rhand", "RFingers": "RFingers", "RThumb": "RThumb",
    },
    # DAZ has one spine joint fewer below the chest and one neck joint fewer: LowerBack and Neck1 stay
    # at rest relative to their parents; DAZ feet have no toe joint.
    "cmu_daz": {
        "Hips": "hip", "Spine": "abdomen", "Spine1": "chest", "Neck": "neck", "Head": "head",
        "LHipJoint": "lButtock", "LeftUpLeg": "lThigh", "LeftLeg": "lShin", "LeftFoot": "lFoot",
        "RHipJoint": "rButtock", "RightUpLeg": "rThigh", "RightLeg": "rShin", "RightFoot": "rFoot",
        "LeftShoulder": "lCollar", "LeftArm": "lShldr", "LeftForeArm": "lForeArm", "LeftHand": "lHand",
        "LFingers": "lIndex1", "LThumb": "lThumb1",
        "RightShoulder": "rCollar", "RightArm": "rShldr", "RightForeArm": "rForeArm", "RightHand": "rHand",
        "RFingers": "rIndex1", "RThumb": "rThumb1",
    },
}


#: Limb joints whose rest direction (towards the given child) is turned onto the source's: the rest poses
#: differ there (MakeHuman's A-pose with bent elbows against the CMU T-pose).  Torso, neck and head
#: copy the source's rotations instead: their bone directions are skeleton geometry (where a converter
#: put the collar or neck joints), not pose, and aligning them would tilt the pelvis or shoulders.
LIMB_ALIGN: dict[str, str] = {
    "LeftUpLeg": "LeftLeg", "LeftLeg": "LeftFoot", "LeftFoot": "LeftToeBase",
    "RightUpLeg": "RightLeg", "RightLeg": "RightFoot", "RightFoot": "RightToeBase",
    "LeftArm": "LeftForeArm", "LeftForeArm": "LeftHand", "LeftHand": "LFingers",
    "RightArm": "RightForeArm", "RightForeArm": "RightHand", "RightHand": "RFingers",
}


def guess_joint_map(source_names: list[str], source: str | os.PathLike = "<bvh>") -> tuple[str, dict[str, str]]:
    """The map of :data:`JOINT_MAPS` whose source joints are all in ``source_names`` (best coverage first).

    Example:
        >>> guess_joint_map(["hip", "abdomen", "chest", "neck", "head"] + [s + p for s in "lr" for p in
        ...     ("Buttock", "Thigh", "Shin", "Foot", "Collar", "Shldr", "ForeArm", "Hand", "Index1", "Thumb1")])[0]
        'cmu_daz'
    """
    names = set(source_names)
    best = None
    for kind, m in JOINT_MAPS.items():
        if set(m.values()) <= names:
            if best is None or len(m) > len(JOINT_MAPS[best]):
                best = kind
    if best is None:
        raise InputError(source, "joint names match none of the known skeletons (CMU MotionBuilder, DAZ, 3dsMax); "
                                 "give a joint map")
    return best, JOINT_MAPS[best]


def check_joint_map(joint_map: dict[str, str], target_names: list[str], source_names: list[str],
                    source: str | os.PathLike = "<joint map>") -> None:
    """Raise InputError for unknown names on either side of a joint map, or a source used twice."""
    bad_t = [t for t in joint_map if t not in target_names]
    if bad_t:
        raise InputError(source, f"unknown body joint {bad_t[0]!r} in the joint map (body joints: {', '.join(target_names)})")
    bad_s = [s for s in joint_map.values() if s not in source_names]
    if bad_s:
        raise InputError(source, f"unknown source joint {bad_s[0]!r} in the joint map (BVH joints: {', '.join(source_names)})")
    vals = list(joint_map.values())
    dup = {v for v in vals if vals.count(v) > 1}
    if dup:
        raise InputError(source, f"source joint {sorted(dup)[0]!r} is mapped to more than one body joint")


def rotation_aligning(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation (3, 3) ``C`` minimising ``Σ |C a_i − b_i|²`` for unit directions a, b (N, 3).

    One pair: the minimal rotation taking a to b.  Several: Kabsch.

    Example:
        >>> C = rotation_aligning(np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
        >>> (C @ [1.0, 0, 0]).round(6).tolist()
        [0.0, 1.0, 0.0]
    """
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    b = b / np.linalg.norm(b, axis=1, keepdims=True)
    if len(a) == 1 or np.linalg.matrix_rank(np.cross(a[:1], a), tol=1e-3) == 0:
        u, v = a[0], b[0] if len(a) == 1 else b.mean(0) / np.linalg.norm(b.mean(0))
        c = float(np.dot(u, v))
        w = np.cross(u, v)
        s = np.linalg.norm(w)
        if s < 1e-9:
            if c > 0:
                return np.eye(3)
            # Half turn about any axis perpendicular to u.
            perp = np.cross(u, [1.0, 0, 0]) if abs(u[0]) < 0.9 else np.cross(u, [0, 1.0, 0])
            perp /= np.linalg.norm(perp)
            return 2 * np.outer(perp, perp) - np.eye(3)
        K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        return np.eye(3) + K + K @ K * ((1 - c) / s**2)
    H = a.T @ b
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    return Vt.T @ np.diag([1, 1, d]) @ U.T


@dataclass
class Retargeted:
    """A clip retargeted onto a body."""

    q: np.ndarray  # (F, 3 + 3J) pose vectors of the body, model frame
    scale: float  # body metres per source unit used for the root translation
    joint_map: dict[str, str]
    fps: float


def _rest_height(rest: np.ndarray, root: int) -> float:
    return float(rest[root, 1] - rest[:, 1].min())


def retarget_bvh(bvh: Bvh, rest_joints: np.ndarray, parents: np.ndarray, names: list[str],
                 joint_map: dict[str, str] | None = None, align: dict[str, str] | None = None) -> Retargeted:
    """Retarget a BVH clip onto a skeleton (the body's rest joints, parents, names).

    Args:
        bvh: the source clip (any units, Y up, facing +Z as the CMU files).
        rest_joints: (J, 3) body rest joints, metres, model frame.
        parents: (J,) body parents. names: J body joint names.
        joint_map: body joint -> source joint; guessed from the names when None.
        align: body joint -> the body child whose bone direction is aligned to the source's; default
            :data:`LIMB_ALIGN` for CMU-named bodies, else every mapped joint with one child.

    Returns:
        :class:`Retargeted` with ``q`` (F, 3 + 3J).
    """
    rest_joints = np.asarray(rest_joints, dtype=np.float64)
    parents = np.asarray(parents)
    J = len(names)
    if joint_map is None:
        _, joint_map = guess_joint_map(bvh.names, bvh.source)
    check_joint_map(joint_map, names, bvh.names, bvh.source)
    if names[0] not in joint_map:
        raise InputError(bvh.source, f"the joint map must map the body's root {names[0]!r}")
    src_idx = {names.index(t): bvh.index(s) for t, s in joint_map.items()}
    mapped = set(src_idx)
    src_rest = bvh.rest_positions()
    src_parents = bvh.parents

    # Rest-pose alignment: limbs turn their rest direction onto the source's; other joints copy rotations.
    if align is not None:
        bad = [n for pair in align.items() for n in pair if n not in names]
        if bad:
            raise InputError("align", f"unknown body joint {bad[0]!r} in the alignment map")
        wrong = [t for t, c in align.items() if parents[names.index(c)] != names.index(t)]
        if wrong:
            raise InputError("align", f"{align[wrong[0]]!r} is not a child of {wrong[0]!r}")
    else:
        align = dict(LIMB_ALIGN) if set(LIMB_ALIGN) | set(LIMB_ALIGN.values()) <= set(names) else {
            names[j]: names[kids[0]] for j in range(J)
            if len(kids := [c for c in range(J) if parents[c] == j]) == 1 and names[j] in joint_map}
    C = np.broadcast_to(np.eye(3), (J, 3, 3)).copy()
    aligned = {names.index(t): names.index(c) for t, c in align.items()}
    for j in range(1, J):
        C[j] = C[parents[j]]  # joints not aligned keep their parent's alignment (fingers follow the hand)
        if j not in aligned or j not in mapped:
            continue
        c = aligned[j]
        s = src_idx[j]
        if c in mapped:
            sdir = src_rest[src_idx[c]] - src_rest[s]
        else:
            skids = [k for k in range(bvh.num_joints) if src_parents[k] == s]
            sdir = bvh.end_sites.get(s, bvh.offsets[skids[0]] if len(skids) == 1 else None)
        tdir = rest_joints[c] - rest_joints[j]
        if sdir is not None and np.linalg.norm(sdir) > 1e-9 and np.linalg.norm(tdir) > 1e-9:
            C[j] = rotation_aligning(tdir[None], np.asarray(sdir)[None])

    Rg_s, pg_s = bvh.global_transforms()
    F = bvh.num_frames
    Rg_t = np.empty((F, J, 3, 3))
    for j in range(J):
        if j in mapped:
            Rg_t[:, j] = Rg_s[:, src_idx[j]] @ C[j]
        else:
            Rg_t[:, j] = Rg_t[:, parents[j]] if parents[j] >= 0 else np.eye(3)
    R_loc = Rg_t.copy()
    for j in range(1, J):
        R_loc[:, j] = np.swapaxes(Rg_t[:, parents[j]], -1, -2) @ Rg_t[:, j]


    aa = matrix_to_axis_angle(torch.from_numpy(R_loc)).numpy()
    # Only the root is unwrapped in time (a person may turn round and round); a joint's rotation
    # relative to its parent beyond pi is no anatomy, only a glitch of the capture, and stays folded.
    aa[:, :1] = unwrap_axis_angle(aa[:, :1])
    src_root = src_idx[0]
    h_src = _rest_height(src_rest, src_root)
    h_t = _rest_height(rest_joints, 0)
    scale = h_t / h_src if h_src > 0 else bvh.scale_to_m
    t = pg_s[:, src_root] * scale - rest_joints[0]
    q = np.concatenate([t, aa.reshape(F, 3 * J)], axis=1)
    return Retargeted(q=q, scale=float(scale), joint_map=dict(joint_map), fps=bvh.fps)


def retarget_to_body(bvh: Bvh, body, joint_map: dict[str, str] | None = None,
                     align: dict[str, str] | None = None) -> Retargeted:
    """:func:`retarget_bvh` onto a :class:`hcap.body.SkinnedBody`."""
    return retarget_bvh(bvh, body.rest_joints.detach().cpu().numpy(), body.parents.cpu().numpy(), body.joint_names,
                        joint_map, align)


def pose_to_bvh(rest_joints: np.ndarray, parents: np.ndarray, names: list[str], q: np.ndarray,
                frame_time: float, units_per_m: float = 100.0) -> Bvh:
    """A BVH clip (centimetres by default) of a body's pose vectors ``q`` (F, 3 + 3J).

    The body's rest frames are axis aligned like BVH's, so the channels are the local rotations
    themselves (Euler ZYX); the root's position channels carry ``rest_joints[0] + t`` and its OFFSET is
    zero: readers disagree on the root's offset beside position channels (three.js's BVHLoader adds
    it, Blender's importer and hcap's reader do not), and a zero offset puts the person in the same
    place in all of them (as the CMU files do).  Reading it back with the identity joint map gives the
    same joint positions.
    """

    rest_joints = np.asarray(rest_joints, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    J = len(names)
    if q.ndim != 2 or q.shape[1] != 3 + 3 * J:
        raise ValueError(f"q must be (F, {3 + 3 * J}), got {q.shape}")
    F = len(q)
    offsets = rest_joints.copy()
    offsets[1:] = rest_joints[1:] - rest_joints[parents[1:]]
    offsets[0] = 0.0  # the root's place is in its position channels alone
    R = axis_angle_to_matrix(torch.from_numpy(q[:, 3:].reshape(F, J, 3))).numpy()
    eul = matrix_to_euler(R, "ZYX")  # (F, J, 3)
    root_pos = (rest_joints[0] + q[:, :3]) * units_per_m
    motion = np.concatenate([root_pos, eul.reshape(F, 3 * J)], axis=1)
    channels = [("Xposition", "Yposition", "Zposition", "Zrotation", "Yrotation", "Xrotation")] + \
               [("Zrotation", "Yrotation", "Xrotation")] * (J - 1)
    end_sites = {}
    for j in range(J):
        if not np.any(parents == j):
            bone = offsets[j] if j > 0 else np.array([0, 0.1, 0])
            end_sites[j] = 0.5 * bone * units_per_m  # a stub along the incoming bone
    return Bvh(list(names), np.asarray(parents, dtype=np.int64).copy(), offsets * units_per_m, channels, end_sites,
               float(frame_time), motion)


def body_motion_to_bvh(body, q, fps: float, units_per_m: float = 100.0) -> Bvh:
    """:func:`pose_to_bvh` for a :class:`hcap.body.SkinnedBody` (q as a tensor or array)."""
    q = q.detach().cpu().numpy() if hasattr(q, "detach") else np.asarray(q)
    return pose_to_bvh(body.rest_joints.detach().cpu().numpy(), body.parents.cpu().numpy(), body.joint_names,
                       q, 1.0 / fps, units_per_m)
