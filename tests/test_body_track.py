"""Pose fitting: energies against independent formulas, the Jacobian against torch.func, tracking rendered
clips of held-out CMU motion against their ground truth, the CLI (outputs, resume, eval) and bad input."""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import shutil
import tomllib

import cv2
import numpy as np
import pytest
import torch

from hcap._shared import REPO_ROOT
from hcap.body.depth import NoPersonError, SegmentWorker, segment_person, segment_take
from hcap.body.energies import (JointLimitEnergy, PointToPlaneEnergy, PosePriorEnergy,
                                SilhouetteEnergy, SmoothnessEnergy)
from hcap.body.evaluate import evaluate_files, mpjpe
from hcap.body.lbs import axis_angle_to_matrix
from hcap.body.model import SkinnedBody
from hcap.body.prior import PosePrior
from hcap.synthetic.depth import SynthConfig, synthesize
from hcap.body.tracking import (BodyTracker, SkinningJacobian, TrackConfig, choose_passes, facing_camera_rotation,
                                forward_kinematics_by_doubling, pose_transforms, rotation_derivatives, so3_left_jacobian,
                                sparse_design, track_folder, vertex_normals, visible_vertices, world_from_camera)
from hcap.camera import Camera
from hcap.cli import main
from hcap.config import load_config
from hcap.errors import InputError

# Held out from the shipped prior (scripts/build_pose_prior.py: HELD_OUT).
HELD_OUT_3DSMAX = "mocap/cmu_3dsmax/bvh11_131_03.bvh"


@pytest.fixture(scope="module")
def body():
    return SkinnedBody.load("default")


@pytest.fixture(scope="module")
def prior():
    return PosePrior.load("default")


@pytest.fixture(scope="module")
def clip(tmp_path_factory, shared_data):
    """12 frames of a held-out CMU clip rendered at 320x240 by the synth (noise, holes, floor, wall)."""
    bvh = shared_data(HELD_OUT_3DSMAX)
    out = tmp_path_factory.mktemp("clip")
    synthesize(bvh, out, frames=12, config=SynthConfig(size=(320, 240)))
    return out


# -- configuration ----------------------------------------------------------------------------------
def test_shipped_config_matches_the_defaults():
    path = REPO_ROOT / "configs" / "body_track.toml"
    data = tomllib.loads(path.read_text())
    default = TrackConfig()
    loaded = load_config(TrackConfig, path)
    assert dataclasses.asdict(loaded) == dataclasses.asdict(default)
    # Every key of the file is a real option with the default's value (the method's weights among them).
    flat = dataclasses.asdict(default)
    for k, v in data.items():
        if isinstance(v, dict):
            for kk, vv in v.items():
                assert flat[k][kk] == vv, (k, kk)
        else:
            assert flat[k] == (list(v) if isinstance(v, list) else v) or tuple(v) == flat[k], k
    assert dataclasses.astuple(default.weights) == (1.0, 0.01, 3.0, 20.0, 1.0)
    assert data["weights"] == {"icp": 1.0, "smooth": 0.01, "silhouette": 3.0, "bound": 20.0, "prior": 1.0}


def test_unknown_config_key_is_an_input_error(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[weights]\nicpp = 2.0\n")
    with pytest.raises(InputError, match="unknown option 'weights.icpp'"):
        load_config(TrackConfig, p)


# -- energies -------------------------------------------------------------------------------------
def test_point_to_plane_and_point_to_point_residuals():
    rng = np.random.default_rng(0)
    v, p = rng.normal(size=(50, 3)), rng.normal(size=(50, 3))
    n = rng.normal(size=(50, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    e = PointToPlaneEnergy(weight=2.0)
    T = lambda a: torch.tensor(a, dtype=torch.float64)
    plane = np.einsum("ij,ij->i", v - p, n) * 100 / math.sqrt(50)
    assert np.allclose(e.residuals(T(v), T(p), T(n)).numpy(), plane)
    assert math.isclose(float(e(T(v), T(p), T(n))), 2.0 * float((plane ** 2).sum()), rel_tol=1e-9)
    point = ((v - p) * 100 / math.sqrt(50)).reshape(-1)
    assert np.allclose(e.residuals(T(v), T(p), None).numpy(), point)
    c = rng.uniform(0.1, 1, 50)
    assert np.allclose(e.residuals(T(v), T(p), T(n), T(c)).numpy(), plane * np.sqrt(c))
    # With a tangent weight: the squared residual is the plane's part plus the weighted rest of the
    # offset, an independent decomposition (1: point-to-point, whatever the normal).
    for a in (0.3, 1.0):
        r = e.residuals(T(v), T(p), T(n), tangent_weight=a).numpy().reshape(50, 3)
        d = (v - p) * 100 / math.sqrt(50)
        along = np.einsum("ij,ij->i", d, n)
        tangential = np.linalg.norm(d - along[:, None] * n, axis=1)
        assert np.allclose((r ** 2).sum(1), along ** 2 + a ** 2 * tangential ** 2)
        J = e.point_jacobian(T(v), T(n), tangent_weight=a)
        assert np.allclose(np.einsum("nij,nj->ni", J.numpy(), v - p), r)    # the residual is linear in v
    assert np.allclose(e.residuals(T(v), T(p), T(n), tangent_weight=1.0).numpy(), point)


def test_smoothness_is_zero_at_constant_velocity_and_is_the_plain_formula():
    D = 9
    sm = SmoothnessEnergy(D, weight=0.01)
    q0 = torch.randn(D, dtype=torch.float64)
    dq = torch.randn(D, dtype=torch.float64)
    assert float(sm(q0 + 2 * dq, q0 + dq, q0)) < 1e-9
    q1, q2 = torch.randn(D, dtype=torch.float64), torch.randn(D, dtype=torch.float64)
    expected = 0.01 * float(((q0 - 2 * q1 + q2) ** 2).sum())
    assert math.isclose(float(sm(q0, q1, q2)), expected, rel_tol=1e-6)


def test_silhouette_distance_matches_the_geometry():
    K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])
    mask = np.zeros((120, 160), bool)
    mask[20:100, 60:100] = True              # columns 60..99
    sil = SilhouetteEnergy(mask, K, weight=3.0)
    z = 2.0
    inside = torch.tensor([[(80 - 79.5) * z / 200, 0.0, z]])
    assert float(sil.residuals(inside)[0]) == 0.0
    # A point 10 px right of the last column: 10 px at 2 m and f = 200 is 10 cm.
    outside = torch.tensor([[(109 - 79.5) * z / 200, (60 - 59.5) * z / 200, z]], requires_grad=True)
    r = sil.residuals(outside)
    assert abs(float(r.detach()[0]) - 10.0) < 0.3
    # Its gradient pulls the point left, back towards the silhouette.
    r.sum().backward()
    assert outside.grad[0, 0] > 0 and abs(float(outside.grad[0, 1])) < 1e-3 * float(outside.grad[0, 0])
    # The linearisation agrees with the sampled value at its own point.
    lin = sil.linearise(outside.detach())
    assert torch.allclose(sil.residuals(outside.detach(), *lin), r.detach(), atol=1e-4)


def test_joint_limits_in_degrees(body):
    lo, hi = body.pose_limits()
    e = JointLimitEnergy(lo, hi, weight=20.0)
    q = body.zero_pose()[0]
    assert float(e(q)) == 0.0
    k = 3 + 3 * body.joint_index("LeftLeg")   # knee: -0.15 rad lower bound on x
    q[k] = float(lo[k]) - math.radians(2.0)
    assert math.isclose(float(e(q)), 20.0 * 4.0, rel_tol=1e-3)
    q[:3] = 50.0                               # the translation is unbounded
    assert math.isclose(float(e(q)), 20.0 * 4.0, rel_tol=1e-3)


def test_pose_terms_diagonal_jacobians_equal_jacfwd(body):
    # The normal equations use these diagonals in place of a backward pass: the joint limits' is
    # the unit scale outside the box and zero inside (at random poses many entries are outside),
    # the smoothness's the unit scale everywhere.
    lo, hi = body.pose_limits()
    bound = JointLimitEnergy(lo, hi)
    smooth = SmoothnessEnergy(body.pose_dim)
    gen = torch.Generator().manual_seed(0)
    for _ in range(3):
        q = torch.randn(body.pose_dim, generator=gen) * 1.5
        J = torch.func.jacfwd(bound.residuals)(q)
        assert torch.count_nonzero(J) > 10 and torch.count_nonzero(J - torch.diag(torch.diagonal(J))) == 0
        assert torch.equal(bound.diagonal_jacobian(q), torch.diagonal(J))
        qp, qp2 = torch.randn(body.pose_dim, generator=gen), torch.randn(body.pose_dim, generator=gen)
        Js = torch.func.jacfwd(lambda x: smooth.residuals(x, qp, qp2))(q)
        assert torch.equal(smooth.diagonal_jacobian(), torch.diagonal(Js))


def test_prior_jacobian_equals_jacfwd(body, prior):
    e = PosePriorEnergy.from_pose_prior(prior)
    q = torch.randn(body.pose_dim) * 0.3
    assert torch.allclose(e.jacobian(body.pose_dim), torch.func.jacfwd(e.residuals)(q), atol=1e-6)


def test_prior_energy_equals_the_priors_own_mahalanobis(body, prior):
    e = PosePriorEnergy.from_pose_prior(prior)
    q = torch.randn(body.pose_dim) * 0.3
    theirs = float(prior(q[None])[0])
    # An independent computation from the covariance stored in the asset.
    with np.load(REPO_ROOT / "hcap" / "assets" / "pose_prior_cmu.npz", allow_pickle=False) as z:
        cov, mean, first = z["covariance"], z["mean"], int(z["first_joint"])
    x = q.double().numpy()[3 + 3 * first:] - mean
    maha = float(x @ np.linalg.solve(cov, x))
    assert math.isclose(float(e(q)), maha, rel_tol=2e-3)
    assert math.isclose(theirs, maha, rel_tol=2e-3)


# -- kinematics and Jacobians ---------------------------------------------------------------------
def test_doubling_fk_equals_the_body_fk(body):
    from hcap.body.lbs import forward_kinematics

    q = torch.randn(3, body.pose_dim) * 0.4
    R = axis_angle_to_matrix(q[:, 3:].reshape(3, -1, 3))
    a = forward_kinematics(R, body.rest_joints, body.parents, q[:, :3])
    b = forward_kinematics_by_doubling(R, body.rest_joints, body.parents, q[:, :3])
    assert torch.allclose(a, b, atol=1e-6)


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


def test_skinning_jacobian_equals_jacfwd(body):
    torch.manual_seed(0)
    vidx = torch.arange(0, body.num_vertices, 7)
    sj = SkinningJacobian(body, vidx)
    q = torch.randn(body.pose_dim) * 0.4
    q[3:6] = torch.tensor([3.0, 0.2, -0.1])
    q[9:12] = 1e-6                                                 # a joint near rest: the Taylor branch
    v, d = sj(q)
    # The one-pose float64 path (_plain_transforms) and the batched torch one agree.
    for plain, batched in zip(sj.transforms(q), (x[0] for x in pose_transforms(body, q[None]))):
        assert torch.allclose(plain, batched, atol=1e-6)
    ref_v = body(q[None]).vertices[0, vidx]
    ref_d = torch.func.jacfwd(lambda x: body(x[None]).vertices[0, vidx])(q)
    assert torch.allclose(v, ref_v, atol=1e-5)
    assert torch.allclose(d, ref_d, atol=2e-5)


def test_sparse_posing_equals_the_dense_design_and_the_model(body):
    # SkinningJacobian.posed multiplies the CSR design matrix for a plain pose and the dense one
    # under autograd: both must pose the body as the model itself does.
    torch.manual_seed(1)
    vidx = torch.arange(0, body.num_vertices, 3)
    sj = SkinningJacobian(body, vidx)
    design_all = sparse_design(body.skin_weights, body.rest_vertices)
    for _ in range(5):
        q = torch.randn(body.pose_dim) * 0.5
        ref = body(q[None]).vertices[0]
        A_flat = sj.transforms(q)[3].transpose(-1, -2).reshape(-1, 3)
        for design, rows in ((None, vidx), (design_all, slice(None))):
            sparse = sj.posed(q, design)
            dense = (sj.phi if design is None else design[0]) @ A_flat
            assert sparse.is_contiguous() and sparse.shape == dense.shape
            assert torch.allclose(sparse, dense, rtol=0, atol=1e-6)
            assert torch.allclose(sparse, ref[rows], atol=1e-5)
        qg = q.clone().requires_grad_(True)          # the autograd path: the dense product, differentiable
        sj.posed(qg).sum().backward()
        assert qg.grad is not None and torch.isfinite(qg.grad).all()


@pytest.mark.parametrize("tangent_weight", [1.0, 0.3, 0.0])
def test_chain_and_autograd_jacobians_give_the_same_step(body, prior, clip, tangent_weight):
    cam = Camera.load(clip / "intrinsics.json")
    q_gt = np.load(clip / "gt_pose.npz")["q_camera"]
    seg = segment_person(cv2.imread(str(clip / "depth" / "000005.png"), cv2.IMREAD_UNCHANGED), cam)
    out = []
    for jac in ("chain", "autograd"):
        cfg = TrackConfig(jacobian=jac, iterations=1, max_iterations=1, data_tangent_weight=tangent_weight)
        tr = BodyTracker(body, cam, PosePriorEnergy.from_pose_prior(prior), cfg)
        out.append(tr.fit_frame(seg, q_gt[4] + 0.02, q_gt[3]).q)
    assert np.abs(out[0] - (q_gt[4] + 0.02)).max() > 1e-3          # the step moved
    assert np.allclose(out[0], out[1], atol=2e-4)


def test_visibility_hides_an_arm_behind_the_torso():
    cam = Camera.from_focal(262.5, (320, 240))
    xs, ys = np.meshgrid(np.linspace(-0.2, 0.2, 15), np.linspace(-0.3, 0.3, 20))
    torso = np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, 3.0)], 1)
    arm_behind = torso[::7] + [0.0, 0.0, 0.15]
    arm_side = torso[::7] + [0.5, 0.0, 0.0]
    P = np.vstack([torso, arm_behind, arm_side])
    N = np.tile([0.0, 0.0, -1.0], (len(P), 1))
    vis = visible_vertices(P, N, cam)
    n_t, n_b = len(torso), len(arm_behind)
    assert vis[:n_t].all() and not vis[n_t:n_t + n_b].any() and vis[n_t + n_b:].all()
    N[:n_t] *= -1                                # back-facing points are never visible
    assert not visible_vertices(P, N, cam)[:n_t].any()


