"""Pipeline speed of ``hcap capture`` at 640x480 colour and 320x240 depth, in both body modes: the
default (the body tracked offline, target >= 5 frames/s whole) and ``--realtime`` (the live tracker,
target >= 15 frames/s per frame), on 2 cores.

Renders a synthetic session (``hcap.synthetic.session``, default sizes), captures it in each mode, and
reports the median time per frame of each per-frame stage (over all frames but the first, which starts
the body fit from the rest pose), the face fit per frame, the one-time stages, and the frame rates:

* ``fps_per_frame``: frames / (pass 1's wall time + face fit + merge): the per-frame work, with
  the depth segmentation of the next frames overlapping the body fit of this one (capture's
  ``prefetch_depth``: a worker process), so it is more than 1 / the sum of the stage medians;
* ``fps_total``: frames over the whole run's wall time (sync, calibration and exports included);
* ``cpu_seconds``: the run's CPU time, its worker processes' included (the depth segmentation's and,
  offline, the body passes' on ``body_pass_workers`` processes: ``hcap.body.track.parallel``).

Peer in the same run: the body tracker alone on the same depth frames (``BodyTracker.fit_frame``;
the method's figure for its body fit was 3 frames/s), with the ratio of the pipeline to it.

    python benchmarks/bench_capture.py [--seconds 3] [--out benchmarks/results/bench_capture.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--landmark-model", default="default", help="landmark cascade (.onnx) to run")
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "bench_capture.json"))
    args = ap.parse_args()
    torch.set_num_threads(1)

    from hcap.synthetic.session import SimConfig, simulate

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        cfg = SimConfig(seconds=args.seconds)
        simulate(tmp / "session", cfg, progress=False)
        modes = {name: _capture_mode(tmp, name, realtime, args.landmark_model, workers)
                 for name, realtime, workers in (("offline", False, 1), ("offline, 2 processes", False, 2),
                                                 ("realtime", True, 1))}
        res = modes["realtime"]["result"]
        p = res.params
        F = len(p["times_s"])
        med = modes["realtime"]["median_seconds_per_frame"]
        per_frame = 1.0 / res.summary["fps_per_frame_stages"]
        serial = sum(med.values())

        # Peer: the body tracker alone on the same frames.
        import cv2

        from hcap.body.depth import segment_person
        from hcap.body.energies import PosePriorEnergy
        from hcap.body.model import SkinnedBody
        from hcap.body.prior import PosePrior
        from hcap.body.track import BodyTracker
        from hcap.camera import Camera

        body = SkinnedBody.load("default")
        K = p["K_depth"]
        cam = Camera(K, size=cfg.depth_size)
        tracker = BodyTracker(body, cam, prior=PosePriorEnergy.from_pose_prior(PosePrior.load("default")))
        segs, floor = [], None
        for f in sorted((tmp / "session" / "depth").glob("*.png")):
            seg = segment_person(cv2.imread(str(f), cv2.IMREAD_UNCHANGED), cam, floor=floor)
            floor = seg.floor
            segs.append(seg)
        q1 = q2 = None
        body_times = []
        for seg in segs:
            t = time.perf_counter()
            fit = tracker.fit_frame(seg, q1, q2)
            body_times.append(time.perf_counter() - t)
            q2, q1 = q1, fit.q
        body_fps = 1.0 / float(np.median(body_times[1:]))

    modes = {k: {kk: vv for kk, vv in v.items() if kk != "result"} for k, v in modes.items()}
    result = {
        "what": "hcap capture, 640x480 colour + 320x240 depth, synthetic session, both body modes",
        "frames": F, "modes": modes, "median_seconds_per_frame": med, "fps_per_frame": 1.0 / per_frame,
        "fps_if_serial": 1.0 / serial,
        "peer_body_tracker_fps": body_fps, "ratio_pipeline_to_body_alone": (1.0 / per_frame) / body_fps,
        "method_body_fps": 3.0, "target_fps_realtime_per_frame": 15.0, "target_fps_offline_whole": 5.0,
        "meets_target": bool(1.0 / per_frame >= 15.0 and modes["offline"]["fps_total"] >= 5.0),
        "torch_threads": 1,
        "machine": platform.platform(), "load_average": list(os.getloadavg()),
        "note": "with prefetch_depth the depth stage is timed in its worker process, overlapping the body fit",
    }
    for k, v in med.items():
        print(f"{k:>22s}: {v * 1000:8.2f} ms/frame (median)")
    for name, m in modes.items():
        print(f"{name}: {m['fps_per_frame']:.2f} frames/s per frame, {m['fps_total']:.2f} frames/s whole "
              f"({m['wall_seconds']:.1f} s for {F} frames, {m['cpu_seconds']:.1f} s of CPU)")
    print(f"realtime per frame {result['fps_per_frame']:.2f} (target 15), offline whole {modes['offline']['fps_total']:.2f} "
          f"(target 5); body tracker alone {body_fps:.2f} frames/s (ratio {result['ratio_pipeline_to_body_alone']:.2f})")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")


def _capture_mode(tmp: Path, name: str, realtime: bool, landmark_model: str, workers: int) -> dict:
    """One capture of the session in ``tmp`` in a body mode (its offline passes on ``workers``
    processes: ``CaptureConfig.body_pass_workers``), and its figures."""
    from hcap.capture import FRAME_STAGES, CaptureConfig, capture

    t0, cpu0 = time.perf_counter(), _cpu_seconds()
    cfg = CaptureConfig(overlays=False, landmark_model=landmark_model, realtime=realtime, body_pass_workers=workers)
    res = capture(tmp / "session", tmp / f"out_{name.replace(', ', '_').replace(' ', '_')}", cfg, resume=False,
                  progress=False)
    wall, cpu = time.perf_counter() - t0, _cpu_seconds() - cpu0
    p = res.params
    secs = p["frame_seconds"][1:]
    med = {stage: float(np.median(secs[:, i])) for i, stage in enumerate(FRAME_STAGES)}
    F = len(p["times_s"])
    med["face fit"] = res.summary["stage_seconds"].get("face fit", 0.0) / F
    return {"result": res, "body_pass_workers": workers, "median_seconds_per_frame": med,
            "fps_per_frame": res.summary["fps_per_frame_stages"],
            "fps_total": F / wall, "wall_seconds": wall, "cpu_seconds": cpu,
            "stage_seconds": {k: round(v, 3) for k, v in res.summary["stage_seconds"].items()}}


def _cpu_seconds() -> float:
    """CPU time (user + system) of this process and of its finished child processes."""
    return sum(u.ru_utime + u.ru_stime for u in (resource.getrusage(resource.RUSAGE_SELF),
                                                  resource.getrusage(resource.RUSAGE_CHILDREN)))


if __name__ == "__main__":
    main()
