"""Are ``hcap body track``'s outputs bit-identical between two git revisions?  (The demo: compare_outputs.py.)

Checks out each revision into a temporary git worktree, runs that revision's ``hcap body track`` (the
offline default and ``--realtime``) on one fixed window of a held-out CMU clip rendered once by
``hcap body synth`` (the checkout this script runs from), and compares every output: each array of
``pose.npz`` and ``joints.npy`` bit for bit (NaN equal to NaN), ``motion.bvh`` byte for byte.  The
``config`` entry of ``pose.npz`` (the settings as JSON) is compared key by key, and options one
revision has and the other does not (removed or renamed) are listed apart from values that differ.

    python scripts/compare_body_track.py a19974f HEAD         # exit 0: identical, 1: they differ

The window is the first held-out clip of the slow accuracy test (``bvh11_131_03``, held out of the
shipped prior), 30 frames from frame 120 at 320x240.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DEFAULT_CLIP = "mocap/cmu_3dsmax/bvh11_131_03.bvh"
MODES = {"offline": [], "realtime": ["--realtime"]}


def _run(cmd: list[str], cwd: Path, env: dict | None = None) -> None:
    done = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True)
    if done.returncode != 0:
        sys.exit(f"{' '.join(cmd)} (in {cwd}) failed:\n{done.stderr[-2000:]}")


def _hcap(worktree: Path, args: list[str]) -> None:
    """``hcap ARGS`` with the code of ``worktree`` (first on the path, whatever is installed)."""
    env = {**os.environ, "PYTHONPATH": str(worktree)}
    check = subprocess.run([sys.executable, "-c", "import hcap; print(hcap.__file__)"], cwd=worktree, env=env,
                           capture_output=True, text=True)
    if not check.stdout.strip().startswith(str(worktree)):
        sys.exit(f"{worktree}: python imports hcap from {check.stdout.strip() or check.stderr}, not the worktree")
    _run([sys.executable, "-m", "hcap", *args], worktree, env)


def _equal(a: np.ndarray, b: np.ndarray) -> bool:
    if a.dtype != b.dtype or a.shape != b.shape:
        return False
    if a.dtype.kind in "fc":
        return bool(np.array_equal(a, b, equal_nan=True)) and a.tobytes() == b.tobytes()
    return bool(np.array_equal(a, b))


def _config_difference(a: np.ndarray, b: np.ndarray) -> tuple[list[str], list[str], list[str]]:
    """Options only in a, only in b, and options in both with other values (dotted names)."""
    def flat(d, prefix=""):
        out = {}
        for k, v in d.items():
            if isinstance(v, dict):
                out.update(flat(v, f"{prefix}{k}."))
            else:
                out[prefix + k] = v
        return out
    fa, fb = flat(json.loads(str(a))), flat(json.loads(str(b)))
    return (sorted(set(fa) - set(fb)), sorted(set(fb) - set(fa)),
            sorted(k for k in set(fa) & set(fb) if fa[k] != fb[k]))


def compare(out_a: Path, out_b: Path) -> tuple[bool, list[str]]:
    """(identical, report lines) of two ``hcap body track`` output folders."""
    lines, same = [], True
    for name in ("joints.npy",):
        a, b = np.load(out_a / name), np.load(out_b / name)
        ok = _equal(a, b)
        same &= ok
        lines.append(f"  {name:28s} {a.dtype}{list(a.shape)}  {'identical' if ok else 'DIFFERS'}")
    with np.load(out_a / "pose.npz") as za, np.load(out_b / "pose.npz") as zb:
        keys = sorted(set(za.files) | set(zb.files))
        for k in keys:
            if k not in za.files or k not in zb.files:
                same = False
                lines.append(f"  pose.npz:{k:19s} only in {'the first' if k in za.files else 'the second'}  DIFFERS")
                continue
            a, b = za[k], zb[k]
            if k == "config":
                only_a, only_b, values = _config_difference(a, b)
                same &= not values
                lines.append(f"  pose.npz:{k:19s} values {'identical' if not values else 'DIFFER: ' + ', '.join(values)}"
                             + (f"; options only in the first: {', '.join(only_a)}" if only_a else "")
                             + (f"; only in the second: {', '.join(only_b)}" if only_b else ""))
                continue
            ok = _equal(a, b)
            same &= ok
            detail = "" if ok or a.shape != b.shape or a.dtype.kind not in "fc" else \
                f" (max |diff| {np.nanmax(np.abs(a.astype(float) - b.astype(float))):.3g})"
            lines.append(f"  pose.npz:{k:19s} {a.dtype}{list(a.shape)}  {'identical' if ok else 'DIFFERS' + detail}")
    ok = (out_a / "motion.bvh").read_bytes() == (out_b / "motion.bvh").read_bytes()
    same &= ok
    lines.append(f"  {'motion.bvh':28s} {'identical' if ok else 'DIFFERS'}")
    return same, lines


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("rev_a", help="a git revision (e.g. a19974f)")
    ap.add_argument("rev_b", help="another (e.g. HEAD)")
    ap.add_argument("--clip", default=DEFAULT_CLIP, help=f"BVH under the shared data (default {DEFAULT_CLIP})")
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--start", type=int, default=120)
    ap.add_argument("--modes", default="offline,realtime", help="comma-separated: offline, realtime")
    ap.add_argument("--keep", type=Path, help="keep the window and the outputs in this folder")
    args = ap.parse_args()
    sys.path.insert(0, str(REPO))
    from hcap._shared import shared_data_dir

    bvh = shared_data_dir() / args.clip
    if not bvh.is_file():
        sys.exit(f"{bvh}: not found (set HCAP_SHARED_DATA)")
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    if any(m not in MODES for m in modes):
        sys.exit(f"--modes: choose among {', '.join(MODES)}")
    with tempfile.TemporaryDirectory(prefix="hcap-compare-") as tmp_name:
        tmp = args.keep or Path(tmp_name)
        tmp.mkdir(parents=True, exist_ok=True)
        window = tmp / "window"
        _hcap(REPO, ["body", "synth", "--motion", str(bvh), "--out", str(window), "--frames", str(args.frames),
                     "--start", str(args.start), "--size", "320x240"])
        outs = {}
        for tag, rev in (("a", args.rev_a), ("b", args.rev_b)):
            sha = subprocess.run(["git", "rev-parse", "--short", rev], cwd=REPO, capture_output=True, text=True,
                                 check=True).stdout.strip()
            wt = Path(tempfile.mkdtemp(prefix=f"hcap-{sha}-"))
            _run(["git", "worktree", "add", "--detach", str(wt), rev], REPO)
            try:
                for mode in modes:
                    out = tmp / f"{tag}_{sha}_{mode}"
                    print(f"{sha}: hcap body track ({mode}) ...", flush=True)
                    _hcap(wt, ["body", "track", str(window / "depth"), "--intrinsics", str(window / "intrinsics.json"),
                               "--out", str(out), "--restart", *MODES[mode]])
                    outs[tag, mode] = (sha, out)
            finally:
                _run(["git", "worktree", "remove", "--force", str(wt)], REPO)
        all_same = True
        print(f"window: {args.clip}, {args.frames} frames from {args.start}, 320x240 (hcap body synth)")
        for mode in modes:
            (sha_a, out_a), (sha_b, out_b) = outs["a", mode], outs["b", mode]
            same, lines = compare(out_a, out_b)
            all_same &= same
            print(f"{mode}: {sha_a} vs {sha_b}")
            print("\n".join(lines))
        print("VERDICT: " + ("bit-identical outputs" if all_same else "the outputs DIFFER"))
        return 0 if all_same else 1


if __name__ == "__main__":
    sys.exit(main())
