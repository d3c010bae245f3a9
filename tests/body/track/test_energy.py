""":mod:`hcap.body.track.energy` and the terms it composes: energies against independent formulas, the
normal equations against torch.func, visibility."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from hcap._shared import REPO_ROOT
from hcap.body.depth import segment_person
from hcap.body.energies import (
    JointLimitEnergy,
    PointToPlaneEnergy,
    PosePriorEnergy,
    SilhouetteEnergy,
    SmoothnessEnergy,
)
from hcap.body.track import BodyTracker, TrackConfig, vertex_normals, visible_vertices
from hcap.camera import Camera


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


def test_silhouette_target_covers_a_far_persons_true_silhouette(body, tmp_path, shared_data):
    """At 4.7 m the Kinect noise model's edge dropout erodes the segment's silhouette by ~1 px, a fifth
    of the person's pixels and most of a forearm's width; the silhouette term's mask, grown into the
    pixels without a reading, covers the render's true silhouette again, and takes in no pixel with
    a reading that the segment left out."""
    from hcap.body.track.energy import silhouette_target
    from hcap.synthetic.depth import SynthConfig, synthesize

    out = tmp_path / "far"
    synthesize(shared_data("mocap/cmu_daz/indian_14.bvh"), out, frames=1,
               config=SynthConfig(size=(320, 240), start=812, min_distance_m=4.5))
    cam = Camera.load(out / "intrinsics.json")
    seg = segment_person(cv2.imread(str(out / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED), cam)
    truth = cv2.imread(str(out / "mask" / "000000.png"), cv2.IMREAD_UNCHANGED) > 0
    assert float(np.median(seg.points[:, 2])) > 4.4

    def missed(mask):
        return float((truth & ~mask).sum() / truth.sum())

    assert missed(seg.mask) > 0.12                                       # the eroded outline
    target = silhouette_target(seg.mask, seg.depth_m, TrackConfig().silhouette_hole_px)
    assert missed(target) < 0.06
    assert not (target & ~seg.mask & (seg.depth_m > 0)).any()            # a reading behind is background
    assert np.array_equal(silhouette_target(seg.mask, seg.depth_m, 0), seg.mask)
    # ... and it is the mask the tracker's silhouette term pulls the model into.
    sil = BodyTracker(body, cam).frame_data(seg).silhouette
    assert np.array_equal(sil.field[..., 0].numpy() == 0, target)
