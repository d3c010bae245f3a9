"""Pipeline speed of ``hcap capture`` at 640x480 colour and 320x240 depth (target: >= 15 frames/s on 2 cores).

Renders a synthetic session (``hcap.synthetic.session``, default sizes), captures it, and reports the median
time per frame of each per-frame stage (over all frames but the first, which starts the body fit from
the rest pose), the face fit per frame, the one-time stages, and the frame rates:

* ``fps_per_frame``: frames / (pass 1's wall time + face fit + merge): the per-frame work, with
  the depth segmentation of the next frames overlapping the body fit of this one (capture's
  ``prefetch_depth``: a worker process), so it is more than 1 / the sum of the stage medians;
* ``fps_total``: frames over the whole run's wall time (sync, calibration and exports included).

Peer in the same run: the body tracker alone on the same depth frames (``BodyTracker.fit_frame``;
the method's figure for its body fit was 3 frames/s), with the ratio of the pipeline to it.

    python benchmarks/bench_capture.py [--seconds 3] [--out benchmarks/results/bench_capture.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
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

    from hcap.capture import FRAME_STAGES, CaptureConfig, capture
    from hcap.synthetic.session import SimConfig, simulate

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        cfg = SimConfig(seconds=args.seconds)
        simulate(tmp / "session", cfg, progress=False)
        t0 = time.perf_counter()
        res = capture(tmp / "session", tmp / "out", CaptureConfig(overlays=False, landmark_model=args.landmark_model), resume=False, progress=False)
        wall = time.perf_counter() - t0
        p = res.params
        secs = p["frame_seconds"][1:]
        med = {name: float(np.median(secs[:, i])) for i, name in enumerate(FRAME_STAGES)}
        F = len(p["times_s"])
        face_per_frame = res.summary["stage_seconds"].get("face fit", 0.0) / F
        med["face fit"] = face_per_frame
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

    result = {
        "what": "hcap capture per-frame pipeline, 640x480 colour + 320x240 depth, synthetic session",
        "frames": F, "median_seconds_per_frame": med, "fps_per_frame": 1.0 / per_frame,
        "fps_if_serial": 1.0 / serial,
        "fps_total": F / wall, "wall_seconds": wall, "one_time_seconds": {k: v for k, v in res.summary["stage_seconds"].items()
                                                                          if k in ("sync", "calibration", "exports")},
        "peer_body_tracker_fps": body_fps, "ratio_pipeline_to_body_alone": (1.0 / per_frame) / body_fps,
        "method_body_fps": 3.0, "target_fps": 15.0, "meets_target": bool(1.0 / per_frame >= 15.0),
        "torch_threads": 1, "machine": platform.platform(), "load_average": list(os.getloadavg()),
        "note": "with prefetch_depth the depth stage is timed in its worker process, overlapping the body fit",
    }
    for k, v in med.items():
        print(f"{k:>22s}: {v * 1000:8.2f} ms/frame (median)")
    print(f"pipeline: {result['fps_per_frame']:.2f} frames/s per frame (target 15), {result['fps_total']:.2f} frames/s "
          f"overall; body tracker alone {body_fps:.2f} frames/s (ratio {result['ratio_pipeline_to_body_alone']:.2f})")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
