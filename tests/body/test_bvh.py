"""BVH reading/writing on the CMU files in shared data, and retargeting onto the default body."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from hcap.body.bvh import format_bvh, parse_bvh, read_bvh
from hcap.body.lbs import joint_positions
from hcap.body.model import SkinnedBody
from hcap.body.retarget import (JOINT_MAPS, LIMB_ALIGN, body_motion_to_bvh, check_joint_map, guess_joint_map, retarget_to_body,
                                rotation_aligning, unwrap_axis_angle)
from hcap.errors import InputError

MB = "mocap/cmu_mb/fairmotion_01_01.bvh"
DAZ = "mocap/cmu_daz/salsa_01.bvh"
MAX = "mocap/cmu_3dsmax/bvh11_131_01.bvh"


@pytest.fixture(scope="module")
def body():
    return SkinnedBody.load("default")


@pytest.mark.parametrize("rel,joints,kind", [(MB, 31, "cmu_mb"), (DAZ, 43, "cmu_daz"), (MAX, 31, "cmu_3dsmax")])
def test_read_cmu_files_and_round_trip(shared_data, rel, joints, kind):
    bvh = read_bvh(shared_data(rel))
    assert bvh.num_joints == joints  # DAZ: 42 joints plus the root
    assert abs(bvh.fps - 120) < 0.01
    assert bvh.motion.shape == (bvh.num_frames, sum(len(c) for c in bvh.channels))
    assert guess_joint_map(bvh.names)[0] == kind
    back = parse_bvh(format_bvh(bvh))
    assert back.names == bvh.names and back.channels == bvh.channels
    np.testing.assert_array_equal(back.parents, bvh.parents)
    np.testing.assert_array_equal(back.offsets, bvh.offsets)
    np.testing.assert_array_equal(back.motion, bvh.motion)  # exact, not approximately
    assert back.frame_time == bvh.frame_time
    assert set(back.end_sites) == set(bvh.end_sites)


def test_fk_keeps_bone_lengths_and_matches_channels(shared_data):
    bvh = read_bvh(shared_data(MB)).frames(0, 400, 10)
    P = bvh.global_positions()
    par = bvh.parents
    for j in range(1, bvh.num_joints):
        np.testing.assert_allclose(np.linalg.norm(P[:, j] - P[:, par[j]], axis=1), np.linalg.norm(bvh.offsets[j]), atol=1e-9)
    # The root's position is its position channels; independent check of the Euler convention (ZYX
    # intrinsic, degrees) on the first child with a non-zero offset.
    np.testing.assert_allclose(P[:, 0], bvh.motion[:, :3])
    z, y, x = np.radians(bvh.motion[:, 3:6]).T
    Rz = np.stack([np.cos(z), -np.sin(z), 0 * z, np.sin(z), np.cos(z), 0 * z, 0 * z, 0 * z, 1 + 0 * z], 1).reshape(-1, 3, 3)
    Ry = np.stack([np.cos(y), 0 * y, np.sin(y), 0 * y, 1 + 0 * y, 0 * y, -np.sin(y), 0 * y, np.cos(y)], 1).reshape(-1, 3, 3)
    Rx = np.stack([1 + 0 * x, 0 * x, 0 * x, 0 * x, np.cos(x), -np.sin(x), 0 * x, np.sin(x), np.cos(x)], 1).reshape(-1, 3, 3)
    Rroot = Rz @ Ry @ Rx
    lhip = bvh.index("LHipJoint")  # zero offset from Hips, then LeftUpLeg
    lul = bvh.index("LeftUpLeg")
    sl = bvh.channel_slices()[lhip]
    R_lhip = Rotation.from_euler("ZYX", bvh.motion[:, sl], degrees=True).as_matrix()
    expect = P[:, 0] + np.einsum("fab,fbc,c->fa", Rroot, R_lhip, bvh.offsets[lul])
    np.testing.assert_allclose(P[:, lul], expect, atol=1e-9)


def test_channel_order_zxy_read_and_written():
    text = """HIERARCHY
