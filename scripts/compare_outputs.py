"""Are two revisions' outputs the same, bit for bit?  For refactors that must not change behaviour.

Runs ``hcap demo`` (a simulated session captured end to end) with each revision's code, in a
temporary git worktree of each, and compares every output: each array of ``params.npz`` (but the
timings, ``frame_seconds``), ``capture.bvh``, ``expressions.csv``, ``frames.csv``, ``capture.glb``,
``sync.json``, ``rig.json``, the session the simulator wrote, and the demo's figures (but its timings).

    python scripts/compare_outputs.py REV_A [REV_B] [--seconds 3]

REV_B defaults to the working tree.  Exit status 0 when everything is identical, 1 otherwise.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
TIMING_KEYS = ("seconds", "fps", "stage_seconds", "minutes")
FILES = ("capture.bvh", "expressions.csv", "frames.csv", "capture.glb", "sync.json", "rig.json")


def _checkout(rev: str | None, tmp: Path) -> Path:
    if rev is None:
        return ROOT
    path = tmp / f"rev_{rev.replace('/', '_')}"
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "-q", str(path), rev], check=True)
    return path


def _run_demo(code: Path, out: Path, seconds: float) -> None:
    env = {**os.environ, "PYTHONPATH": str(code)}
    subprocess.run([sys.executable, "-m", "hcap", "demo", "--out", str(out), "--seconds", str(seconds)], env=env,
                   check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def _untimed(d):
    if isinstance(d, dict):
        return {k: _untimed(v) for k, v in d.items() if not any(t in k for t in TIMING_KEYS)}
    return d


def compare(a: Path, b: Path) -> list[str]:
    """The differences between two demo folders (empty: identical)."""
    diffs = []
    pa, pb = np.load(a / "capture" / "params.npz"), np.load(b / "capture" / "params.npz")
    if set(pa.files) != set(pb.files):
        diffs.append(f"params.npz members differ: {sorted(set(pa.files) ^ set(pb.files))}")
    for k in sorted(set(pa.files) & set(pb.files)):
        if k != "frame_seconds" and not np.array_equal(pa[k], pb[k], equal_nan=pa[k].dtype.kind == "f"):
            diffs.append(f"params.npz[{k}] differs")
    for name in FILES:
        fa, fb = a / "capture" / name, b / "capture" / name
        if fa.is_file() != fb.is_file() or (fa.is_file() and fa.read_bytes() != fb.read_bytes()):
            diffs.append(f"{name} differs")
    for f in sorted((a / "session").rglob("*")):
        g = b / "session" / f.relative_to(a / "session")
        if f.is_file() and (not g.is_file() or hashlib.sha256(f.read_bytes()).digest() != hashlib.sha256(g.read_bytes()).digest()):
            diffs.append(f"session/{f.relative_to(a / 'session')} differs")
    sa = _untimed(json.loads((a / "summary.json").read_text()))
    sb = _untimed(json.loads((b / "summary.json").read_text()))
    if sa != sb:
        diffs.append("summary.json figures differ: " + ", ".join(k for k in sa if sa.get(k) != sb.get(k)))
    return diffs


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("rev_a")
    ap.add_argument("rev_b", nargs="?", help="default: the working tree")
    ap.add_argument("--seconds", type=float, default=3.0, help="the demo's length (default 3, as hcap demo)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        outs = []
        for rev in (args.rev_a, args.rev_b):
            code = _checkout(rev, tmp)
            # (both runs in one folder, moved away after: the files name their paths)
            _run_demo(code, tmp / "demo", args.seconds)
            outs.append((tmp / "demo").rename(tmp / f"demo_{len(outs)}"))
        diffs = compare(*outs)
    subprocess.run(["git", "-C", str(ROOT), "worktree", "prune"], check=False)
    label = f"{args.rev_a} vs {args.rev_b or 'working tree'}"
    if diffs:
        print(f"DIFFERENT ({label}):\n  " + "\n  ".join(diffs))
        return 1
    print(f"IDENTICAL ({label}): params.npz (but timings), {', '.join(FILES)}, the session and the demo's figures")
    return 0


if __name__ == "__main__":
    sys.exit(main())
