"""The head-pose merge against an independent construction, and the filling of lost frames."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from hcap.body.model import SkinnedBody
from hcap.merge import FACE_TO_HEAD, fill_rotations, fill_vectors, merge_head_rotation, rotation_error_deg


@pytest.fixture(scope="module")
def body():
    return SkinnedBody.load("default")


def _random_poses(body, F, rng):
    q = np.zeros((F, body.pose_dim))
    q[:, :3] = rng.normal(0, 0.3, (F, 3)) + [0.0, 0.0, 3.0]
    q[:, 3:] = rng.normal(0, 0.25, (F, 3 * body.num_joints))
    return q


def _rig(rng):
    M = np.eye(4)
    M[:3, :3] = Rotation.from_rotvec(rng.normal(0, 0.1, 3)).as_matrix()
    M[:3, 3] = [0.08, -0.03, 0.01]
    return M


def test_merged_head_has_the_face_rotation_and_nothing_else_moves(body):
    rng = np.random.default_rng(3)
    F = 6
    q = _random_poses(body, F, rng)
    M = _rig(rng)
    # The truth, built without hcap.merge: a head orientation in depth space, what the colour camera
    # would measure for it (R_color = R_d→c · G · A), then FK of the merged pose must give G back.
    G_true = Rotation.from_rotvec(rng.normal(0, 0.8, (F, 3))).as_matrix()
    R_dc = M[:3, :3].T
    R_color = np.einsum("ij,fjk,kl->fil", R_dc, G_true, FACE_TO_HEAD)
    res = merge_head_rotation(body, q, Rotation.from_matrix(R_color).as_rotvec(), M)
    with torch.no_grad():
        before = body(torch.from_numpy(q).float())
        after = body(torch.from_numpy(res.q).float())
    h = body.joint_index("Head")
    G_after = after.transforms[:, h, :3, :3].double().numpy()
    # float32 FK: compare matrices (arccos near 1 would amplify float32 rounding to ~0.03 degrees).
    assert np.abs(G_after - G_true).max() < 2e-5
    assert np.abs(res.head_global - G_true).max() < 1e-9
    # No joint moves (the head is placed by its parent chain; no head translation is taken).
    assert torch.allclose(before.joints, after.joints, atol=1e-5)
    # Only the head's channels of q changed.
    changed = np.flatnonzero(np.abs(res.q - q).max(0) > 1e-9)
    assert set(changed) <= {3 + 3 * h, 4 + 3 * h, 5 + 3 * h}
    # Vertices without head weight stay put; head vertices move with the new rotation.
    w = body.skin_weights[:, h]
    still = w == 0
    assert torch.allclose(before.vertices[:, still], after.vertices[:, still], atol=1e-5)
    assert (before.vertices[:, w > 0.9] - after.vertices[:, w > 0.9]).norm(dim=-1).max() > 0.01


def test_frontal_face_gives_a_head_facing_the_camera(body):
    # Body facing the depth camera: root rotation = model (Y up, +Z forward) -> camera (y down, z forward
    # away) = diag(1, -1, -1).  A face fit of R = I (looking at the camera) must leave that head as is.
    q = np.zeros((1, body.pose_dim))
    q[0, 3:6] = Rotation.from_matrix(np.diag([1.0, -1.0, -1.0])).as_rotvec()
    res = merge_head_rotation(body, q, np.zeros((1, 3)), np.eye(4))
    assert np.allclose(res.q, q, atol=1e-6)


def test_invalid_frames_keep_the_body_head(body):
    rng = np.random.default_rng(5)
    q = _random_poses(body, 4, rng)
    R = rng.normal(0, 0.5, (4, 3))
    valid = np.array([True, False, True, False])
    res = merge_head_rotation(body, q, R, np.eye(4), valid=valid)
    assert np.allclose(res.q[~valid], q[~valid])
    assert not np.allclose(res.q[valid], q[valid])
    assert res.merged.tolist() == valid.tolist()
    with pytest.raises(ValueError):
        merge_head_rotation(body, q, R[:3], np.eye(4))


def test_fill_rotations_is_slerp_across_gaps():
    rng = np.random.default_rng(1)
    key = Rotation.from_rotvec(rng.normal(0, 0.7, (2, 3)))
    F = 7
    valid = np.zeros(F, bool)
    valid[[1, 5]] = True
    R = Rotation.from_rotvec(rng.normal(0, 2.0, (F, 3))).as_matrix()  # garbage in the gaps
    R[1], R[5] = key[0].as_matrix(), key[1].as_matrix()
    out, filled = fill_rotations(R, valid)
    assert filled.tolist() == (~valid).tolist()
    # Independent slerp: the relative rotation's axis-angle scaled by the fraction.
    rel = (key[0].inv() * key[1]).as_rotvec()
    for f in (2, 3, 4):
        s = (f - 1) / 4
        want = (key[0] * Rotation.from_rotvec(s * rel)).as_matrix()
        assert rotation_error_deg(out[f][None], want[None])[0] < 1e-6
    # Ends hold the nearest valid frame.
    assert np.allclose(out[0], R[1]) and np.allclose(out[6], R[5])
    with pytest.raises(ValueError):
        fill_rotations(R, np.zeros(F, bool))


def test_fill_vectors_linear_and_ends():
    v = np.arange(12, dtype=float).reshape(6, 2) ** 2
    valid = np.array([False, True, False, False, True, False])
    out, filled = fill_vectors(v, valid)
    assert np.allclose(out[2], v[1] + (v[4] - v[1]) / 3)
    assert np.allclose(out[3], v[1] + 2 * (v[4] - v[1]) / 3)
    assert np.allclose(out[0], v[1]) and np.allclose(out[5], v[4])
    assert np.allclose(out[valid], v[valid]) and filled.tolist() == (~valid).tolist()
