"""``hcap-train``: train models from annotated data.

    hcap-train landmarks DATA_DIR --config configs/landmarks.toml --out model.npz [--onnx model.onnx]
        [--regressor ert|lbf]

DATA_DIR holds 300-W ``.pts`` files beside images, or one dlib imglab XML / JSON / CSV list
(:mod:`training.data`).  Faces are boxed by the runtime's detector (:mod:`training.boxes`), the
cascade the config's ``regressor`` names (:class:`training.ert.ERTRegressor` or
:class:`training.lbf.LBFRegressor`) is fitted and saved as npz; ``--onnx`` also exports the graph
the runtime loads (:func:`export.onnx_cascade.export_onnx`, the same for both).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from export.onnx_cascade import export_onnx
from hcap.cli._outputs import writes
from hcap.cli._types import positive_int
from hcap.config import load_config, to_dict
from hcap.errors import InputError, user_error_line
from hcap.face.face_detect import HOG_CONVENTION, BoxConvention, dlib_available
from hcap.io import write_text_atomic
from training.boxes import detect_all, match_boxes, with_fallback
from training.data import read_dataset
from training.ert import ERTRegressor
from training.lbf import LBFRegressor

log = logging.getLogger("hcap.train")


@dataclasses.dataclass
class LBFConfig:
    """The ``[lbf]`` table of ``configs/landmarks.toml``: LBFRegressor parameters (see its docstring).

    Defaults = the shipped default model's configuration (``configs/landmarks.toml``, reasons there;
    ``annotation_offset_x`` is a property of the 300-W annotations: set 0 for other data unless
    measured, see :class:`training.lbf.LBFRegressor`).
    """

    n_stages: int = 7
    n_trees: int = 4
    tree_depth: int = 5
    n_pool: int = 48
    n_candidates: int = 400
    radii: tuple = (0.30, 0.22, 0.16, 0.12, 0.09, 0.07, 0.05)
    n_init: int = 12
    flip: bool = True
    annotation_offset_x: float = 1.06
    jitter_scale: float = 0.08
    jitter_shift: float = 0.05
    jitter_rotation_deg: float = 10.0
    rare_repeats: int = 1
    rare_tail: float = 0.05
    subsample: float = 0.10
    max_features: float = 0.15
    min_samples_leaf: int = 5
    ridge_alpha: float = 8.0
    alpha_grid: tuple = (2.0, 4.0, 8.0)
    validation_fraction: float = 0.1
    n_components: int = 48
    cg_iterations: int = 30
    seed: int = 0


@dataclasses.dataclass
class ERTConfig:
    """The ``[ert]`` table of ``configs/landmarks.toml``: ERTRegressor parameters (see its docstring).

    Defaults = the shipped configuration (``configs/landmarks.toml``, reasons there): Kazemi &
    Sullivan's and dlib's cascade (10 stages x 500 trees of depth 4, nu 0.1, 400 pool pixels,
    20 split tests, lambda 0.1) with hcap's augmentation (mirrors, jittered start shapes).
    """

    n_stages: int = 10
    n_trees: int = 500
    tree_depth: int = 4
    nu: float = 0.1
    n_pool: int = 400
    n_test_splits: int = 20
    lambda_prior: float = 0.1
    pool_padding: float = 0.1
    n_init: int = 10
    flip: bool = True
    annotation_offset_x: float = 1.06
    jitter_scale: float = 0.08
    jitter_shift: float = 0.05
    jitter_rotation_deg: float = 10.0
    n_components: int = 64
    search_components: int = 32
    seed: int = 0


@dataclasses.dataclass
class BoxesConfig:
    """The ``[boxes]`` table of ``configs/landmarks.toml``: the face detector the model is trained for.

    ``detector``: ``"dlib-hog"`` (dlib's HOG frontal-face detector, in the ``dlib-bin`` wheel) or
    ``"opencv-haar"`` (OpenCV's Haar cascade, inside opencv-python).  HOG is the default: measured
    on 500 training faces, the same cascade trained and tested on HOG boxes gave 6.21 % inter-pupil
    NME against 6.47 % on Haar boxes (and it costs ~4x less CPU: 9.8 vs 39.7-44.6 ms a test image).
    ``fallback``: the detector used where the primary finds nothing (its boxes converted to the
    primary's convention), and in place of HOG when dlib is missing; ``""`` for none.
    """

    detector: str = "dlib-hog"
    fallback: str = "opencv-haar"


@dataclasses.dataclass
class LandmarksConfig:
    """``configs/landmarks.toml``: which cascade (``regressor``), the parameters of each, and the boxes."""

    regressor: str = "lbf"
    lbf: LBFConfig = dataclasses.field(default_factory=LBFConfig)
    ert: ERTConfig = dataclasses.field(default_factory=ERTConfig)
    boxes: BoxesConfig = dataclasses.field(default_factory=BoxesConfig)

    def __post_init__(self):
        if self.regressor not in ("ert", "lbf"):
            raise ValueError(f"regressor must be 'ert' or 'lbf', not {self.regressor!r}")


def make_regressor(cfg: LandmarksConfig, n_jobs: int = 2, progress: bool = True):
    """The unfitted cascade ``cfg.regressor`` names, with its table's parameters."""
    if cfg.regressor == "lbf":
        params = to_dict(cfg.lbf)
        params["radii"] = tuple(params["radii"])
        return LBFRegressor(**params, n_jobs=n_jobs, progress=progress)

    return ERTRegressor(**to_dict(cfg.ert), progress=progress)


def detector_convention(kind: str):
    """The :class:`hcap.face.face_detect.BoxConvention` (parameters, unmeasured) of detector ``kind``."""
    if kind == "dlib-hog":
        return HOG_CONVENTION
    if kind == "opencv-haar":
        return BoxConvention()
    raise InputError("[boxes]", f"unknown face detector {kind!r} (dlib-hog or opencv-haar)")


@dataclasses.dataclass
class TrainingSet:
    images: list
    shapes: np.ndarray
    boxes: np.ndarray
    detected: np.ndarray
    convention: object
    paths: list
    fallback_convention: object = None

    def box_metadata(self) -> dict:
        """The model metadata entries of the box conventions."""
        meta = {"box_convention": self.convention.to_dict()}
        if self.fallback_convention is not None:
            meta["fallback_box_convention"] = self.fallback_convention.to_dict()
        return meta


def _cached_detections(paths: list, conv, n_jobs: int, progress: bool, detection_cache) -> list:
    key = json.dumps({k: v for k, v in conv.to_dict().items() if k not in ("offset", "scale")}, sort_keys=True)
    everything = {}
    if detection_cache and Path(detection_cache).is_file():
        everything = json.loads(Path(detection_cache).read_text())
    cache = everything.get(key, {})
    todo = [p for p in paths if p not in cache]
    if todo:
        for path, boxes in zip(todo, detect_all(todo, conv, n_jobs=n_jobs, progress=progress)):
            cache[path] = boxes.tolist()
        if detection_cache:
            everything[key] = cache
            write_text_atomic(detection_cache, json.dumps(everything))
    return [np.asarray(cache[p], dtype=np.float64).reshape(-1, 4) for p in paths]


def load_training_set(data_dir, n_jobs: int = 2, limit: int | None = None, progress: bool = True,
                      detection_cache=None, boxes: BoxesConfig | None = None) -> TrainingSet:
    """Annotations, grayscale images and detector boxes of a dataset folder or list file.

    ``detection_cache``: a JSON file keeping the detectors' boxes per image (keyed by path and
    detector parameters), so rebuilding with other LBF parameters skips the detection.
    ``boxes``: the detector and its fallback (default :class:`BoxesConfig`); a ``dlib-hog``
    primary without dlib installed is an error here (training must use the runtime's detector).
    """
    boxes = boxes or BoxesConfig()
    conv = detector_convention(boxes.detector)
    fb_conv = detector_convention(boxes.fallback) if boxes.fallback else None
    if conv.kind == "dlib-hog" and not dlib_available():
        raise InputError("[boxes] detector", "dlib-hog needs dlib (pip install dlib-bin), or set detector = \"opencv-haar\"")

    if limit is not None and not (isinstance(limit, int) and limit >= 1):
        raise InputError("--limit", f"must be a whole number >= 1, got {limit!r}")
    anns = read_dataset(data_dir)
    if limit is not None:
        anns = anns[:limit]
    images = []
    for a in anns:
        g = cv2.imread(str(a.image), cv2.IMREAD_GRAYSCALE)
        if g is None:
            raise InputError(a.image, "cannot decode the image")
        images.append(g)
    shapes = np.stack([a.points for a in anns])
    paths = [str(a.image) for a in anns]
    dets = _cached_detections(paths, conv, n_jobs, progress, detection_cache)
    tb = match_boxes(dets, shapes, conv)
    fb_measured = None
    if fb_conv is not None:
        fb = match_boxes(_cached_detections(paths, fb_conv, n_jobs, progress, detection_cache), shapes, fb_conv)
        fb_measured = fb.convention
        tb = with_fallback(tb, dets, fb, shapes)
    return TrainingSet(images, shapes, tb.boxes, tb.detected, tb.convention, paths, fb_measured)


@writes(files=("out", "onnx"))
def train_landmarks(args) -> int:
    cfg = load_config(LandmarksConfig, args.config, regressor=args.regressor)
    if args.seed is not None:
        cfg.lbf.seed = cfg.ert.seed = args.seed
    if args.detector:
        cfg.boxes.detector = args.detector
    box_cfg = cfg.boxes
    t0 = time.perf_counter()
    ts = load_training_set(args.data_dir, n_jobs=args.jobs, limit=args.limit, progress=not args.quiet, boxes=box_cfg)
    model = make_regressor(cfg, n_jobs=args.jobs, progress=not args.quiet)
    try:
        model.fit(ts.images, ts.boxes, ts.shapes, box_offset_x=ts.convention.offset[0])
    except ValueError as exc:
        raise InputError(args.config or "config", str(exc)) from None
    total = time.perf_counter() - t0
    meta = {**ts.box_metadata(),
            "training_set": {"path": str(Path(args.data_dir).resolve()), "faces": len(ts.images),
                             "detected": int(ts.detected.sum()), "name": args.name or Path(args.data_dir).name},
            "train_seconds_total": total}
    model.save(args.out, **meta)
    log.info("saved %s (%d faces, %.0f s total, %.0f s fitting)", args.out, len(ts.images), total, model.fit_seconds_)
    if args.onnx:
        model.metadata_ = meta
        export_onnx(model, args.onnx)
        log.info("exported %s", args.onnx)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hcap-train", description="Train hcap models from annotated data.")
    parser.add_argument("-v", "--verbose", action="count", default=0)
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bars, only warnings")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    p = sub.add_parser("landmarks", help="train the landmark regressor (ERT or LBF cascade)")
    p.add_argument("data_dir", metavar="DATA_DIR", help="folder of images + .pts, or an imglab XML / JSON / CSV list")
    p.add_argument("--config", default=None, help="TOML as configs/landmarks.toml (default: built-in defaults)")
    p.add_argument("--regressor", choices=["ert", "lbf"], default=None, help="override the config's regressor")
    p.add_argument("--out", required=True, help="output model (.npz)")
    p.add_argument("--onnx", default=None, help="also export the ONNX graph the runtime loads")
    p.add_argument("--jobs", type=positive_int, default=2, help="parallel landmarks / detection threads")
    p.add_argument("--limit", type=positive_int, default=None, help="use only the first N faces (quick experiments)")
    p.add_argument("--seed", type=int, default=None, help="override the config's seed")
    p.add_argument("--detector", choices=["dlib-hog", "opencv-haar"], default=None,
                   help="face detector of the training boxes (default: the config's [boxes] detector, dlib-hog)")
    p.add_argument("--name", default=None, help="training-set name stored in the model (default: folder name)")
    p.set_defaults(func=train_landmarks)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING if args.quiet else (logging.DEBUG if args.verbose > 1 else logging.INFO)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print(f"hcap-train {args.command}: interrupted", file=sys.stderr)
        return 130
    except BaseException as exc:   # noqa: BLE001 - bugs re-raised
        line = user_error_line(exc)
        if line is None:
            raise
        print(f"hcap-train {args.command}: error: {line}", file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
