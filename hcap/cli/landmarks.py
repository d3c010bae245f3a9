"""``hcap landmarks``: detect 2D facial landmarks, track them through a video, evaluate a model on annotated faces.

    hcap landmarks detect IMAGES... --out points.json [--overlay DIR] [--model default|PATH]
    hcap landmarks track VIDEO --out track.json [--frames N] [--no-smoothing] [--overlay OUT.avi]
    hcap landmarks eval DATA_DIR --model default|PATH --out eval.json [--plot ced.png]

``detect`` and ``track`` write the same JSON (:data:`hcap.face.landmarks.LANDMARKS_FORMAT`), which
``hcap face fit --landmarks`` reads.
"""

from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path

import cv2
import numpy as np
from tqdm.auto import tqdm

from hcap.cli._outputs import writes
from hcap.errors import InputError
from hcap.face.face_detect import match_detection
from hcap.face.landmarks import LANDMARKS_FORMAT, LandmarkDetector, auc, ced, nme, to_gray_u8
from hcap.face.tracking import LandmarkTracker
from hcap.io import atomic_path, write_text_atomic
from training.data import read_dataset

log = logging.getLogger("hcap.landmarks")

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp", ".pgm", ".ppm"}


def _collect_images(items) -> list[Path]:
    out = []
    for it in items:
        p = Path(it)
        if p.is_dir():
            out += sorted(q for q in p.iterdir() if q.suffix.lower() in IMAGE_SUFFIXES)
        elif p.is_file():
            out.append(p)
        else:
            raise InputError(p, "no such image or folder")
    if not out:
        raise InputError(" ".join(map(str, items)), "no images found")
    return out


@writes(files=("out",), dirs=("overlay",))
def _detect(args) -> int:
    det = LandmarkDetector(args.model, threads=args.threads, flip_average=args.flip_average)
    paths = _collect_images(args.images)
    results = []
    for path in tqdm(paths, desc="landmarks", disable=args.quiet or len(paths) < 5, leave=False):
        try:
            gray = to_gray_u8(read_photo(path))
        except InputError as exc:
            if not args.skip_bad:
                raise
            log.warning("skipped %s", exc)
            results.append({"image": str(path), "error": exc.problem, "faces": []})
            continue
        faces = det.detect(gray)
        results.append({"image": str(path), "width": gray.shape[1], "height": gray.shape[0],
                        "faces": [face_entry(b, p, s) for b, p, s in zip(faces.boxes, faces.points, faces.scores)]})
        if args.overlay:
            img = cv2.imread(os.fspath(path), cv2.IMREAD_COLOR)
            for b, p in zip(faces.boxes, faces.points):
                x, y, w, h = (int(round(v)) for v in b)
                cv2.rectangle(img, (x, y), (x + w, y + h), (0, 200, 255), 1)
                for px, py in p:
                    cv2.circle(img, (int(round(px)), int(round(py))), 2, (0, 255, 0), -1)
            target = Path(args.overlay) / (path.stem + ".png")
            with atomic_path(target) as tmp:
                if not cv2.imwrite(os.fspath(tmp), img):
                    raise InputError(target, "cannot write the overlay image")
    doc = {"format": LANDMARKS_FORMAT, "version": 1, "model": str(det.path), "n_points": det.n_points,
           "box_convention": det.convention.to_dict(), "coordinates": "0-based pixels", "images": results}
    write_text_atomic(args.out, json.dumps(doc, indent=1))
    n_faces = sum(len(r["faces"]) for r in results)
    print(f"{n_faces} faces in {len(results)} images -> {args.out}")
    return 0


def read_photo(path):
    """The image at ``path`` as decoded for the cascade, refusing what is not a photograph: a
    16-bit single-channel file is a depth map (millimetres), where a face detector only finds
    false faces."""
    arr = cv2.imread(os.fspath(path), cv2.IMREAD_GRAYSCALE | cv2.IMREAD_ANYDEPTH)
    if arr is None:
        raise InputError(path, "cannot decode the image (not an image file, or corrupt)")
    if arr.dtype != "uint8":
        raise InputError(path, f"a {arr.dtype} single-channel image (a depth map?): landmarks need a photograph "
                               "(8-bit grey or colour)")
    return arr


