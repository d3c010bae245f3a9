"""``hcap body track`` (pose the body to each depth frame) and ``hcap body eval`` (MPJPE against ground truth)."""

from __future__ import annotations

import argparse
import logging

import torch

from hcap.body import track as tracking
from hcap.body.evaluate import evaluate_files
from hcap.body.model import SkinnedBody
from hcap.camera import write_json
from hcap.cli._outputs import writes
from hcap.errors import InputError

log = logging.getLogger("hcap.body.track")


@writes(files=("out",))
def run_eval(args: argparse.Namespace) -> int:
    names = None
    try:
        body = SkinnedBody.load("default")
        names = body.joint_names
    except Exception:  # noqa: BLE001 - names are a nicety; a missing asset must not block the figure
        pass
    res = evaluate_files(args.pred, args.gt, names)
    print(f"MPJPE {res.mean_mm:.1f} mm (median {res.median_mm:.1f} mm) over {len(res.per_frame_mm)} frames, "
          f"{len(res.per_joint_mm)} joints")
    if args.per_joint:
        for n, v in zip(res.joint_names, res.per_joint_mm):
            print(f"  {n:18s} {v:7.1f} mm")
    if args.out:
        write_json(args.out, res.to_dict())
    return 0


def _check_track_flags(args: argparse.Namespace) -> None:
    """InputError naming the flag of ``hcap body track`` whose value is out of range."""
    if args.threads < 1:
        raise InputError("--threads", f"must be a whole number >= 1, got {args.threads}")
    if args.frames is not None and args.frames <= 0:
        raise InputError("--frames", f"must be positive, got {args.frames}")
    if args.scale_m is not None and not args.scale_m > 0:
        raise InputError("--scale-m", f"must be positive, got {args.scale_m}")
    if args.realtime and args.passes not in (None, 1):
        raise InputError("--passes", f"--realtime tracks in one forward pass; got --passes {args.passes}")
    if args.passes is not None and args.passes < 1:
        raise InputError("--passes", f"passes must be a whole number >= 1, got {args.passes!r}")
    if not args.fps > 0:
        raise InputError("--fps", f"must be positive, got {args.fps}")


@writes(dirs=("out",), lock="out", keep=("track_checkpoint.npz",))
def run_track(args: argparse.Namespace) -> int:
    _check_track_flags(args)
    threads = torch.get_num_threads()
    torch.set_num_threads(args.threads)
    try:
        summary = tracking.track_folder(args.depth_dir, args.intrinsics, args.out, body=args.body, prior=args.prior,
                                        config_path=args.config, scale_m=args.scale_m, select=args.select, fps=args.fps,
                                        max_frames=args.frames, restart=args.restart, passes=args.passes,
                                        realtime=args.realtime, pattern=args.pattern)
    finally:
        torch.set_num_threads(threads)   # (for a caller in the same process: tests, pipelines)
    print(f"tracked {summary['frames']} frames ({summary['tracked']} with a person; a lost limb re-seeded on "
          f"{summary['reseeded']}, the body found again on {summary['relocated']}; frames taken from later passes: "
          f"{summary['from_later_passes'] or 'none'}) -> {summary['out']}")
    return 0
