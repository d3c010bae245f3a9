"""Takes per minute of ``hcap batch`` on this machine: a local Ray with 1 and with 2 workers against
the same takes captured one after another by ``hcap capture`` (each its own process), in one run.

Renders ``--takes`` simulated sessions (``hcap.simulate``; not timed), then times, in turn:

* ``sequential``: ``python -m hcap capture SESSION --out OUT`` for each take, one after another;
* ``batch, 1 worker`` and ``batch, 2 workers``: :func:`hcap.batch.capture_many` over all the takes,
  from the call to its return (the local Ray's start and shutdown included).

and checks that every batch take's outputs are the sequential run's bit for bit.  Per take it
reports what the batch measured (``TakeResult``): wall seconds, CPU seconds inside the task (the
take's process after its start-up, and its depth worker), peak resident memory of each: the
figures a cluster is sized with (docs/batch.md); and the CPU seconds of a whole ``hcap capture``
process (start-up included) of the sequential run.  The Ray start and shutdown alone are timed too.  ``--repeats`` alternates the
three runs that many times and reports medians.

    nice -n 10 python benchmarks/bench_batch.py [--takes 4] [--seconds 1] [--depth-size 320x240]
        [--repeats 1] [--out benchmarks/results/bench_batch.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def _same(a: Path, b: Path) -> bool:
    """The deterministic outputs of two captures of a take have the same bytes."""
    names = ("capture.bvh", "capture.glb", "expressions.csv", "frames.csv", "rig.json", "sync.json")
    return all((a / n).read_bytes() == (b / n).read_bytes() for n in names)


def _children_cpu() -> float:
    import resource

    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _sequential(sessions: list[Path], out: Path) -> tuple[float, float]:
    """(wall, CPU seconds) of ``hcap capture`` on each session in turn (CPU: the processes and the
    depth workers they waited for)."""
    t0, c0 = time.perf_counter(), _children_cpu()
    for s in sessions:
        subprocess.run([sys.executable, "-m", "hcap", "-q", "capture", str(s), "--out", str(out / s.name)],
                       check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0, _children_cpu() - c0


def _batch(sessions: list[Path], out: Path, workers: int):
    """(wall, result) of capture_many with a local Ray of ``workers``, its start and shutdown
    included."""
    from hcap.batch import capture_many

    t0 = time.perf_counter()
    res = capture_many(sessions, out, workers=workers, progress=False)
    wall = time.perf_counter() - t0
    if not res.ok:
        raise SystemExit(f"bench_batch: a take failed: {res.failed[0].error}")
    return wall, res


def _ray_start_stop() -> float:
    from hcap.batch.runner import ray_session

    t0 = time.perf_counter()
    with ray_session(None, 2, 1.0):
        pass
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--takes", type=int, default=4)
    ap.add_argument("--seconds", type=float, default=1.0, help="length of each simulated take")
    ap.add_argument("--depth-size", default="320x240")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "bench_batch.json"))
    args = ap.parse_args()

    from hcap.synthetic.session import SimConfig, simulate

    w, h = (int(v) for v in args.depth_size.split("x"))
    load_before = os.getloadavg()
    runs: dict[str, list[float]] = {"sequential": [], "batch, 1 worker": [], "batch, 2 workers": []}
    takes: dict[str, list[dict]] = {}
    cpus: dict[str, list[float]] = {"sequential": []}
    identical = True
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        sessions = []
        for i in range(args.takes):
            s = tmp / "sessions" / f"take_{i:02d}"
            simulate(s, SimConfig(seconds=args.seconds, depth_size=(w, h), seed=i), progress=False)
            sessions.append(s)
        ray_s = _ray_start_stop()   # (also warms the file cache for the runs)
        for r in range(args.repeats):
            seq = tmp / f"seq_{r}"
            wall, cpu = _sequential(sessions, seq)
            runs["sequential"].append(wall)
            cpus["sequential"].append(cpu)
            for workers, key in ((1, "batch, 1 worker"), (2, "batch, 2 workers")):
                wall, res = _batch(sessions, tmp / f"batch_{workers}_{r}", workers)
                runs[key].append(wall)
                takes.setdefault(key, []).extend(t.to_dict() for t in res.takes)
                identical &= all(_same(seq / s.name, tmp / f"batch_{workers}_{r}" / s.name) for s in sessions)
                print(f"{key}: {wall:.1f} s", flush=True)
            print(f"sequential: {runs['sequential'][-1]:.1f} s", flush=True)
    frames = int(round(args.seconds * 30))
    med = {k: statistics.median(v) for k, v in runs.items()}
    table = {k: {"seconds_median": round(v, 2), "seconds": [round(x, 2) for x in runs[k]],
                 "takes_per_minute": round(60.0 * args.takes / v, 3),
                 "ratio_to_sequential": round(med["sequential"] / v, 3)} for k, v in med.items()}
    # The CPU a take costs run by hcap capture (its process from start to exit, the depth worker
    # included), and what the machine would do if the takes had its cores to themselves.
    seq_cpu = statistics.median(cpus["sequential"]) / args.takes
    table["sequential"].update(cpu_seconds_per_take=round(seq_cpu, 2),
                               takes_per_minute_cpu_bound=round(60.0 * (os.cpu_count() or 1) / seq_cpu, 2))

    def per_take(key: str, field: str) -> float:
        return round(statistics.median(t[field] for t in takes[key]), 2)

    result = {
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "host": platform.node(), "cpu": _cpu_model(),
        "cores": os.cpu_count(), "load_average_before": [round(x, 2) for x in load_before],
        "load_average_after": [round(x, 2) for x in os.getloadavg()],
        "note": "shared host: other jobs ran beside this one (the load averages); compare the ratios",
        "command": "nice -n 10 python benchmarks/bench_batch.py " + " ".join(sys.argv[1:]),
        "takes": args.takes, "frames_per_take": frames, "depth_size": [w, h], "repeats": args.repeats,
        "ray_start_and_shutdown_s": round(ray_s, 2), "outputs_identical_to_sequential": bool(identical),
        "runs": table,
        "per_take": {key: {f: per_take(key, f) for f in ("seconds", "cpu_seconds", "peak_rss_mb", "child_peak_rss_mb")}
                     for key in takes},
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