def test_visibility_of_occluder_rows_equals_visibility_of_those_points(body):
    # The tracker passes its vertex subset as rows of the whole mesh (point_rows): the cells are then
    # looked up, and the answer must be the one for the points themselves.
    cam = Camera.from_focal(262.5, (320, 240))
    q = torch.zeros(body.pose_dim)
    q[:3] = torch.tensor([0.0, 0.0, 3.0]) - body.rest_joints[0]
    q[3:6] = torch.tensor([0.0, 2.5, 0.0])                       # turned: one side hides the other
    verts = body(q[None]).vertices[0].numpy().astype(np.float64)
    normals = vertex_normals(torch.from_numpy(verts).float(), body.faces).numpy()
    rows = np.arange(0, len(verts), 3)
    plain = visible_vertices(verts[rows], normals[rows], cam, occluders=verts)
    looked_up = visible_vertices(verts[rows], normals[rows], cam, occluders=verts, point_rows=rows)
    assert 0.2 < plain.mean() < 0.8                              # some hidden, some seen
    assert np.array_equal(plain, looked_up)


def test_facing_rotation_and_world_frame():
    from hcap.body.depth import FloorPlane

    R = axis_angle_to_matrix(torch.tensor(facing_camera_rotation(np.array([0.0, -1, 0]), np.array([0.5, 0.2, 3.0])))).numpy()
    assert np.allclose(R @ [0, 1, 0], [0, -1, 0], atol=1e-9)     # model up -> camera up
    front = R @ [0, 0, 1]
    assert front[2] < -0.98                                        # faces back at the camera
    floor = FloorPlane(np.array([0.0, -np.cos(0.2), -np.sin(0.2)]), 1.1)
    M = world_from_camera(floor)
    on_floor = -1.1 * floor.normal + np.array([0.3, 0.0, 0.0])
    assert abs((M @ np.append(on_floor, 1))[1]) < 1e-9             # the floor is y = 0
    assert np.allclose(M[:3, :3] @ M[:3, :3].T, np.eye(3))


