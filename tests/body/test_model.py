"""The skinned body: rotations, FK and LBS against independent references; the shipped default body."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from hcap.body.lbs import (axis_angle_to_matrix, forward_kinematics, joint_positions, linear_blend_skinning,
                           matrix_to_axis_angle)
from hcap.body.model import SkinnedBody, default_body_path
from hcap.errors import InputError

CMU_MB = ["Hips", "LHipJoint", "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase", "RHipJoint", "RightUpLeg",
          "RightLeg", "RightFoot", "RightToeBase", "LowerBack", "Spine", "Spine1", "Neck", "Neck1", "Head",
          "LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand", "LeftFingerBase", "LFingers", "LThumb",
          "RightShoulder", "RightArm", "RightForeArm", "RightHand", "RightFingerBase", "RFingers", "RThumb"]


@pytest.fixture(scope="module")
def body():
    return SkinnedBody.load("default")


def test_axis_angle_matches_scipy():
    rng = np.random.default_rng(0)
    v = np.concatenate([rng.normal(size=(50, 3)), rng.normal(size=(5, 3)) * 1e-6, np.zeros((1, 3)),
                        np.array([[np.pi, 0, 0], [0, -np.pi * 0.999, 0]])])
    R = axis_angle_to_matrix(torch.from_numpy(v)).numpy()
    np.testing.assert_allclose(R, Rotation.from_rotvec(v).as_matrix(), atol=1e-12)
    back = matrix_to_axis_angle(torch.from_numpy(R)).numpy()
    # Same rotation (axis-angle at pi is ambiguous in sign, so compare matrices).
    np.testing.assert_allclose(Rotation.from_rotvec(back).as_matrix(), R, atol=1e-9)
    ok = np.linalg.norm(v, axis=1) < 3.0
    np.testing.assert_allclose(back[ok], v[ok], atol=1e-7)


def test_rotation_gradient_finite_at_zero():
    v = torch.zeros(1, 3, requires_grad=True)
    (axis_angle_to_matrix(v) @ torch.tensor([1.0, 2.0, 3.0])).sum().backward()
    assert torch.all(torch.isfinite(v.grad))
    # d(R x)/dv at 0 is -[x]_x, so the gradient of sum(R x) is x cross (1,1,1) (a nonzero value).
    np.testing.assert_allclose(v.grad[0].numpy(), np.cross([1.0, 2.0, 3.0], [1.0, 1.0, 1.0]), atol=1e-6)


def _fk_reference(rotvecs: np.ndarray, rest: np.ndarray, parents: list[int], t: np.ndarray) -> np.ndarray:
    """Independent FK with 4x4 matrices from scipy: G_j = G_p · T(offset) · R_j."""
    out = []
    for j, p in enumerate(parents):
        L = np.eye(4)
        L[:3, :3] = Rotation.from_rotvec(rotvecs[j]).as_matrix()
        L[:3, 3] = rest[j] - (rest[p] if p >= 0 else -t)
        out.append(L if p < 0 else out[p] @ L)
    return np.stack(out)


def test_forward_kinematics_matches_reference():
    rng = np.random.default_rng(1)
    parents = [-1, 0, 1, 2, 1, 0, 5]
    rest = rng.normal(size=(7, 3))
    rv = rng.normal(size=(7, 3))
    t = rng.normal(size=3)
    G = forward_kinematics(axis_angle_to_matrix(torch.from_numpy(rv))[None], torch.from_numpy(rest),
                           torch.tensor(parents), torch.from_numpy(t)[None])[0].numpy()
    np.testing.assert_allclose(G, _fk_reference(rv, rest, parents, t), atol=1e-10)


def test_fk_rejects_bad_parents_and_shapes():
    R = torch.eye(3).expand(1, 3, 3, 3)
    with pytest.raises(ValueError, match="parents"):
        forward_kinematics(R, torch.zeros(3, 3), torch.tensor([-1, 2, 0]))
    with pytest.raises(ValueError, match="rest_joints"):
        forward_kinematics(R, torch.zeros(4, 3), torch.tensor([-1, 0, 0]))


def test_lbs_rigid_when_one_bone():
    rng = np.random.default_rng(2)
    v = torch.from_numpy(rng.normal(size=(20, 3)))
    rest = torch.from_numpy(rng.normal(size=(2, 3)))
    rv = torch.from_numpy(rng.normal(size=(1, 2, 3)))
    t = torch.from_numpy(rng.normal(size=(1, 3)))
    G = forward_kinematics(axis_angle_to_matrix(rv), rest, torch.tensor([-1, 0]), t)
    w = torch.zeros(20, 2, dtype=torch.float64)
    w[:, 0] = 1
    posed = linear_blend_skinning(v, w, G, rest)[0].numpy()
    R0 = Rotation.from_rotvec(rv[0, 0].numpy()).as_matrix()
    expect = (v.numpy() - rest[0].numpy()) @ R0.T + rest[0].numpy() + t[0].numpy()
    np.testing.assert_allclose(posed, expect, atol=1e-10)


def test_default_body_contents(body):
    assert body.joint_names == CMU_MB
    assert 2000 <= body.num_vertices <= 6000
    v = body.rest_vertices.numpy()
    assert abs(v[:, 1].min()) < 1e-4  # soles at y = 0
    assert 1.5 < v[:, 1].max() < 1.9  # a person's height in metres
    assert np.all(body.faces.numpy() < body.num_vertices)
    np.testing.assert_allclose(body.skin_weights.sum(1).numpy(), 1.0, atol=1e-4)
    # Left joints at +x, right joints at -x, mirrored within 1 cm.
    J = body.rest_joints.numpy()
    for n in CMU_MB:
        if n.startswith(("Left", "L")) and n not in ("LowerBack",):
            r = n.replace("Left", "Right") if n.startswith("Left") else "R" + n[1:]
            i, k = CMU_MB.index(n), CMU_MB.index(r)
            np.testing.assert_allclose(J[i] * [-1, 1, 1], J[k], atol=0.01)
    # Faces outward: the signed volume is positive and about a person's (60-90 litres).
    f = body.faces.numpy()
    vol = np.einsum("ij,ij->i", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum() / 6
    assert 0.04 < vol < 0.12
    assert default_body_path().stat().st_size < 2_000_000


def test_forward_rest_and_bone_lengths(body):
    out = body(body.zero_pose(1))
    torch.testing.assert_close(out.vertices[0], body.rest_vertices)
    torch.testing.assert_close(out.joints[0], body.rest_joints)
    g = torch.Generator().manual_seed(0)
    q = torch.randn(3, body.pose_dim, generator=g) * 0.5
    out = body(q)
    par = body.parents.numpy()
    rest_len = np.linalg.norm(body.rest_joints.numpy()[1:] - body.rest_joints.numpy()[par[1:]], axis=1)
    for b in range(3):
        posed = out.joints[b].numpy()
        np.testing.assert_allclose(np.linalg.norm(posed[1:] - posed[par[1:]], axis=1), rest_len, atol=1e-5)
    torch.testing.assert_close(out.joints, joint_positions(q, body.rest_joints, body.parents))


def test_knee_moves_only_the_shin(body):
    q = body.zero_pose(1)
    k = body.joint_index("LeftLeg")
    q[0, 3 + 3 * k] = 1.2  # bend the left knee
    out = body(q)
    moved = (out.vertices[0] - body.rest_vertices).norm(dim=1).numpy()
    w = body.skin_weights.numpy()
    below_knee = w[:, [k, k + 1, k + 2]].sum(1)  # LeftLeg, LeftFoot, LeftToeBase
    assert moved[below_knee == 0].max() < 1e-6
    feet = below_knee > 0.99
    assert moved[feet].min() > 0.05
    # The ankle swings backwards (-z) and up: a knee bends one way.
    ankle = out.joints[0, k + 1] - body.rest_joints[k + 1]
    assert ankle[2] < -0.2 and ankle[1] > 0.1


def test_limits(body):
    lo, hi = body.pose_limits()
    assert lo.shape == (body.pose_dim,) and torch.all(lo < hi)
    k = body.joint_index("LeftLeg")
    assert body.limits_lo[k, 0] <= 0 < body.limits_hi[k, 0] and body.limits_lo[k, 0] > -0.5


def test_gradients_finite_at_rest(body):
    q = body.zero_pose(1).requires_grad_(True)
    body(q).vertices.square().sum().backward()
    assert torch.all(torch.isfinite(q.grad)) and q.grad.abs().sum() > 0


def test_save_load_round_trip(body, tmp_path):
    p = tmp_path / "b.npz"
    body.save(p)
    b2 = SkinnedBody.load(p)
    assert b2.joint_names == body.joint_names
    torch.testing.assert_close(b2.skin_weights, body.skin_weights)
    torch.testing.assert_close(b2.faces, body.faces)


def test_bad_body_files(body, tmp_path):
    with pytest.raises(InputError, match="not found"):
        SkinnedBody.load(tmp_path / "nope.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(InputError, match="junk.npz"):
        SkinnedBody.load(tmp_path / "junk.npz")
    a = body.to_arrays()
    bad = dict(a)
    del bad["skin_weights"]
    np.savez(tmp_path / "missing.npz", **bad)
    with pytest.raises(InputError, match="missing skin_weights"):
        SkinnedBody.load(tmp_path / "missing.npz")
    bad = dict(a, faces=np.zeros((0, 3), np.int32))
    np.savez(tmp_path / "nofaces.npz", **bad)
    with pytest.raises(InputError, match="faces"):
        SkinnedBody.load(tmp_path / "nofaces.npz")
    bad = dict(a, faces=a["faces"] + body.num_vertices)
    np.savez(tmp_path / "range.npz", **bad)
    with pytest.raises(InputError, match="vertex indices"):
        SkinnedBody.load(tmp_path / "range.npz")


def test_vertex_areas_match_trimesh(body):
    import trimesh

    m = trimesh.Trimesh(body.rest_vertices.double().numpy(), body.faces.numpy(), process=False)
    ref = np.zeros(body.num_vertices)
    np.add.at(ref, m.faces.ravel(), np.repeat(m.area_faces / 3, 3))
    np.testing.assert_allclose(body.vertex_areas().numpy(), ref, rtol=1e-5, atol=1e-10)
    assert abs(float(body.vertex_areas().sum()) - m.area) < 1e-4


def test_joints_without_skinning_equal_forward_joints(body):
    g = torch.Generator().manual_seed(3)
    q = 0.4 * torch.randn(7, body.pose_dim, generator=g)
    assert torch.equal(body.joints(q), body(q).joints)
    with pytest.raises(ValueError, match="q must have shape"):
        body.joints(q[:, :-1])