def face_entry(box, points, score) -> dict:
    """One face of the landmarks JSON."""
    return {"box": [round(float(v), 2) for v in box], "score": round(float(score), 4),
            "points": np.round(np.asarray(points, float), 3).tolist()}


def _track(args) -> int:
    det = LandmarkDetector(args.model, threads=args.threads)
    tracker = LandmarkTracker(det, smoothing=not args.no_smoothing, redetect_every=args.redetect_every)
    cap = cv2.VideoCapture(os.fspath(args.video))
    if not Path(args.video).is_file() or not cap.isOpened():
        raise InputError(args.video, "cannot open the video")
    n_total = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) or None
    n = min(args.frames, n_total or args.frames) if args.frames else n_total
    fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
    frames, t_track = [], 0.0
    with tqdm(total=n, desc="track", unit="frame", disable=args.quiet) as bar:
        while not args.frames or len(frames) < args.frames:
            ok, img = cap.read()
            if not ok:
                break
            t = time.perf_counter()
            r = tracker.update(img)
            t_track += time.perf_counter() - t
            k = len(frames)
            frames.append({"image": f"{args.video}#{k}", "frame": k, "width": img.shape[1], "height": img.shape[0],
                           "lost": r.lost, "reason": r.reason, "redetected": r.redetected,
                           "faces": [] if r.lost else [face_entry(r.box, r.points, r.score)]})
            bar.update()
    cap.release()
    if not frames:
        raise InputError(args.video, "no frame could be decoded")
    tracked = sum(not f["lost"] for f in frames)
    doc = {"format": LANDMARKS_FORMAT, "version": 1, "model": str(det.path), "n_points": det.n_points,
           "box_convention": det.convention.to_dict(), "coordinates": "0-based pixels", "video": str(args.video),
           "fps": fps, "smoothing": not args.no_smoothing, "frames_tracked": tracked,
           "ms_per_frame": 1000 * t_track / len(frames), "images": frames}
    write_text_atomic(args.out, json.dumps(doc))
    print(f"face tracked on {tracked} of {len(frames)} frames ({100 * tracked / len(frames):.1f} %), "
          f"{1000 * t_track / len(frames):.2f} ms a frame -> {args.out}")
    return 0


