"""``hcap calibrate``: spatial calibration of the hybrid rig from paired chessboard views."""

from __future__ import annotations

import argparse
import logging

from hcap.cli._outputs import writes
from hcap.cli._types import positive_float

log = logging.getLogger(__name__)


def _board_arg(text: str) -> tuple[int, int]:
    import re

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
    p.set_defaults(func=run)


@writes(files=("out", "report"))
def run(args: argparse.Namespace) -> int:
    import dataclasses

    from hcap.calib import CalibrationConfig, calibrate_rig, read_gray, resolve_image_paths
    from hcap.camera import Camera
    from hcap.config import load_config
    from hcap.errors import InputError

    cfg = load_config(CalibrationConfig, args.config, drop_outliers=True if args.drop_outliers else None)
    det = cfg.detection
    if args.subpix_window is not None:
        if args.subpix_window < 0:
            raise InputError("--subpix-window", f"must be >= 0, got {args.subpix_window}")
        det = dataclasses.replace(det, subpix_window=args.subpix_window)
    if args.fixed_window:
        det = dataclasses.replace(det, adaptive_window=False)
    cfg = dataclasses.replace(cfg, detection=det)

    color = resolve_image_paths(args.color, "--color")
    depth = resolve_image_paths(args.depth, "--depth")
    depth_camera = Camera.load(args.depth_intrinsics) if args.depth_intrinsics else None
    result = calibrate_rig(
        color, depth, board=args.board, square_m=args.square, depth_camera=depth_camera, config=cfg,
        color_source="--color", depth_source="--depth", depth_camera_source=args.depth_intrinsics or "--depth-intrinsics",
    )
    rig = result.rig
    rig.extra["color_files"] = [str(p) for p in color]
    rig.extra["depth_files"] = [str(p) for p in depth]
    if args.depth_intrinsics:
        rig.extra["depth_intrinsics_file"] = str(args.depth_intrinsics)
    rig.extra["config"] = dataclasses.asdict(cfg)
    rig.save(args.out)
    if args.report:
        from hcap.calib.report import save_report

        first = next(v for v in result.views if v.used)
        save_report(result, args.report, read_gray(first.color), read_gray(first.depth))
    s = result.spread.summary()
    print(f"views: {len(result.views)} used, {len(result.dropped)} dropped, {len(result.outliers)} outliers")
    print(f"colour: RMS {rig.color.rms_px:.4f} px, fx {rig.color.fx:.2f} fy {rig.color.fy:.2f} cx {rig.color.cx:.2f} cy {rig.color.cy:.2f}")
    tag = "calibrated" if result.depth.calibrated else "given intrinsics"
    print(f"depth ({tag}): RMS {rig.depth.rms_px:.4f} px, fx {rig.depth.fx:.2f} fy {rig.depth.fy:.2f} cx {rig.depth.cx:.2f} cy {rig.depth.cy:.2f}")
    print(f"stereo: RMS {rig.stereo_rms_px:.4f} px, baseline {rig.baseline_m * 1000:.2f} mm, rotation {result.stereo.rotation_deg:.3f} deg")
    print(f"per-view spread: {s['translation_rms_mm']:.2f} mm RMS (max {s['translation_max_mm']:.2f}), "
          f"{s['rotation_rms_deg']:.3f} deg RMS (max {s['rotation_max_deg']:.3f})")
    print(f"wrote {args.out}" + (f" and {args.report}" if args.report else ""))
    return 0