ROOT r
{
OFFSET 0 0 0
CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
End Site
{
OFFSET 0 1 0
}
}
MOTION
Frames: 2
Frame Time: 0.5
1 2 3 10 20 30
0 0 0 0 0 0
"""
    bvh = parse_bvh(text)
    R = bvh.local_rotations()[0, 0]
    expect = Rotation.from_euler("ZXY", [10, 20, 30], degrees=True).as_matrix()  # Rz @ Rx @ Ry
    np.testing.assert_allclose(R, expect, atol=1e-12)
    assert parse_bvh(format_bvh(bvh)).channels == [("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation")]


@pytest.mark.parametrize("text,line,msg", [
    ("HIERARCHY\nROOT a\n{\nOFFSET 0 0\n}\n", 4, "OFFSET needs 3"),
    ("HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\nCHANNELS 3 Xrotation Yrotation\n}\n", 5, "CHANNELS says 3"),
    ("HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\nCHANNELS 1 Wrotation\n}\n", 5, "unknown channel"),
    ("HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\nCHANNELS 1 Xrotation\n}\nMOTION\nFrames: 2\nFrame Time: 0.1\n1\n", 10, "only 1 frame"),
    ("HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\nCHANNELS 1 Xrotation\n}\nMOTION\nFrames: 2\nFrame Time: 0.1\n1\n2 3\n", 11, "has 2 values"),
    ("HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\nCHANNELS 1 Xrotation\n}\nMOTION\nFrames: 1\nFrame Time: 0.1\nabc\n", 10, "not a number"),
    ("HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\nCHANNELS 1 Xrotation\n}\nMOTION\nFrames: 1\nFrame Time: 0.1\nnan\n", 10, "NaN"),
    ("HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\n", 4, "unexpected end"),
    ("hello\n", 1, "expected HIERARCHY"),
])
def test_bad_bvh_names_the_line(text, line, msg):
    with pytest.raises(InputError, match=msg) as ei:
        parse_bvh(text, source="clip.bvh")
    assert ei.value.source == f"clip.bvh:{line}"


def test_missing_bvh(tmp_path):
    with pytest.raises(InputError, match="not found"):
        read_bvh(tmp_path / "none.bvh")


def test_rotation_aligning_kabsch():
    R = Rotation.from_rotvec([0.3, -0.7, 0.2]).as_matrix()
    a = np.random.default_rng(0).normal(size=(4, 3))
    np.testing.assert_allclose(rotation_aligning(a, a @ R.T), R, atol=1e-9)


def _angles(body, P, bvh, S, joint_map, pairs):
    """Angle (deg, per frame) between body vector a->b and the source's vector between the mapped joints."""
    names = body.joint_names
    out = {}
    for ta, tb in pairs:
        if ta in joint_map and tb in joint_map:
            u = P[:, names.index(tb)] - P[:, names.index(ta)]
            v = S[:, bvh.index(joint_map[tb])] - S[:, bvh.index(joint_map[ta])]
            cos = (u * v).sum(1) / np.linalg.norm(u, axis=1) / np.linalg.norm(v, axis=1)
            out[tb] = np.degrees(np.arccos(np.clip(cos, -1, 1)))
    return out