# -- tracking against ground truth ----------------------------------------------------------------
def test_first_frame_from_rest_pose_finds_the_person(body, prior, clip):
    cam = Camera.load(clip / "intrinsics.json")
    gt = np.load(clip / "gt_joints.npy")
    seg = segment_person(cv2.imread(str(clip / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED), cam)
    tr = BodyTracker(body, cam, PosePriorEnergy.from_pose_prior(prior))
    q0 = tr.initial_pose(seg)
    start = mpjpe(tr.joints(q0[None]), gt[:1]).mean_mm
    fit = tr.fit_frame(seg)
    got = mpjpe(tr.joints(fit.q[None]), gt[:1])
    assert got.mean_mm < 45.0 and got.mean_mm < start / 2
    # The torso and legs, which the camera sees well, are within a few centimetres.
    core = [body.joint_index(n) for n in ("Hips", "Spine1", "Neck", "LeftUpLeg", "RightUpLeg", "LeftLeg", "RightLeg")]
    assert got.per_joint_mm[core].max() < 60.0


def test_short_clip_tracks_to_ground_truth(body, prior, clip):
    cam = Camera.load(clip / "intrinsics.json")
    gt = np.load(clip / "gt_joints.npy")
    files = sorted((clip / "depth").glob("*.png"))
    segs, floor = [], None
    for f in files:
        s = segment_person(cv2.imread(str(f), cv2.IMREAD_UNCHANGED), cam, floor=floor)
        floor = s.floor
        segs.append(s)
    tr = BodyTracker(body, cam, PosePriorEnergy.from_pose_prior(prior)).fit(segs)
    res = mpjpe(tr.joints(tr.poses_), gt, body.joint_names)
    assert res.mean_mm < 40.0, res.mean_mm
    assert res.per_frame_mm[1:].max() < 60.0           # it does not lose the person on the way
    assert all(f.iterations >= TrackConfig().iterations for f in tr.fits_[1:])


@pytest.mark.slow
@pytest.mark.parametrize("rel", ["mocap/cmu_3dsmax/bvh11_131_03.bvh", "mocap/cmu_daz/salsa_27.bvh",
                                 "mocap/cmu_daz/martial_08.bvh", "mocap/cmu_daz/indian_14.bvh",
                                 "mocap/cmu_mb/fairmotion_01_01.bvh"])
def test_held_out_clips_meet_the_accuracy_target(rel, shared_data, tmp_path):
    """The issue's target: MPJPE <= 30 mm on 320x240 renders of CMU clips not used for the prior."""
    bvh = shared_data(rel)
    # One second in: the DAZ and MotionBuilder files open with a T-pose frame that jumps to the motion.
    synthesize(bvh, tmp_path, frames=90, config=SynthConfig(size=(320, 240), start=120))
    track_folder(tmp_path / "depth", tmp_path / "intrinsics.json", tmp_path / "out")
    res = evaluate_files(tmp_path / "out" / "joints.npy", tmp_path / "gt_joints.npy")
    logging.getLogger(__name__).info("%s: MPJPE %.1f mm", rel, res.mean_mm)
    assert res.mean_mm <= 30.0, f"{rel}: MPJPE {res.mean_mm:.1f} mm"


# -- a take's frames segmented in a worker process ----------------------------------------------------
def _same_segment(a, b):
    if a is None or b is None:
        return a is b
    return (all(np.array_equal(getattr(a, k), getattr(b, k), equal_nan=True)
                for k in ("mask", "points", "pixels", "normals", "contour", "head_center", "up", "depth_m"))
            and (a.floor is None) == (b.floor is None)
            and (a.floor is None or np.array_equal(a.floor.normal, b.floor.normal) and a.floor.offset == b.floor.offset))


def test_segment_worker_gives_the_frames_of_segment_take(clip, tmp_path):
    cam = Camera.load(clip / "intrinsics.json")
    files = sorted((clip / "depth").glob("*.png"))
    nobody = tmp_path / "nobody.png"                        # a valid frame without a person: a wall at 4 m
    cv2.imwrite(str(nobody), np.full((240, 320), 4000, np.uint16))
    take = files[:5] + [nobody] + files[5:8]
    in_turn = list(segment_take(take, cam))
    with SegmentWorker(take, cam, ahead=2) as worker:
        worked = list(worker)
    assert [f.index for f in worked] == [f.index for f in in_turn] == list(range(len(take)))
    assert in_turn[5].segment is None and isinstance(in_turn[5].no_person, NoPersonError)
    assert "no person" in str(in_turn[5].no_person) and "nobody.png" in str(in_turn[5].no_person)
    assert [str(f.no_person) for f in worked] == [str(f.no_person) for f in in_turn]
    assert type(worked[5].no_person) is NoPersonError                  # (it crossed the pipe as itself)
    assert all(_same_segment(a.segment, b.segment) for a, b in zip(worked, in_turn))
    assert in_turn[4].segment.floor is not None             # a floor was found (and then held)
    # some frames, and a given floor and previous segment, as a resumed run passes them
    part = list(SegmentWorker(take, cam, floor=in_turn[1].segment.floor, previous=in_turn[1].segment, frames=range(2, 5)))
    assert [f.index for f in part] == [2, 3, 4]
    assert all(_same_segment(a.segment, b.segment) for a, b in zip(part, in_turn[2:5]))


def test_segment_take_reads_frames_in_the_order_given(clip):
    # hcap body track's later passes read the take backwards and in other orders: each frame is cut
    # with the segment of the frame read before it.
    cam = Camera.load(clip / "intrinsics.json")
    files = sorted((clip / "depth").glob("*.png"))[:5]
    got = list(segment_take(files, cam, frames=[3, 1, 2]))
    assert [f.index for f in got] == [3, 1, 2]
    raw = lambda k: cv2.imread(str(files[k]), cv2.IMREAD_UNCHANGED)
    s3 = segment_person(raw(3), cam)
    s1 = segment_person(raw(1), cam, floor=s3.floor, previous=s3)
    s2 = segment_person(raw(2), cam, floor=s3.floor, previous=s1)
    assert all(_same_segment(a.segment, b) for a, b in zip(got, (s3, s1, s2)))


def test_segment_worker_started_before_its_take_is_known(clip):
    # hcap capture starts the worker's process first and hands it the take at pass 1.
    cam = Camera.load(clip / "intrinsics.json")
    files = sorted((clip / "depth").glob("*.png"))[:4]
    with SegmentWorker() as worker:
        with pytest.raises(RuntimeError, match="submit"):
            next(worker)
        with pytest.raises(TypeError, match="camera"):
            worker.submit(files, None)
        got = list(worker.submit(files, cam))
        with pytest.raises(RuntimeError, match="one take"):
            worker.submit(files, cam)
    assert all(_same_segment(a.segment, b.segment) for a, b in zip(got, segment_take(files, cam), strict=True))


def test_segment_worker_raises_a_bad_frame_after_the_frames_before_it(clip, tmp_path):
    cam = Camera.load(clip / "intrinsics.json")
    files = sorted((clip / "depth").glob("*.png"))
    bad = tmp_path / "000003.png"
    bad.write_bytes(b"not a png")
    worker = SegmentWorker(files[:3] + [bad] + files[3:6], cam)
    got = [next(worker).index for _ in range(3)]
    with pytest.raises(InputError, match=r"000003\.png.*could not be decoded"):
        next(worker)
    assert got == [0, 1, 2]
    with pytest.raises(StopIteration):                     # closed after the error
        next(worker)


def test_segment_worker_that_dies_is_an_error_not_a_hang(clip):
    cam = Camera.load(clip / "intrinsics.json")
    files = sorted((clip / "depth").glob("*.png"))
    worker = SegmentWorker(files, cam, ahead=1)
    next(worker)
    worker._process.kill()
    with pytest.raises(RuntimeError, match="worker stopped.*__main__"):
        for _ in files:
            next(worker)


# -- CLI ------------------------------------------------------------------------------------------
def _small_clip(tmp_path, shared_data, frames=6, size=(160, 120)):
    bvh = shared_data(HELD_OUT_3DSMAX)
    d = tmp_path / "clip"
    synthesize(bvh, d, frames=frames, config=SynthConfig(size=size))
    cfg = tmp_path / "fast.toml"
    cfg.write_text("first_iterations = 12\n")
    return d, cfg


def test_cli_track_writes_outputs_and_eval_reads_them(tmp_path, shared_data, capsys, body):
    from hcap.body.bvh import read_bvh

    d, cfg = _small_clip(tmp_path, shared_data)
    out = tmp_path / "out"
    rc = main(["body", "track", str(d / "depth"), "--intrinsics", str(d / "intrinsics.json"), "--out", str(out),
               "--config", str(cfg)])
    assert rc == 0
    joints = np.load(out / "joints.npy")
    assert joints.shape == (6, body.num_joints, 3) and joints.dtype == np.float32
    with np.load(out / "pose.npz", allow_pickle=False) as z:
        assert z["q"].shape == (6, body.pose_dim)
        assert z["tracked"].all() and z["head_center"].shape == (6, 3)
        assert list(z["joint_names"]) == body.joint_names
        q = z["q"]
        M = z["world_from_camera"]
    # joints.npy is the body posed by pose.npz, in depth-camera space.
    assert np.allclose(body(torch.from_numpy(q).float()).joints.numpy(), joints, atol=1e-5)
    # The head centre P_depth lies near the tracked head joint.
    with np.load(out / "pose.npz", allow_pickle=False) as z:
        assert np.median(np.linalg.norm(z["head_center"] - joints[:, body.joint_index("Head")], axis=1)) < 0.15
    # motion.bvh reads back with every frame and joint, and its hips follow the tracked root in the floor frame.
    bvh = read_bvh(out / "motion.bvh")
    assert bvh.num_frames == 6 and bvh.names == body.joint_names
    hips_world = (joints[:, 0] @ M[:3, :3].T + M[:3, 3]) * 100.0
    assert np.allclose(bvh.global_positions()[:, 0], hips_world, atol=0.5)
    assert not (out / "track_checkpoint.npz").exists()
    capsys.readouterr()
    rc = main(["body", "eval", str(out / "joints.npy"), str(d / "gt_joints.npy"), "--out", str(tmp_path / "e.json")])
    printed = capsys.readouterr().out
    assert rc == 0 and printed.startswith("MPJPE ")
    res = json.loads((tmp_path / "e.json").read_text())
    direct = mpjpe(joints, np.load(d / "gt_joints.npy"))
    assert math.isclose(res["mpjpe_mm"], direct.mean_mm, rel_tol=1e-6)
    assert f"{direct.mean_mm:.1f}" in printed and len(res["per_joint_mm"]) == body.num_joints


def _same_outputs(out_a, out_b):
    """Two runs' outputs agree bit for bit: joints and every array of pose.npz."""
    assert np.array_equal(np.load(out_a / "joints.npy"), np.load(out_b / "joints.npy"))
    with np.load(out_a / "pose.npz") as a, np.load(out_b / "pose.npz") as b:
        assert set(a.files) == set(b.files)
        for k in a.files:
            assert np.array_equal(a[k], b[k], equal_nan=a[k].dtype.kind == "f"), k


@pytest.mark.parametrize("realtime", [False, True])
def test_cli_track_resumes_after_an_interruption(realtime, tmp_path, shared_data, caplog):
    """In the default run and in --realtime (its depth read by a worker process, from the saved silhouette)."""
    # At 320x240 (the person has more points than TrackConfig.n_points: each frame's are drawn at random)
    d, cfg = _small_clip(tmp_path, shared_data, frames=6, size=(320, 240))
    frames = sorted((d / "depth").glob("*.png"))
    good = frames[4].read_bytes()
    frames[4].write_bytes(b"not a png")           # the run stops here with a clear error ...
    out = tmp_path / "out"
    with pytest.raises(InputError, match="frame 4 could not be decoded"):
        track_folder(d / "depth", d / "intrinsics.json", out, config_path=cfg, checkpoint_every=2, realtime=realtime)
    assert (out / "track_checkpoint.npz").exists() and not (out / "joints.npy").exists()
    frames[4].write_bytes(good)                   # ... and, repaired, resumes from its last finished frame
    with caplog.at_level(logging.INFO, logger="hcap.body.tracking"):
        track_folder(d / "depth", d / "intrinsics.json", out, config_path=cfg, checkpoint_every=2, realtime=realtime)
    assert any("resuming from frame 4 of 6" in r.getMessage() for r in caplog.records)
    track_folder(d / "depth", d / "intrinsics.json", tmp_path / "fresh", config_path=cfg, realtime=realtime)
    # the uninterrupted run's result exactly: the tracker's sampling, its re-seeding schedule and the
    # previous frame's silhouette were saved with the poses
    _same_outputs(out, tmp_path / "fresh")


def test_cli_track_reports_per_frame_the_pass_that_explains_the_depth_better(tmp_path, shared_data, body, prior):
    """passes: frames the first (forward) pass keeps are the forward-only run's, bit for bit; the
    frames a later pass took are explained better by its pose than by the forward one."""
    d, cfg = _small_clip(tmp_path, shared_data, frames=8)
    fwd_cfg = tmp_path / "forward.toml"
    cfg.write_text(cfg.read_text() + "refine_iterations = 0\n")   # (it would mix each frame's neighbours in)
    fwd_cfg.write_text(cfg.read_text() + "passes = 1\n")
    track_folder(d / "depth", d / "intrinsics.json", tmp_path / "fwd", config_path=fwd_cfg)
    info = track_folder(d / "depth", d / "intrinsics.json", tmp_path / "both", config_path=cfg)
    with np.load(tmp_path / "fwd" / "pose.npz") as a, np.load(tmp_path / "both" / "pose.npz") as b:
        q_fwd, q_both, which, which_fwd = a["q_per_frame"], b["q_per_frame"], b["pass_index"], a["pass_index"]
    assert not which_fwd.any() and set(which.tolist()) <= set(range(TrackConfig().passes))
    assert info["from_later_passes"] == [int((which == p).sum()) for p in range(1, TrackConfig().passes)]
    back = which > 0
    assert 0 < back.sum() < len(back), which              # the first and a later pass win frames on this clip
    assert np.array_equal(q_both[~back], q_fwd[~back])
    assert not np.allclose(q_both[back], q_fwd[back])
    cam = Camera.load(d / "intrinsics.json")
    tr = BodyTracker(body, cam, PosePriorEnergy.from_pose_prior(prior), load_config(TrackConfig, cfg))
    files = sorted((d / "depth").glob("*.png"))
    floor = segment_person(cv2.imread(str(files[0]), cv2.IMREAD_UNCHANGED), cam).floor
    for i in np.flatnonzero(back):
        seg = segment_person(cv2.imread(str(files[i]), cv2.IMREAD_UNCHANGED), cam, floor=floor)
        assert tr.choose_pose(seg, [q_fwd[i], q_both[i]], key=i) == 1, i


@pytest.mark.parametrize("stage", ["pass", "refine"])
def test_cli_track_resumes_in_a_later_stage(stage, tmp_path, shared_data, caplog, monkeypatch):
    """A run interrupted (Ctrl-C) in its second, backward pass or in the refinement resumes there,
    not from frame 0, and gives the uninterrupted run's result."""
    import hcap.body.tracking as tracking

    d, cfg = _small_clip(tmp_path, shared_data, frames=6, size=(320, 240))
    track_folder(d / "depth", d / "intrinsics.json", tmp_path / "whole", config_path=cfg)
    # (a frame's refinement refines every pass's pose: one refine_candidates call a frame)
    owner, name = (tracking.TrackingPass, "step") if stage == "pass" else (tracking.BodyTracker, "refine_candidates")
    original, calls = getattr(owner, name), []

    def interrupted(self, *args, **kwargs):
        calls.append(1)
        if len(calls) == 4:
            raise KeyboardInterrupt
        return original(self, *args, **kwargs)

    out = tmp_path / "out"
    monkeypatch.setattr(owner, name, interrupted)
    with pytest.raises(KeyboardInterrupt):
        track_folder(d / "depth", d / "intrinsics.json", out, config_path=cfg, checkpoint_every=1)
    resumed_calls = []

    def counted(self, *args, **kwargs):
        resumed_calls.append(1)
        return original(self, *args, **kwargs)

    monkeypatch.setattr(owner, name, counted)
    expected_index = 1 if stage == "pass" else TrackConfig().passes   # the refinement follows the passes
    with np.load(out / "track_checkpoint.npz") as z:
        assert int(z["pass_index"]) == expected_index and int(z["pass_done"]) == 3 and len(z["q"]) == 6
    with caplog.at_level(logging.INFO, logger="hcap.body.tracking"):
        track_folder(d / "depth", d / "intrinsics.json", out, config_path=cfg, checkpoint_every=1)
    passes = TrackConfig().passes
    message = f"resuming pass 2 of {passes} after 3 of its frames" if stage == "pass" else "resuming the refinement after 3"
    assert any(message in r.getMessage() for r in caplog.records)
    # Only what was left is done again: pass 2's frames 2-0 and the six of each pass after it, or the
    # refinement's frames 3-5.
    assert len(resumed_calls) == (3 + 6 * (passes - 2) if stage == "pass" else 3), len(resumed_calls)
    _same_outputs(out, tmp_path / "whole")


def test_cli_track_restarts_from_an_unusable_checkpoint(tmp_path, shared_data, caplog):
    """A truncated or incomplete checkpoint (a run killed mid-write where renames are not atomic, a
    file from another version) is warned about by name and the run starts afresh: never a zipfile
    traceback, never a resume from half a state."""
    d, cfg = _small_clip(tmp_path, shared_data, frames=4)
    fresh = tmp_path / "fresh"
    track_folder(d / "depth", d / "intrinsics.json", fresh, config_path=cfg)
    expected = np.load(fresh / "joints.npy")
    # A real checkpoint: a run stopped by a broken frame 3 after checkpointing frames 0-2.
    frames = sorted((d / "depth").glob("*.png"))
    good = frames[3].read_bytes()
    frames[3].write_bytes(b"not a png")
    with pytest.raises(InputError):
        track_folder(d / "depth", d / "intrinsics.json", tmp_path / "stopped", config_path=cfg, checkpoint_every=1)
    frames[3].write_bytes(good)
    real = tmp_path / "stopped" / "track_checkpoint.npz"
    with np.load(real, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    assert len(arrays["q"]) == 3 and arrays["sequence_history"].shape == (2, arrays["q"].shape[1])
    assert arrays["previous_mask"].shape == (120, 160) and arrays["sequence_recent"].shape == (3, 4)
    broken = {
        "truncated": lambda p: p.write_bytes(real.read_bytes()[: real.stat().st_size // 2]),
        "incomplete": lambda p: np.savez(p, **{k: v for k, v in arrays.items() if k != "energy"}),
        # (a checkpoint of session 11's version, before the sequence's state was saved)
        "earlier version": lambda p: np.savez(p, **{k: v for k, v in arrays.items() if k != "sequence_recent"}),
        "ragged": lambda p: np.savez(p, **{**arrays, "q": arrays["q"][:2]}),
        "bad history": lambda p: np.savez(p, **{**arrays, "sequence_history": arrays["sequence_history"][:, :5]}),
        "bad recent": lambda p: np.savez(p, **{**arrays, "sequence_recent": arrays["sequence_recent"][:, :3]}),
        "bad sampling": lambda p: np.savez(p, **{**arrays, "sequence_sampling": np.array('{"bit_generator": "MT"}')}),
        "mask of another size": lambda p: np.savez(p, **{**arrays, "previous_mask": arrays["previous_mask"][:60]}),
    }
    for name, write in broken.items():
        out = tmp_path / name
        out.mkdir()
        ckpt = out / "track_checkpoint.npz"
        write(ckpt)
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="hcap.body.tracking"):
            track_folder(d / "depth", d / "intrinsics.json", out, config_path=cfg)
        warned = [r.getMessage() for r in caplog.records if "starting from frame 0" in r.getMessage()]
        assert len(warned) == 1 and str(ckpt) in warned[0], (name, warned)
        assert np.allclose(np.load(out / "joints.npy"), expected, atol=1e-6), name
        assert not ckpt.exists()


def test_passes_chosen_over_the_take_make_no_frame_by_frame_comparison(tmp_path, shared_data, monkeypatch):
    """With every pass's pose refined and the passes chosen over the take (the defaults), a later
    pass's fit is not compared with the pose reported so far (choose_pose): the choice over the take
    replaces those poses.  The result is the one the comparisons gave."""
    import hcap.body.tracking as tracking

    d, cfg = _small_clip(tmp_path, shared_data, frames=6)
    calls = []
    choose = tracking.BodyTracker.choose_pose
    monkeypatch.setattr(tracking.BodyTracker, "choose_pose", lambda self, *a, **k: calls.append(1) or choose(self, *a, **k))
    track_folder(d / "depth", d / "intrinsics.json", tmp_path / "plain", config_path=cfg)
    assert not calls
    step = tracking.TrackingPass.step
    monkeypatch.setattr(tracking.TrackingPass, "step", lambda self, *a: step(self, *a[:4], True))
    track_folder(d / "depth", d / "intrinsics.json", tmp_path / "compared", config_path=cfg)
    assert len(calls) == 6 * (TrackConfig().passes - 1)
    _same_outputs(tmp_path / "plain", tmp_path / "compared")


def test_track_folder_and_body_tracker_fit_report_the_same_poses(tmp_path, shared_data, body, prior):
    """The library's whole-take fit and ``hcap body track`` run the same passes and refinement (every
    pass's pose refined, the chosen pass recorded): the same poses and pass per frame."""
    d, cfg = _small_clip(tmp_path, shared_data, frames=6)
    track_folder(d / "depth", d / "intrinsics.json", tmp_path / "out", config_path=cfg)
    cam = Camera.load(d / "intrinsics.json")
    config = load_config(TrackConfig, cfg)
    segs, seg, floor = [], None, None
    for f in sorted((d / "depth").glob("*.png")):
        seg = segment_person(cv2.imread(str(f), cv2.IMREAD_UNCHANGED), cam, config.depth, floor=floor, previous=seg)
        floor = seg.floor if floor is None else floor
        segs.append(seg)
    tr = BodyTracker(body, cam, PosePriorEnergy.from_pose_prior(prior), config).fit(segs)
    with np.load(tmp_path / "out" / "pose.npz") as z:
        assert np.allclose(z["q_per_frame"], tr.poses_, atol=1e-9)
        assert np.array_equal(z["pass_index"], tr.pass_index_) and len(set(tr.pass_index_.tolist())) > 1


def test_cli_track_runs_torch_on_the_threads_asked_and_restores_them(tmp_path, shared_data, monkeypatch):
    import hcap.body.tracking as tracking

    d, cfg = _small_clip(tmp_path, shared_data, frames=2)
    seen, real = [], tracking.track_folder

    def recording(*args, **kwargs):
        seen.append(torch.get_num_threads())
        return real(*args, **kwargs)

    monkeypatch.setattr(tracking, "track_folder", recording)
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        for extra, expected in (([], 1), (["--threads", "2"], 2)):
            rc = main(["body", "track", str(d / "depth"), "--intrinsics", str(d / "intrinsics.json"), "--config",
                       str(cfg), "--passes", "1", "--out", str(tmp_path / f"o{expected}"), *extra])
            assert rc == 0 and seen[-1] == expected and torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
    assert (tmp_path / "o1" / "joints.npy").is_file()


@pytest.mark.parametrize("settings", ["", "refine_every_pass = false\n"])
def test_cli_track_a_take_that_starts_before_the_person_is_in_view(settings, tmp_path, shared_data, body, prior):
    """Frames before the first person (a take started on the empty room) hold the pose its first
    frame reports, not tracked; the frames from it on are those of the take started there (with the
    refinement of every pass's pose and with that of the reported pose only)."""
    d, cfg = _small_clip(tmp_path, shared_data, frames=6)
    cfg.write_text(cfg.read_text() + settings)
    files = sorted((d / "depth").glob("*.png"))
    later = tmp_path / "from2"
    later.mkdir()
    for f in files[2:]:
        shutil.copy(f, later / f.name)
    for f in files[:2]:
        cv2.imwrite(str(f), np.full((120, 160), 3000, np.uint16))   # a wall at 3 m, nobody
    track_folder(d / "depth", d / "intrinsics.json", tmp_path / "all", config_path=cfg)
    track_folder(later, d / "intrinsics.json", tmp_path / "late", config_path=cfg)
    with np.load(tmp_path / "all" / "pose.npz") as a, np.load(tmp_path / "late" / "pose.npz") as b:
        assert a["tracked"].tolist() == [False, False, True, True, True, True]
        assert np.array_equal(a["q_per_frame"][2:], b["q_per_frame"])
        assert np.array_equal(a["q_per_frame"][0], b["q_per_frame"][0]) and np.array_equal(a["q_per_frame"][1], b["q_per_frame"][0])
        assert np.isnan(a["head_center"][:2]).all() and np.isfinite(a["q"]).all()
        q_cli = a["q_per_frame"]
    assert np.isfinite(np.load(tmp_path / "all" / "joints.npy")).all()
    # The library's whole-take fit holds them the same way.
    cam = Camera.load(d / "intrinsics.json")
    config = load_config(TrackConfig, cfg)
    segs = [f.segment for f in segment_take(files, cam, config.depth)]
    tr = BodyTracker(body, cam, PosePriorEnergy.from_pose_prior(prior), config).fit(segs)
    assert np.allclose(tr.poses_, q_cli, atol=1e-9) and [f.tracked for f in tr.fits_] == [False, False] + [True] * 4
    with pytest.raises(ValueError, match="no frame has a person"):
        BodyTracker(body, cam, PosePriorEnergy.from_pose_prior(prior), config).fit([None, None])


def test_cli_track_realtime_gives_the_live_trackers_poses(tmp_path, clip, body, prior, capsys):
    """--realtime: the forward tracker's own estimates, frame by frame (what hcap capture and the
    frame-rate benchmark run), with no refinement and no smoothing; it takes no other pass count."""
    from hcap.body.tracking import BodySequence

    out = tmp_path / "rt"
    assert main(["body", "track", str(clip / "depth"), "--intrinsics", str(clip / "intrinsics.json"), "--out", str(out),
                 "--realtime"]) == 0
    cam = Camera.load(clip / "intrinsics.json")
    seq = BodySequence(BodyTracker(body, cam, PosePriorEnergy.from_pose_prior(prior), TrackConfig()))
    live = [seq.step(f.segment).estimate for f in segment_take(sorted((clip / "depth").glob("*.png")), cam,
                                                                  TrackConfig().depth)]
    with np.load(out / "pose.npz") as z:
        assert np.array_equal(z["q_per_frame"], np.stack(live)) and np.array_equal(z["q"], z["q_per_frame"])
        assert not z["pass_index"].any()
    assert np.array_equal(np.load(out / "joints.npy"), seq.tracker.joints(np.stack(live)).astype(np.float32))
    capsys.readouterr()
    assert main(["body", "track", str(clip / "depth"), "--intrinsics", str(clip / "intrinsics.json"), "--out",
                 str(tmp_path / "x"), "--realtime", "--passes", "3"]) == 1
    assert "--realtime tracks in one forward pass" in capsys.readouterr().err


def test_cli_track_picks_the_depth_files_of_a_real_kinect_folder(tmp_path, shared_data, capsys):
    """The real Kinect v1 frame of five people sits beside its colour image: the whole folder is
    refused naming the colour file, --pattern picks the depth, and the nearest person is posed (the
    head joint by the head the segmentation found, the model within a few cm of the depth)."""
    d = shared_data("depth/kinect_v1_five_people")
    K = tmp_path / "kinect.json"
    Camera(np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]]), size=(640, 480)).save(K)
    assert main(["body", "track", str(d), "--intrinsics", str(K), "--out", str(tmp_path / "all")]) == 1
    assert "five_people_rgb.png" in capsys.readouterr().err
    out = tmp_path / "depth"
    assert main(["body", "track", str(d), "--pattern", "*depth*", "--intrinsics", str(K), "--out", str(out)]) == 0
    with np.load(out / "pose.npz") as z:
        head = np.load(out / "joints.npy")[0, list(z["joint_names"]).index("Head")]
        assert z["tracked"].all() and z["frames"].tolist() == ["five_people_depth_mm.png"]
        assert np.linalg.norm(head - z["head_center"][0]) < 0.15 and z["icp_rms_m"][0] < 0.06


