"""``hcap body track`` (pose the body to each depth frame) and ``hcap body eval`` (MPJPE against ground truth)."""

from __future__ import annotations

import argparse
import logging

from hcap.cli._outputs import writes

log = logging.getLogger("hcap.body.track")


def register(body_sub) -> None:
    p = body_sub.add_parser(
        "track", help="fit the skinned body to every frame of a depth recording",
        description="Track the body through a folder of uint16 depth PNGs (millimetres). Writes OUT/joints.npy "
                    "(F, J, 3 metres, depth-camera space), OUT/pose.npz and OUT/motion.bvh; an interrupted run "
                    "resumes from its last finished frame.")
    p.add_argument("depth_dir", metavar="DEPTH_DIR", help="folder of depth images (uint16, 0 = no reading)")
    p.add_argument("--intrinsics", required=True, help="depth camera JSON (hcap camera, bare intrinsics, or a rig)")
    p.add_argument("--body", default="default", help="'default' or a body .npz (default: default)")
    p.add_argument("--prior", default="default", help="'default', 'none' or a prior .npz (default: default)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--config", help="TOML overriding the tracking settings (see configs/body_track.toml)")
    p.add_argument("--scale-m", type=float, default=None, help="metres per depth unit (default 0.001: millimetres)")
    p.add_argument("--select", choices=["nearest", "largest"], default=None, help="which person when there are several")
    p.add_argument("--facing", choices=["toward", "away", "auto"], default=None,
                   help="which way the person faces at the start: toward the camera, away from it, or auto "
                        "(default, the config's: both fitted, the one that explains the depth better kept)")
    p.add_argument("--fps", type=float, default=30.0, help="frame rate of the recording, for motion.bvh (default 30)")
    p.add_argument("--pattern", default="*",
                   help="glob of the depth files in DEPTH_DIR (e.g. '*_depth.png'; default all images)")
    p.add_argument("--frames", type=int, default=None, help="track only the first N frames")
    p.add_argument("--passes", type=int, default=None,
                   help="passes over the recording (default: the config's, 5; 1 = forward only; the "
                        "refinement after them is the config's refine_iterations)")
    p.add_argument("--realtime", action="store_true",
                   help="the live tracker (what hcap capture runs): one forward pass, no refinement and no "
                        "smoothing over time, so each frame's pose comes from it and the frames before; the "
                        "depth segmented ahead in a worker process; ~20x faster, less accurate")
    p.add_argument("--restart", action="store_true", help="ignore a checkpoint in OUT and start from frame 0")
    # One thread by default: the per-frame problems are small, so a second torch thread gains 5-20 % on an
    # idle 2-core machine, and its threads wait on each other when another program keeps the other core
    # busy (5-8x slower; python benchmarks/bench_body_track.py --busy).
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads for the fit (default 1: a second gains 5-20 %% on an idle machine "
                        "and costs 5-8x while another program keeps the other core busy)")
    p.set_defaults(func=run_track)

    e = body_sub.add_parser("eval", help="MPJPE of tracked joints against ground truth",
                            description="Print the mean per-joint position error (mm) of PRED (F, J, 3) against GT.")
    e.add_argument("pred", metavar="PRED", help="tracked joints .npy (e.g. OUT/joints.npy)")
    e.add_argument("gt", metavar="GT", help="ground-truth joints .npy (e.g. DIR/gt_joints.npy)")
    e.add_argument("--out", help="also write the result (mean, per joint, per frame) as JSON")
    e.add_argument("--per-joint", action="store_true", help="print the error of every joint")
    e.set_defaults(func=run_eval)


@writes(files=("out",))
def run_eval(args: argparse.Namespace) -> int:
    from hcap.body.evaluate import evaluate_files
    from hcap.body.model import SkinnedBody
    from hcap.camera import write_json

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
    from hcap.errors import InputError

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
    import torch

    from hcap.body import track as tracking

    _check_track_flags(args)
    threads = torch.get_num_threads()
    torch.set_num_threads(args.threads)
    try:
        summary = tracking.track_folder(args.depth_dir, args.intrinsics, args.out, body=args.body, prior=args.prior,
                                        config_path=args.config, scale_m=args.scale_m, select=args.select, fps=args.fps,
                                        max_frames=args.frames, restart=args.restart, passes=args.passes,
                                        realtime=args.realtime, pattern=args.pattern, facing=args.facing)
    finally:
        torch.set_num_threads(threads)   # (for a caller in the same process: tests, pipelines)
    print(f"tracked {summary['frames']} frames ({summary['tracked']} with a person; a lost limb re-seeded on "
          f"{summary['reseeded']}, the body found again on {summary['relocated']}; frames taken from later passes: "
          f"{summary['from_later_passes'] or 'none'}; flagged: {summary['flagged']}, median confidence "
          f"{summary['confidence_median']:.2f}) -> {summary['out']}")
    return 0
