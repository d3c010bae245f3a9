"""The offline body passes (``hcap body track``'s default, what ``hcap capture`` runs after pass 1) on
1 and 2 processes, side by side in one run: the demo session's depth take (``hcap.synthetic.session``,
default sizes: 90 frames at 320x240), tracked by ``track_files`` with ``workers=1`` and ``workers=2``
alternately, ``--rounds`` times each.

Reports per mode the medians of the wall time, the CPU time of this process and of the worker
(its start included), and the critical path (the larger of the two: the wall time on an idle
2-core host), their ratios, and whether the poses are the same bit for bit.  On a shared host the
wall time follows the other jobs' load; the CPU figures do not.

    python benchmarks/bench_body_passes.py [--seconds 3] [--rounds 2] [--out benchmarks/results/bench_body_passes.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "bench_body_passes.json"))
    args = ap.parse_args()
    torch.set_num_threads(1)

    from hcap.body.energies import PosePriorEnergy
    from hcap.body.model import SkinnedBody
    from hcap.body.prior import PosePrior
    from hcap.body.track import BodyTracker, track_files
    from hcap.body.track.checkpoint import take_fingerprint
    from hcap.camera import Camera
    from hcap.io.frames import list_depth_files
    from hcap.synthetic.session import SimConfig, simulate

    rows: dict = {1: [], 2: []}
    poses: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        cfg = SimConfig(seconds=args.seconds)
        simulate(tmp / "session", cfg, progress=False)
        files = list_depth_files(tmp / "session" / "depth", "*")
        camera = Camera.load(tmp / "session" / "kinect_intrinsics.json").scaled(tuple(cfg.depth_size))
        body = SkinnedBody.load("default")
        prior = PosePriorEnergy.from_pose_prior(PosePrior.load("default"))
        for _ in range(args.rounds):
            for workers in (1, 2):
                tracker = BodyTracker(body, camera, prior=prior)
                fp = take_fingerprint(files, camera, tracker.config, "default", "default")
                children0 = resource.getrusage(resource.RUSAGE_CHILDREN)
                t0, cpu0 = time.perf_counter(), time.process_time()
                Q, _ = track_files(tracker, files, tmp / f"ckpt{workers}.npz", fp, restart=True, workers=workers)
                wall, cpu_here = time.perf_counter() - t0, time.process_time() - cpu0
                children1 = resource.getrusage(resource.RUSAGE_CHILDREN)
                cpu_worker = (children1.ru_utime - children0.ru_utime) + (children1.ru_stime - children0.ru_stime)
                poses.setdefault(workers, []).append(Q)
                row = {"wall_seconds": wall, "cpu_seconds_here": cpu_here, "cpu_seconds_worker": cpu_worker,
                       "cpu_seconds_total": cpu_here + cpu_worker, "critical_path_seconds": max(cpu_here, cpu_worker)}
                rows[workers].append(row)
                print(f"workers={workers}: " + ", ".join(f"{k} {v:.2f}" for k, v in row.items()), flush=True)
    med = {w: {k: float(statistics.median(r[k] for r in rs)) for k in rs[0]} for w, rs in rows.items()}
    same = all(np.array_equal(poses[1][0], q) for qs in poses.values() for q in qs)
    result = {
        "what": "offline body passes (5 passes, refinement, choice, smoothing) of the demo's depth take",
        "frames": len(files), "rounds": args.rounds, "median": {f"workers_{w}": m for w, m in med.items()},
        "ratio_wall_1_to_2": med[1]["wall_seconds"] / med[2]["wall_seconds"],
        "ratio_critical_path_1_to_2": med[1]["critical_path_seconds"] / med[2]["critical_path_seconds"],
        "ratio_cpu_total_2_to_1": med[2]["cpu_seconds_total"] / med[1]["cpu_seconds_total"],
        "bit_identical": bool(same), "torch_threads": 1, "machine": platform.platform(),
        "load_average": list(os.getloadavg()),
    }
    print(f"1 -> 2 processes: wall x{result['ratio_wall_1_to_2']:.2f}, critical path "
          f"x{result['ratio_critical_path_1_to_2']:.2f}, total CPU x{result['ratio_cpu_total_2_to_1']:.2f}; "
          f"bit-identical: {same}")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
