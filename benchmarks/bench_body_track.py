"""Speed (and accuracy) of ``hcap body track`` at 320x240: frames per second, medians over frames.

Renders a held-out CMU clip with the synth (Kinect-like noise, holes, floor and wall), then times, per
frame, the depth preprocessing (``segment_person`` with the floor found once) and the pose fit
(``BodyTracker.track_frame``, warm-started), with torch on 2 threads and on 1 in the same run, in
turn, ``--rounds`` times each (the target: >= 30 frames/s on 2 cores; the method ran at 3 frames/s),
and as ``hcap capture`` runs it on 2 cores: one torch thread fitting while a second thread segments
the next frame's depth (the wall time from fit to fit).  The peer in the same run is the same tracker with the
Jacobian by ``torch.func.jacfwd`` of the whole residual vector (``jacobian = "autograd"``); the ratio
is quoted.  MPJPE against the render's ground truth is reported beside the speed.

Run: ``python benchmarks/bench_body_track.py [--frames 60] [--clip mocap/cmu_daz/salsa_27.bvh] [--busy]``
(``--busy``: each thread count timed once more beside a process that keeps the other core busy).  A last row times
``hcap body track`` itself on the same render (offline: all of ``TrackConfig.passes``, reading, smoothing, writing).
Writes ``benchmarks/results/bench_body_track.json``, with the host's speed before and after the run (the
seconds of a plain 10^7-step Python loop: figures from different days compare only beside it).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import platform
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from hcap._shared import REPO_ROOT, shared_data_dir
from hcap.body.energies import PosePriorEnergy
from hcap.body.evaluate import evaluate_files
from hcap.body.model import SkinnedBody
from hcap.body.prior import PosePrior
from hcap.body.track import BodyTracker, TrackConfig, track_folder
from hcap.camera import Camera
from hcap.synthetic.depth import SynthConfig, synthesize


def _spin(seconds: float) -> None:
    """Keep one core busy (a plain Python loop), as another program on the machine would."""
    t_end = time.perf_counter() + seconds
    while time.perf_counter() < t_end:
        sum(range(10000))


def python_loop_seconds() -> float:
    """Seconds for a plain 10^7-step Python loop: the host's speed beside the figures (it has ranged
    0.24-1.0 s on this project's machines; the tracker's many small tensor ops scale with it)."""
    t0 = time.perf_counter()
    s = 0
    for i in range(10**7):
        s += i
    return time.perf_counter() - t0


def run(tracker, segs_raw, camera, depth_cfg, gt, prefetch: str | None = None, files=None):
    """Track the frames in turn; with ``prefetch`` the next frames' depth is segmented while this frame's
    body is fitted, in a second thread (``"thread"``) or in a worker process (``"process"``, a
    :class:`~hcap.body.depth.SegmentWorker` reading ``files``): the frame time is then the wall time
    from one finished fit to the next."""
    from concurrent.futures import ThreadPoolExecutor

    from hcap.body.depth import SegmentWorker, segment_person

    from hcap.body.track import BodySequence

    t_seg, t_fit, t_wall, poses, iters, fits = [], [], [], [], [], []
    seq = BodySequence(tracker)

    def segment(raw, floor, previous):
        t0 = time.perf_counter()
        # as track_folder: the floor found once, the previous frame's segment to re-join a cut person
        seg = segment_person(raw, camera, depth_cfg, floor=floor, previous=previous)
        return seg, time.perf_counter() - t0

    if prefetch == "process":
        with SegmentWorker(files, camera, depth_cfg) as worker:
            t_prev = time.perf_counter()
            for frame in worker:
                t1 = time.perf_counter()
                fit = seq.step(frame.segment)
                t2 = time.perf_counter()
                fits.append(fit)
                t_seg.append(frame.seconds)
                t_fit.append(t2 - t1)
                t_wall.append(t2 - t_prev)
                t_prev = t2
                iters.append(fit.iterations)
                poses.append(fit.estimate)
        return _summary(tracker, fits, poses, iters, t_seg, t_fit, t_wall, gt, prefetch)
    pool = ThreadPoolExecutor(max_workers=1) if prefetch == "thread" else None
    seg, dt = segment(segs_raw[0], None, None)
    floor = seg.floor
    pending = None   # the next frame's segmentation, under way in the pool
    t_prev = time.perf_counter()
    for k in range(len(segs_raw)):
        if k:
            seg, dt = pending.result() if pool is not None else segment(segs_raw[k], floor, seg)
        pending = pool.submit(segment, segs_raw[k + 1], floor, seg) if pool is not None and k + 1 < len(segs_raw) else None
        t1 = time.perf_counter()
        fit = seq.step(seg)
        t2 = time.perf_counter()
        fits.append(fit)
        t_seg.append(dt)
        t_fit.append(t2 - t1)
        t_wall.append(t2 - t_prev)
        t_prev = t2
        iters.append(fit.iterations)
        poses.append(fit.estimate)
    if pool is not None:
        pool.shutdown()
    return _summary(tracker, fits, poses, iters, t_seg, t_fit, t_wall, gt, prefetch)


def _summary(tracker, fits, poses, iters, t_seg, t_fit, t_wall, gt, prefetch) -> dict:
    J = tracker.joints(np.stack(poses))
    err = np.linalg.norm(J - gt[: len(J)], axis=-1) * 1000
    # The first frame starts from the rest pose (tens of iterations): speed is measured on the rest.
    seg_ms = float(np.median(t_seg[1:]) * 1000)
    fit_ms = float(np.median(t_fit[1:]) * 1000)
    # The median hides the frames that try limb re-seeding (~100 ms each); the mean counts them.
    # Frames in turn: a frame costs its segmentation and its fit; prefetched, the wall time between fits.
    frame_ms = float(np.median(t_wall[1:]) * 1000) if prefetch else seg_ms + fit_ms
    mean_ms = float(np.mean(t_wall[1:]) * 1000 if prefetch else (np.mean(t_seg[1:]) + np.mean(t_fit[1:])) * 1000)
    return {"segment_ms": seg_ms, "fit_ms": fit_ms, "frame_ms": frame_ms, "fps": 1000.0 / frame_ms, "prefetch": prefetch,
            "mean_frame_ms": mean_ms, "mean_fps": 1000.0 / mean_ms,
            # after the first frame (which re-seeds in rounds from the rest pose)
            "reseed_tried": int(sum(f.reseed_tried for f in fits[1:])), "reseeded": int(sum(f.reseeded > 0 for f in fits[1:])),
            "first_frame_s": float(t_fit[0]), "mean_iterations": float(np.mean(iters[1:])),
            "mpjpe_mm": float(err.mean())}


def _parse_args(argv=None) -> tuple[argparse.Namespace, list[int]]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--clip", default="mocap/cmu_3dsmax/bvh11_131_03.bvh", help="held out from the prior")
    ap.add_argument("--start", type=int, default=120, help="first source frame (skips the T-pose frames)")
    # The target is on 2 cores; 1 thread (what hcap capture and hcap body track use by default)
    # is timed beside it: 2 threads gain little on an idle host and lose several times over with
    # the other core busy (--busy).
    ap.add_argument("--threads", default="2,1", help="torch thread counts timed in turn, e.g. 2,1")
    ap.add_argument("--rounds", type=int, default=3, help="runs of each thread count, interleaved (the median is kept)")
    ap.add_argument("--peer-frames", type=int, default=15, help="frames for the slow autograd peer")
    ap.add_argument("--busy", action="store_true",
                    help="also time each thread count once with the other core kept busy by another process")
    args = ap.parse_args(argv)
    threads = [int(t) for t in str(args.threads).split(",")]
    if not threads or min(threads) < 1:
        ap.error(f"--threads: thread counts of at least 1, got {args.threads!r}")
    return args, threads


def report(name, r):
    print(f"{name:18s} {r['frames']:3d} frames: segment {r['segment_ms']:.1f} ms + fit {r['fit_ms']:.1f} ms = "
          f"{r['frame_ms']:.1f} ms/frame -> {r['fps']:.1f} frames/s (median; {r['mean_iterations']:.1f} iterations); "
          f"mean {r['mean_frame_ms']:.1f} ms -> {r['mean_fps']:.1f} frames/s (re-seeding tried on {r['reseed_tried']} "
          f"frames, kept on {r['reseeded']}); MPJPE {r['mpjpe_mm']:.1f} mm")


def _time_forward_variants(threads, rounds, body, prior, camera, raws, gt, files) -> tuple[list, dict]:
    """The thread counts in turn, round after round (the host's speed drifts; interleaving shares
    the drift), each run a fresh tracker; per count the run with the median mean frame time.
    Beside them, the tracker on 2 cores: one torch thread fitting while a second thread
    segments the next frame's depth ("1+thread"), or while a worker process segments the
    next frames ("1+process", hcap.body.depth.SegmentWorker: no GIL shared)."""
    variants = [(t, None) for t in threads] + [(1, "thread"), (1, "process")]
    runs = {v: [] for v in variants}
    for _ in range(max(1, rounds)):
        for t, prefetch in variants:
            torch.set_num_threads(t)
            tracker = BodyTracker(body, camera, PosePriorEnergy.from_pose_prior(prior), TrackConfig())
            runs[t, prefetch].append(dict(run(tracker, raws, camera, TrackConfig().depth, gt, prefetch=prefetch,
                                              files=files), frames=len(raws), threads=t))
    return variants, runs


def _time_other_core_busy(threads, body, prior, camera, raws, gt, results) -> None:
    """A second torch thread gains 1.05-1.2x on an idle machine; with the other core taken by
    another program, torch's threads wait on each other.  One run per count beside a
    process that spins."""
    for t in threads:
        torch.set_num_threads(t)
        spinner = multiprocessing.get_context("spawn").Process(target=_spin, args=(600.0,), daemon=True)
        spinner.start()
        time.sleep(0.5)
        try:
            tracker = BodyTracker(body, camera, PosePriorEnergy.from_pose_prior(prior), TrackConfig())
            results[f"chain_{t}_threads_other_core_busy"] = dict(
                run(tracker, raws, camera, TrackConfig().depth, gt), frames=len(raws), threads=t, rounds=1)
        finally:
            spinner.terminate()
            spinner.join()
        report(f"{t} thr., core busy", results[f"chain_{t}_threads_other_core_busy"])


def _keep_medians(variants, runs, results) -> None:
    for t, prefetch in variants:
        ordered = sorted(runs[t, prefetch], key=lambda r: r["mean_frame_ms"])
        key = {None: f"chain_{t}_threads", "thread": "chain_1_thread_depth_prefetched",
               "process": "chain_1_thread_depth_in_a_process"}[prefetch]
        results[key] = dict(ordered[len(ordered) // 2], rounds=len(ordered),
                            mean_fps_runs=[r["mean_fps"] for r in runs[t, prefetch]],
                            fps_runs=[r["fps"] for r in runs[t, prefetch]])
        report(f"chain, 1+{prefetch}" if prefetch else f"chain, {t} thread{'s' if t > 1 else ''}", results[key])


def _time_track_folder(tmp: Path) -> tuple[dict, float, float, float, float]:
    """What `hcap body track` does offline: reading the frames, all its passes, the refinement, the
    smoothing and the outputs; the whole run's time over its frames (the first frame's search
    included, once per pass), on the CLI's default of one torch thread.  The forward rows are
    the real-time tracker.  Then `hcap body track --realtime`: the forward tracker through the
    CLI's path (reading the files, the depth worker's start, the outputs), timed from the call to
    the written outputs.  Returns (offline info, offline seconds, offline MPJPE, realtime seconds,
    realtime MPJPE)."""
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    info = track_folder(tmp / "depth", tmp / "intrinsics.json", tmp / "out", restart=True)
    seconds = time.perf_counter() - t0
    offline_mm = evaluate_files(tmp / "out" / "joints.npy", tmp / "gt_joints.npy").mean_mm
    t0 = time.perf_counter()
    track_folder(tmp / "depth", tmp / "intrinsics.json", tmp / "rt", restart=True, realtime=True)
    rt_seconds = time.perf_counter() - t0
    rt_mm = evaluate_files(tmp / "rt" / "joints.npy", tmp / "gt_joints.npy").mean_mm
    return info, seconds, offline_mm, rt_seconds, rt_mm


def _time_on_a_render(args, threads) -> tuple[dict, int, tuple]:
    """Every timed row on one render of the clip: (results, frames, the track_folder figures)."""
    bvh = shared_data_dir() / args.clip
    body = SkinnedBody.load("default")
    prior = PosePrior.load("default")
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        synthesize(bvh, tmp, frames=args.frames, config=SynthConfig(size=(320, 240), start=args.start))
        camera = Camera.load(tmp / "intrinsics.json")
        raws = [cv2.imread(str(f), cv2.IMREAD_UNCHANGED) for f in sorted((tmp / "depth").glob("*.png"))]
        gt = np.load(tmp / "gt_joints.npy")
        files = sorted((tmp / "depth").glob("*.png"))
        variants, runs = _time_forward_variants(threads, args.rounds, body, prior, camera, raws, gt, files)
        if args.busy:
            _time_other_core_busy(threads, body, prior, camera, raws, gt, results)
        _keep_medians(variants, runs, results)
        torch.set_num_threads(threads[0])
        cfg = TrackConfig(jacobian="autograd")
        tracker = BodyTracker(body, camera, PosePriorEnergy.from_pose_prior(prior), cfg)
        results["autograd"] = dict(run(tracker, raws[:args.peer_frames], camera, cfg.depth, gt), frames=args.peer_frames,
                                   threads=threads[0])
        report(f"autograd, {threads[0]} thr.", results["autograd"])
        folder = _time_track_folder(tmp)
    return results, len(raws), folder


def main() -> None:
    args, threads = _parse_args()
    loop_start = python_loop_seconds()
    torch.set_num_threads(threads[0])
    results, n, (info, seconds, offline_mm, rt_seconds, rt_mm) = _time_on_a_render(args, threads)
    results["realtime_track_folder"] = {"seconds": rt_seconds, "frames": n, "mean_fps": n / rt_seconds,
                                        "mpjpe_mm": rt_mm, "threads": 1}
    print(f"hcap body track --realtime, 1 thread, {n} frames: {rt_seconds:.2f} s -> "
          f"{n / rt_seconds:.1f} frames/s (the whole call, loading and outputs included); MPJPE {rt_mm:.1f} mm")
    results["offline_track_folder"] = {"seconds": seconds, "frames": n, "mean_frame_ms": 1000 * seconds / n,
                                       "mean_fps": n / seconds, "frames_from_later_passes": info["from_later_passes"],
                                       "mpjpe_mm": offline_mm, "threads": 1}
    r = results["offline_track_folder"]
    print(f"offline (hcap body track, {TrackConfig().passes} passes + refinement, 1 thread) {n} frames: "
          f"{r['mean_frame_ms']:.1f} ms/frame -> {r['mean_fps']:.1f} frames/s (whole run); frames from the later passes "
          f"{info['from_later_passes']}; MPJPE {offline_mm:.1f} mm")
    chain = results[f"chain_{threads[0]}_threads"]
    ratio = results["autograd"]["fit_ms"] / chain["fit_ms"]
    print(f"fit speed-up of the chain-rule Jacobian over jacfwd ({threads[0]} threads): {ratio:.1f}x; "
          f"target 30 frames/s on 2 cores, method 3 frames/s")
    loop_end = python_loop_seconds()
    print(f"host: a 10^7-step Python loop took {loop_start:.2f} s before the run and {loop_end:.2f} s after")
    out = {"clip": args.clip, "start": args.start, "size": [320, 240], "threads": threads, "rounds": args.rounds,
           "load_average": os.getloadavg(), "machine": platform.platform(), "results": results,
           "python_loop_s": [loop_start, loop_end],
           "speedup_chain_over_autograd": ratio, "target_fps": 30.0, "method_fps": 3.0}
    path = REPO_ROOT / "benchmarks" / "results" / "bench_body_track.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
