"""The arguments of ``hcap landmarks`` (its handlers: :mod:`hcap.cli.landmarks`, imported when it runs)."""

from __future__ import annotations

from hcap.cli._types import positive_int


def register(sub) -> None:
    p = sub.add_parser("landmarks", help="2D facial landmarks (LBF cascade in onnxruntime)")
    lsub = p.add_subparsers(dest="landmarks_command", metavar="SUBCOMMAND")
    lsub.required = True

    d = lsub.add_parser("detect", help="detect faces and their landmarks in images")
    d.add_argument("images", nargs="+", metavar="IMAGES", help="image files or folders of images")
    d.add_argument("--out", required=True, help="output JSON with boxes and points per image")
    d.add_argument("--overlay", default=None, metavar="DIR", help="also write each image with its points drawn")
    d.add_argument("--model", default="default", help="'default' or an exported .onnx")
    d.add_argument("--threads", type=positive_int, default=1, help="onnxruntime threads")
    d.add_argument("--skip-bad", action="store_true", help="warn and skip unreadable images instead of stopping")
    d.add_argument("--flip-average", action="store_true", help="average with the mirrored face (2x time, lower error)")
    d.set_defaults(handler="hcap.cli.landmarks:_detect")

    t = lsub.add_parser("track", help="track one face's landmarks through a video (the tracker capture uses)")
    t.add_argument("video", metavar="VIDEO", help="a video file (anything OpenCV decodes)")
    t.add_argument("--out", required=True, help="output JSON, one entry per frame")
    t.add_argument("--model", default="default", help="'default' or an exported .onnx")
    t.add_argument("--frames", type=int, default=0, help="track only the first N frames (0: all)")
    t.add_argument("--no-smoothing", action="store_true", help="the cascade's raw points (no One Euro smoothing)")
    t.add_argument("--redetect-every", type=int, default=0, help="also re-detect every N frames (0: only when lost)")
    t.add_argument("--threads", type=int, default=1, help="onnxruntime threads")
    t.set_defaults(handler="hcap.cli.landmarks:_track")

    e = lsub.add_parser("eval", help="NME / CED / AUC of a model on annotated faces, with the runtime's own boxes")
    e.add_argument("data_dir", metavar="DATA_DIR", help="folder of images + .pts (or an imglab XML / JSON / CSV list)")
    e.add_argument("--model", default="default", help="'default' or an exported .onnx")
    e.add_argument("--out", required=True, help="output eval.json")
    e.add_argument("--plot", default=None, help="also plot the CED curve (PNG)")
    e.add_argument("--threads", type=positive_int, default=1, help="onnxruntime threads")
    e.add_argument("--flip-average", action="store_true", help="average with the mirrored face (2x time, lower error)")
    e.set_defaults(handler="hcap.cli.landmarks:_eval")
