"""The offline expression stage: the take's box QP with a zero-lag temporal term (against a dense
reference), and on a simulated take against the truth: smoother than the causal tracker without its
lag, bounded, sparse, the hidden channels 0; capture's face pass runs it unless --realtime."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from hcap.capture.config import CaptureConfig
from hcap.capture.face_pass import fit_faces
from hcap.capture.timing import StageTimer
from hcap.face.expressions import UNOBSERVABLE, ExpressionConfig, solve_box_qp, solve_box_qp_chain
from hcap.face.fitting import FitConfig
from hcap.face.model import BilinearFaceModel
from hcap.face.tracker import FaceTracker
from hcap.synthetic.demo import expression_figures

from ._takes import FACE_RIG, simulated_expression_take


@pytest.fixture(scope="module")
def default_model():
    return BilinearFaceModel.load("default")


def _dense(H, link):
    F, k = H.shape[:2]
    A = np.zeros((F * k, F * k))
    for t in range(F):
        A[t * k:(t + 1) * k, t * k:(t + 1) * k] = H[t]
    for t in range(F - 1):
        for i in range(k):
            a, b = t * k + i, (t + 1) * k + i
            A[a, a] += link[t]
            A[b, b] += link[t]
            A[a, b] -= link[t]
            A[b, a] -= link[t]
    return A


def test_chain_qp_is_the_dense_box_qp_and_respects_the_breaks():
    rng = np.random.default_rng(0)
    F, k = 12, 5
    G = rng.normal(size=(F, k, k))
    H = np.einsum("tij,tkj->tik", G, G) / k + 0.05 * np.eye(k)
    q = rng.normal(size=(F, k)) * 1.5                 # optima partly outside [0, 1]: both bounds active
    link = np.full(F - 1, 2.0)
    link[5] = 0.0                                     # the take breaks between frames 5 and 6
    x = solve_box_qp_chain(H, q, np.zeros((F, k)), link, iterations=50)
    A = _dense(H, link)
    ref = solve_box_qp(torch.from_numpy(A), torch.from_numpy(q.reshape(-1)), torch.zeros(F * k), iterations=100).numpy()
    assert x.min() >= 0.0 and x.max() <= 1.0
    assert (x == 0).any() and (x == 1).any()
    np.testing.assert_allclose(x.reshape(-1), ref, atol=1e-8)
    # Split at the break, each half alone has the same optimum.
    a = solve_box_qp_chain(H[:6], q[:6], np.zeros((6, k)), link[:5], iterations=50)
    np.testing.assert_allclose(a, x[:6], atol=1e-8)
    with pytest.raises(ValueError, match="link"):
        solve_box_qp_chain(H, q, np.zeros((F, k)), link[:-1])


def test_chain_qp_has_no_lag():
    """A step in the data: the chain's optimum is symmetric about it (the causal anchor lags behind)."""
    F = 20
    H = np.tile(np.eye(1), (F, 1, 1))
    target = (np.arange(F) >= 10).astype(float) * 0.8 + 0.1
    x = solve_box_qp_chain(H, -target[:, None], np.zeros((F, 1)), np.full(F - 1, 3.0), iterations=20)[:, 0]
    np.testing.assert_allclose(x + x[::-1], 1.0, atol=1e-9)     # odd-symmetric about the step
    assert 0.15 < x[9] < 0.5 < x[10] < 0.85                      # and it is smoothed


@pytest.fixture(scope="module")
def take(default_model):
    """90 frames of the simulated session's expressions on a turning head with 2 px landmark noise
    (a detector's scale), one landmark a frame thrown 40 px off."""
    return simulated_expression_take(default_model, noise_px=2.0, seed=5)


def _weights(m, fits):
    return np.array([[f.blendshapes[k] for k in m.expression_names] for f in fits])


@pytest.fixture(scope="module")
def tracked(default_model, take):
    """(causal fits, offline fits) of the take with the default settings, the identity learnt."""
    m = default_model
    w_id, lms, priors, _ = take
    tracker = FaceTracker(m, FACE_RIG, FitConfig()).fit(lms, priors)
    causal = tracker.track(lms, priors)
    return causal, tracker.smooth(lms, priors, causal)


def test_offline_stage_is_smoother_without_lag_bounded_and_sparse(default_model, take, tracked):
    m = default_model
    truth = take[3]
    causal, offline = (_weights(m, f) for f in tracked)
    fc, fo = expression_figures(causal, truth), expression_figures(offline, truth)
    assert offline.min() >= 0.0 and offline.max() <= 1.0
    hidden = [m.expression_names.index(n) for n in UNOBSERVABLE]
    assert np.all(offline[:, hidden] == 0.0)
    assert fo["expression_jitter_ratio"] <= 0.75 * fc["expression_jitter_ratio"]
    assert fo["expression_active_r"] >= fc["expression_active_r"]
    assert fo["expression_mae"] <= fc["expression_mae"]
    assert fo["expression_inactive_mean"] <= 0.02


def test_offline_stage_off_or_unbounded_smoothing_fails_the_figures(default_model, take, tracked):
    """offline_smooth 0 returns the causal fits as they are; a very strong one flattens the take."""
    m = default_model
    w_id, lms, priors, truth = take
    causal, offline = tracked
    cfg = FitConfig(expression=dataclasses.replace(ExpressionConfig(), offline_smooth=0.0))
    off = FaceTracker(m, FACE_RIG, cfg).hold_identity(causal[0].w_id).smooth(lms, priors, causal)
    assert all(a is b for a, b in zip(off, causal))
    cfg = FitConfig(expression=dataclasses.replace(ExpressionConfig(), offline_smooth=1e5))
    flat = FaceTracker(m, FACE_RIG, cfg).hold_identity(causal[0].w_id).smooth(lms, priors, causal)
    ff = expression_figures(_weights(m, flat), truth)
    fo = expression_figures(_weights(m, offline), truth)
    assert ff["expression_active_r"] < fo["expression_active_r"] - 0.1


def test_capture_face_pass_runs_the_offline_stage_unless_realtime(default_model, take):
    m = default_model
    _, lms, priors, truth = take
    F = len(lms)
    lm = np.stack(lms)
    ok = np.ones(F, bool)
    ok[40] = False                                    # a lost frame: the take breaks there
    c = m.head_centre()
    T_g = np.stack(priors) + c                        # R_guess = I: T = T_g − R c
    R_guess = np.tile(np.eye(3), (F, 1, 1))

    def weights(realtime):
        timer = StageTimer()
        fits, fok = fit_faces(m, FACE_RIG, lm, ok, T_g, R_guess, c, CaptureConfig(realtime=realtime), timer, True)
        W = torch.from_numpy(np.stack([f["w_exp"] for f in fits])).float()
        return m.blendshape_weights(W).double().numpy(), fok, timer.seconds

    live, ok_live, sec_live = weights(True)
    quality, ok_q, sec_q = weights(False)
    assert not ok_q[40] and ok_q.sum() == F - 1
    assert "face fit (offline)" in sec_q and "face fit (offline)" not in sec_live
    keep = ok_q
    fl, fq = expression_figures(live[keep], truth[keep]), expression_figures(quality[keep], truth[keep])
    assert fq["expression_jitter_ratio"] < 0.75 * fl["expression_jitter_ratio"]
    assert fq["expression_active_r"] >= fl["expression_active_r"]
