"""The real-time (forward) tracker against an older checkout's, interleaved in one process.

The host's speed drifts by up to 2x within minutes on the shared machines, so frame rates measured in
separate runs compare poorly; this loads the body tracker (``hcap/body/track/``, or
``hcap/body/tracking.py`` in checkouts before the package) and ``hcap/body/energies.py`` of an older
checkout (``git worktree add /tmp/old REV``), with the rest of its ``hcap``, beside the working tree's, and tracks the same
rendered clip (``hcap body synth`` of a held-out CMU clip, 320x240) with each in turn, round after
round, on one torch thread:

* ``old, in turn``: the old tracker, each frame segmented and then fitted;
* ``new, in turn``: this checkout's tracker, the same;
* ``new + SegmentWorker``: the depth segmented in a worker process ahead of the fit.

It reports the wall time from fit to fit (mean and median over the frames after the first), the
median over rounds, the per-round ratios to the old tracker, and a digest of the poses: a speed-up
that keeps the arithmetic keeps the digest.  The depth preprocessing is this checkout's for all three
(``hcap.body.depth.segment_take``).

Run: ``python benchmarks/ab_forward_tracker.py OLD_ROOT [--rounds 6] [--frames 60]`` (~1 min a round).
"""

from __future__ import annotations

import argparse
import hashlib
import importlib
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _old_modules(root: Path):
    """The old checkout's tracker and energies modules, imported from its own ``hcap`` (this
    checkout's ``hcap`` modules are set aside meanwhile and put back after)."""
    def ours():
        return [k for k in sys.modules if k == "hcap" or k.startswith("hcap.")]

    saved = {k: sys.modules.pop(k) for k in ours()}
    sys.path.insert(0, str(root))
    try:
        energies = importlib.import_module("hcap.body.energies")
        package = (root / "hcap" / "body" / "track" / "__init__.py").is_file()
        tracking = importlib.import_module("hcap.body.track" if package else "hcap.body.tracking")
    finally:
        sys.path.remove(str(root))
        for k in ours():
            del sys.modules[k]
        sys.modules.update(saved)
    return tracking, energies


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("old_root", type=Path, help="an older checkout (a git worktree) of this repository")
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--clip", default="mocap/cmu_3dsmax/bvh11_131_03.bvh")
    ap.add_argument("--start", type=int, default=120)
    args = ap.parse_args()
    tracker_files = ("hcap/body/track/__init__.py", "hcap/body/tracking.py")
    if not (args.old_root / "hcap/body/energies.py").is_file() or not any((args.old_root / f).is_file()
                                                                        for f in tracker_files):
        ap.error(f"{args.old_root}: no body tracker (give the root of a checkout of this repository)")

    import torch

    torch.set_num_threads(1)
    import hcap.body.energies as new_energies
    import hcap.body.track as new_tracking
    from hcap._shared import shared_data_dir
    from hcap.body.depth import SegmentWorker, segment_take
    from hcap.body.model import SkinnedBody
    from hcap.body.prior import PosePrior
    from hcap.synthetic.depth import SynthConfig, synthesize
    from hcap.camera import Camera

    old_tracking, old_energies = _old_modules(args.old_root)
    body, prior = SkinnedBody.load("default"), PosePrior.load("default")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        synthesize(shared_data_dir() / args.clip, tmp, frames=args.frames,
                   config=SynthConfig(size=(320, 240), start=args.start))
        camera = Camera.load(tmp / "intrinsics.json")
        files = sorted((tmp / "depth").glob("*.png"))

        def run(tracking, energies, worker: bool):
            prior_energy = energies.PosePriorEnergy.from_pose_prior(prior)
            tracker = tracking.BodyTracker(body, camera, prior_energy, tracking.TrackConfig())
            sequence = tracking.BodySequence(tracker)
            frames = SegmentWorker(files, camera) if worker else segment_take(files, camera)
            times, poses, t_prev = [], [], None
            for frame in frames:
                poses.append(sequence.step(frame.segment).estimate)
                t = time.perf_counter()
                if t_prev is not None:
                    times.append(t - t_prev)
                t_prev = t
            digest = hashlib.md5(np.stack(poses).astype(np.float32).tobytes()).hexdigest()[:8]
            return np.array(times) * 1000.0, digest

        variants = {"old, in turn": (old_tracking, old_energies, False),
                    "new, in turn": (new_tracking, new_energies, False),
                    "new + SegmentWorker": (new_tracking, new_energies, True)}
        results = {name: [] for name in variants}
        for r in range(max(1, args.rounds)):
            for name in (list(variants) if r % 2 == 0 else list(variants)[::-1]):
                ms, digest = run(*variants[name])
                results[name].append((float(ms.mean()), float(np.median(ms)), digest))
                print(f"round {r} {name:20s} mean {ms.mean():5.1f} median {np.median(ms):5.1f} ms a frame, poses {digest}",
                      flush=True)
    for name, rows in results.items():
        mean = statistics.median(x[0] for x in rows)
        median = statistics.median(x[1] for x in rows)
        print(f"{name:20s} median of rounds: mean {mean:5.1f} ms -> {1000 / mean:4.1f} frames/s; median {median:5.1f} ms -> "
              f"{1000 / median:4.1f} frames/s; poses {sorted({x[2] for x in rows})}")
    old = results["old, in turn"]
    for name in list(variants)[1:]:
        ratios = [a[0] / b[0] for a, b in zip(results[name], old)]
        print(f"{name} / old, in turn (mean frame time) per round: {' '.join(f'{x:.2f}' for x in ratios)}; "
              f"median {statistics.median(ratios):.3f}")


if __name__ == "__main__":
    main()