@pytest.mark.parametrize("rel", [MB, MAX, DAZ])
def test_retargeted_bones_follow_the_clip(shared_data, body, rel):
    bvh = read_bvh(shared_data(rel)).frames(0, 1200, 8)
    r = retarget_to_body(bvh, body)
    assert r.q.shape == (bvh.num_frames, body.pose_dim) and np.all(np.isfinite(r.q))
    P = joint_positions(torch.from_numpy(r.q), body.rest_joints.double(), body.parents).numpy()
    S = bvh.global_positions()
    # Limb bones (thigh, shin, foot, upper arm, forearm) point exactly where the clip's do.  The hand is
    # left out: in the MotionBuilder skeleton the fingers hang from an extra FingerBase joint.
    limbs = [(a, b) for a, b in LIMB_ALIGN.items() if a not in ("LeftHand", "RightHand")]
    limb = _angles(body, P, bvh, S, r.joint_map, limbs)
    assert len(limb) >= 8
    for name, ang in limb.items():
        assert ang.max() < 0.5, (name, ang.max())
    # The torso copies the clip's rotations, so its shape (pelvis to chest, head and feet) follows the
    # clip up to the two skeletons' different rest geometry: within 12 degrees in every frame.
    shape = _angles(body, P, bvh, S, r.joint_map, [("Hips", e) for e in ("Spine1", "Head", "LeftFoot", "RightFoot")])
    assert len(shape) == 4
    for name, ang in shape.items():
        assert ang.max() < 12.0, (name, ang.max())
    # The feet stay near the floor: the lowest joint is within 15 cm of y = 0 in most frames.
    low = P[..., 1].min(1)
    assert np.median(np.abs(low)) < 0.15
    # Time continuity: no axis-angle jumps of 2 pi between neighbouring frames (the CMU hand joints are
    # left out: their markers are erratic, the 3dsMax thumb turns 3.9 rad between frames 8 apart; the DAZ
    # salsa_01 clip itself flips its feet by 170 degrees around frame 824, so it is left out here).
    if rel == DAZ:
        return
    hands = [body.joint_index(n) for n in ("LeftHand", "LFingers", "LThumb", "RightHand", "RFingers", "RThumb")]
    body_joints = [j for j in range(body.num_joints) if j not in hands]
    aa = r.q[:, 3:].reshape(len(r.q), -1, 3)[:, body_joints]
    assert np.abs(np.diff(aa, axis=0)).max() < 2.0


def test_rest_pose_of_the_clip_is_near_the_body_rest(shared_data, body):
    """A clip's own rest pose (all channels zero) maps to small angles except where A-pose and T-pose differ."""
    bvh = read_bvh(shared_data(MB)).frames(0, 1)
    bvh.motion[:] = 0
    q = retarget_to_body(bvh, body).q[0, 3:].reshape(-1, 3)
    ang = np.degrees(np.linalg.norm(q, axis=1))
    arms = {body.joint_index(n) for n in ("LeftArm", "LeftForeArm", "LeftHand", "RightArm", "RightForeArm", "RightHand")}
    assert all(ang[j] < 16 for j in range(body.num_joints) if j not in arms), ang.round(1)
    assert all(30 < ang[j] < 60 for j in arms if "Hand" not in body.joint_names[j])  # A-pose to T-pose


def test_body_bvh_round_trip(body):
    g = torch.Generator().manual_seed(3)
    q = (torch.randn(5, body.pose_dim, generator=g) * 0.4).double()
    bvh = parse_bvh(format_bvh(body_motion_to_bvh(body, q, fps=30)))
    assert bvh.names == body.joint_names and abs(bvh.fps - 30) < 1e-9
    # The BVH's own FK (centimetres) reproduces the body's joints.
    P = joint_positions(q, body.rest_joints.double(), body.parents).numpy()
    np.testing.assert_allclose(bvh.global_positions() / 100.0, P, atol=1e-6)
    # And retargeting it back with the identity map gives the same joints.
    r = retarget_to_body(bvh, body, JOINT_MAPS["cmu_mb"])
    P2 = joint_positions(torch.from_numpy(r.q), body.rest_joints.double(), body.parents).numpy()
    np.testing.assert_allclose(P2, P, atol=1e-4)


