""":mod:`hcap.body.track.skinning`: posing by pointer doubling and the skinning Jacobian against the
body model and torch.func."""

from __future__ import annotations

import torch

from hcap.body.lbs import axis_angle_to_matrix
from hcap.body.track import SkinningJacobian, forward_kinematics_by_doubling, pose_transforms, sparse_design


def test_doubling_fk_equals_the_body_fk(body):
    from hcap.body.lbs import forward_kinematics

    q = torch.randn(3, body.pose_dim) * 0.4
    R = axis_angle_to_matrix(q[:, 3:].reshape(3, -1, 3))
    a = forward_kinematics(R, body.rest_joints, body.parents, q[:, :3])
    b = forward_kinematics_by_doubling(R, body.rest_joints, body.parents, q[:, :3])
    assert torch.allclose(a, b, atol=1e-6)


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
