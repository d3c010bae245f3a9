"""The arguments of ``hcap capture`` (its handlers: :mod:`hcap.cli.capture`, imported when it runs)."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser(
        "capture", help="turn a recorded session into an animated avatar (BVH, Live Link CSV, glb, report)",
        description="Sync the face video and the Kinect by flashes, calibrate (or load rig.json), find the person and "
                    "head in each depth frame, track face landmarks in the region the depth head projects to, fit "
                    "the face with the depth translation prior and the body to depth, merge the head rotation, and "
                    "export capture.bvh, expressions.csv, params.npz, capture.glb and report.html. Lost frames are "
                    "flagged (frames.csv, params.npz) and interpolated. A stopped run resumes from its last frame.")
    p.add_argument("session", help="session folder (with session.toml) or the session.toml file")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--config", help="TOML overriding the defaults (see configs/capture.toml)")
    p.add_argument("--face-video", help="face camera video or image folder (overrides session.toml)")
    p.add_argument("--kinect-color", help="the Kinect's colour/IR stream for the flash sync")
    p.add_argument("--depth", help="folder of uint16 depth images")
    p.add_argument("--rig", help="a ready rig.json (skips the chessboard calibration)")
    p.add_argument("--landmarks", metavar="POINTS_JSON",
                   help="68 points per face frame from your own tracker (hcap landmarks detect's points JSON with "
                        "\"frame\" indices) instead of the detector")
    p.add_argument("--calib-color", nargs="+", help="colour-camera chessboard views")
    p.add_argument("--calib-depth", nargs="+", help="Kinect chessboard views (paired by sorted name)")
    p.add_argument("--face-fps", type=float, help="face camera frame rate")
    p.add_argument("--kinect-fps", type=float, help="Kinect frame rate")
    p.add_argument("--max-frames", type=int, help="only the first N depth frames")
    p.add_argument("--no-resume", action="store_true", help="start again instead of resuming an earlier run in OUT")
    p.add_argument("--no-overlays", action="store_true", help="skip the overlay videos")
    p.add_argument("--keep-state", action="store_true",
                   help="keep OUT/.state (the per-frame checkpoints) after a successful run; by default it is "
                        "removed then, and kept only by a run that stopped, to resume from")
    p.add_argument("--realtime", action="store_true",
                   help="the live body tracker's poses (one forward pass, ~5x faster) instead of the offline "
                        "tracker's passes over the take (the default, as hcap body track), and the face's causal "
                        "fits without the offline stage over the take")
    p.set_defaults(handler="hcap.cli.capture:run_capture")

    s = sub.add_parser(
        "simulate", help="render a synthetic session with known truth (same layout as a real one)",
        description="The default body playing a BVH clip in Kinect-like depth with the Kinect colour stream, the "
                    "default face model's head with expressions in the long-focus colour camera, flashes at known "
                    "times, chessboard pairs seen by both cameras, and truth.npz with everything known.")
    s.add_argument("--out", required=True, help="session folder to write")
    s.add_argument("--motion", help="BVH clip (default: the bundled CMU 01_01 clip)")
    s.add_argument("--seconds", type=float, default=3.0, help="length of the Kinect recording (default 3)")
    s.add_argument("--offset-s", type=float, default=0.4, help="the face camera starts this much earlier (default 0.4)")
    s.add_argument("--fps-face", type=float, default=30.0)
    s.add_argument("--fps-kinect", type=float, default=30.0)
    s.add_argument("--seed", type=int, default=0)
    s.set_defaults(handler="hcap.cli.capture:run_simulate")

    d = sub.add_parser(
        "demo", help="simulate a session, capture it and compare with the truth (summary.json)",
        description="The whole method on a synthetic session whose truth is known: prints and saves summary.json "
                    "with the sync, calibration, landmark, face, head-rotation (merged vs body only), face-depth "
                    "(depth prior vs colour only) and body errors and the pipeline's frame rate.")
    d.add_argument("--out", default="hcap_demo", help="output folder (default ./hcap_demo)")
    d.add_argument("--seconds", type=float, default=3.0, help="length of the simulated session (default 3)")
    d.add_argument("--motion", help="BVH clip (default: the bundled CMU clip)")
    d.add_argument("--landmarks", choices=("detector", "truth"), default="detector",
                   help="capture's own landmarks (default) or the true ones with 1 px noise, given to capture as a "
                        "landmark file: the solver's share of the error apart from the detector's")
    d.set_defaults(handler="hcap.cli.capture:run_demo")
