"""``hcap face fit``: fit the bilinear face model to 68 2D landmarks per image or frame.

Example:
    hcap face fit --landmarks faces/ --model default --focal 1300 --out fit.json
    hcap face fit --landmarks frames/ --sequence --camera rig.json --translation-prior T.json --out fit.json
"""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from hcap.camera import RIG_FORMAT, Camera, Rig, read_json, write_json
from hcap.cli._outputs import writes
from hcap.config import load_config, to_dict
from hcap.errors import InputError
from hcap.face.fitting import FitConfig, fit, read_landmarks
from hcap.face.landmarks import read_landmarks_output
from hcap.face.sources import load_face_model
from hcap.face.tracker import FaceTracker

log = logging.getLogger(__name__)

LANDMARK_SUFFIXES = (".pts", ".npy", ".json")
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp")
FIT_FORMAT = "hcap.face.fit"


def _landmark_files(path: Path) -> list[Path]:
    if path.is_file():
        return [path]
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in LANDMARK_SUFFIXES)
        if not files:
            raise InputError(path, f"no landmark files ({', '.join(LANDMARK_SUFFIXES)}) in the folder")
        return files
    raise InputError(path, "landmark file or folder not found")


def _read_camera(path: str):
    d = read_json(path)
    if d.get("format") == RIG_FORMAT or "color" in d:
        return Rig.from_dict(d, path).color
    return Camera.from_dict(d, path)


def _focal_camera(focal: float, lm_file: Path, size):
    if focal <= 0:
        raise InputError("--focal", f"must be positive, got {focal}")
    if size:
        return Camera.from_focal(focal, tuple(size))
    for suf in IMAGE_SUFFIXES:
        img = lm_file.with_suffix(suf)
        if img.is_file():
            im = cv2.imread(str(img), cv2.IMREAD_UNCHANGED)
            if im is None:
                raise InputError(img, "cannot read the image (needed for its size)")
            return Camera.from_focal(focal, (im.shape[1], im.shape[0]))
    raise InputError(lm_file, "no image beside it to give the image size: pass --size W H")


def _translation_priors(path: str | None, files: list[Path]):
    if path is None:
        return [None] * len(files)
    d = read_json(path)
    if "T" in d:
        t = np.asarray(d["T"], dtype=np.float64)
        if t.shape == (3,):
            return [t] * len(files)
        if t.shape == (len(files), 3):
            return list(t)
        raise InputError(path, f"'T' must be [x, y, z] or {len(files)} of them, got shape {list(t.shape)}")
    missing = [f.stem for f in files if f.stem not in d]
    if missing:
        raise InputError(path, f"no translation for {missing[0]} (and {len(missing) - 1} more)" if len(missing) > 1
                         else f"no translation for {missing[0]}")
    return [np.asarray(d[f.stem], dtype=np.float64) for f in files]


@writes(files=("out",))
def run_fit(args) -> int:
    cfg = load_config(FitConfig, args.config)

    files = _landmark_files(Path(args.landmarks))
    # the JSON `hcap landmarks detect` / `track` writes: one face per image or frame, with its size
    found = read_landmarks_output(files[0]) if len(files) == 1 and files[0].suffix.lower() == ".json" else None
    files = [Path(e.name) for e in found] if found else files
    landmarks = [e.points for e in found] if found else [read_landmarks(f) for f in files]
    priors = _translation_priors(args.translation_prior, files)
    model = load_face_model(args.model)
    if args.camera:
        cameras = [_read_camera(args.camera)] * len(files)
    else:
        sizes = [args.size or (e.width, e.height) for e in found] if found else [args.size] * len(files)
        cameras = [_focal_camera(args.focal, f, size) for f, size in zip(files, sizes)]
    results = []
    if args.sequence:
        tracker = FaceTracker(model, cameras[0], cfg).fit(landmarks, priors)
        for f, lm, tg in tqdm(list(zip(files, landmarks, priors)), desc="face fit", unit="frame", disable=None):
            results.append(tracker.track_frame(lm, tg, str(f)))
    else:
        for f, lm, tg, cam in tqdm(list(zip(files, landmarks, priors, cameras)), desc="face fit", unit="image", disable=None):
            results.append(fit(lm, model, cam, tg, cfg, source=str(f)))
    out = {
        "format": FIT_FORMAT, "version": 1, "model": args.model, "model_name": model.name,
        "blendshape_names": model.expression_names, "config": to_dict(cfg), "sequence": bool(args.sequence),
        "frames": [dict(r.to_dict(), camera_K=c.K.tolist()) for r, c in zip(results, cameras)],
    }
    write_json(args.out, out)
    rmse = [r.rmse_px for r in results]
    log.info("fitted %d %s, reprojection RMSE median %.2f px (max %.2f) -> %s", len(results),
             "frames" if args.sequence else "images", sorted(rmse)[len(rmse) // 2], max(rmse), args.out)
    return 0