def test_cli_bad_input(tmp_path, shared_data, capsys):
    d, cfg = _small_clip(tmp_path, shared_data, frames=2)
    wrong = tmp_path / "wrong.json"
    Camera.from_focal(525.0, (640, 480)).save(wrong)
    rc = main(["body", "track", str(d / "depth"), "--intrinsics", str(wrong), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 1 and "depth image is 160x120 but the intrinsics are for 640x480" in err
    rc = main(["body", "track", str(d / "depth"), "--intrinsics", str(d / "intrinsics.json"), "--passes", "0",
               "--out", str(tmp_path / "o0")])
    assert rc == 1 and "--passes" in (err := capsys.readouterr().err) and "whole number >= 1, got 0" in err
    rc = main(["body", "track", str(d / "depth"), "--intrinsics", str(d / "intrinsics.json"), "--threads", "0",
               "--out", str(tmp_path / "t0")])
    assert rc == 1 and "--threads" in (err := capsys.readouterr().err) and "whole number >= 1, got 0" in err
    # Depth saved as float metres (a 32-bit float TIFF) is refused with the fix named.
    fdir = tmp_path / "float"
    fdir.mkdir()
    cv2.imwrite(str(fdir / "0.tiff"), np.full((120, 160), 2.5, np.float32))
    rc = main(["body", "track", str(fdir), "--intrinsics", str(d / "intrinsics.json"), "--out", str(tmp_path / "o2")])
    assert rc == 1 and "metres" in capsys.readouterr().err
    # All-zero frames and frames with no person.
    for name, img in (("zero", np.zeros((120, 160), np.uint16)), ("empty", np.full((120, 160), 3000, np.uint16))):
        zd = tmp_path / name
        zd.mkdir()
        cv2.imwrite(str(zd / "0.png"), img)
        rc = main(["body", "track", str(zd), "--intrinsics", str(d / "intrinsics.json"), "--out", str(tmp_path / name / "o")])
        msg = capsys.readouterr().err
        assert rc == 1 and ("all pixels are 0" in msg if name == "zero" else "no person found" in msg)
    # Re-seeding limbs the body does not have, or joints that do not start a limb: the config file named.
    for limbs, words in ((["Foo"], "has no joint 'Foo'"), (["Head"], "'Head' does not start a limb")):
        bad = tmp_path / f"limbs_{limbs[0]}.toml"
        bad.write_text(f"reseed_limbs = {json.dumps(limbs)}\n")
        rc = main(["body", "track", str(d / "depth"), "--intrinsics", str(d / "intrinsics.json"), "--config", str(bad),
                   "--out", str(tmp_path / "o3")])
        msg = capsys.readouterr().err
        assert rc == 1 and str(bad) in msg and words in msg


def test_eval_bad_input(tmp_path, capsys):
    a = tmp_path / "a.npy"
    b = tmp_path / "b.npy"
    np.save(a, np.zeros((5, 31, 3), np.float32))
    np.save(b, np.zeros((4, 31, 3), np.float32))
    assert main(["body", "eval", str(a), str(b)]) == 1
    assert "same frames and joints" in capsys.readouterr().err
    bad = np.zeros((5, 31, 3), np.float32)
    bad[1, 2, 0] = np.nan
    np.save(b, bad)
    assert main(["body", "eval", str(a), str(b)]) == 1
    assert "NaN" in capsys.readouterr().err
    assert main(["body", "eval", str(a), str(tmp_path / "missing.npy")]) == 1
    assert "file not found" in capsys.readouterr().err


def test_recovery_refit_keeps_the_better_fit(body, prior, clip):
    cam = Camera.load(clip / "intrinsics.json")
    q_gt = np.load(clip / "gt_pose.npz")["q_camera"]
    seg = segment_person(cv2.imread(str(clip / "depth" / "000006.png"), cv2.IMREAD_UNCHANGED), cam)
    tr = BodyTracker(body, cam, PosePriorEnergy.from_pose_prior(prior), TrackConfig(recover_factor=1.0, recover_iterations=6))
    # A bad warm start: both arms swung far off.
    q_bad = q_gt[5].copy()
    for name in ("LeftArm", "RightArm"):
        j = body.joint_index(name)
        q_bad[3 + 3 * j: 6 + 3 * j] += [0.0, 0.0, 1.2]
    plain = tr.fit_frame(seg, q_bad, q_bad)
    kept = tr.track_frame(seg, q_bad, q_bad, reference_rms_m=1e-3)      # forces the refit
    assert kept.icp_rms_m <= plain.icp_rms_m + 1e-9
    assert tr.track_frame(seg, q_gt[5], q_gt[4], reference_rms_m=None).iterations >= 2   # no reference: no refit


# -- limb re-seeding ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def arm_out_frame(tmp_path_factory, shared_data):
    """One 320x240 render of the held-out indian_14 with the left arm held out from the body
    (source frame 812: the 18th frame of the 30 fps window from 740 that the tracker lost the arm in)."""
    out = tmp_path_factory.mktemp("arm_out")
    synthesize(shared_data("mocap/cmu_daz/indian_14.bvh"), out, frames=1, config=SynthConfig(size=(320, 240), start=812))
    return out


def test_reseeding_brings_back_a_lost_arm(body, prior, arm_out_frame):
    cam = Camera.load(arm_out_frame / "intrinsics.json")
    q_gt = np.load(arm_out_frame / "gt_pose.npz")["q_camera"][0]
    gt = np.load(arm_out_frame / "gt_joints.npy")[0]
    seg = segment_person(cv2.imread(str(arm_out_frame / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED), cam)
    pe = PosePriorEnergy.from_pose_prior(prior)
    tr = BodyTracker(body, cam, pe, TrackConfig())
    # The tracker's belief: the true pose but the left arm where the prior holds a lost arm (its mean).
    li = list(tr.config.reseed_limbs).index("LeftShoulder")
    limb = tr._limbs[li]
    q_lost = q_gt.copy()
    q_lost[limb.columns.numpy()] = limb.angles[0].numpy()
    hand = body.joint_index("LeftHand")

    def hand_error(q):
        return float(np.linalg.norm(tr.joints(q[None])[0, hand] - gt[hand]))

    plain = tr.fit_frame(seg, q_lost, q_lost)
    assert hand_error(plain.q) > 0.25                  # the plain fit keeps the arm lost (~47 cm off)
    assert tr.unexplained_points(tr.frame_data(seg), plain.q).mean() > tr.config.reseed_unexplained
    kept = tr.track_frame(seg, q_lost, q_lost)
    assert kept.reseed_tried and kept.reseeded == 1 + li
    assert hand_error(kept.q) < 0.05                   # back on the data (~1.4 cm)
    off = BodyTracker(body, cam, pe, TrackConfig(reseed_unexplained=0.0)).track_frame(seg, q_lost, q_lost)
    assert not off.reseed_tried and hand_error(off.q) > 0.25
    # A frame the pose explains is left alone.
    fine = tr.track_frame(seg, q_gt, q_gt)
    assert not fine.reseed_tried and hand_error(fine.q) < 0.05


def test_choose_pose_prefers_the_pose_the_depth_shows(body, prior, arm_out_frame):
    """The pose the depth shows beats one with the arm where a lost arm sits, in either order;
    choosing does not move the tracker's own sampling."""
    cam = Camera.load(arm_out_frame / "intrinsics.json")
    q_gt = np.load(arm_out_frame / "gt_pose.npz")["q_camera"][0]
    seg = segment_person(cv2.imread(str(arm_out_frame / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED), cam)
    tr = BodyTracker(body, cam, PosePriorEnergy.from_pose_prior(prior), TrackConfig())
    limb = tr._limbs[list(tr.config.reseed_limbs).index("LeftShoulder")]
    q_lost = q_gt.copy()
    q_lost[limb.columns.numpy()] = limb.angles[0].numpy()      # the arm at the prior's mean
    state = tr._rng.bit_generator.state
    assert tr.choose_pose(seg, [q_lost, q_gt], key=3) == 1
    assert tr.choose_pose(seg, [q_gt, q_lost], key=3) == 0
    assert tr._rng.bit_generator.state == state
    assert tr.choose_pose(seg, [q_lost]) == 0


def test_refined_candidates_score_the_true_arm_below_a_lost_one(body, prior, arm_out_frame):
    """Of two passes' poses, one with the arm where a lost arm sits, the refinement's scores favour
    the refined true one, in either order, and each refined pose is what refine() makes of it."""
    cam = Camera.load(arm_out_frame / "intrinsics.json")
    q_gt = np.load(arm_out_frame / "gt_pose.npz")["q_camera"][0]
    seg = segment_person(cv2.imread(str(arm_out_frame / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED), cam)
    pe = PosePriorEnergy.from_pose_prior(prior)

    def tracker():   # (refinements draw the frame's points from the tracker's generator: fresh ones)
        return BodyTracker(body, cam, pe, TrackConfig())

    tr = tracker()
    limb = tr._limbs[list(tr.config.reseed_limbs).index("LeftShoulder")]
    q_lost = q_gt.copy()
    q_lost[limb.columns.numpy()] = limb.angles[0].numpy()
    hand = body.joint_index("LeftHand")
    gt = np.load(arm_out_frame / "gt_joints.npy")[0]
    no_prev = [(None, None)] * 2
    qs, scores = tr.refine_candidates(seg, [q_lost, q_gt], no_prev, key=4)
    same = tracker()
    refined = [same.refine(seg, q_lost), same.refine(seg, q_gt)]
    assert int(np.argmin(scores)) == 1 and np.array_equal(qs[1], refined[1]) and np.array_equal(qs[0], refined[0])
    assert np.linalg.norm(tr.joints(qs[1][None])[0, hand] - gt[hand]) < 0.05
    assert np.linalg.norm(tr.joints(refined[0][None])[0, hand] - gt[hand]) > 0.15   # refined, still lost
    qs2, scores2 = tracker().refine_candidates(seg, [q_gt, q_lost], no_prev, key=4)
    assert int(np.argmin(scores2)) == 0 and np.linalg.norm(tr.joints(qs2[0][None])[0, hand] - gt[hand]) < 0.05
    qs1, scores1 = tracker().refine_candidates(seg, [q_lost], no_prev[:1])
    assert len(scores1) == 1 and np.isfinite(scores1[0]) and np.array_equal(qs1[0], tracker().refine(seg, q_lost))


def test_first_frame_reseeding_finds_the_limbs_the_rest_pose_left(body, prior, tmp_path, shared_data):
    """A salsa turn's first frame (held-out salsa_27, source frame 480): fitted from the rest pose
    alone, an arm stays down by the body; rounds of re-seeding bring the limbs onto the data."""
    import dataclasses

    synthesize(shared_data("mocap/cmu_daz/salsa_27.bvh"), tmp_path, frames=1, config=SynthConfig(size=(320, 240), start=480))
    cam = Camera.load(tmp_path / "intrinsics.json")
    gt = np.load(tmp_path / "gt_joints.npy")[0]
    seg = segment_person(cv2.imread(str(tmp_path / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED), cam)
    pe = PosePriorEnergy.from_pose_prior(prior)

    def mpjpe(rounds):
        tr = BodyTracker(body, cam, pe, dataclasses.replace(TrackConfig(), first_reseed_rounds=rounds))
        fit = tr.track_frame(seg)
        return float(np.linalg.norm(tr.joints(fit.q[None])[0] - gt, axis=-1).mean()), fit

    before, _ = mpjpe(0)
    after, fit = mpjpe(TrackConfig().first_reseed_rounds)
    assert before > 0.09                 # measured 112 mm
    assert after < 0.05 and fit.reseeded > 0   # measured 34 mm


def test_directed_candidates_aim_the_limb_at_the_unexplained_points(body, prior, arm_out_frame):
    from hcap.body.tracking import FrameData

    cam = Camera.load(arm_out_frame / "intrinsics.json")
    q = np.load(arm_out_frame / "gt_pose.npz")["q_camera"][0]
    tr = BodyTracker(body, cam, PosePriorEnergy.from_pose_prior(prior), TrackConfig())
    J = tr.joints(q[None])[0]
    for limb in tr._limbs:
        ball, _, end = limb.joints
        target = J[ball] + np.array([0.3, -0.2, -0.25])
        pts = (target + np.random.default_rng(0).normal(0, 0.01, (20, 3))).astype(np.float32)
        frame = FrameData(None, pts, torch.from_numpy(pts), pts, None, None)
        angles = tr.directed_limb_candidates(frame, q, np.ones(20, bool), limb)
        assert angles.shape == (3, 9)
        moved = q.copy()
        moved[limb.columns.numpy()] = angles[0].numpy()
        J2 = tr.joints(moved[None])[0]
        d = J2[end] - J2[ball]
        # Straightened and pointing at the far points; the ball joint itself stays put.
        assert np.dot(d, target - J[ball]) / np.linalg.norm(d) / np.linalg.norm(target - J[ball]) > 0.999
        assert np.linalg.norm(J2[ball] - J[ball]) < 1e-5
        far = FrameData(None, pts + 5.0, torch.from_numpy(pts + 5.0), pts, None, None)
        assert tr.directed_limb_candidates(far, q, np.ones(20, bool), limb).shape[0] == 0   # out of reach


def test_spinning_root_stays_wrapped_and_continuous():
    from hcap.body.tracking import nearest_equivalent_axis_angle, wrap_axis_angle

    rng = np.random.default_rng(0)
    for _ in range(50):
        aa = rng.normal(size=3) * 3.0
        w = wrap_axis_angle(aa)
        assert np.linalg.norm(w) <= math.pi + 1e-9
        R1 = axis_angle_to_matrix(torch.from_numpy(aa)[None])[0]
        R2 = axis_angle_to_matrix(torch.from_numpy(w)[None])[0]
        assert torch.allclose(R1, R2, atol=1e-9)
        ref = aa + rng.normal(size=3) * 0.05
        near = nearest_equivalent_axis_angle(w, ref)
        assert torch.allclose(axis_angle_to_matrix(torch.from_numpy(near)[None])[0], R1, atol=1e-9)
        assert np.linalg.norm(near - ref) <= np.linalg.norm(w - ref) + 1e-9


def test_a_lost_body_is_found_again(body, prior, clip):
    cam = Camera.load(clip / "intrinsics.json")
    q_gt = np.load(clip / "gt_pose.npz")["q_camera"]
    gt = np.load(clip / "gt_joints.npy")
    seg = segment_person(cv2.imread(str(clip / "depth" / "000006.png"), cv2.IMREAD_UNCHANGED), cam)
    pe = PosePriorEnergy.from_pose_prior(prior)
    # The previous poses a metre to the side of the person, and moving away fast.
    q1, q2 = q_gt[5].copy(), q_gt[4].copy()
    q1[0] += 1.0
    q2[0] += 0.5
    cfg = TrackConfig()
    tr = BodyTracker(body, cam, pe, cfg)
    plain = tr.fit_frame(seg, q1, q2)
    # No data reach the body: the plain fit stays lost.
    assert tr.unexplained_points(tr.frame_data(seg), plain.q).mean() > cfg.relocate_unexplained
    found = tr.track_frame(seg, q1, q2)
    assert found.relocated and found.unexplained < 0.05
    assert np.linalg.norm(tr.joints(found.q[None])[0, 0] - gt[6, 0]) < 0.10
    off = BodyTracker(body, cam, pe, TrackConfig(relocate_unexplained=0.0)).track_frame(seg, q1, q2)
    assert not off.relocated and np.linalg.norm(tr.joints(off.q[None])[0, 0] - gt[6, 0]) > 0.5


def test_body_sequence_state_goes_on_exactly_as_the_sequence(body, prior, clip, tmp_path):
    """A sequence rebuilt from its saved state (npz, no pickle) on a fresh tracker has the same poses,
    recent fits and point sampling, and fits the next frames bit for bit as the original does."""
    from hcap.body.tracking import BodySequence, reseed_due

    cam = Camera.load(clip / "intrinsics.json")
    segs = [f.segment for f in segment_take(sorted((clip / "depth").glob("*.png"))[:6], cam, TrackConfig().depth)]
    pe = PosePriorEnergy.from_pose_prior(prior)
    seq = BodySequence(BodyTracker(body, cam, pe, TrackConfig()))
    for seg in segs[:4]:
        seq.step(seg)
    np.savez(tmp_path / "state.npz", **seq.state())
    with np.load(tmp_path / "state.npz", allow_pickle=False) as z:
        state = {k: z[k] for k in z.files}
    fresh = BodyTracker(body, cam, pe, TrackConfig())
    assert fresh.sampling_state != seq.tracker.sampling_state       # (four frames' points were drawn)
    resumed = BodySequence.from_state(fresh, state)
    assert resumed.recent == seq.recent and len(seq.recent) == 4
    assert np.array_equal(resumed.history, seq.history) and np.array_equal(resumed.last_estimate, seq.last_estimate)
    assert fresh.sampling_state == seq.tracker.sampling_state
    for seg in segs[4:]:
        assert np.array_equal(resumed.step(seg).q, seq.step(seg).q)
    # A re-seeding tried in vain on the last frame holds the next try off in the resumed run too.
    vain = {**state, "recent": np.array([[1.0, 0.01, 1.0, 0.0]])}
    assert reseed_due(BodySequence.from_state(fresh, state).recent, 3)
    assert not reseed_due(BodySequence.from_state(fresh, vain).recent, 3)
    with pytest.raises(ValueError, match="history has shape"):
        BodySequence.from_state(fresh, {**state, "history": state["history"][:, :5]})
    with pytest.raises(ValueError, match="lacks recent"):
        BodySequence.from_state(fresh, {k: v for k, v in state.items() if k != "recent"})
    with pytest.raises(ValueError, match="sampling"):
        BodySequence.from_state(fresh, {**state, "sampling": np.array("[1, 2]")})


def test_no_velocity_across_a_reseeded_limb_or_a_relocated_body(body, prior, arm_out_frame, clip):
    """After a frame re-seeds a limb, the next frame starts that limb where it was found (the last two
    poses agree on its angles; the rest keeps its velocity); after a relocation, the whole body."""
    from hcap.body.tracking import BodySequence

    cam = Camera.load(arm_out_frame / "intrinsics.json")
    q_gt = np.load(arm_out_frame / "gt_pose.npz")["q_camera"][0]
    seg = segment_person(cv2.imread(str(arm_out_frame / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED), cam)
    pe = PosePriorEnergy.from_pose_prior(prior)
    tr = BodyTracker(body, cam, pe, TrackConfig())
    li = list(tr.config.reseed_limbs).index("LeftShoulder")
    cols = tr._limbs[li].columns.numpy()
    q_lost = q_gt.copy()
    q_lost[cols] = tr._limbs[li].angles[0].numpy()
    q_before = q_lost.copy()
    q_before[cols] += 0.05                    # the lost arm was moving
    seq = BodySequence(tr, np.stack([q_before, q_lost]))
    fit = seq.step(seg)
    assert fit.reseeded == 1 + li
    older, newer = seq.history
    assert np.array_equal(newer, fit.q) and np.array_equal(older[cols], fit.q[cols])
    others = np.setdiff1d(np.arange(len(q_lost)), cols)
    assert np.array_equal(older[others], q_lost[others])

    cam = Camera.load(clip / "intrinsics.json")
    q_gt = np.load(clip / "gt_pose.npz")["q_camera"]
    seg = segment_person(cv2.imread(str(clip / "depth" / "000006.png"), cv2.IMREAD_UNCHANGED), cam)
    q1, q2 = q_gt[5].copy(), q_gt[4].copy()   # a metre to the side and moving away (see the test above)
    q1[0] += 1.0
    q2[0] += 0.5
    seq = BodySequence(BodyTracker(body, cam, pe, TrackConfig()), np.stack([q2, q1]))
    fit = seq.step(seg)
    assert fit.relocated and np.array_equal(seq.history, np.stack([fit.q, fit.q]))


def test_reseed_schedule_retries_later():
    from hcap.body.tracking import FrameFit, reseed_due

    def fit(share=0.002, tried=False, kept=0):
        return FrameFit(q=np.zeros(3), energy=0.0, iterations=2, icp_rms_m=0.01, unexplained=share,
                        reseed_tried=tried, reseeded=kept)

    cfg = TrackConfig()
    assert reseed_due([], cfg.reseed_retry_every)
    assert not reseed_due([fit(), fit(0.03, tried=True)], 3)            # a vain try one frame ago
    assert not reseed_due([fit(0.03, tried=True), fit()], 3)            # ... two frames ago
    assert reseed_due([fit(0.03, tried=True), fit(), fit()], 3)         # ... three: due again
    assert reseed_due([fit(), fit(0.03, tried=True, kept=1)], 3)        # a try that brought a limb back


# -- the polish ----------------------------------------------------------------------------------------
def test_polish_step_is_the_weak_prior_step_of_the_same_linearisation(body, prior, clip):
    """The free polish (fit_frame's q_polished) equals the LM step of normal equations built with the
    prior at polish_prior_weight, at the same pose and correspondences."""
    cam = Camera.load(clip / "intrinsics.json")
    q_gt = np.load(clip / "gt_pose.npz")["q_camera"]
    seg = segment_person(cv2.imread(str(clip / "depth" / "000006.png"), cv2.IMREAD_UNCHANGED), cam)
    tr = BodyTracker(body, cam, PosePriorEnergy.from_pose_prior(prior))
    frame = tr.frame_data(seg)
    q = torch.from_numpy(q_gt[5].astype(np.float32))
    d2m, m2d, sil_sub, lin = tr._matches(q, frame, tr.config.max_match_m)
    qp, qp2 = (torch.from_numpy(q_gt[k].astype(np.float32)) for k in (5, 4))
    sil = (frame.silhouette, sil_sub, lin)
    H, g, _ = tr._normal_equations(q, d2m, m2d, sil, qp, qp2)
    Hw, gw, _ = tr._normal_equations(q, d2m, m2d, sil, qp, qp2, prior_weight=tr.config.polish_prior_weight)
    from hcap.body.tracking import lm_solve

    want = q.clone()
    want[tr._free] += lm_solve(Hw, gw, 1e-3)
    got = tr._polish_step(q, H, g, 1e-3)
    assert np.abs(got[6:] - want.double().numpy()[6:]).max() < 1e-4
    assert np.abs(got - q.double().numpy()).max() > 1e-3          # it does move


def test_polish_brings_the_reported_pose_nearer_the_truth(body, prior, clip):
    """Each frame fitted from its two ground-truth poses before: the method's prior holds the
    optimum off the truth, and the polished estimate is nearer it; off, the estimate is the fit."""
    cam = Camera.load(clip / "intrinsics.json")
    q_gt = np.load(clip / "gt_pose.npz")["q_camera"]
    gt = np.load(clip / "gt_joints.npy")
    segs = [segment_person(cv2.imread(str(clip / "depth" / f"{k:06d}.png"), cv2.IMREAD_UNCHANGED), cam)
            for k in range(2, 12)]
    err = {}
    for name, cfg in {"linear": TrackConfig(), "iterated": TrackConfig(polish_iterations=2),
                      "off": TrackConfig(polish_prior_weight=-1.0)}.items():
        tr = BodyTracker(body, cam, PosePriorEnergy.from_pose_prior(prior), cfg)
        fits = [tr.track_frame(s, q_gt[k + 1], q_gt[k], reseed=False) for k, s in enumerate(segs)]
        tracked = mpjpe(tr.joints(np.stack([f.q for f in fits])), gt[2:]).mean_mm
        err[name] = (tracked, mpjpe(tr.joints(np.stack([f.estimate for f in fits])), gt[2:]).mean_mm)
        if name == "off":
            assert all(f.q_polished is None and f.estimate is f.q for f in fits)
    assert err["linear"][0] == pytest.approx(err["off"][0], abs=1e-6)   # the tracked pose is untouched
    assert err["linear"][1] < 0.9 * err["linear"][0], err
    assert err["iterated"][1] < err["linear"][1], err


def test_refine_brings_tracked_poses_nearer_the_truth_and_zero_iterations_is_identity(body, prior, clip):
    """The offline refinement of a tracked take (each frame against the refined ones before it) is
    nearer the truth than the estimates it starts from; with 0 iterations it returns them."""
    cam = Camera.load(clip / "intrinsics.json")
    gt = np.load(clip / "gt_joints.npy")
    segs, floor = [], None
    for k in range(12):
        segs.append(segment_person(cv2.imread(str(clip / "depth" / f"{k:06d}.png"), cv2.IMREAD_UNCHANGED), cam,
                                   floor=floor))
        floor = segs[-1].floor
    tr = BodyTracker(body, cam, PosePriorEnergy.from_pose_prior(prior), TrackConfig(passes=1, refine_iterations=0))
    est = tr.fit(segs).poses_
    refiner = BodyTracker(body, cam, PosePriorEnergy.from_pose_prior(prior), TrackConfig())
    refined = est.copy()
    for i, seg in enumerate(segs):
        refined[i] = refiner.refine(seg, est[i], refined[i - 1] if i else None, refined[i - 2] if i > 1 else None)
    before, after = mpjpe(tr.joints(est), gt).mean_mm, mpjpe(tr.joints(refined), gt).mean_mm
    assert after < 0.9 * before, (before, after)
    assert np.array_equal(tr.refine(segs[3], est[3], est[2], est[1]), est[3])


# -- output smoothing ----------------------------------------------------------------------------------
def test_smooth_poses_filters_rotations_as_rotations(clip):
    from scipy.ndimage import gaussian_filter1d
    from scipy.spatial.transform import Rotation

    from hcap.body.tracking import smooth_poses

    # About one axis the quaternion filter is the plain filter of the angle.
    q = np.zeros((9, 9))
    q[:, 7] = np.linspace(0.2, 1.0, 9) + 0.05 * (-1) ** np.arange(9)
    assert np.allclose(smooth_poses(q, 1.0)[:, 7], gaussian_filter1d(q[:, 7], 1.0, mode="nearest"), atol=2e-3)
    # A spin through pi flips the axis-angle's sign; the rotations stay continuous.
    ang = np.linspace(np.pi - 0.3, np.pi + 0.3, 9)
    spin = np.zeros((9, 6))
    spin[:, 3:] = Rotation.from_euler("y", ang[:, None]).as_rotvec()
    got = Rotation.from_rotvec(smooth_poses(spin, 1.0)[:, 3:])
    want = Rotation.from_euler("y", gaussian_filter1d(ang, 1.0, mode="nearest")[:, None])
    assert (got * want.inv()).magnitude().max() < 2e-3
    # Noisy ground-truth poses of the clip come out nearer the truth.
    q_gt = np.load(clip / "gt_pose.npz")["q_camera"]
    noisy = q_gt + np.random.default_rng(0).normal(0.0, 0.03, q_gt.shape)
    def err(x):
        return np.abs(x - q_gt).mean()
    assert err(smooth_poses(noisy, 1.0)) < 0.7 * err(noisy)


def test_first_frame_draws_find_a_limb_one_draw_misses(body, prior, tmp_path, shared_data):
    """salsa_27 from source frame 740: the approximate score ranks the raised limb's right angles
    below wrong ones, so one draw a limb refits the wrong start; three find it."""
    # the whole window (the camera is placed for its motion), its first frame fitted
    synthesize(shared_data("mocap/cmu_daz/salsa_27.bvh"), tmp_path, frames=90, config=SynthConfig(size=(320, 240), start=740))
    cam = Camera.load(tmp_path / "intrinsics.json")
    gt = np.load(tmp_path / "gt_joints.npy")[0]
    seg = segment_person(cv2.imread(str(tmp_path / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED), cam,
                         TrackConfig().depth)
    pe = PosePriorEnergy.from_pose_prior(prior)

    def mpjpe(draws):
        tr = BodyTracker(body, cam, pe, TrackConfig(first_reseed_draws=draws))
        fit = tr.track_frame(seg)
        return float(np.linalg.norm(tr.joints(fit.estimate[None])[0] - gt, axis=-1).mean())

    one, three = mpjpe(1), mpjpe(TrackConfig().first_reseed_draws)
    assert one > 0.05 and three < 0.03, (one, three)   # measured 71 and 18 mm


def test_tangent_weights_must_lie_between_plane_and_point(body):
    cam = Camera.from_focal(262.5, (320, 240))
    for bad in ({"data_tangent_weight": 1.5}, {"refine_tangent_weight": -0.1}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            BodyTracker(body, cam, None, TrackConfig(**bad))


def test_a_bad_choice_jump_weight_is_an_error_naming_the_config(body, tmp_path, shared_data):
    cam = Camera.from_focal(262.5, (320, 240))
    for bad in (-0.01, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="choice_jump_weight must be a finite number >= 0"):
            BodyTracker(body, cam, None, TrackConfig(choice_jump_weight=bad))
    d, _ = _small_clip(tmp_path, shared_data, frames=2)
    cfg = tmp_path / "bad.toml"
    cfg.write_text("choice_jump_weight = -1.0\n")
    with pytest.raises(InputError, match="bad.toml.*choice_jump_weight"):
        track_folder(d / "depth", d / "intrinsics.json", tmp_path / "out", config_path=cfg)


def test_refinement_with_the_plane_weighted_data_term_stays_nearer_the_truth(body, prior, shared_data, tmp_path):
    """From the true poses of a noise-free render, the refinement's energy should keep the truth: the
    point-to-point data->model half (tangent weight 1) moves the limbs to line the sparse vertices up
    with the depth, the plane-weighted one (the refinement's 0.3) much less."""
    from hcap.synthetic.depth import SensorModel

    clean = SensorModel(sigma0_m=0.0, sigma2_m=0.0, edge_drop=0.0, grazing_start_deg=89.0, grazing_end_deg=89.9,
                        projector_baseline_m=0.0)
    synthesize(shared_data("mocap/cmu_daz/martial_08.bvh"), tmp_path, frames=25,
               config=SynthConfig(size=(320, 240), start=300, sensor=clean))
    cam = Camera.load(tmp_path / "intrinsics.json")
    q_gt = np.load(tmp_path / "gt_pose.npz")["q_camera"]
    gt = np.load(tmp_path / "gt_joints.npy")
    trackers = {tw: BodyTracker(body, cam, PosePriorEnergy.from_pose_prior(prior),
                                TrackConfig(refine_iterations=16, refine_tangent_weight=tw)) for tw in (1.0, 0.3)}
    err = {tw: [] for tw in trackers}
    seg = None
    for i in range(25):
        seg = segment_person(cv2.imread(str(tmp_path / "depth" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED), cam, previous=seg)
        if i >= 2 and i % 3 == 0:
            for tw, tr in trackers.items():
                q = tr.refine(seg, q_gt[i], q_gt[i - 1], q_gt[i - 2])
                err[tw].append(mpjpe(tr.joints(q[None]), gt[i:i + 1]).mean_mm)
    mean = {tw: float(np.mean(e)) for tw, e in err.items()}
    assert mean[0.3] < 0.8 * mean[1.0], mean


def test_choose_passes_finds_the_cheapest_path_and_breaks_it_at_frames_without_candidates():
    """The Viterbi choice against brute force over every path: its cost (scores plus the weighted
    squared joint jumps between consecutive frames) is the least, on random cases with missing
    candidates and frames without any (-1, the path broken there)."""
    import itertools

    def cost(path, S, Jt, w):
        c = 0.0
        for f, p in enumerate(path):
            if p >= 0:
                c += S[p, f]
                if f and path[f - 1] >= 0:
                    c += w * ((Jt[p, f] - Jt[path[f - 1], f - 1]) ** 2).sum(-1).mean() * 1e4
        return c

    rng = np.random.default_rng(1)
    breaks = 0
    for _ in range(150):
        P, F = int(rng.integers(1, 4)), int(rng.integers(1, 6))
        S = rng.random((P, F))
        S[rng.random((P, F)) < 0.25] = np.inf
        Jt = rng.normal(size=(P, F, 2, 3)) * 0.1
        w = float(rng.choice([0.0, 0.01, 1.0]))
        got = choose_passes(S, Jt, w)
        options = [np.flatnonzero(np.isfinite(S[:, f])).tolist() or [-1] for f in range(F)]
        best = min(cost(path, S, Jt, w) for path in itertools.product(*options))
        assert cost(tuple(got), S, Jt, w) == pytest.approx(best, abs=1e-9)
        assert [g == -1 for g in got] == [opts == [-1] for opts in options]
        breaks += sum(opts == [-1] for opts in options)
    assert breaks > 10
    with pytest.raises(ValueError, match="scores must have shape"):
        choose_passes(np.zeros((2, 3)), np.zeros((2, 4, 1, 3)), 0.01)
