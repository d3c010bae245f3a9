"""The arguments of ``hcap body model`` (its handlers: :mod:`hcap.cli.body_model`, imported when it runs)."""

from __future__ import annotations

import argparse

from hcap.cli._types import non_negative_int, positive_float, positive_int


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must be WIDTHxHEIGHT such as 320x240, got {text!r}") from None
    if w <= 0 or h <= 0 or w > 4096 or h > 4096:
        raise argparse.ArgumentTypeError(f"size must be positive and at most 4096x4096, got {text!r}")
    return w, h


def register(sub) -> None:
    p = sub.add_parser("synth", help="render Kinect-like depth of the default body driven by a BVH clip",
                       description="Render Kinect-like depth frames (uint16 mm PNGs) of the default body driven by a "
                                   "BVH clip, with intrinsics.json, gt_joints.npy (F, J, 3, depth-camera metres) and "
                                   "gt_pose.npz.")
    p.add_argument("--motion", required=True, help="BVH clip (CMU MotionBuilder, DAZ or 3dsMax joint names, or --joint-map)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--frames", type=positive_int, default=None, help="number of frames (default: the whole clip)")
    p.add_argument("--size", type=_size, default=None, help="image size WIDTHxHEIGHT (default 320x240)")
    p.add_argument("--fps", type=float, default=None, help="frame rate of the renders (default 30; the clip is subsampled)")
    p.add_argument("--start", type=non_negative_int, default=None, help="first frame of the clip (default 0)")
    p.add_argument("--seed", type=int, default=None, help="noise seed (default 0)")
    p.add_argument("--joint-map", default=None, help="JSON {body joint: BVH joint} for other skeletons")
    p.add_argument("--config", default=None, help="TOML overriding the synth settings (see configs/synth.toml)")
    p.set_defaults(handler="hcap.cli.body_model:_synth")

    p = sub.add_parser("fit-prior", help="fit the Gaussian pose prior to BVH clips",
                       description="Fit a Gaussian prior of joint angles (Ledoit-Wolf shrinkage) to BVH clips "
                                   "retargeted onto the body.")
    p.add_argument("bvh", nargs="+", help="BVH clips")
    p.add_argument("--out", required=True, help="output prior .npz")
    p.add_argument("--body", default="default", help="body the clips are retargeted onto (default|body.npz)")
    p.add_argument("--fps", type=positive_float, default=30.0, help="subsample the clips to this rate (default 30)")
    p.set_defaults(handler="hcap.cli.body_model:_fit_prior")

    p = sub.add_parser("import", help="import a mesh with a skeleton, computing skin weights automatically",
                       description="Build a body .npz from a mesh (OBJ/PLY/STL/glTF... via trimesh) and a skeleton "
                                   "JSON, with skin weights computed automatically (bone-distance weights diffused "
                                   "over the mesh).")
    p.add_argument("mesh", help="mesh file, metres, Y up, facing +Z")
    p.add_argument("--skeleton", required=True, help='skeleton JSON {"joints": [{"name", "parent", "position"}, ...]}')
    p.add_argument("--out", required=True, help="output body .npz")
    p.add_argument("--scale", type=positive_float, default=1.0, help="multiply mesh and skeleton coordinates (e.g. 0.01 for cm)")
    p.set_defaults(handler="hcap.cli.body_model:_import")
