"""Benchmark of the body scan (``hcap body scan``) at 320x240.

* The whole fusion loop (``scan_frames`` without the final mesh: box cut, raycast, ICP, TSDF
  integration) over a rendered turn-around of the reshaped default body, in frames per second --
  the issue's target is at least 15 frames/s on 2 cores.  Medians over repeats; wall clock and the
  process's CPU time (on a machine shared with other jobs the CPU time is the better guess of the
  quiet wall time of a single-threaded run).
* Its parts, per frame: TSDF integration of the full box, the raycast, the ICP.
* Peer in the same run: the textbook vectorised numpy projective TSDF update (meshgrid of voxel
  centres, 4x4 transform, projection, masked running average -- what most Python KinectFusion ports do),
  on the same volume and frame, quoted as a ratio.
* The same at 1.5 cm voxels (a third of the voxels) for the speed/detail trade-off, and each with
  one and two torch threads (the small ICP and raycast operations gain nothing from a second thread).

* ``--accuracy``: also the issue's accuracy run -- 60 frames of the reshaped body (known per-bone
  length and girth changes) turning once at 320x240, scanned with the defaults and rigged: the mean
  distance of the scan's vertices to the true surface and of the fitted joints to the true joints.

    python benchmarks/bench_body_scan.py [--frames 30] [--repeats 3] [--threads 1,2] [--accuracy]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hcap.synthetic.depth import render_turnaround
from hcap.body.fusion import (ScanConfig, TSDFVolume, extract_mesh, integrate_tsdf, raycast_tsdf,   # noqa: E402
                              scan_frames, track_frame)
from hcap.body.model import SkinnedBody  # noqa: E402
from hcap.body.scan_rig import reshaped_body  # noqa: E402
from hcap.camera import Camera  # noqa: E402


def timed(fn):
    t, c = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - t, time.process_time() - c


def numpy_integrate(tsdf, weight, origin, voxel, trunc, depth, camera, body_from_camera):
    """The textbook peer: every voxel centre through a 4x4 transform, projected, masked running average."""
    X, Y, Z = tsdf.shape
    g = np.stack(np.meshgrid(np.arange(X), np.arange(Y), np.arange(Z), indexing="ij"), -1).reshape(-1, 3)
    pts = origin + voxel * g.astype(np.float32)
    T = np.linalg.inv(body_from_camera).astype(np.float32)
    pc = pts @ T[:3, :3].T + T[:3, 3]
    z = pc[:, 2]
    u = np.round(pc[:, 0] / z * camera.fx + camera.cx).astype(np.int64)
    v = np.round(pc[:, 1] / z * camera.fy + camera.cy).astype(np.int64)
    H, W = depth.shape
    ok = (z > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    d = np.zeros_like(z)
    d[ok] = depth[v[ok], u[ok]]
    sdf = d - z
    upd = ok & (d > 0) & (sdf >= -trunc)
    obs = np.minimum(1.0, sdf[upd] / trunc)
    t, w = tsdf.reshape(-1), weight.reshape(-1)
    t[upd] = (t[upd] * w[upd] + obs) / (w[upd] + 1)
    w[upd] += 1


# The known shape change of the accuracy run (the same as tests/body/test_scan.py).
LENGTH = {"LeftUpLeg": 1.06, "RightUpLeg": 1.06, "LeftLeg": 1.06, "RightLeg": 1.06,
          "LeftArm": 0.95, "RightArm": 0.95, "LeftForeArm": 0.95, "RightForeArm": 0.95}
GIRTH = {"Spine": 1.12, "Spine1": 1.12, "LowerBack": 1.12, "LeftUpLeg": 1.08, "RightUpLeg": 1.08}


def accuracy(cam: Camera) -> dict:
    import trimesh
    from scipy.spatial import cKDTree

    from hcap.body.scan_rig import rig_scan

    truth = reshaped_body(SkinnedBody.load("default"), LENGTH, GIRTH)
    frames, M = render_turnaround(truth, cam, frames=60, seed=2)
    res, wall, _ = timed(lambda: scan_frames([(f"{i}", f) for i, f in enumerate(frames)], cam, ScanConfig(), progress=False))
    T = np.linalg.inv(M) @ np.linalg.inv(res.poses[0])  # scan body frame -> camera 0 -> truth model frame
    v = res.mesh.vertices @ T[:3, :3].T + T[:3, 3]
    gt = trimesh.sample.sample_surface_even(trimesh.Trimesh(truth.rest_vertices.numpy(), truth.faces.numpy()),
                                            400_000, seed=0)[0]
    d_scan = cKDTree(gt).query(v)[0]
    sv = trimesh.sample.sample_surface_even(trimesh.Trimesh(v, res.mesh.faces), 400_000, seed=0)[0]
    d_truth = cKDTree(sv).query(truth.rest_vertices.numpy())[0]
    rig, rig_wall, _ = timed(lambda: rig_scan(res.mesh.vertices, res.mesh.faces))
    J = rig.fit.joints @ T[:3, :3].T + T[:3, 3]
    err = np.linalg.norm(J - truth.rest_joints.numpy(), axis=1)
    r = {"scan_to_truth_mean_mm": float(d_scan.mean() * 1000), "scan_to_truth_p90_mm": float(np.percentile(d_scan, 90) * 1000),
         "truth_to_scan_mean_mm": float(d_truth.mean() * 1000), "joints_mean_mm": float(err.mean() * 1000),
         "joints_max_mm": float(err.max() * 1000), "joints_max_name": truth.joint_names[int(err.argmax())],
         "watertight": bool(res.mesh.is_watertight), "scan_s": wall, "rig_s": rig_wall}
    print(f"accuracy (60 frames, 320x240, default {ScanConfig().voxel_m * 100:g} cm voxels): scan -> truth {r['scan_to_truth_mean_mm']:.1f} mm mean "
          f"(p90 {r['scan_to_truth_p90_mm']:.1f}), truth -> scan {r['truth_to_scan_mean_mm']:.1f} mm (targets: 10 mm); "
          f"joints {r['joints_mean_mm']:.1f} mm mean, max {r['joints_max_mm']:.1f} ({r['joints_max_name']}) (target 20 mm)")
    return r


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", default="1,2", help="torch thread counts to run with, comma-separated (default 1,2)")
    ap.add_argument("--accuracy", action="store_true", help="also run the 60-frame accuracy check")
    args = ap.parse_args()
    threads = [int(t) for t in str(args.threads).split(",")]
    cam = Camera.from_focal(262.5, (320, 240))
    body = reshaped_body(SkinnedBody.load("default"), {"LeftLeg": 1.06, "RightLeg": 1.06}, {"Spine": 1.1})
    frames, _ = render_turnaround(body, cam, frames=args.frames, seed=0)
    seq = [(f"{i}", f) for i, f in enumerate(frames)]
    results = {"machine": platform.platform(), "python": platform.python_version(), "torch": torch.__version__,
               "threads": threads, "frames": args.frames, "size": [320, 240], "repeats": args.repeats}

    for n_threads, (label, vox, trunc) in [(t, c) for t in threads for c in (("voxel_10mm", 0.01, 0.04),
                                                                          ("voxel_15mm", 0.015, 0.04))]:
        torch.set_num_threads(n_threads)
        label = f"{label}_threads{n_threads}"
        cfg = ScanConfig(min_frames=1, voxel_m=vox, truncation_m=trunc)
        walls, cpus = [], []
        res = None
        for _ in range(args.repeats):
            res, w, c = timed(lambda: scan_frames(seq, cam, cfg, progress=False, extract=False))
            walls.append(w)
            cpus.append(c)
        vol = res.volume
        _, mc_wall, _ = timed(lambda: extract_mesh(vol))
        # Parts, on the fused volume and the middle frame.
        k = len(frames) // 2
        depth = torch.from_numpy(frames[k].astype(np.float32) / 1000)
        pose = res.poses[k]
        scratch = TSDFVolume.empty(vol.origin, vol.shape, vol.voxel_m, vol.truncation_m)
        part = {"integrate": [], "raycast": [], "icp": [], "numpy_peer": []}
        from hcap.body.fusion import _backproject_t, _raycast_hints, _subject_mask

        Pc = _backproject_t(depth, cam)
        subject = _subject_mask(depth, Pc, pose, vol, cfg)
        mask, start = _raycast_hints(depth, subject, cfg.raycast_downsample, cfg.truncation_m)
        cam_rc = cam.scaled((160, 120))
        idx = torch.nonzero(subject.reshape(-1)).squeeze(-1)
        t_np = np.ones(vol.shape, np.float32)
        w_np = np.zeros(vol.shape, np.float32)
        for _ in range(max(3, args.repeats)):
            part["integrate"].append(timed(lambda: integrate_tsdf(scratch, depth, subject, cam, pose))[1])
            part["numpy_peer"].append(timed(lambda: numpy_integrate(t_np, w_np, vol.origin.astype(np.float32), vol.voxel_m,
                                                                     vol.truncation_m, depth.numpy(), cam, pose))[1])
            maps, w, _ = timed(lambda: raycast_tsdf(vol, cam_rc, res.poses[k - 1], pixel_mask=mask, start_z=start))
            part["raycast"].append(w)
            part["icp"].append(timed(lambda: track_frame(Pc.reshape(-1, 3)[idx], idx, cam.size, maps, res.poses[k - 1],
                                                         res.poses[k - 1], cfg))[1])
        med = {key: statistics.median(v) * 1000 for key, v in part.items()}
        r = {
            "voxels": int(np.prod(vol.shape)), "shape": list(vol.shape),
            "fusion_fps_wall": args.frames / statistics.median(walls),
            "fusion_fps_cpu": args.frames / statistics.median(cpus),
            "integrate_ms": med["integrate"], "numpy_peer_integrate_ms": med["numpy_peer"],
            "peer_ratio": med["numpy_peer"] / med["integrate"],
            "raycast_ms": med["raycast"], "icp_ms": med["icp"], "marching_cubes_ms": mc_wall * 1000,
        }
        results[label] = r
        print(f"{label}: {r['voxels']} voxels; fusion {r['fusion_fps_wall']:.1f} frames/s wall, "
              f"{r['fusion_fps_cpu']:.1f} frames/s of CPU time (target 15); per frame: integrate {r['integrate_ms']:.1f} ms "
              f"(numpy peer {r['numpy_peer_integrate_ms']:.1f} ms, {r['peer_ratio']:.1f}x), raycast {r['raycast_ms']:.1f} ms, "
              f"ICP {r['icp_ms']:.1f} ms; marching cubes once {r['marching_cubes_ms']:.0f} ms")
    if args.accuracy:
        torch.set_num_threads(threads[0])
        results["accuracy"] = accuracy(cam)
    out = ROOT / "benchmarks" / "results" / "bench_body_scan.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
