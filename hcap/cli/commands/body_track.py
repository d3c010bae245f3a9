"""The arguments of ``hcap body track`` (its handlers: :mod:`hcap.cli.body_track`, imported when it runs)."""

from __future__ import annotations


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
    p.set_defaults(handler="hcap.cli.body_track:run_track")

    e = body_sub.add_parser("eval", help="MPJPE of tracked joints against ground truth",
                            description="Print the mean per-joint position error (mm) of PRED (F, J, 3) against GT.")
    e.add_argument("pred", metavar="PRED", help="tracked joints .npy (e.g. OUT/joints.npy)")
    e.add_argument("gt", metavar="GT", help="ground-truth joints .npy (e.g. DIR/gt_joints.npy)")
    e.add_argument("--out", help="also write the result (mean, per joint, per frame) as JSON")
    e.add_argument("--per-joint", action="store_true", help="print the error of every joint")
    e.set_defaults(handler="hcap.cli.body_track:run_eval")
