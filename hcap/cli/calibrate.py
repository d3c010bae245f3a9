"""``hcap calibrate``: spatial calibration of the hybrid rig from paired chessboard views."""

from __future__ import annotations

import argparse
import dataclasses
import logging

from hcap.calib import CalibrationConfig, calibrate_rig, read_gray, resolve_image_paths
from hcap.calib.report import save_report
from hcap.camera import Camera
from hcap.cli._outputs import writes
from hcap.config import load_config
from hcap.errors import InputError

log = logging.getLogger(__name__)


@writes(files=("out", "report"))
def run(args: argparse.Namespace) -> int:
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
