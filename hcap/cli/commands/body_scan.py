"""The arguments of ``hcap body scan`` (its handlers: :mod:`hcap.cli.body_scan`, imported when it runs)."""

from __future__ import annotations

from hcap.cli._types import positive_float, positive_int


def register(sub) -> None:
    p = sub.add_parser("scan", help="fuse a depth recording of a person turning into a closed body mesh",
                       description="KinectFusion for a person: frame-to-model point-to-plane ICP against the "
                                   "raycast TSDF (coarse to fine), projective TSDF fusion, marching cubes; the person "
                                   "cut from floor and background, holes closed. Writes OUT (PLY, body frame: metres, "
                                   "Y up, floor at y=0, facing +Z towards the first camera) and OUT.json (poses). "
                                   "When tracking is lost, the frames before it are kept in OUT.partial.ply / "
                                   ".partial.tsdf.npz and the command fails naming the frame.")
    p.add_argument("depth_dir", metavar="DEPTH_DIR", help="folder of uint16 depth images (millimetres by default)")
    p.add_argument("--intrinsics", required=True, help="depth camera intrinsics JSON (hcap camera or rig) at the frames' size")
    p.add_argument("--out", required=True, help="output mesh (.ply; .obj/.stl also work)")
    p.add_argument("--pattern", default="*", help="glob of the depth files in DEPTH_DIR (e.g. '*_depth.tiff'; default all images)")
    p.add_argument("--subject", choices=("person", "scene"), default=None,
                   help="person: the nearest person in frame 0 (default); scene: everything in range above the floor")
    p.add_argument("--min-frames", type=positive_int, default=None, help="fewest frames accepted (default 10)")
    p.add_argument("--voxel", type=positive_float, default=None, help="voxel edge in metres (default 0.015)")
    p.add_argument("--scale", type=positive_float, default=None, help="metres per depth unit (default 0.001)")
    p.add_argument("--config", default=None, help="TOML overriding the settings (table [scan], see configs/body_scan.toml)")
    p.set_defaults(handler="hcap.cli.body_scan:_scan")

    p = sub.add_parser("rig", help="fit the default body to a scan and rig the scan with its skeleton",
                       description="Fit the default body's shape (per-bone length and girth) and pose to a scan from "
                                   "'hcap body scan', then give the scan the fitted skeleton and skin weights "
                                   "(transferred from the fitted default, or heat diffusion) un-posed into the default's "
                                   "rest pose: the body file drives with the same rig, limits and prior as the default.")
    p.add_argument("scan", metavar="SCAN", help="scan mesh (PLY/OBJ/STL, body frame: metres, Y up, floor y=0, facing +Z)")
    p.add_argument("--out", required=True, help="output body .npz (SkinnedBody.load reads it)")
    p.add_argument("--template", default="default", help="body fitted to the scan (default|body.npz)")
    p.add_argument("--weights", choices=("transfer", "heat"), default=None, help="skin weights (default transfer)")
    p.add_argument("--config", default=None, help="TOML overriding the settings (table [rig], see configs/body_scan.toml)")
    p.set_defaults(handler="hcap.cli.body_scan:_rig")