def evaluate(data_dir, model="default", threads: int = 1, progress: bool = True, flip_average: bool = False) -> dict:
    """Evaluate ``model`` on the annotated faces of ``data_dir`` with the runtime's own face boxes.

    Each annotated face is matched to a detection (:func:`hcap.face.face_detect.match_detection`);
    NME, AUC and failure rates are over the faces the detector found (as 300-W results are
    reported), and the ``*_all`` fields count missed faces as failures.  NME in percent; AUC@0.08
    of the inter-pupil CED.  ``ms_per_face`` is the landmark cascade alone (after detection), one
    onnxruntime call per image.
    """
    det = LandmarkDetector(model, threads=threads, flip_average=flip_average)
    anns = read_dataset(data_dir)
    if det.n_points != 68 or len(anns[0].points) != 68:
        raise InputError(data_dir, "eval needs 68-point annotations and a 68-point model (iBUG eye points)")
    preds, gts, found, cascade_s, detect_s = [], [], [], 0.0, 0.0
    for a in tqdm(anns, desc="eval", disable=not progress, leave=False):
        gray = to_gray_u8(a.image)
        t = time.perf_counter()
        boxes = det.detector.detect(gray)
        detect_s += time.perf_counter() - t
        k = match_detection(boxes, a.points, det.convention)
        gts.append(a.points)
        if k is None:
            found.append(False)
            preds.append(np.full_like(a.points, np.nan))
            continue
        t = time.perf_counter()
        pts = det.fit(gray, boxes[k:k + 1])[0]
        cascade_s += time.perf_counter() - t
        found.append(True)
        preds.append(pts)
    gt, pred, found = np.stack(gts), np.stack(preds), np.array(found)
    e_ip = np.full(len(gt), np.inf)
    e_io = np.full(len(gt), np.inf)
    if found.any():
        e_ip[found] = nme(pred[found], gt[found], "interpupil")
        e_io[found] = nme(pred[found], gt[found], "interocular")
    d = found
    res = {
        "model": str(det.path), "data": str(data_dir), "flip_average": flip_average, "faces": int(len(gt)),
        "detected": int(d.sum()),
        "detection_rate": float(d.mean()),
        "nme_interpupil": float(100 * e_ip[d].mean()) if d.any() else None,
        "nme_interocular": float(100 * e_io[d].mean()) if d.any() else None,
        "median_nme_interpupil": float(100 * np.median(e_ip[d])) if d.any() else None,
        "auc_08": auc(e_ip[d], 0.08) if d.any() else 0.0,
        "failure_08": float((e_ip[d] > 0.08).mean()) if d.any() else 1.0,
        "failure_10": float((e_ip[d] > 0.10).mean()) if d.any() else 1.0,
        "auc_08_interocular": auc(e_io[d], 0.08) if d.any() else 0.0,
        "auc_08_all": auc(e_ip, 0.08),
        "failure_08_all": float((e_ip > 0.08).mean()),
        "failure_10_all": float((e_ip > 0.10).mean()),
        "ms_per_face": float(1000 * cascade_s / max(d.sum(), 1)),
        "ms_detect_per_image": float(1000 * detect_s / len(gt)),
        "units": "NME in percent of the normalising distance; failure rates and AUC as fractions",
    }
    t, c = ced(e_ip[d], 0.10, 101)
    res["ced_interpupil"] = {"threshold": t.round(4).tolist(), "fraction": c.round(5).tolist()}
    res["per_face_nme_interpupil"] = [None if not np.isfinite(v) else round(float(100 * v), 4) for v in e_ip]
    return res


@writes(files=("out", "plot"))
def _eval(args) -> int:
    res = evaluate(args.data_dir, args.model, threads=args.threads, progress=not args.quiet, flip_average=args.flip_average)
    write_text_atomic(args.out, json.dumps(res, indent=1))
    if args.plot:
        plot_ced(res, args.plot)
    if not res["detected"]:   # (no face found: no NME to give, the failure rates say so)
        print(f"no face detected in {res['faces']} annotated faces -> {args.out}")
        return 0
    print(f"NME inter-pupil {res['nme_interpupil']:.2f} %, inter-ocular {res['nme_interocular']:.2f} %, "
          f"AUC@0.08 {res['auc_08']:.3f}, failure@8% {100 * res['failure_08']:.1f} %, "
          f"detected {res['detected']}/{res['faces']}, {res['ms_per_face']:.2f} ms/face -> {args.out}")
    return 0


def plot_ced(res: dict, path) -> None:
    """Plot the inter-pupil CED curve of an :func:`evaluate` result to ``path`` (atomic)."""
    import matplotlib  # pyplot after choosing Agg, here: importing hcap never sets the backend

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    c = res["ced_interpupil"]
    fig, ax = plt.subplots(figsize=(5, 4))
    ax.plot(100 * __import__("numpy").asarray(c["threshold"]), c["fraction"],
            label=f"{Path(res['model']).name}: " + (f"NME {res['nme_interpupil']:.2f} %, AUC@8 {res['auc_08']:.3f}"
                                                     if res["detected"] else "no face detected"))
    ax.set_xlabel("NME, inter-pupil (%)")
    ax.set_ylabel("fraction of faces")
    ax.set_xlim(0, 10)
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title(f"CED on {Path(res['data']).name} ({res['detected']}/{res['faces']} faces detected)")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120)
    plt.close(fig)