def test_bad_joint_maps(body, shared_data):
    bvh = read_bvh(shared_data(MB)).frames(0, 5)
    with pytest.raises(InputError, match="unknown body joint 'Tail'"):
        check_joint_map({"Tail": "Hips"}, body.joint_names, bvh.names)
    with pytest.raises(InputError, match="unknown source joint 'hip'"):
        retarget_to_body(bvh, body, {"Hips": "hip"})
    with pytest.raises(InputError, match="more than one"):
        check_joint_map({"Hips": "Hips", "Spine": "Hips"}, body.joint_names, bvh.names)
    with pytest.raises(InputError, match="match none"):
        guess_joint_map(["a", "b"])
    with pytest.raises(InputError, match="unknown body joint 'Knee'"):
        retarget_to_body(bvh, body, align={"Knee": "LeftFoot"})
    with pytest.raises(InputError, match="not a child"):
        retarget_to_body(bvh, body, align={"LeftUpLeg": "LeftFoot"})


def test_unwrap_axis_angle_removes_2pi_jumps():
    # A steady spin about z past pi: matrix_to_axis_angle folds the angle into [0, pi] and jumps.
    from hcap.body.lbs import axis_angle_to_matrix, matrix_to_axis_angle

    angles = np.linspace(0, 5.0, 40)
    aa = np.stack([np.zeros_like(angles), np.zeros_like(angles), angles], 1)[:, None]
    folded = matrix_to_axis_angle(axis_angle_to_matrix(torch.from_numpy(aa))).numpy()
    assert np.abs(np.diff(folded, axis=0)).max() > 5.0
    np.testing.assert_allclose(unwrap_axis_angle(folded), aa, atol=1e-9)


@pytest.mark.slow
def test_joint_limits_contain_real_motion_all_clips(shared_data, body):
    """Every CMU clip in the shared data: the limits hold >= 99 % of each joint's plausible frames."""
    _check_limits(body, sorted(shared_data("mocap").glob("*/*.bvh")))


def test_joint_limits_contain_real_motion(shared_data, body):
    """The same on a clip of each kind (the dance with crossed legs among them)."""
    _check_limits(body, [shared_data(MB), shared_data(MAX), shared_data("mocap/cmu_daz/indian_07.bvh")])


# Clips whose capture turns a joint impossibly for a stretch: DAZ salsa_07's head rolls over backwards
# through 100-170 degrees (from about 10 s to the end), after which the 150-degree glitch filter drops it.
KNOWN_GLITCHES = {"salsa_07.bvh": ("Head",)}


def _check_limits(body, paths):
    from hcap.body.prior import clip_angles, glitch_frames

    lo, hi = body.limits_lo.numpy()[1:], body.limits_hi.numpy()[1:]
    for p in paths:
        if p.name == "standard.bvh":
            continue
        X, _ = clip_angles(p, body, fps=10)
        X = X[~glitch_frames(X)].reshape(-1, body.num_joints - 1, 3)  # capture glitches (> 150 deg) aside
        outside = ((X < lo) | (X > hi)).any(2).mean(0)
        for name in KNOWN_GLITCHES.get(p.name, ()):
            outside[body.joint_index(name) - 1] = 0
        assert outside.max() <= 0.01, (p.name, body.joint_names[1 + int(outside.argmax())], outside.max())
    # And they do reject what no body does: the knee bent forwards, the spine folded double.
    k = body.joint_index("LeftLeg")
    assert body.limits_lo[k, 0] > -0.5 and body.limits_hi[body.joint_index("Spine"), 0] < 1.6


def test_units_scale_and_guess(shared_data):
    mb = read_bvh(shared_data(MB)).frames(0, 50, 10)
    daz = read_bvh(shared_data(DAZ)).frames(0, 50, 10)
    # CMU units are 1/0.45 inch = 5.64 cm; DAZ's are centimetres: the height-based guess lands near both.
    assert 0.045 < mb.scale_to_m < 0.07 and 0.008 < daz.scale_to_m < 0.013
    m = mb.scaled(mb.scale_to_m)
    np.testing.assert_allclose(m.global_positions(), mb.global_positions() * mb.scale_to_m, atol=1e-9)
    np.testing.assert_allclose(m.local_rotations(), mb.local_rotations())
    assert 1.4 < np.ptp(m.rest_positions()[:, 1]) < 1.8  # a person's joints span, metres
