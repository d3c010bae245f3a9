"""``hcap body scan | rig``: fuse a turn-around depth recording into the user's body mesh, then rig it."""

from __future__ import annotations

import json
import logging
from dataclasses import replace

from hcap.body.fusion import ScanConfig, scan_depth
from hcap.body.model import SkinnedBody
from hcap.body.scan_rig import RigConfig, read_scan_mesh, rig_scan, save_rigged
from hcap.camera import Camera
from hcap.cli._outputs import writes
from hcap.config import load_config

log = logging.getLogger("hcap.body")


@writes(files=("out",))
def _scan(args) -> int:
    cfg = load_config(ScanConfig, args.config, section="scan") if args.config else ScanConfig()
    over = {k: v for k, v in (("subject", args.subject), ("min_frames", args.min_frames)) if v is not None}
    if args.voxel is not None:
        over["voxel_m"] = args.voxel
        over["truncation_m"] = max(cfg.truncation_m, 2 * args.voxel)
    if args.scale is not None:
        over["depth"] = replace(cfg.depth, scale_m=args.scale)
    cfg = replace(cfg, **over)
    camera = Camera.load(args.intrinsics)
    summary = scan_depth(args.depth_dir, camera, args.out, cfg, pattern=args.pattern)
    print(json.dumps(summary))
    return 0


@writes(files=("out",))
def _rig(args) -> int:
    cfg = load_config(RigConfig, args.config, section="rig") if args.config else RigConfig()
    if args.weights is not None:
        cfg = replace(cfg, weights=args.weights)
    template = SkinnedBody.load(args.template)
    v, f = read_scan_mesh(args.scan)
    rigged = rig_scan(v, f, template, cfg, source=args.scan)
    save_rigged(args.out, rigged)
    print(json.dumps({"out": args.out, **{k: rigged.report[k] for k in ("vertices", "mean_distance_mm", "height_m")}}))
    return 0
