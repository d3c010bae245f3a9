"""The pose prior: Ledoit–Wolf against scikit-learn, densities against scipy, the shipped CMU prior."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from scipy.stats import multivariate_normal

from hcap.body.model import SkinnedBody
from hcap.body.prior import GaussianPosePrior, PosePrior, clip_angles, ledoit_wolf, mahalanobis_sq, read_prior_npz
from hcap.cli import main
from hcap.errors import InputError


@pytest.fixture(scope="module")
def body():
    return SkinnedBody.load("default")


def test_ledoit_wolf_matches_sklearn():
    sk = pytest.importorskip("sklearn.covariance")
    rng = np.random.default_rng(0)
    for n, p in ((40, 10), (500, 30), (25, 60)):
        A = rng.normal(size=(p, p))
        X = rng.normal(size=(n, p)) @ A + rng.normal(size=p)
        cov, s = ledoit_wolf(X)
        ref = sk.LedoitWolf().fit(X)
        np.testing.assert_allclose(cov, ref.covariance_, rtol=1e-9, atol=1e-12)
        assert abs(s - ref.shrinkage_) < 1e-10


def test_gaussian_prior_recovers_a_known_gaussian():
    rng = np.random.default_rng(1)
    D = 6
    A = rng.normal(size=(D, D)) * 0.3
    cov = A @ A.T + 0.05 * np.eye(D)
    mean = rng.normal(size=D)
    X = rng.multivariate_normal(mean, cov, size=20000)
    prior = GaussianPosePrior(min_variance=0.0).fit(X)
    np.testing.assert_allclose(prior.mean_, mean, atol=0.02)
    # Within 4 standard errors of a sample covariance, sqrt((c_ij^2 + c_ii c_jj) / n).
    se = np.sqrt((cov**2 + np.outer(np.diag(cov), np.diag(cov))) / len(X))
    assert prior.shrinkage_ < 0.01 and np.all(np.abs(prior.covariance_ - cov) < 4 * se)
    Y = rng.normal(size=(5, D))
    ref = multivariate_normal(prior.mean_, prior.covariance_)
    np.testing.assert_allclose(prior.score_samples(Y), ref.logpdf(Y), rtol=1e-9)
    d = Y - prior.mean_
    np.testing.assert_allclose(prior.mahalanobis_sq(Y), np.einsum("ni,ij,nj->n", d, np.linalg.inv(prior.covariance_), d))


def test_partly_observed_dimensions():
    rng = np.random.default_rng(2)
    X = rng.normal(size=(1000, 4)) * [1.0, 1.0, 0.5, 2.0]
    obs = np.ones_like(X, dtype=bool)
    obs[:600, 3] = False  # dimension 3 seen only in the last 400 samples
    X[:600, 3] = 0.0  # ... and left at rest elsewhere, which must not shrink its variance
    prior = GaussianPosePrior(min_variance=0.0).fit(X, obs)
    assert abs(prior.covariance_[3, 3] - X[600:, 3].var()) < 1e-12 and prior.covariance_[3, 3] > 3.0
    assert prior.covariance_[0, 3] == 0 and prior.fully_observed_.tolist() == [True, True, True, False]
    with pytest.raises(ValueError, match="NaN"):
        GaussianPosePrior().fit(np.full((3, 2), np.nan))


def test_energy_module_residuals_and_gradient():
    rng = np.random.default_rng(3)
    D = 9  # three joints after the root
    A = rng.normal(size=(D, D))
    P = A @ A.T + np.eye(D)
    mean = rng.normal(size=D)
    prior = PosePrior(mean, P, ["root", "a", "b", "c"])
    q = torch.randn(2, 3 + 12, dtype=torch.float64, requires_grad=True)
    e = prior(q)
    x = q[:, 6:].detach().numpy()
    np.testing.assert_allclose(e.detach().numpy(), np.einsum("ni,ij,nj->n", x - mean, P, x - mean), rtol=1e-5)
    r = prior.residuals(q)
    torch.testing.assert_close((r * r).sum(-1), e)
    e.sum().backward()
    g = q.grad.numpy()
    np.testing.assert_allclose(g[:, :6], 0)
    np.testing.assert_allclose(g[:, 6:], 2 * (x - mean) @ P, rtol=1e-4, atol=1e-5)
    L = torch.linalg.cholesky(torch.from_numpy(P))
    torch.testing.assert_close(mahalanobis_sq(q[:, 6:].detach(), torch.from_numpy(mean), L), e.detach())
    with pytest.raises(InputError, match="dimensions"):
        PosePrior(mean, P, ["root", "a"])
    with pytest.raises(InputError, match="positive definite"):
        PosePrior(mean, -P, ["root", "a", "b", "c"])


def test_shipped_prior(body, shared_data):
    prior = PosePrior.load("default")
    prior.check_body(body)
    d = read_prior_npz(prior_path := __import__("hcap.body.prior", fromlist=["x"]).default_prior_path())
    assert prior_path.stat().st_size < 500_000
    held = [str(h) for h in d["held_out"]]
    trained = set(str(c) for c in d["train_clips"])
    assert "cmu_mb/fairmotion_01_01.bvh" in held and not trained & set(held)
    assert int(d["num_samples"]) > 10000 and 0 <= float(d["shrinkage"]) <= 1
    # Held-out motion (never seen by the prior) scores far better than random poses within the limits.
    X, _ = clip_angles(shared_data("mocap/cmu_mb/fairmotion_01_01.bvh"), body, fps=10)
    q = np.zeros((len(X), body.pose_dim))
    q[:, 6:] = X
    e_clip = prior(torch.from_numpy(q).float()).numpy()
    g = torch.Generator().manual_seed(0)
    lo, hi = body.limits_lo[1:].reshape(-1), body.limits_hi[1:].reshape(-1)
    rand = torch.zeros(200, body.pose_dim)
    rand[:, 6:] = lo + (hi - lo) * torch.rand(200, lo.numel(), generator=g)
    e_rand = prior(rand).numpy()
    assert np.median(e_clip) / prior.dim < 5.0  # measured 3.4 at 30 fps (held-out MotionBuilder clip)
    assert np.median(e_rand) > 20 * np.median(e_clip)
    with pytest.raises(InputError, match="other joints"):
        prior.check_body(type("B", (), {"joint_names": ["x"] * 31})())


def test_fit_prior_cli(shared_data, tmp_path, capsys):
    clips = [shared_data("mocap/cmu_3dsmax/bvh11_131_01.bvh"), shared_data("mocap/cmu_daz/salsa_10.bvh")]
    out = tmp_path / "prior.npz"
    assert main(["body", "fit-prior", *map(str, clips), "--out", str(out), "--fps", "10"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["dims"] == 90 and summary["frames"] > 100
    prior = PosePrior.load(out)
    assert prior.dim == 90 and [str(c) for c in read_prior_npz(out)["clips"]] == [c.name for c in clips]
    assert main(["body", "fit-prior", str(tmp_path / "none.bvh"), "--out", str(out)]) == 1
    assert "none.bvh: BVH file not found" in capsys.readouterr().err
    (tmp_path / "bad.npz").write_bytes(b"x")
    with pytest.raises(InputError, match="bad.npz"):
        PosePrior.load(tmp_path / "bad.npz")
