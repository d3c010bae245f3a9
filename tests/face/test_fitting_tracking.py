"""The tracking fast path (:class:`HeldIdentityProblem`): its closed-form normal equations against autograd,
and a tracked sequence against the reference tracker (autograd Jacobians, generic block solvers)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from hcap.camera import Camera
from hcap.face.fitting import FaceFitEnergy, FitConfig, autograd_linearization, rodrigues
from hcap.face.tracker import FaceTracker, HeldIdentityProblem
from hcap.face.model import BilinearFaceModel

LONG_FOCUS = Camera.from_focal(3000.0, (1920, 1080))


@pytest.fixture(scope="module")
def default_model():
    return BilinearFaceModel.load("default")


def _face(m, seed):
    g = torch.Generator().manual_seed(seed)
    w_id = m.id_mean + torch.linalg.cholesky(m.id_cov.double()).float() @ torch.randn(m.n_id, generator=g)
    w_exp = m.exp_mean + 0.3 * torch.randn(m.n_exp, generator=g) * m.exp_cov.diagonal().sqrt()
    return w_id, w_exp


@pytest.mark.parametrize("with_prior", [True, False])
@pytest.mark.parametrize("reprojection", ["mean", "sum"])
def test_held_identity_normal_equations_match_autograd(default_model, with_prior, reprojection):
    """A = JᵀJ (+ prior), g = Jᵀr (+ prior) and the block costs of both blocks against jacfwd of the energy's
    own residual functions (FaceFitEnergy.reprojection and the priors), at a point off the solution."""
    m = default_model
    w_id, w_exp = _face(m, 3)
    r_true, T_true = torch.tensor([0.1, -0.3, 0.05]), torch.tensor([0.02, -0.01, 1.2])
    uv = LONG_FOCUS.project((m.landmarks(w_id, w_exp)[0] @ rodrigues(r_true).T + T_true).double().numpy())
    lm = torch.tensor(uv + np.random.default_rng(3).normal(0, 2.0, uv.shape), dtype=torch.float32)
    Tg = T_true + torch.tensor([0.003, -0.002, 0.004]) if with_prior else None
    cfg = FitConfig(reprojection=reprojection)
    e = FaceFitEnergy(m, torch.tensor(LONG_FOCUS.K), cfg)
    prob = HeldIdentityProblem(e, m.landmark_exp_basis(w_id))
    frame = prob.frame(lm, Tg)
    R, T, w = rodrigues(r_true + 0.04), T_true + torch.tensor([0.004, 0.002, -0.01]), w_exp + 0.02
    x = prob.point(R, T, w, frame)

    def pose_res(s):
        Rs, Ts = rodrigues(s[:3]) @ R, T + s[3:]
        return torch.cat([e.reprojection(Rs, Ts, m.landmarks(w_id, w)[0], lm), e.translation_prior(Ts, Tg)])

    def exp_res(s):
        return torch.cat([e.reprojection(R, T, m.landmarks(w_id, w + s)[0], lm), e.exp_prior(w + s)])

    for block, res, n in (("pose", pose_res, 6), ("exp", exp_res, m.n_exp)):
        lin = (prob.pose_block if block == "pose" else prob.exp_block)(frame)[0](x)
        ref = autograd_linearization(res, lambda x0, s: x0 + s, torch.zeros(n), n)   # at s = 0
        assert float(lin.cost) == pytest.approx(float(ref.cost), rel=1e-4), block
        assert torch.allclose(lin.A, ref.A, atol=1e-4 * ref.A.abs().max(), rtol=1e-3), block
        assert torch.allclose(lin.g, ref.g, atol=1e-4 * ref.g.abs().max(), rtol=1e-3), block
    # The point's camera-space landmarks and its full energy are the energy module's.
    E = e(R, T, w_id, w, lm, Tg)
    id_term = float(e.id_prior(w_id) @ e.id_prior(w_id))
    assert x.reproj + x.c_t + x.c_exp + id_term == pytest.approx(float(E), rel=1e-4)
    assert torch.allclose(x.C.T, m.landmarks(w_id, w)[0] @ R.T + T, atol=1e-6)


def _sequence(m, n, seed=7):
    w_id, _ = _face(m, seed)
    rng = np.random.default_rng(seed)
    nb = len(m.expression_names)
    names = [m.expression_names.index(k) for k in ("jawOpen", "mouthSmileLeft", "eyeBlinkRight")]
    lms, priors, truth = [], [], []
    for i in range(n):
        r = torch.tensor([0.3 * math.sin(i / 4), 0.35 * math.sin(i / 3), 0.1 * math.sin(i / 5)])
        T = torch.tensor([0.02 * math.sin(i / 6), -0.01, 1.2 + 0.04 * math.cos(i / 5)])
        c = torch.zeros(nb + 1)
        for j, k in enumerate(names):
            c[1 + k] = 0.5 * (1 + math.sin(i / (2 + j) + j))
        c[0] = 1 - c[1:].sum()
        P = (m.landmarks(w_id, m.expression_factor.T @ c)[0] @ rodrigues(r).T + T).double().numpy()
        lms.append(LONG_FOCUS.project(P) + rng.normal(0, 0.5, (68, 2)))
        priors.append(T.double().numpy() + rng.normal(0, 0.002, 3))
        truth.append(P)
    return lms, priors, truth


@pytest.mark.parametrize("prior", [True, False])
def test_fast_tracker_follows_the_autograd_reference_tracker(default_model, prior):
    """The same identity, then every frame (cold first, warm after) through both trackers: the fast path must
    land on the reference's solution (same energy, same LM rule), frame by frame, and on the truth."""
    m = default_model
    lms, priors, truth = _sequence(m, 12)
    pri = priors if prior else None
    fast = FaceTracker(m, LONG_FOCUS, FitConfig()).fit(lms, pri)
    # The very same identity for the frame-by-frame check (learning it is fit_frames, tested elsewhere).
    ref = FaceTracker(m, LONG_FOCUS, FitConfig(jacobian="autograd")).hold_identity(fast.w_id_)
    a, b = fast.track(lms, pri), ref.track(lms, pri)
    for fa, fb, P in zip(a, b, truth):
        assert np.abs(fa.landmarks_3d - fb.landmarks_3d).max() < 2e-4          # 0.2 mm between the two paths
        assert np.abs(fa.rotation - fb.rotation).max() < 1e-3
        assert fa.rmse_px == pytest.approx(fb.rmse_px, abs=0.02)
        assert fa.blendshapes.keys() == fb.blendshapes.keys()
        assert max(abs(fa.blendshapes[k] - fb.blendshapes[k]) for k in fa.blendshapes) < 0.02
        assert np.array_equal(fa.w_id, fast.w_id_.double().numpy())
    # Without the depth prior the distance is nearly unobservable (the reason for the prior): only the
    # reprojection is held to the noise level then.
    assert np.median([f.rmse_px for f in a]) < 1.5               # as the ICT tracking test (benchmark: 1.25 px)
    if prior:
        assert np.median([np.linalg.norm(f.landmarks_3d - P, axis=1).mean() for f, P in zip(a, truth)]) < 3e-3
