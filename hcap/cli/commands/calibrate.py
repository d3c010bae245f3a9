"""The arguments of ``hcap calibrate`` (its handlers: :mod:`hcap.cli.calibrate`, imported when it runs)."""

from __future__ import annotations

import argparse
import re

from hcap.cli._types import positive_float


def _board_arg(text: str) -> tuple[int, int]:
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if not m or int(m.group(1)) < 2 or int(m.group(2)) < 2:
        raise argparse.ArgumentTypeError(f"expected COLSxROWS of inner corners (each >= 2) such as 9x6, got {text!r}")
    return int(m.group(1)), int(m.group(2))


def register(sub) -> None:
    p = sub.add_parser(
        "calibrate",
        help="calibrate the colour camera, the depth camera and their relative pose from chessboard views",
        description=(
            "Zhang's method for each camera (OpenCV), then stereo calibration with the intrinsics fixed. "
            "Colour and depth views are paired by sorted file name; a pair whose board is not found in "
            "both images is dropped with a warning. Writes a rig JSON with both cameras, depth_from_color "
            "(4x4, metres), stereo_rms_px and per-view errors."
        ),
        epilog="example: hcap calibrate --color calib/left*.jpg --depth calib/right*.jpg --board 9x6 --square 0.025 --out rig.json --report calib.png",
    )
    p.add_argument("--color", nargs="+", required=True, metavar="PATH",
                   help="colour-camera views: a folder, a glob pattern or image files")
    p.add_argument("--depth", nargs="+", required=True, metavar="PATH",
                   help="depth-camera views (its infrared or colour stream): a folder, a glob or files")
    p.add_argument("--board", type=_board_arg, default=(9, 6), metavar="COLSxROWS",
                   help="inner corners of the chessboard (default 9x6: a board of 10x7 squares)")
    p.add_argument("--square", type=positive_float, default=0.025, metavar="METRES", help="square side in metres (default 0.025)")
    p.add_argument("--out", required=True, metavar="rig.json", help="where to write the rig")
    p.add_argument("--report", metavar="calib.png", help="also draw per-view errors and detected corners to this PNG")
    p.add_argument("--depth-intrinsics", metavar="FILE.json",
                   help="known depth-camera intrinsics (camera JSON); then the depth camera is not calibrated")
    p.add_argument("--config", metavar="FILE.toml", help="options (see configs/calibrate.toml)")
    p.add_argument("--subpix-window", type=int, metavar="PX",
                   help="cornerSubPix half-window (default 11, shrunk on small squares unless --fixed-window)")
    p.add_argument("--fixed-window", action="store_true",
                   help="never shrink the sub-pixel window (OpenCV sample's procedure; reproduces its figures)")
    p.add_argument("--drop-outliers", action="store_true", help="recalibrate once without the views flagged as outliers")
    p.set_defaults(handler="hcap.cli.calibrate:run")
