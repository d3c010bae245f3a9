"""The arguments of ``hcap face`` (its handlers: :mod:`hcap.cli.face`, imported when it runs)."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("face", help="face model fitting", description="Face model fitting.")
    fsub = p.add_subparsers(dest="face_command", metavar="SUBCOMMAND")
    fsub.required = True
    f = fsub.add_parser(
        "fit", help="fit the bilinear face model to 68 landmarks per image/frame",
        description="Fit the bilinear face model to 68 iBUG landmarks (.pts 1-based, .npy/.json 0-based pixels) "
                    "in the colour camera; writes R (axis-angle), T (metres), w_id, w_exp, blendshape weights "
                    "and the reprojection RMSE per image or frame.")
    f.add_argument("--landmarks", required=True, help="a landmark file or a folder of them, or the JSON of "
                                                      "`hcap landmarks detect` / `track`")
    f.add_argument("--model", default="default", help="default | ict:PATH | facewarehouse:PATH | model.npz")
    cam = f.add_mutually_exclusive_group(required=True)
    cam.add_argument("--camera", help="rig.json (its colour camera) or a camera JSON")
    cam.add_argument("--focal", type=float, help="focal length in pixels (principal point at the image centre; "
                                                 "the image beside each landmark file gives the size)")
    f.add_argument("--size", type=int, nargs=2, metavar=("W", "H"), help="image size for --focal when no image is beside the landmarks")
    f.add_argument("--translation-prior", help='JSON: {"T": [x, y, z]} for all, {"T": [[x, y, z], ...]} one per file, '
                                               'or {"<file stem>": [x, y, z], ...} (metres, colour camera)')
    f.add_argument("--sequence", action="store_true",
                   help="the files are frames of one person: identity from keyframes, then tracked with warm start")
    f.add_argument("--config", help="TOML overriding the fit settings (see configs/face_fit.toml)")
    f.add_argument("--out", required=True, help="output fit.json")
    f.set_defaults(handler="hcap.cli.face:run_fit")
