"""Benchmark of hcap calibrate: speed against plain OpenCV, and accuracy on rendered rigs.

    python benchmarks/bench_calibrate.py [--repeats 5] [--seeds 5]

(OpenCV is set to one thread inside.)

Speed, medians over repeats, on the 13 real pairs of ``calib/opencv_stereo``:
  * peer: the plain OpenCV pipeline of its stereo_calib sample (findChessboardCorners, cornerSubPix
    11x11, calibrateCamera for each camera, stereoCalibrate with fixed intrinsics);
  * hcap: :func:`hcap.calib.calibrate_rig` on the same files (adds the partial-board check, the
    canonical corner order, per-view poses, spread and outlier flags); the ratio hcap / peer;
  * render: :func:`hcap.synthetic.chessboard.render_chessboard` per image, 960x540 and 640x576, 6x6 supersampling.
Accuracy: relative-pose errors (mm, degrees) of rendered rigs (960x540 colour, 640x576 depth, 12
views, blur 0.6 px, noise 1 grey level) over several seeds, with the depth camera calibrated and
with its intrinsics given.  Writes ``benchmarks/results/bench_calibrate.json``.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import cv2
import numpy as np

from hcap._shared import REPO_ROOT, shared_data_dir
from hcap.calib import Chessboard, DetectionConfig, CalibrationConfig, calibrate_rig, rotation_angle_deg
from hcap.synthetic.chessboard import random_rig_poses, render_chessboard, rotation
from hcap.camera import Camera

BOARD = Chessboard(9, 6, 0.025)
COLOR = Camera(np.array([[1000.0, 0, 481.2], [0, 999.5, 268.9], [0, 0, 1]]), [-0.12, 0.09, 0.0007, -0.0004, 0.0], (960, 540))
DEPTH = Camera(np.array([[505.3, 0, 322.3], [0, 505.9, 290.1], [0, 0, 1]]), [0.08, -0.15, 0.001, -0.0005, 0.03], (640, 576))
TRUE_M = np.eye(4)
TRUE_M[:3, :3] = rotation([0.3, 1.0, 0.2], 1.5)
TRUE_M[:3, 3] = [-0.062, 0.004, 0.002]


def opencv_peer(left: list[Path], right: list[Path]) -> dict:
    """OpenCV's stereo_calib sample pipeline, as plain cv2 calls."""
    obj = np.zeros((54, 3), np.float32)
    obj[:, :2] = np.mgrid[0:9, 0:6].T.reshape(-1, 2) * 0.025
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.01)
    pts = []
    for files in (left, right):
        cs = []
        for f in files:
            g = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
            ok, c = cv2.findChessboardCorners(g, (9, 6), None, cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
            cs.append(cv2.cornerSubPix(g, c.reshape(-1, 1, 2), (11, 11), (-1, -1), crit))
        pts.append(cs)
    cams = [cv2.calibrateCamera([obj] * len(c), c, (640, 480), None, None)[:3] for c in pts]
    out = cv2.stereoCalibrate([obj] * len(pts[0]), pts[0], pts[1], cams[0][1], cams[0][2], cams[1][1], cams[1][2], (640, 480), flags=cv2.CALIB_FIX_INTRINSIC)
    return {"rms_left": cams[0][0], "rms_right": cams[1][0], "stereo_rms": out[0], "baseline_mm": float(np.linalg.norm(out[6]) * 1000)}


def median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def rendered_accuracy(seed: int) -> dict:
    rng = np.random.default_rng(seed)
    poses = random_rig_poses(COLOR, DEPTH, TRUE_M, BOARD, 12, distance_m=(0.35, 0.65), rng=rng)
    kw = dict(supersample=6, blur_sigma_px=0.6, noise_std=1.0, rng=rng)
    color = [render_chessboard(COLOR, BOARD, p, **kw) for p in poses]
    depth = [render_chessboard(DEPTH, BOARD, TRUE_M @ p, **kw) for p in poses]
    out = {"seed": seed}
    for name, cam in (("calibrated", None), ("given_depth_K", DEPTH)):
        M = calibrate_rig(color, depth, BOARD, depth_camera=cam).rig.depth_from_color
        out[name] = {
            "translation_error_mm": float(np.linalg.norm(M[:3, 3] - TRUE_M[:3, 3]) * 1000),
            "rotation_error_deg": float(rotation_angle_deg(M[:3, :3] @ TRUE_M[:3, :3].T)),
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--seeds", type=int, default=5)
    args = ap.parse_args()
    cv2.setNumThreads(1)

    folder = shared_data_dir() / "calib" / "opencv_stereo"
    left, right = sorted(folder.glob("left*.jpg")), sorted(folder.glob("right*.jpg"))
    results: dict = {"machine": platform.platform(), "cv2": cv2.__version__, "repeats": args.repeats}

    ref_cfg = CalibrationConfig(detection=DetectionConfig(adaptive_window=False))
    peer = opencv_peer(left, right)
    hcap_ref = calibrate_rig(left, right, BOARD, config=ref_cfg)
    hcap_def = calibrate_rig(left, right, BOARD)
    t_peer = median_time(lambda: opencv_peer(left, right), args.repeats)
    t_hcap = median_time(lambda: calibrate_rig(left, right, BOARD, config=ref_cfg), args.repeats)
    results["opencv_stereo"] = {
        "peer_opencv_s": t_peer,
        "hcap_s": t_hcap,
        "ratio_hcap_over_peer": t_hcap / t_peer,
        "peer_figures": peer,
        "hcap_fixed_window": {
            "rms_color": hcap_ref.color.camera.rms_px, "rms_depth": hcap_ref.depth.camera.rms_px,
            "stereo_rms": hcap_ref.stereo.rms_px, "baseline_mm": hcap_ref.stereo.baseline_m * 1000,
            "rotation_deg": hcap_ref.stereo.rotation_deg,
        },
        "hcap_default": {
            "rms_color": hcap_def.color.camera.rms_px, "rms_depth": hcap_def.depth.camera.rms_px,
            "stereo_rms": hcap_def.stereo.rms_px, "baseline_mm": hcap_def.stereo.baseline_m * 1000,
            "rotation_deg": hcap_def.stereo.rotation_deg, "spread": hcap_def.spread.summary(),
        },
    }
    print(f"opencv_stereo, 13 pairs: peer OpenCV {t_peer:.3f} s, hcap {t_hcap:.3f} s (ratio {t_hcap / t_peer:.2f})")
    print(f"  figures: peer {peer}")
    print(f"  hcap (fixed window): {results['opencv_stereo']['hcap_fixed_window']}")

    pose = random_rig_poses(COLOR, DEPTH, TRUE_M, BOARD, 1, rng=np.random.default_rng(0))[0]
    for name, cam, P in (("color_960x540", COLOR, pose), ("depth_640x576", DEPTH, TRUE_M @ pose)):
        t = median_time(lambda: render_chessboard(cam, BOARD, P, supersample=6, blur_sigma_px=0.6, noise_std=1.0), args.repeats)
        results[f"render_{name}_s"] = t
        print(f"render {name}, 6x6 supersampling: {t:.3f} s")

    acc = [rendered_accuracy(s) for s in range(1, args.seeds + 1)]
    results["rendered_accuracy"] = acc
    for name in ("calibrated", "given_depth_K"):
        t = [a[name]["translation_error_mm"] for a in acc]
        r = [a[name]["rotation_error_deg"] for a in acc]
        results[f"rendered_{name}_summary"] = {"translation_median_mm": statistics.median(t), "translation_max_mm": max(t),
                                                "rotation_median_deg": statistics.median(r), "rotation_max_deg": max(r)}
        print(f"rendered rigs ({name}), {len(acc)} seeds: translation median {statistics.median(t):.3f} mm, max {max(t):.3f} mm; "
              f"rotation median {statistics.median(r):.4f} deg, max {max(r):.4f} deg")

    out = REPO_ROOT / "benchmarks" / "results" / "bench_calibrate.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
