"""Benchmark of hcap sync: bright-pixel counting speed against video decoding, and accuracy on
rendered flash recordings.

    python benchmarks/bench_sync.py [--repeats 5] [--no-accuracy]

(Run it with OMP_NUM_THREADS=1; OpenCV is set to one thread inside.)

Speed, on one core (OpenCV single-threaded), medians over repeats:
  * decode: frames/s of OpenCV decoding the real ``vtest.avi`` (768x576 MPEG-4), the peer;
  * count: frames/s of :func:`hcap.sync.count_bright` on 640x480 frames already in memory
    (BGR, and grey), the operation the issue targets at >= 1000 frames/s;
  * stream: frames/s of :func:`hcap.sync.measure_stream` (counting plus its per-frame
    bookkeeping) over an in-memory 640x480 source.
Accuracy: the rendered scenarios of tests/sync/test_sync.py (30/25/23.976 fps, minutes apart, a missed
flash), errors in frames; and onset errors of single rendered streams under harder conditions
(noise, flash strength and spread, no auto exposure, shutter, flashes shorter than a frame).  Writes ``benchmarks/results/bench_sync.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import statistics
import time
from pathlib import Path

import cv2
import numpy as np

from hcap._shared import REPO_ROOT, shared_data_dir
from hcap.io.frames import Frame, FrameSource
from hcap.sync import MatchConfig, SyncConfig, count_bright, measure_stream, synchronize
from hcap.synthetic.flashes import FlashScene, RenderedCamera, true_clock_map


class MemorySource(FrameSource):
    def __init__(self, frames, fps=30.0):
        self.frames, self.fps, self.timestamps, self.path = frames, fps, None, Path("<memory>")

    def __len__(self):
        return len(self.frames)

    def __iter__(self):
        for i, f in enumerate(self.frames):
            yield Frame(i, i / self.fps, f)


def _median_rate(fn, n_items, repeats):
    """Median items/s over repeats, by wall clock; also by this process's CPU time, which on a
    shared machine leaves out the time other jobs held the core (recorded in ``CPU_RATES``)."""
    rates, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        rates.append(n_items / (time.perf_counter() - t0))
        cpu.append(n_items / max(time.process_time() - c0, 1e-9))
    CPU_RATES.append(statistics.median(cpu))
    return statistics.median(rates), rates


CPU_RATES: list[float] = []


def bench_speed(repeats: int) -> dict:
    cv2.setNumThreads(1)
    video = shared_data_dir() / "video" / "vtest.avi"
    if not video.exists():
        raise SystemExit(f"{video} not found (real data in ../shared/data)")

    decoded: list[np.ndarray] = []

    def decode():
        decoded.clear()
        cap = cv2.VideoCapture(str(video))
        while True:
            ok, img = cap.read()
            if not ok:
                break
            decoded.append(img)
        cap.release()

    decode()
    n_video = len(decoded)
    decode_fps, decode_all = _median_rate(decode, n_video, repeats)
    frames = [cv2.resize(f, (640, 480), interpolation=cv2.INTER_AREA) for f in decoded[:400]]
    grey = [cv2.cvtColor(f, cv2.COLOR_BGR2GRAY) for f in frames]
    level = 0.9 * 255

    def count(frs):
        return lambda: [count_bright(f, level) for f in frs]

    count_bgr, count_bgr_all = _median_rate(count(frames), len(frames), repeats)
    count_grey, count_grey_all = _median_rate(count(grey), len(grey), repeats)
    stream_fps, stream_all = _median_rate(lambda: measure_stream(MemorySource(frames)), len(frames), repeats)
    cpu = dict(zip(["decode", "count_bgr", "count_grey", "measure_stream"], CPU_RATES[-4:]))
    return {
        "per_cpu_second": cpu,
        "decode_vtest_768x576_fps": decode_fps,
        "count_bgr_640x480_fps": count_bgr,
        "count_grey_640x480_fps": count_grey,
        "measure_stream_bgr_640x480_fps": stream_fps,
        "count_over_decode": count_bgr / decode_fps,
        "all_runs": {"decode": decode_all, "count_bgr": count_bgr_all, "count_grey": count_grey_all,
                     "measure_stream": stream_all},
        "frames": {"decoded": n_video, "counted": len(frames)},
    }


FLASHES = (4.31, 6.137, 9.912, 11.05, 13.48)
SCENARIOS = [  # (fps_a, fps_b, start_a, start_b, missed_a, missed_b), as in tests/sync/test_sync.py
    (30.0, 25.0, 0.0, 120.0, (), (2,)),
    (25.0, 23.976, 95.5, 0.0, (1,), ()),
    (23.976, 30.0, 0.0, 150.3, (), (4,)),
]


def bench_accuracy() -> list[dict]:
    rows = []
    for fps_a, fps_b, start_a, start_b, missed_a, missed_b in SCENARIOS:
        late = max(start_a, start_b)
        scene = FlashScene(tuple(late + t for t in FLASHES))
        end = late + 16.0
        a = RenderedCamera(scene, fps_a, start_a, duration_s=end - start_a, missed=missed_a, seed=11)
        b = RenderedCamera(scene, fps_b, start_b, duration_s=end - start_b, missed=missed_b, seed=12)
        t0 = time.perf_counter()
        res = synchronize(a, b)
        seconds = time.perf_counter() - t0
        fixed = synchronize(a, b, dataclasses.replace(SyncConfig(), matching=MatchConfig(fit_rate=False)))
        rate, off = true_clock_map(a, b)
        frame = 1.0 / max(fps_a, fps_b)
        ta = np.array(a.flash_onsets_stream_s())
        onset_err = max(float(np.max(np.abs(np.array(res.events_a_s) - ta))) * fps_a,
                        float(np.max(np.abs(np.array(res.events_b_s) - b.flash_onsets_stream_s()))) * fps_b)
        # The map over the time both cameras recorded (A's clock), where it is used.
        lo = max(0.0, (0.0 - off) / rate)
        hi = min(len(a) / fps_a, (len(b) / fps_b - off) / rate)
        t = np.linspace(lo, hi, 200)
        overlap_err = float(np.max(np.abs(res.a_to_b(t) - (rate * t + off)))) / frame
        rows.append({
            "fps_a": fps_a, "fps_b": fps_b, "start_a_s": start_a, "start_b_s": start_b,
            "frames_a": len(a), "frames_b": len(b), "matched": len(res.matched),
            "max_onset_error_frames": onset_err,
            "map_error_at_flashes_frames": float(np.max(np.abs(res.a_to_b(ta) - (rate * ta + off)))) / frame,
            "map_error_over_overlap_frames": overlap_err,
            "offset_error_fitted_rate_frames": (res.offset_s - off) / frame,
            "offset_error_rate_fixed_frames": (fixed.offset_s - off) / frame,
            "rate_error": res.rate - rate,
            "sync_seconds_incl_rendering": seconds,
        })
    return rows


ROBUSTNESS = [  # (label, camera options, scene options, event options)
    ("default scene", {}, {}, {}),
    ("noise sigma 6 levels", {"noise_std": 6.0}, {}, {}),
    ("strong flash (8x room light)", {}, {"flash_strength": 8.0}, {}),
    ("weak flash (0.6x room light)", {}, {"flash_strength": 0.6}, {}),
    ("flash lights the whole view", {}, {"flash_radius": 2.0}, {}),
    ("no auto exposure", {"auto_exposure": False}, {}, {}),
    ("640x480", {"size": (640, 480)}, {}, {}),
    ("exposure half the frame (known)", {"exposure_fraction": 0.5}, {}, {"exposure_fraction": 0.5}),
    ("flash 0.03 s (under a frame)", {}, {"flash_duration_s": 0.03}, {}),
]


def bench_robustness(seed: int = 0) -> list[dict]:
    """Onset errors of single streams over conditions: 4 flashes at random sub-frame phases, at
    each of 30, 25 and 23.976 fps."""
    from hcap.sync import EventConfig, detect

    rng = np.random.default_rng(seed)
    rows = []
    for label, cam_kw, scene_kw, ev_kw in ROBUSTNESS:
        errs, wrong = [], 0
        for fps in (30.0, 25.0, 23.976):
            onsets = tuple(2.0 + k * 1.37 + rng.uniform(0, 1 / fps) for k in range(4))
            cam = RenderedCamera(FlashScene(onsets, **scene_kw), fps, duration_s=8.5, seed=int(rng.integers(1000)), **cam_kw)
            _, det = detect(cam, SyncConfig(events=EventConfig(**ev_kw)))
            est, truth = np.array([e.onset_s for e in det.events]), np.array(cam.flash_onsets_stream_s())
            if len(est) != len(truth):
                wrong += 1
                continue
            errs += list((est - truth) * fps)
        errs = np.abs(np.array(errs))
        rows.append({"condition": label, "streams_with_wrong_event_count": wrong, "onsets": int(errs.size),
                     "max_onset_error_frames": float(errs.max()) if errs.size else None,
                     "median_onset_error_frames": float(np.median(errs)) if errs.size else None})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--no-accuracy", action="store_true")
    args = ap.parse_args()
    result = {"machine": platform.processor() or platform.machine(), "opencv": cv2.__version__,
              "speed": bench_speed(args.repeats)}
    s = result["speed"]
    print(f"decode vtest.avi (768x576): {s['decode_vtest_768x576_fps']:8.0f} frames/s (peer)")
    print(f"count_bright BGR 640x480:   {s['count_bgr_640x480_fps']:8.0f} frames/s "
          f"({s['count_over_decode']:.1f}x decode)")
    print(f"count_bright grey 640x480:  {s['count_grey_640x480_fps']:8.0f} frames/s")
    print(f"measure_stream BGR 640x480: {s['measure_stream_bgr_640x480_fps']:8.0f} frames/s")
    c = s["per_cpu_second"]
    print(f"per CPU-second (excludes time other jobs held the core): decode {c['decode']:.0f}, count BGR "
          f"{c['count_bgr']:.0f}, count grey {c['count_grey']:.0f}, measure_stream {c['measure_stream']:.0f} frames/s")
    if not args.no_accuracy:
        result["accuracy"] = bench_accuracy()
        for r in result["accuracy"]:
            print(f"{r['fps_a']:g} -> {r['fps_b']:g} fps, starts {r['start_a_s']:g}/{r['start_b_s']:g} s: "
                  f"onset err <= {r['max_onset_error_frames']:.3f} fr, map err at flashes {r['map_error_at_flashes_frames']:+.3f} fr, "
                  f"over the overlap <= {r['map_error_over_overlap_frames']:.3f} fr, "
                  f"offset err (rate fitted) {r['offset_error_fitted_rate_frames']:+.3f} fr, "
                  f"(rate fixed) {r['offset_error_rate_fixed_frames']:+.3f} fr")
        result["robustness"] = bench_robustness()
        for r in result["robustness"]:
            err = "n/a" if r["max_onset_error_frames"] is None else f"{r['max_onset_error_frames']:.3f}"
            print(f"{r['condition']:34s} onset error max {err} frames over {r['onsets']} onsets; "
                  f"{r['streams_with_wrong_event_count']}/3 streams with missed/extra events")
    out = REPO_ROOT / "benchmarks" / "results" / "bench_sync.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"-> {out}")


if __name__ == "__main__":
    main()
