"""``hcap capture``, ``hcap simulate`` and ``hcap demo``: the end-to-end commands."""

from __future__ import annotations

import json
import math

from hcap.capture import CaptureConfig, capture
from hcap.cli._outputs import writes
from hcap.config import load_config
from hcap.errors import InputError
from hcap.io.run_dir import StateDir
from hcap.session import load_session
from hcap.synthetic.demo import run_demo as demo
from hcap.synthetic.session import SimConfig, simulate


# Bounds of the capture settings a TOML file may set (the dataclass gives the types).
CAPTURE_RANGES = {"threads": (1, 256), "body_pass_workers": (0, 64), "prior_refits": (0, 100), "face_max_rmse_iod": (0, None),
                  "body_smoothing_frames": (0, None), "landmarks.redetect_every": (0, None),
                  "landmarks.roi_search": (0, None), "landmarks.roi_face_px": (0, None),
                  "landmarks.max_residual": (0, None), "landmarks.max_offset": (0, None),
                  "landmarks.max_scale": (1, None), "landmarks.min_face_contrast": (0, None)}


# A simulated session's arrays are made whole in memory: 10 minutes bounds it (the demo uses 3 s),
# and no camera here runs above 240 frames a second.
MAX_SIM_SECONDS = 600.0
MAX_SIM_FPS = 240.0


def _at_most(name: str, value, bound: float):
    if value is not None and value > bound:
        raise InputError(name, f"must be at most {bound:g}, got {value:g}")


def _positive(name: str, value):
    if value is not None and not (value > 0 and math.isfinite(value)):
        raise InputError(name, f"must be a positive finite number, got {value}")


@writes(dirs=("out",), lock="out", keep=(".state",))
def run_capture(args) -> int:
    _positive("--face-fps", args.face_fps)
    _positive("--kinect-fps", args.kinect_fps)
    _positive("--max-frames", args.max_frames)
    sess = load_session(args.session, face_video=args.face_video, kinect_color=args.kinect_color, depth=args.depth,
                        rig=args.rig, calib_color=args.calib_color, calib_depth=args.calib_depth,
                        face_fps=args.face_fps, kinect_fps=args.kinect_fps)
    cfg = load_config(CaptureConfig, args.config, overlays=False if args.no_overlays else None,
                      ranges=CAPTURE_RANGES, landmarks_file=args.landmarks, realtime=True if args.realtime else None)
    res = capture(sess, args.out, cfg, resume=not args.no_resume, max_frames=args.max_frames)
    StateDir(args.out).finish(keep=args.keep_state)
    print(json.dumps({k: v for k, v in res.summary.items() if k != "stage_seconds"}, indent=2, default=float))
    return 0


@writes(dirs=("out",), lock="out")
def run_simulate(args) -> int:
    for name in ("seconds", "fps_face", "fps_kinect"):
        _positive("--" + name.replace("_", "-"), getattr(args, name))
    _at_most("--seconds", args.seconds, MAX_SIM_SECONDS)
    _at_most("--fps-face", args.fps_face, MAX_SIM_FPS)
    _at_most("--fps-kinect", args.fps_kinect, MAX_SIM_FPS)
    _at_most("--offset-s", args.offset_s, MAX_SIM_SECONDS)
    if args.offset_s < 0:
        raise InputError("--offset-s", f"must be >= 0 (the face camera starts first), got {args.offset_s}")
    cfg = SimConfig(seconds=args.seconds, offset_s=args.offset_s, fps_face=args.fps_face, fps_kinect=args.fps_kinect,
                    seed=args.seed)
    print(json.dumps(simulate(args.out, cfg, motion=args.motion), indent=2))
    return 0


@writes(dirs=("out",), lock="out")
def run_demo(args) -> int:
    _positive("--seconds", args.seconds)
    _at_most("--seconds", args.seconds, MAX_SIM_SECONDS)
    summary = demo(args.out, seconds=args.seconds, motion=args.motion, landmarks=args.landmarks)
    print(json.dumps(summary, indent=2))
    return 0
