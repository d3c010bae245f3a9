"""The face fit: energy, analytic vs autograd Jacobians, recovery with/without the depth prior, real 300-W faces,
tracking, bad input, the CLI and the config file."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from hcap.camera import Camera, Rig
from hcap.config import load_config
from hcap.errors import InputError
from hcap.face.fitting import (FaceFitEnergy, FitConfig, crop_camera, fit, pose_block, read_landmarks, rodrigues,
                               rotation_to_axis_angle, weight_block)
from hcap.face.tracker import FaceTracker
from hcap.face.model import BilinearFaceModel

from ._takes import FACE_RIG, simulated_expression_take

ROOT = Path(__file__).resolve().parents[2]
LONG_FOCUS = Camera.from_focal(3000.0, (1920, 1080))     # a long-focus colour camera, face at ~1.2 m


@pytest.fixture(scope="module")
def default_model():
    return BilinearFaceModel.load("default")



def sample_face(m: BilinearFaceModel, seed: int, n_active: int = 3, rot_sd: float = 0.15):
    """Known parameters: identity from the prior, a few blendshapes at <= 0.5, a moderate head pose."""
    g = torch.Generator().manual_seed(seed)
    w_id = m.id_mean + torch.linalg.cholesky(m.id_cov.double()).float() @ torch.randn(m.n_id, generator=g)
    nb = len(m.expression_names)
    c = torch.zeros(nb + 1)
    c[torch.randperm(nb, generator=g)[:n_active] + 1] = torch.rand(n_active, generator=g) * 0.5
    c[0] = 1 - c[1:].sum()
    w_exp = m.expression_factor.T @ c
    r = torch.randn(3, generator=g) * rot_sd
    T = torch.tensor([0.03, -0.02, 1.2]) + torch.randn(3, generator=g) * 0.02
    return w_id, w_exp, r, T


def observe(m, w_id, w_exp, r, T, cam, noise_px, seed):
    P = (m.landmarks(w_id, w_exp)[0] @ rodrigues(r).T + T).double().numpy()
    return P, cam.project(P) + np.random.default_rng(seed).normal(0, noise_px, (68, 2))


# -- geometry and the energy ---------------------------------------------------------------------
def test_rodrigues_and_its_inverse_match_opencv():
    rng = np.random.default_rng(0)
    for v in [np.zeros(3), np.array([1e-6, 0, 0]), *rng.normal(size=(5, 3)), np.array([0.0, math.pi - 1e-4, 0.0])]:
        R = rodrigues(torch.tensor(v, dtype=torch.float64))
        R_cv, _ = cv2.Rodrigues(v.reshape(3, 1))
        assert np.allclose(R.numpy(), R_cv, atol=1e-9)
        back = rotation_to_axis_angle(torch.tensor(R_cv))
        assert np.allclose(cv2.Rodrigues(back.reshape(3, 1))[0], R_cv, atol=1e-9)


def test_energy_is_the_method_sum_checked_against_camera_project(default_model):
    m = default_model
    w_id, w_exp, r, T = sample_face(m, 0)
    P, uv = observe(m, w_id, w_exp, r, T, LONG_FOCUS, 1.0, 0)
    Tg = T + torch.tensor([0.001, -0.002, 0.003])
    for mode, scale in (("sum", 1.0), ("mean", 1.0 / 68)):
        cfg = FitConfig(reprojection=mode)
        e = FaceFitEnergy(m, torch.tensor(LONG_FOCUS.K), cfg)
        E = e(r, T, w_id, w_exp, torch.tensor(uv, dtype=torch.float32), Tg)
        reproj = ((LONG_FOCUS.project(P) - uv) ** 2).sum() * scale       # Camera.project as the reference
        prior_t = cfg.lambda_translation * ((Tg - T).double().numpy() ** 2).sum() / cfg.translation_prior_unit_m ** 2
        d_id = (w_id - m.id_mean).double().numpy()
        d_exp = (w_exp - m.exp_mean).double().numpy()
        maha = (cfg.lambda_id * d_id @ np.linalg.solve(m.id_cov.double().numpy(), d_id)
                + cfg.lambda_exp * d_exp @ np.linalg.solve(m.exp_cov.double().numpy(), d_exp))
        assert float(E) == pytest.approx(reproj + prior_t + maha, rel=2e-3)


@pytest.mark.parametrize("block", ["pose", "id", "exp"])
def test_analytic_normal_equations_match_autograd(default_model, block):
    m = default_model
    w_id, w_exp, r, T = sample_face(m, 1)
    _, uv = observe(m, w_id, w_exp, r, T, LONG_FOCUS, 2.0, 1)
    lm = torch.tensor(uv, dtype=torch.float32)
    R = rodrigues(r + 0.05)
    Tg = T + 0.004
    lins = {}
    for jac in ("analytic", "autograd"):
        e = FaceFitEnergy(m, torch.tensor(LONG_FOCUS.K), FitConfig(jacobian=jac))
        if block == "pose":
            lin, cost, retract = pose_block(e, m.landmarks(w_id, w_exp)[0], lm, Tg)
            x = (R, T + 0.01)
        elif block == "id":
            lin, cost, retract = weight_block(e, [(m.landmark_id_basis(w_exp), R, T, lm)] * 2, "id")
            x = w_id * 1.05
        else:
            lin, cost, retract = weight_block(e, [(m.landmark_exp_basis(w_id), R, T, lm)], "exp")
            x = w_exp + 0.01
        lins[jac] = lin(x)
        assert float(lins[jac].cost) == pytest.approx(float(cost(x)), rel=1e-4)
    a, b = lins["analytic"], lins["autograd"]
    scale = b.A.abs().max()
    assert torch.allclose(a.A, b.A, atol=1e-4 * scale, rtol=1e-3)
    assert torch.allclose(a.g, b.g, atol=1e-4 * b.g.abs().max(), rtol=1e-3)


# -- recovery from known parameters ------------------------------------------------------------------
def _recover(m, seeds, prior_noise_m, cfg=None):
    out = []
    for s in seeds:
        w_id, w_exp, r, T = sample_face(m, s)
        P, uv = observe(m, w_id, w_exp, r, T, LONG_FOCUS, 0.5, s)
        rng = np.random.default_rng(100 + s)
        Tg = None if prior_noise_m is None else T.double().numpy() + rng.normal(0, prior_noise_m, 3)
        f = fit(uv, m, LONG_FOCUS, Tg, cfg)
        out.append((np.linalg.norm(f.landmarks_3d - P, axis=1).mean(), abs(f.translation[2] - float(T[2])), f.rmse_px))
    return np.array(out)


def test_recovery_ict_under_2mm_and_depth_prior_cuts_z_error(ict_model):
    """The method's fit (its Gaussian w_exp block, which can express any expression the model has) to
    one image's landmarks recovers the face to the landmarks' noise level.  (The blendshape solver
    holds channels 68 landmarks cannot see at 0 and is sparse: it is tested on sequences.)"""
    seeds = range(3)
    method = FitConfig(expressions="gaussian")
    with_prior = _recover(ict_model, seeds, 0.0, method)
    print("ICT recovery with exact depth prior: 3D mm", (with_prior[:, 0] * 1e3).round(2), "z mm", (with_prior[:, 1] * 1e3).round(3))
    assert with_prior[:, 0].mean() < 2e-3
    assert with_prior[:, 2].max() < 1.0                    # fitted to the noise level (0.5 px), not beyond
    # A realistic depth prior (2 mm of noise) against none: the z error at least 5x smaller.
    noisy = _recover(ict_model, seeds, 0.002, method)
    none = _recover(ict_model, seeds, None, method)
    print("z error mm, prior (2 mm noise):", (noisy[:, 1] * 1e3).round(2), "no prior:", (none[:, 1] * 1e3).round(2))
    assert none[:, 1].mean() > 5 * noisy[:, 1].mean()


def test_recovery_default_model_and_depth_prior(default_model):
    seeds = range(3)
    with_prior = _recover(default_model, seeds, 0.0)
    none = _recover(default_model, seeds, None)
    print("default recovery: 3D mm", (with_prior[:, 0] * 1e3).round(2), "z mm without prior", (none[:, 1] * 1e3).round(2))
    assert np.median(with_prior[:, 0]) < 2e-3
    assert none[:, 1].mean() > 5 * max(with_prior[:, 1].mean(), 1e-4)


def test_tracker_holds_identity_and_follows_a_sequence(ict_model):
    m = ict_model
    w_id, _, _, _ = sample_face(m, 5)
    lms, priors, truth = [], [], []
    rng = np.random.default_rng(5)
    nb = len(m.expression_names)
    jaw = m.expression_names.index("jawOpen")
    for i in range(12):
        r = torch.tensor([0.1 * math.sin(i / 3), 0.3 * math.sin(i / 4), 0.0])
        T = torch.tensor([0.01 * i / 12, 0.0, 1.2])
        c = torch.zeros(nb + 1)
        c[1 + jaw] = 0.4 * (1 + math.sin(i / 2)) / 2
        c[0] = 1 - c[1:].sum()
        P, uv = observe(m, w_id, m.expression_factor.T @ c, r, T, LONG_FOCUS, 0.5, i)
        lms.append(uv)
        priors.append(T.double().numpy() + rng.normal(0, 0.002, 3))
        truth.append(P)
    tracker = FaceTracker(m, LONG_FOCUS, FitConfig()).fit(lms, priors)
    fits = tracker.track(lms, priors)
    assert all(np.array_equal(f.w_id, fits[0].w_id) for f in fits)
    err = [np.linalg.norm(f.landmarks_3d - P, axis=1).mean() for f, P in zip(fits, truth)]
    rmse = [f.rmse_px for f in fits]
    truth_jaw = [0.4 * (1 + math.sin(i / 2)) / 2 for i in range(12)]
    got_jaw = [f.blendshapes["jawOpen"] for f in fits]
    print("tracking 3D mm", np.round(np.array(err) * 1e3, 2), "rmse px", np.round(rmse, 2), "jawOpen", np.round(got_jaw, 2))
    assert np.median(err) < 3e-3 and np.median(rmse) < 1.5
    # Measured limit: with 68 landmarks and the method's weak priors the held identity absorbs part of
    # the jaw opening (jawOpen comes back biased low, see docs/face.md); the track still follows it.
    assert np.corrcoef(got_jaw, truth_jaw)[0, 1] > 0.5


def test_distorted_landmarks_are_undistorted_first(default_model):
    m = default_model
    w_id, w_exp, r, T = sample_face(m, 2)
    T = T + torch.tensor([0.22, 0.12, 0.0])                 # off-centre, where the lens distorts most
    P, uv = observe(m, w_id, w_exp, r, T, LONG_FOCUS, 0.0, 2)
    dist = np.array([-0.2, 0.1, 0.001, -0.001, 0.0])
    cam_d = Camera(K=LONG_FOCUS.K, dist=dist, size=LONG_FOCUS.size)
    uv_d = cv2.projectPoints(P, np.zeros(3), np.zeros(3), LONG_FOCUS.K, dist)[0].reshape(-1, 2)   # OpenCV distorts
    assert np.abs(uv_d - uv).max() > 3                      # distortion matters here
    # Exact recovery needs the unbiased expression block: sample_face draws any of the 52 channels (gaze
    # and tongue too), which the default blendshape solver holds at 0 and shrinks by its L1 term.
    cfg = FitConfig(expressions="gaussian")
    a = fit(uv, m, LONG_FOCUS, T.numpy(), cfg)
    b = fit(uv_d, m, cam_d, T.numpy(), cfg)
    assert np.abs(a.landmarks_3d - b.landmarks_3d).max() < 2e-4 and b.rmse_px < 0.3


# -- real faces (300-W / LFPW test, ground-truth landmarks) ------------------------------------------
def _real_error(model, folder: Path, n: int | None):
    files = sorted(folder.glob("*.pts"))
    if n:
        files = files[:: max(1, len(files) // n)][:n]
    errs = []
    for f in files:
        p = read_landmarks(f)
        cam = crop_camera(f.with_suffix(".jpg"))          # unknown focal: 3x the crop side (see crop_camera)
        fr = fit(p, model, cam, source=str(f))
        errs.append(np.linalg.norm(cam.project(fr.landmarks_3d) - p, axis=1).mean() / np.linalg.norm(p[36] - p[45]))
    return np.array(errs)


def test_real_faces_subset_under_3pct_iod(shared_data, default_model, ict_model):
    folder = shared_data("faces68/test")
    for name, model in (("default", default_model), ("ict", ict_model)):
        e = _real_error(model, folder, 12)
        print(f"{name}: 300-W test subset mean error {e.mean() * 100:.2f} % IOD")
        assert e.mean() < 0.03


@pytest.mark.slow
def test_real_faces_all_224_under_3pct_iod(shared_data, default_model, ict_model):
    folder = shared_data("faces68/test")
    for name, model in (("default", default_model), ("ict", ict_model)):
        e = _real_error(model, folder, None)
        print(f"{name}: 300-W test ({len(e)} faces) mean error {e.mean() * 100:.2f} % IOD, max {e.max() * 100:.2f}")
        assert len(e) == 224 and e.mean() < 0.03


def test_pts_are_read_one_based(shared_data):
    f = sorted(shared_data("faces68/test").glob("*.pts"))[0]
    lines = f.read_text().splitlines()
    first = [float(v) for v in lines[lines.index("{") + 1].split()]
    p = read_landmarks(f)
    assert p.shape == (68, 2) and np.allclose(p[0], np.array(first) - 1.0)


# -- bad input -----------------------------------------------------------------------------------------
def test_bad_landmarks_and_missing_camera_are_input_errors(default_model, tmp_path):
    m = default_model
    good = LONG_FOCUS.project((m.landmarks(m.id_mean, m.exp_mean)[0] + torch.tensor([0, 0, 1.0])).double().numpy())
    with pytest.raises(InputError, match="need 68 landmarks"):
        fit(good[:60], m, LONG_FOCUS)
    nan = good.copy()
    nan[5] = np.nan
    with pytest.raises(InputError, match="NaN"):
        fit(nan, m, LONG_FOCUS)
    with pytest.raises(InputError, match="collapsed"):
        fit(np.full((68, 2), 100.0) + np.random.default_rng(0).normal(0, 0.1, (68, 2)), m, LONG_FOCUS)
    with pytest.raises(InputError, match="no camera"):
        fit(good, m, None)
    with pytest.raises(InputError, match="translation prior"):
        fit(good, m, LONG_FOCUS, translation_prior=[0.0, 0.0, -1.0])
    bad = tmp_path / "x.pts"
    bad.write_text("version: 1\nn_points: 2\n{\n1 2\n3 4\n}\n")
    with pytest.raises(InputError, match="x.pts: need 68 landmarks"):
        read_landmarks(bad)


def test_truncated_or_npz_landmark_npy_is_an_input_error_naming_the_file(tmp_path):
    good = tmp_path / "good.npy"
    pts = np.random.default_rng(0).uniform(100, 200, (68, 2))
    np.save(good, pts)
    assert np.array_equal(read_landmarks(good), pts)
    truncated = tmp_path / "truncated.npy"
    truncated.write_bytes(good.read_bytes()[:100])                 # the header and part of the data
    archive = tmp_path / "archive.npy"
    with open(archive, "wb") as f:
        np.savez(f, landmarks=np.zeros((68, 2)))                   # an npz under an .npy name
    for path in (truncated, archive):
        with pytest.raises(InputError, match="not a readable .npy") as err:
            read_landmarks(path)
        assert err.value.source == str(path)


# -- CLI and config -----------------------------------------------------------------------------------
def test_config_file_matches_the_dataclass_defaults():
    cfg = load_config(FitConfig, ROOT / "configs" / "face_fit.toml")
    assert cfg == FitConfig()
    import tomllib
    keys = set(tomllib.loads((ROOT / "configs" / "face_fit.toml").read_text()))
    assert keys == {f.name for f in dataclasses.fields(FitConfig)}
    assert (cfg.lambda_translation, cfg.lambda_id, cfg.lambda_exp) == (1.0, 0.001, 0.001)


def test_cli_face_fit_writes_fit_json(shared_data, tmp_path):
    from hcap.cli import main

    src = shared_data("faces68/test")
    folder = tmp_path / "in"
    folder.mkdir()
    for f in sorted(src.glob("*.pts"))[:3]:
        (folder / f.name).write_bytes(f.read_bytes())
        (folder / f.with_suffix(".jpg").name).write_bytes(f.with_suffix(".jpg").read_bytes())
    out = tmp_path / "fit.json"
    assert main(["face", "fit", "--landmarks", str(folder), "--model", "default", "--focal", "1200", "--out", str(out)]) == 0
    d = json.loads(out.read_text())
    assert d["format"] == "hcap.face.fit" and len(d["frames"]) == 3
    fr = d["frames"][0]
    assert len(fr["R"]) == 3 and len(fr["T"]) == 3 and 0.3 < fr["T"][2] < 3.0
    assert set(fr["blendshapes"]) == set(d["blendshape_names"]) and len(d["blendshape_names"]) == 52
    assert all(0.0 <= v <= 1.0 for v in fr["blendshapes"].values())
    assert fr["rmse_px"] < 0.05 * np.linalg.norm(np.subtract(*read_landmarks(folder / Path(fr["source"]).name)[[36, 45]]))
    # A rig file gives the colour camera; a translation prior per file by stem.
    rig = tmp_path / "rig.json"
    Rig(color=Camera.from_focal(1200.0, (448, 448)), depth=Camera.from_focal(525.0, (640, 480))).save(rig)
    prior = tmp_path / "T.json"
    prior.write_text(json.dumps({p.stem: [0.0, 0.0, 1.0] for p in folder.glob("*.pts")}))
    assert main(["face", "fit", "--landmarks", str(folder), "--camera", str(rig), "--translation-prior", str(prior),
                 "--sequence", "--out", str(out)]) == 0
    d = json.loads(out.read_text())
    assert d["sequence"] and all(abs(f["T"][2] - 1.0) < 0.02 for f in d["frames"])
    assert len({tuple(f["w_id"]) for f in d["frames"]}) == 1             # identity held over the sequence
    # Bad input: exit 1 with the file named.
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "a.npy").write_bytes(b"")
    np.save(bad / "a.npy", np.zeros((10, 2)))
    assert main(["face", "fit", "--landmarks", str(bad), "--focal", "1000", "--size", "640", "480", "--out", str(out)]) == 1


# -- the blendshape expression solver ------------------------------------------------------------


@pytest.fixture(scope="module")
def expression_take(default_model):
    """90 frames of the simulated session's expressions (hcap.synthetic: jaw, mouth corners, stretch,
    lips, brows, blinks; the other channels 0) on a turning head, 1 px landmark noise, and one landmark
    per frame thrown 40 px off (a detector's outlier)."""
    return simulated_expression_take(default_model, noise_px=1.0, seed=3)


def _track_weights(m, take, config):
    w_id, lms, priors, _ = take
    fits = FaceTracker(m, FACE_RIG, config).hold_identity(w_id).track(lms, priors)
    return np.array([[f.blendshapes[k] for k in m.expression_names] for f in fits])


def test_blendshape_jacobian_matches_autograd(default_model):
    from hcap.face.expressions import BlendshapeBasis, BlendshapeSolver, ExpressionConfig, ExpressionEnergy

    m = default_model
    w_id, _, r, T = sample_face(m, 5)
    basis = BlendshapeBasis(m, w_id)
    cfg = ExpressionConfig()
    energy = ExpressionEnergy(basis, torch.tensor(LONG_FOCUS.K), cfg)
    b = torch.rand(basis.k, generator=torch.Generator().manual_seed(1)) * 0.5
    R = rodrigues(r)
    lm = torch.rand(68, 2) * 200 + 800
    w = torch.rand(68) + 0.2
    ref = torch.func.jacfwd(lambda x: energy.residuals(x, R, T, lm, None, w)[:136])(b)
    C = R @ (basis.X0 + torch.matmul(basis.D, b)) + T[:, None]
    iz, xy = 1 / C[2], C[:2] / C[2]
    f2w = energy.K.diagonal()[:2, None] * energy.rw * w.sqrt()
    J, _ = BlendshapeSolver(basis, cfg).jacobian(R, iz, xy, f2w)
    assert torch.allclose(J, ref, rtol=1e-4, atol=1e-4 * float(ref.abs().max()))


def test_box_qp_matches_a_bounded_quasi_newton(default_model):
    """solve_box_qp against scipy's L-BFGS-B on random strictly convex problems with active bounds."""
    from scipy.optimize import minimize

    from hcap.face.expressions import solve_box_qp

    rng = np.random.default_rng(0)
    for _ in range(20):
        n = int(rng.integers(3, 40))
        A = rng.normal(size=(n + 5, n))
        H, q = A.T @ A + 0.01 * np.eye(n), rng.normal(size=n) * 3
        x = solve_box_qp(torch.tensor(H), torch.tensor(q), torch.zeros(n), iterations=50).numpy()
        ref = minimize(lambda v: 0.5 * v @ H @ v + q @ v, np.full(n, 0.5), jac=lambda v: H @ v + q,
                       bounds=[(0, 1)] * n, method="L-BFGS-B", options=dict(ftol=1e-14, gtol=1e-10, maxiter=5000)).x
        assert x.min() >= 0 and x.max() <= 1
        f = lambda v: 0.5 * v @ H @ v + q @ v  # noqa: E731
        assert f(x) <= f(ref) + 1e-7 * (1 + abs(f(ref)))


def test_blendshape_solver_follows_the_truth_bounded_sparse_smooth(default_model, expression_take):
    """Against the simulated truth: the default solver's weights are in [0, 1], the channels 68 landmarks
    cannot see are exactly 0, and the issue's figures hold (r, inactive weight, jitter, MAE); the
    method's unbounded Gaussian solver fails them on the same frames."""
    from hcap.face.expressions import UNOBSERVABLE
    from hcap.synthetic.demo import expression_figures

    m = default_model
    truth = expression_take[3]
    est = _track_weights(m, expression_take, FitConfig())
    assert est.min() >= 0.0 and est.max() <= 1.0
    hidden = [m.expression_names.index(n) for n in UNOBSERVABLE]
    assert np.all(est[:, hidden] == 0.0)
    fig = expression_figures(est, truth)
    assert fig["expression_active_r"] >= 0.8
    assert fig["expression_inactive_mean"] <= 0.02
    assert fig["expression_jitter_ratio"] <= 2.0
    assert fig["expression_mae"] <= 0.05
    gauss = expression_figures(_track_weights(m, expression_take, FitConfig(expressions="gaussian")), truth)
    assert gauss["expression_inactive_mean"] > 0.02 or gauss["expression_jitter_ratio"] > 2.0


def test_blendshape_solver_without_its_temporal_sparse_or_robust_terms_is_worse(default_model, expression_take):
    """Each term earns its place: removing the temporal term raises the jitter, the L1 term the weight on
    channels that are 0 in the truth, Huber's weights the error under the outlier landmark."""
    from hcap.face.expressions import ExpressionConfig
    from hcap.synthetic.demo import expression_figures

    m = default_model
    truth = expression_take[3]
    base = ExpressionConfig()

    def figures(**kw):
        return expression_figures(_track_weights(m, expression_take, FitConfig(expression=dataclasses.replace(base, **kw))), truth)

    ref = figures()
    assert figures(lambda_smooth=0.0)["expression_jitter_ratio"] > 1.3 * ref["expression_jitter_ratio"]
    assert figures(lambda_sparse=0.0)["expression_inactive_mean"] > 1.5 * ref["expression_inactive_mean"]
    assert figures(huber_px=1e6)["expression_mae"] > ref["expression_mae"]
    # Every channel solved (gaze, tongue, ... included): the hidden channels take up weight they do not have.
    from hcap.face.expressions import UNOBSERVABLE

    allc = figures(include=tuple(UNOBSERVABLE))
    assert allc["expression_inactive_mean"] > ref["expression_inactive_mean"]
