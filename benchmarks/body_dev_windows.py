"""Accuracy of ``hcap body track`` on the 23 development windows: the windows settings are chosen on.

The five CMU clips held out of the shipped prior (the slow test's clips), 90 frames (3 s) from
source frames 300, 480, 740, 1000 and 1300 where the clip has room for 360 more, rendered at
320x240 by ``hcap body synth`` and tracked by :func:`hcap.body.track.track_folder` with the
defaults or ``--config``.  The test windows (source frame 120, ``python -m pytest
tests/body/track/ -m slow``) are not among them: they report progress, these choose.  The
tracker is chaotic on these clips (float-level changes move single windows by +-20 mm), so compare
means over all 23, one torch thread (the thread count changes the order of float sums).

Run: ``python benchmarks/body_dev_windows.py [--config my.toml] [--work DIR] [--tag NAME]``
(~4 min; renders are kept in ``--work`` and reused).  Writes
``benchmarks/results/body_dev_windows[_TAG].json`` with the MPJPE per window, the mean and median.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import statistics
import time
from pathlib import Path

from hcap._shared import REPO_ROOT, shared_data_dir

CLIPS = ("mocap/cmu_3dsmax/bvh11_131_03.bvh", "mocap/cmu_daz/salsa_27.bvh", "mocap/cmu_daz/martial_08.bvh",
         "mocap/cmu_daz/indian_14.bvh", "mocap/cmu_mb/fairmotion_01_01.bvh")
STARTS = (300, 480, 740, 1000, 1300)
FRAMES = 90
ROOM = 360   # source frames a window needs after its start (90 frames at 30 fps from 120 fps sources)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=None, help="a body_track TOML (default: the shipped settings)")
    ap.add_argument("--work", default=None, help="folder for the renders and outputs (default: a temporary one)")
    ap.add_argument("--tag", default=None, help="suffix of the results file")
    args = ap.parse_args()

    import tempfile

    import torch

    from hcap.body.bvh import read_bvh
    from hcap.body.evaluate import evaluate_files
    from hcap.synthetic.depth import SynthConfig, synthesize
    from hcap.body.track import track_folder

    torch.set_num_threads(1)
    logging.basicConfig(level=logging.WARNING)
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="hcap_dev_windows_"))
    results, t0 = {}, time.perf_counter()
    for rel in CLIPS:
        bvh = shared_data_dir() / rel
        n_source = len(read_bvh(bvh).motion)
        for start in (s for s in STARTS if s + ROOM <= n_source):
            name = f"{Path(rel).stem}_{start}"
            win = work / "renders" / name
            if not (win / "gt_joints.npy").is_file():
                synthesize(bvh, win, frames=FRAMES, config=SynthConfig(size=(320, 240), start=start))
            out = work / "out" / (args.tag or "default") / name
            track_folder(win / "depth", win / "intrinsics.json", out, config_path=args.config, restart=True)
            results[name] = evaluate_files(out / "joints.npy", win / "gt_joints.npy").mean_mm
            print(f"{name:24s} {results[name]:6.1f} mm", flush=True)
    values = list(results.values())
    summary = {"windows": results, "mean_mm": statistics.fmean(values), "median_mm": statistics.median(values),
               "config": args.config, "seconds": time.perf_counter() - t0, "load_average": os.getloadavg(),
               "machine": platform.platform()}
    print(f"{len(values)} windows: mean {summary['mean_mm']:.1f} mm, median {summary['median_mm']:.1f} mm")
    path = REPO_ROOT / "benchmarks" / "results" / f"body_dev_windows{'_' + args.tag if args.tag else ''}.json"
    path.write_text(json.dumps(summary, indent=2) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
