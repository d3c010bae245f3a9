"""Benchmark of the face fit: tracking a frame (warm start, identity held) and the first-frame / keyframe cost.

Synthetic sequence with known truth: a random identity from the model's prior, a head turning and
nodding (±20°) with expressions changing smoothly, seen by a long-focus camera (f = 3000 px,
1920x1080, face at 1.2 m), landmarks with 0.5 px noise, the depth prior T_g = true T + 2 mm noise.
One core (torch.set_num_threads(1)).  The default tracker solves blendshape weights
(hcap.face.expressions); beside it, in the same run, the method's Gaussian w_exp block it replaced.
Peers in the same run, quoted as ratios: the same tracking loop
through the generic block solvers (solve_pose / solve_expression with closed-form Jacobians: what
FaceTracker ran before its HeldIdentityProblem fast path) and the tracker with autograd Jacobians
(torch.func.jacfwd).  The offline stage (FaceTracker.smooth, a separate pass over the tracked
take) is timed per frame beside them.  Per-frame times are medians over the frames, then the median over repeats;
the machine's 1-minute load is recorded with each figure (the machine is shared).

    python benchmarks/bench_face_fit.py [--model default] [--frames 200] [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hcap.camera import Camera  # noqa: E402
from hcap.face.fitting import (FaceFitEnergy, FitConfig, _check_prior, _prepare, fit,  # noqa: E402
                               rodrigues, solve_expression, solve_pose)
from hcap.face.tracker import FaceTracker  # noqa: E402
from hcap.face.model import BilinearFaceModel  # noqa: E402


def synthetic_sequence(model: BilinearFaceModel, cam: Camera, n: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    rng = np.random.default_rng(seed)
    w_id = model.id_mean + torch.linalg.cholesky(model.id_cov.double()).float() @ torch.randn(model.n_id, generator=g)
    nb = len(model.expression_names)
    t = np.linspace(0, 2 * np.pi, n)
    lms, priors, truth = [], [], []
    for i in range(n):
        r = torch.tensor([0.35 * np.sin(t[i] * 1.3), 0.35 * np.sin(t[i]), 0.1 * np.sin(2 * t[i])], dtype=torch.float32)
        T = torch.tensor([0.02 * np.sin(t[i]), -0.01, 1.2 + 0.05 * np.cos(t[i])], dtype=torch.float32)
        c = np.zeros(nb + 1)
        for j, k in enumerate((model.expression_names.index(x) for x in ("jawOpen", "mouthSmileLeft", "mouthSmileRight", "eyeBlinkLeft")
                               if x in model.expression_names)):
            c[1 + k] = 0.5 * (1 + np.sin(t[i] * (j + 1) + j))
        c[0] = 1 - c[1:].sum()
        w_exp = model.expression_factor.T @ torch.tensor(c, dtype=torch.float32)
        P = model.landmarks(w_id, w_exp)[0] @ rodrigues(r).T + T
        lms.append(cam.project(P.double().numpy()) + rng.normal(0, 0.5, (68, 2)))
        priors.append(T.double().numpy() + rng.normal(0, 0.002, 3))
        truth.append(P.double().numpy())
    return lms, priors, truth


def time_tracking(model, cam, lms, priors, cfg, repeats):
    tracker = FaceTracker(model, cam, cfg).fit(lms, priors)
    per_frame, per_frame_cpu, fits = [], [], None
    for _ in range(repeats):
        tracker.reset()
        tracker.track_frame(lms[0], priors[0])             # cold first frame, not timed here
        times, cpu, out = [], [], []
        for lm, tg in zip(lms[1:], priors[1:]):
            t0, c0 = time.perf_counter(), time.process_time()
            out.append(tracker.track_frame(lm, tg))
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
        per_frame.append(statistics.median(times))
        per_frame_cpu.append(statistics.median(cpu))
        fits = out
    # Wall time is what a user sees; CPU time (this process only) is less disturbed by other load.  The
    # best repeat is the least disturbed one on the shared machine (reported beside the median, not instead).
    return statistics.median(per_frame), statistics.median(per_frame_cpu), min(per_frame), fits


def time_generic_blocks(model, cam, lms, priors, cfg, w_id, repeats):
    """The warm-start tracking loop through the generic block solvers (the pre-fast-path FaceTracker)."""
    energy = FaceFitEnergy(model, torch.as_tensor(cam.K, dtype=torch.float32), cfg)
    basis = model.landmark_exp_basis(w_id)
    warm = FaceTracker(model, cam, cfg).hold_identity(w_id)
    per_frame, errs = [], None
    for _ in range(repeats):
        warm.reset()
        f0 = warm.track_frame(lms[0], priors[0])             # the same cold first frame, not timed
        R = rodrigues(torch.from_numpy(f0.rotation).float())
        T, w = torch.from_numpy(f0.translation).float(), torch.from_numpy(f0.w_exp).float()
        times, pts3 = [], []
        with torch.no_grad():
            for lm_raw, tg_raw in zip(lms[1:], priors[1:]):
                t0 = time.perf_counter()
                lm, tg = _prepare(lm_raw, cam, "frame"), _check_prior(tg_raw, "frame")
                for _ in range(cfg.rounds):
                    pts = (basis @ w).reshape(68, 3)
                    R, T = solve_pose(energy, R, T, pts, lm, tg, cfg.tracking_iterations)
                    w = solve_expression(energy, R, T, basis, w, lm, cfg.tracking_iterations)
                pts3.append(((basis @ w).reshape(68, 3) @ R.T + T).double().numpy())
                times.append(time.perf_counter() - t0)
        per_frame.append(statistics.median(times))
        errs = pts3
    return statistics.median(per_frame), min(per_frame), errs


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default="default")
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "bench_face_fit.json"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    model = BilinearFaceModel.load(args.model)
    cam = Camera.from_focal(3000.0, (1920, 1080))
    lms, priors, truth = synthetic_sequence(model, cam, args.frames)
    cfg = FitConfig()
    results = {"model": args.model, "frames": args.frames, "repeats": args.repeats, "threads": 1,
               "machine": platform.processor() or platform.machine(), "torch": torch.__version__}

    # First frame: a cold single-image fit (identity, pose, expression from the mean face).
    first = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        fit(lms[0], model, cam, priors[0], cfg)
        first.append(time.perf_counter() - t0)
    results["first_frame_ms"] = statistics.median(first) * 1e3
    results["load_average_1min"] = os.getloadavg()[0]      # the machine's load while measuring
    t0 = time.perf_counter()
    FaceTracker(model, cam, cfg).fit(lms, priors)
    results["keyframe_identity_ms"] = (time.perf_counter() - t0) * 1e3

    med, med_cpu, best, fits = time_tracking(model, cam, lms, priors, cfg, args.repeats)
    results["load_average_1min_tracking"] = os.getloadavg()[0]
    err = [np.linalg.norm(f.landmarks_3d - P, axis=1).mean() * 1e3 for f, P in zip(fits, truth[1:])]
    results["tracking_frame_ms"] = med * 1e3
    results["tracking_frame_cpu_ms"] = med_cpu * 1e3
    results["tracking_frame_ms_best_repeat"] = best * 1e3
    results["tracking_rmse_px_median"] = statistics.median(f.rmse_px for f in fits)
    results["tracking_3d_error_mm_median"] = statistics.median(err)

    # The offline stage (FaceTracker.smooth: capture's default after tracking, skipped by --realtime)
    # over the same tracked frames: its cost per frame, beside the tracking's.
    tracker = FaceTracker(model, cam, cfg).fit(lms, priors)
    tracked = tracker.track(lms, priors)
    off = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        smoothed = FaceTracker(model, cam, cfg).hold_identity(tracker.w_id_).smooth(lms, priors, tracked)
        off.append((time.perf_counter() - t0) / len(lms))
    results["offline_stage_frame_ms"] = statistics.median(off) * 1e3
    results["offline_stage_3d_error_mm_median"] = statistics.median(
        np.linalg.norm(f.landmarks_3d - P, axis=1).mean() * 1e3 for f, P in zip(smoothed[1:], truth[1:]))

    # Side by side: the method's expression block (w_exp under the Gaussian prior, unbounded), which
    # the blendshape solver replaced as the default; same frames, same identity learning, same run.
    med_g, med_g_cpu, best_g, fits_g = time_tracking(model, cam, lms, priors, FitConfig(expressions="gaussian"),
                                                     args.repeats)
    results["tracking_frame_ms_gaussian_expressions"] = med_g * 1e3
    results["tracking_frame_cpu_ms_gaussian_expressions"] = med_g_cpu * 1e3
    results["tracking_frame_ms_best_repeat_gaussian_expressions"] = best_g * 1e3
    results["ratio_blendshapes_vs_gaussian_expressions"] = med / med_g
    results["tracking_3d_error_mm_median_gaussian_expressions"] = statistics.median(
        np.linalg.norm(f.landmarks_3d - P, axis=1).mean() * 1e3 for f, P in zip(fits_g, truth[1:]))

    # The speed / accuracy trade-off of the method's 3 tracking rounds: 1 round.
    med1, med1_cpu, _, fits1 = time_tracking(model, cam, lms, priors, FitConfig(rounds=1), args.repeats)
    results["tracking_frame_ms_1_round"] = med1 * 1e3
    results["tracking_frame_cpu_ms_1_round"] = med1_cpu * 1e3
    results["tracking_3d_error_mm_median_1_round"] = statistics.median(
        np.linalg.norm(f.landmarks_3d - P, axis=1).mean() * 1e3 for f, P in zip(fits1, truth[1:]))

    # Peer: the same loop through the generic block solvers (closed form, no reuse between blocks).
    w_id = FaceTracker(model, cam, cfg).fit(lms, priors).w_id_
    med_gb, best_gb, pts_gb = time_generic_blocks(model, cam, lms, priors, FitConfig(expressions="gaussian"), w_id,
                                                  args.repeats)
    results["tracking_frame_ms_generic_blocks"] = med_gb * 1e3
    results["tracking_frame_ms_generic_blocks_best_repeat"] = best_gb * 1e3
    results["tracking_3d_error_mm_median_generic_blocks"] = statistics.median(
        np.linalg.norm(P3 - P, axis=1).mean() * 1e3 for P3, P in zip(pts_gb, truth[1:]))
    results["speedup_fast_path_vs_generic_blocks"] = med_gb / med_g     # both with the Gaussian w_exp block
    results["load_average_1min_generic_blocks"] = os.getloadavg()[0]

    cfg_ad = FitConfig(jacobian="autograd")
    med_ad, _, _, _ = time_tracking(model, cam, lms[:40], priors[:40], cfg_ad, max(1, args.repeats // 2))
    results["tracking_frame_ms_autograd"] = med_ad * 1e3
    results["speedup_analytic_vs_autograd"] = med_ad / med
    results["target_tracking_frame_ms"] = 1.0
    results["method_reference_ms"] = "20 ms a frame including landmarks (the method's figure)"
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(results, indent=1) + "\n")
    for k, v in results.items():
        print(f"{k}: {v:.3f}" if isinstance(v, float) else f"{k}: {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
