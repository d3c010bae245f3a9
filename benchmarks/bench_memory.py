"""Peak resident memory of ``hcap capture`` on the demo session: the process, and the process with
its depth worker and helpers (sampled together, so the peak of the sum is what the machine holds).

Renders the demo's session (``hcap simulate`` with the demo's settings, not measured) unless
``--session`` names one, then runs ``python -m hcap capture SESSION --out OUT --no-resume`` and
samples ``VmRSS`` of it and of its child processes from ``/proc`` every ``--interval`` seconds, and
their ``Pss`` (proportional set size: a page the processes share, such as torch's libraries mapped in
the main process and in its workers, counts once in the sum, where the RSS sum counts it in each).
The kernel's own peak of the main process (``ru_maxrss`` of the reaped child) is reported beside
the sampled one.  The issue's target: ≤ 600 MB (10^6 bytes).

    nice -n 10 python benchmarks/bench_memory.py [--session S] [--out benchmarks/results/bench_memory.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from hcap.synthetic.session import SimConfig, simulate

TARGET_MB = 600.0


def _proc_kib(path: str, key: str) -> int:
    """The ``key:`` figure (kB) of a /proc file, 0 when the process has ended."""
    try:
        for line in Path(path).read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1])
    except (OSError, ValueError):
        pass
    return 0


def _rss_kib(pid: int) -> int:
    return _proc_kib(f"/proc/{pid}/status", "VmRSS")


def _pss_kib(pid: int) -> int:
    """The process's proportional share of its resident pages (a page shared by n processes counts
    1/n in each: the libraries torch maps in the main process and its workers count once in the sum)."""
    return _proc_kib(f"/proc/{pid}/smaps_rollup", "Pss")


def _children(pid: int) -> list[int]:
    try:
        text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    except OSError:
        return []
    kids = [int(x) for x in text.split()]
    return kids + [g for k in kids for g in _children(k)]


def _render_demo_session(where: Path) -> Path:
    """The demo's session, rendered as ``hcap demo`` renders it (its defaults, 3 s)."""
    session = where / "session"
    simulate(session, SimConfig(seconds=3.0), progress=False)
    return session


def measure(session: Path, out: Path, interval: float) -> dict:
    """Run ``hcap capture`` on ``session`` into ``out`` and sample its memory until it ends."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    proc = subprocess.Popen([sys.executable, "-m", "hcap", "-q", "capture", str(session), "--out", str(out),
                             "--no-resume"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    peak_main = peak_sum = peak_pss = 0
    n_max = 0
    t0 = time.perf_counter()
    while proc.poll() is None:
        kids = _children(proc.pid)
        main = _rss_kib(proc.pid)
        total = main + sum(_rss_kib(k) for k in kids)
        pss = sum(_pss_kib(k) for k in [proc.pid, *kids])
        peak_main, peak_sum, n_max = max(peak_main, main), max(peak_sum, total), max(n_max, 1 + len(kids))
        peak_pss = max(peak_pss, pss)
        time.sleep(interval)
    err = proc.stderr.read()
    if proc.returncode != 0:
        raise SystemExit(f"hcap capture failed ({proc.returncode}): {err.strip()[-500:]}")
    kernel_peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return {"seconds": time.perf_counter() - t0,
            "peak_main_mb": peak_main * 1024 / 1e6, "peak_with_children_mb": peak_sum * 1024 / 1e6,
            "peak_pss_with_children_mb": peak_pss * 1024 / 1e6,
            "kernel_maxrss_mb": kernel_peak * 1024 / 1e6 if kernel_peak > before else None,
            "processes_at_most": n_max}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--session", type=Path, help="a session to capture (default: render the demo's)")
    ap.add_argument("--interval", type=float, default=0.2, help="seconds between samples")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "bench_memory.json")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        session = args.session or _render_demo_session(Path(tmp))
        figures = measure(session, Path(tmp) / "capture", args.interval)
    result = {"what": "peak resident memory of hcap capture on the demo session", "target_mb": TARGET_MB,
              **figures, "meets_target": figures["peak_with_children_mb"] <= TARGET_MB,
              "date": time.strftime("%Y-%m-%d"), "machine": platform.platform(), "cpus": os.cpu_count(),
              "load_average": list(os.getloadavg()),
              "command": "python benchmarks/bench_memory.py"}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
