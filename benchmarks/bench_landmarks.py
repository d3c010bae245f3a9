"""Benchmark of the 68-point landmark cascades against dlib, all on the same faces, boxes and run.

    python benchmarks/bench_landmarks.py [--parts static small video] [--repeats 5]
        [--ert build/landmarks68/landmarks68_ert.onnx] [--lbf build/landmarks68/landmarks68_lbf.onnx]
        [--dlib-trained build/landmarks68/dlib_peer/dlib_trained_68.dat] [--train-dlib]
        [--also NAME=OTHER.onnx ...] [--model default]

``static`` (faces68/test, 224 LFPW test faces): every face gets ONE box, the runtime's detector
chain (dlib HOG, no upsampling; the Haar cascade converted where HOG finds nothing) matched to the
annotation, and every model runs in that box: hcap ERT and LBF (onnxruntime, one thread), dlib's
shipped ``shape_predictor_68_face_landmarks.dat`` (Debian ``libdlib-data``) and dlib's own trainer
(``dlib.train_shape_predictor``) trained on exactly hcap's training faces and boxes (with the
mirrors hcap trains on), options in the JSON.  NME inter-pupil / inter-ocular (%), failure rate at
8 % and 10 %, AUC@0.08, CED curves (PNG); ms a face single (median of ``--repeats`` passes over
all faces, wall and CPU), faces/s batched (hcap: all faces in one call, onnxruntime 1 thread;
dlib has no batch call: its single loop); training minutes and model MB.  ``--also`` adds other
cascade files (e.g. the previously shipped one, a candidate) to this part, so a new model is
compared with the old one in the same run.
``small``: the test images shrunk so the annotated outer eye corners are 32 and 20 px apart, the
runtime's detector (upsampling pass included) and the default cascade: share found, NME on found.
``video`` (real/talking_face_video/franck.mp4): hcap's tracker (default, raw, flip-averaged, and
started from the previous shape), dlib (HOG search + shipped model every frame) and MediaPipe Face
Mesh video mode (mediapipe 0.10.14, its 68-point subset) on the first 1200 frames: jitter (median
over consecutive frame pairs of the mean point motion after removing the least-squares similarity
between the frames, / inter-ocular distance), frames tracked, ms a frame, and how each track
follows MediaPipe's frame by frame (:func:`agreement`: the video has no annotations; this shows lag
and drift that smoothing would hide); hcap's tracker also over all 4800 frames.
Writes ``benchmarks/results/bench_landmarks.json`` and ``bench_landmarks_ced.png``.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np

from hcap._shared import REPO_ROOT, shared_data_dir

BUILD = REPO_ROOT / "build" / "landmarks68"
DLIB_SHIPPED = Path("/usr/share/dlib/shape_predictor_68_face_landmarks.dat")


def _timed(fn, repeats):
    """(median wall s, median CPU s) of ``fn()`` over repeats."""
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return statistics.median(wall), statistics.median(cpu)


def accuracy(pred: np.ndarray, gt: np.ndarray) -> dict:
    from hcap.face.landmarks import auc, ced, nme

    e_ip, e_io = nme(pred, gt, "interpupil"), nme(gt=gt, pred=pred, kind="interocular")
    t, c = ced(e_ip, 0.10, 101)
    return {"nme_interpupil": float(100 * e_ip.mean()), "nme_interocular": float(100 * e_io.mean()),
            "median_nme_interpupil": float(100 * np.median(e_ip)), "failure_08": float((e_ip > 0.08).mean()),
            "failure_10": float((e_ip > 0.10).mean()), "auc_08": auc(e_ip, 0.08),
            "ced_interpupil": {"threshold": t.round(4).tolist(), "fraction": c.round(5).tolist()}}


def test_faces(test_dir: Path, model: str):
    """(greys, boxes (K, 4) float32, gts) of the test faces the runtime's detector chain boxes."""
    from hcap.face.face_detect import match_detection
    from hcap.face.landmarks import LandmarkDetector, to_gray_u8
    from training.data import read_dataset

    det = LandmarkDetector(model)
    anns = read_dataset(test_dir)
    grays, boxes, gts = [], [], []
    for a in anns:
        g = to_gray_u8(a.image)
        b = det.detector.detect(g)
        k = match_detection(b, a.points, det.convention)
        if k is not None:
            grays.append(g)
            boxes.append(b[k].astype(np.float32))
            gts.append(a.points)
    return grays, np.stack(boxes), np.stack(gts), len(anns)


def bench_hcap_model(path: Path, grays, boxes, gts, repeats: int) -> dict:
    from hcap.face.landmarks import LandmarkDetector, pad_stack

    det = LandmarkDetector(path, threads=1)
    feeds = [(g[None], b[None], np.zeros(1, np.int64)) for g, b in zip(grays, boxes)]
    pred = np.concatenate([det.run(*f) for f in feeds])
    stack, idx = pad_stack(grays), np.arange(len(grays), dtype=np.int64)
    batch = det.run(stack, boxes, idx)
    assert np.abs(batch - pred).max() < 1e-3

    def single():
        for f in feeds:
            det.run(*f)

    single()
    w1, c1 = _timed(single, repeats)
    wb, cb = _timed(lambda: det.run(stack, boxes, idx), repeats)
    n = len(grays)
    meta = det.metadata
    return {"model": str(path), "regressor": meta.get("regressor", "lbf"), "model_mb": round(path.stat().st_size / 1e6, 2),
            "train_minutes": round((meta.get("train_seconds_fit") or meta.get("train_seconds_total") or np.nan) / 60, 1),
            "accuracy": accuracy(pred, gts),
            "speed": {"single_ms_per_face_wall": 1000 * w1 / n, "single_ms_per_face_cpu": 1000 * c1 / n,
                      "batched_faces_per_s_wall": n / wb, "batched_faces_per_s_cpu": n / max(cb, 1e-9)}}


# Test-time modes of the shipped cascade (LandmarkDetector options; no training), all through
# LandmarkDetector.fit a face a call: its defaults (the same path's reference), flip-averaged, 5 start
# shapes averaged (no mirror), and flip-averaged from 5 start shapes with one re-start.
TEST_TIME_MODES = {
    "LandmarkDetector.fit defaults": {},
    "flip-averaged": {"flip_average": True},
    "5 starts": {"n_starts": 5},
    "flip-averaged, 5 starts, 1 re-start": {"flip_average": True, "n_starts": 5, "restarts": 1},
}


def bench_hcap_mode(path: Path, grays, boxes, gts, repeats: int, options: dict) -> dict:
    """One test-time mode of a cascade through ``LandmarkDetector.fit``, a face a call."""
    from hcap.face.landmarks import LandmarkDetector

    det = LandmarkDetector(path, threads=1, **options)

    def single():
        return np.stack([det.fit(g, b[None])[0] for g, b in zip(grays, boxes)])

    pred = single()
    w1, c1 = _timed(single, max(1, repeats // 2))
    n = len(grays)
    return {"model": str(path), "options": options, "accuracy": accuracy(pred, gts),
            "speed": {"single_ms_per_face_wall": 1000 * w1 / n, "single_ms_per_face_cpu": 1000 * c1 / n}}


def bench_dlib_model(path: Path, grays, boxes, gts, repeats: int, info: dict | None = None) -> dict:
    import dlib

    predictor = dlib.shape_predictor(os.fspath(path))
    # dlib rectangles are inclusive: (x, y, w, h) -> left x, right x + w - 1 (the HOG convention)
    rects = [dlib.rectangle(int(round(x)), int(round(y)), int(round(x + w - 1)), int(round(y + h - 1))) for x, y, w, h in boxes]

    def run():
        return [predictor(g, r) for g, r in zip(grays, rects)]

    pred = np.array([[[sp.part(k).x, sp.part(k).y] for k in range(68)] for sp in run()], float)
    w, c = _timed(run, repeats)
    n = len(grays)
    out = {"model": str(path), "model_mb": round(path.stat().st_size / 1e6, 2), "dlib": dlib.__version__,
           "accuracy": accuracy(pred, gts),
           "speed": {"single_ms_per_face_wall": 1000 * w / n, "single_ms_per_face_cpu": 1000 * c / n,
                     "batched_faces_per_s_wall": n / w, "batched_faces_per_s_cpu": n / max(c, 1e-9)}}
    if info:
        out.update({"train_minutes": round(info["train_minutes"], 1), "train_options": info["options"],
                    "train_threads": info["threads"]})
    return out


def plot_ced(static: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4.5))
    for name, r in static["models"].items():
        c, a = r["accuracy"]["ced_interpupil"], r["accuracy"]
        ax.plot(100 * np.asarray(c["threshold"]), c["fraction"],
                label=f"{name}: NME {a['nme_interpupil']:.2f} %, fail@8 {100 * a['failure_08']:.1f} %")
    ax.set_xlabel("NME, inter-pupil (%)")
    ax.set_ylabel("fraction of faces")
    ax.set_xlim(0, 10)
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title(f"LFPW test, {static['faces_boxed']} of {static['faces']} faces, the same boxes for all")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def bench_static(args, test_dir: Path) -> dict:
    models = {"hcap ERT": Path(args.ert), "hcap LBF": Path(args.lbf)}
    for spec in args.also or ():   # other cascade files (the previous shipped one, a candidate), same run
        name, _, path = spec.rpartition("=")
        models[f"hcap {name or Path(path).stem}"] = Path(path)
    models = {k: v for k, v in models.items() if v.is_file()}
    grays, boxes, gts, n_all = test_faces(test_dir, str(next(iter(models.values()))))
    out = {"faces": n_all, "faces_boxed": len(grays), "boxes": "dlib HOG (no upsampling), Haar converted where HOG "
           "finds nothing, matched to each annotation; the same box for every model", "models": {}}
    for name, path in models.items():
        out["models"][name] = bench_hcap_model(path, grays, boxes, gts, args.repeats)
    if "hcap LBF" in models:
        for mode, options in TEST_TIME_MODES.items():
            out["models"][f"hcap LBF, {mode}"] = bench_hcap_mode(models["hcap LBF"], grays, boxes, gts, args.repeats, options)
    if importlib.util.find_spec("dlib") is not None:
        if DLIB_SHIPPED.is_file():
            out["models"]["dlib shipped"] = bench_dlib_model(DLIB_SHIPPED, grays, boxes, gts, args.repeats)
        trained = Path(args.dlib_trained)
        if trained.is_file():
            info_path = Path(str(trained) + ".json")
            info = json.loads(info_path.read_text()) if info_path.is_file() else None
            out["models"]["dlib trainer, hcap's faces"] = bench_dlib_model(trained, grays, boxes, gts, args.repeats, info)
    return out


def bench_small(model: str, test_dir: Path, iods=(32, 20)) -> dict:
    """The test images shrunk so the outer eye corners are ``iod`` px apart: detection share and NME."""
    import cv2

    from hcap.face.face_detect import match_detection
    from hcap.face.landmarks import LandmarkDetector, nme, to_gray_u8
    from training.data import read_dataset

    det = LandmarkDetector(model)
    anns = read_dataset(test_dir)
    out = {}
    for iod in iods:
        found, errs, t_det = 0, [], 0.0
        for a in anns:
            g = to_gray_u8(a.image)
            s = iod / float(np.linalg.norm(a.points[36] - a.points[45]))
            small = cv2.resize(g, (max(8, round(g.shape[1] * s)), max(8, round(g.shape[0] * s))), interpolation=cv2.INTER_AREA)
            sx, sy = small.shape[1] / g.shape[1], small.shape[0] / g.shape[0]
            pts = (a.points + 0.5) * [sx, sy] - 0.5
            t = time.perf_counter()
            faces = det.detect(small)
            t_det += time.perf_counter() - t
            k = match_detection(faces.boxes, pts, det.convention)
            if k is not None:
                found += 1
                errs.append(float(nme(faces.points[k][None], pts[None], "interpupil")[0]))
        out[f"iod_{iod}px"] = {"faces": len(anns), "found": found, "found_share": found / len(anns),
                               "nme_interpupil_found": float(100 * np.mean(errs)) if errs else None,
                               "failure_08_found": float(np.mean(np.array(errs) > 0.08)) if errs else None,
                               "ms_per_image_detect_and_fit": 1000 * t_det / len(anns)}
    return out


# --------------------------------------------------------------------------- dlib's trainer, the fair peer

# dlib's 68-point training example (python_examples/train_shape_predictor.py) sets oversampling 300,
# nu 0.05, tree depth 2 over the library defaults (cascade 10, 500 trees a level, pool 400, 20 test
# splits, lambda 0.1).  On 2 x 2012 faces (with mirrors, as hcap trains) oversampling 300 would be
# 1.2 M samples; DLIB_PEER_OPTIONS are the largest that train within 60 min here (measured, stated in
# the results JSON).
DLIB_EXAMPLE_OPTIONS = {"oversampling_amount": 300, "nu": 0.05, "tree_depth": 2}


def write_dlib_training_xml(ts, work: Path, perm, annotation_offset_x: float, box_offset_x: float) -> Path:
    """hcap's training faces (and their mirrors, as hcap trains) as a dlib imglab XML with hcap's boxes."""
    import cv2

    from training.augment import mirror_faces

    work.mkdir(parents=True, exist_ok=True)
    widths = np.array([im.shape[1] for im in ts.images])
    mshapes, mboxes = mirror_faces(ts.shapes, ts.boxes, widths, perm, annotation_offset_x, box_offset_x)
    lines = ["<?xml version='1.0' encoding='ISO-8859-1'?>", "<dataset><images>"]

    def entry(path, box, pts):
        x, y, w, h = (int(round(v)) for v in box)
        parts = "".join(f"<part name='{k:02d}' x='{int(round(px))}' y='{int(round(py))}'/>" for k, (px, py) in enumerate(pts))
        lines.append(f"<image file='{path}'><box top='{y}' left='{x}' width='{w}' height='{h}'>{parts}</box></image>")

    mdir = work / "mirrored"
    mdir.mkdir(exist_ok=True)
    for k, (img, path) in enumerate(zip(ts.images, ts.paths)):
        entry(path, ts.boxes[k], ts.shapes[k])
        mp = mdir / f"{k:05d}.png"
        if not mp.is_file():
            cv2.imwrite(str(mp), img[:, ::-1])
        entry(mp, mboxes[k], mshapes[k])
    lines.append("</images></dataset>")
    xml = work / "train_dlib.xml"
    xml.write_text("\n".join(lines))
    return xml


def train_dlib_peer(xml: Path, out: Path, options: dict, threads: int = 2) -> dict:
    """Run ``dlib.train_shape_predictor`` on ``xml``; returns the options and the training minutes."""
    import dlib

    opts = dlib.shape_predictor_training_options()
    for k, v in options.items():
        setattr(opts, k, v)
    opts.num_threads = threads
    opts.be_verbose = True
    t0 = time.perf_counter()
    dlib.train_shape_predictor(str(xml), str(out), opts)
    info = {"options": options, "threads": threads, "train_minutes": (time.perf_counter() - t0) / 60,
            "model_mb": out.stat().st_size / 1e6}
    Path(str(out) + ".json").write_text(json.dumps(info, indent=1))
    return info




# iBUG 68 points on MediaPipe's Face Mesh (468 vertices): jaw from the subject's right, brows, nose
# bridge and base, eyes (outer corner first, clockwise), outer and inner lips.
MEDIAPIPE_68 = [127, 234, 93, 132, 58, 172, 136, 150, 152, 377, 365, 397, 288, 361, 323, 454, 356,
                70, 63, 105, 66, 107, 336, 296, 334, 293, 300,
                168, 197, 5, 4, 75, 97, 2, 326, 305,
                33, 160, 158, 133, 153, 144, 362, 385, 387, 263, 373, 380,
                61, 39, 37, 0, 267, 269, 291, 405, 314, 17, 84, 181,
                78, 82, 13, 312, 308, 317, 14, 87]


# MediaPipe 0.10.14 needs protobuf < 5 and onnx >= 6.31: it runs in its own interpreter
# (HCAP_MEDIAPIPE_PYTHON, default build/mp_venv/bin/python: `python3.11 -m venv build/mp_venv &&
# build/mp_venv/bin/pip install mediapipe==0.10.14`), which writes its points to an npz.
MEDIAPIPE_SCRIPT = """
import sys, time, cv2, numpy as np, mediapipe as mp
video, n, out, idx = sys.argv[1], int(sys.argv[2]), sys.argv[3], [int(v) for v in sys.argv[4].split(",")]
cap = cv2.VideoCapture(video)
mesh = mp.solutions.face_mesh.FaceMesh(static_image_mode=False, max_num_faces=1, refine_landmarks=False)
pts = np.full((n, len(idx), 2), np.nan); spent = 0.0
for k in range(n):
    ok, img = cap.read()
    if not ok:
        break
    t = time.perf_counter()
    res = mesh.process(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
    spent += time.perf_counter() - t
    if res.multi_face_landmarks:
        lm = res.multi_face_landmarks[0].landmark
        h, w = img.shape[:2]
        pts[k] = [[lm[i].x * w, lm[i].y * h] for i in idx]
np.savez(out, points=pts, seconds=spent, version=mp.__version__)
"""


def mediapipe_python() -> str | None:
    p = os.environ.get("HCAP_MEDIAPIPE_PYTHON", str(BUILD.parent / "mp_venv" / "bin" / "python"))
    return p if Path(p).is_file() else None


def run_mediapipe(python: str, video: Path, n: int) -> tuple[dict, np.ndarray]:
    """(summary, points (n, 68, 2)) of MediaPipe Face Mesh in video mode, in its own interpreter."""
    import subprocess
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "mp.npz"
        subprocess.run([python, "-c", MEDIAPIPE_SCRIPT, os.fspath(video), str(n), os.fspath(out),
                        ",".join(map(str, MEDIAPIPE_68))], check=True, capture_output=True)
        with np.load(out, allow_pickle=False) as z:
            pts = z["points"]
            return _track_summary(pts, float(z["seconds"]), {"mediapipe": str(z["version"])}), pts


def read_video(path: Path, n: int) -> list[np.ndarray]:
    import cv2

    cap = cv2.VideoCapture(os.fspath(path))
    frames = []
    while len(frames) < n:
        ok, img = cap.read()
        if not ok:
            break
        frames.append(img)
    cap.release()
    return frames


def _track_summary(points: np.ndarray, seconds: float, extra: dict | None = None) -> dict:
    from hcap.face.tracking import landmark_jitter

    ok = np.all(np.isfinite(points), axis=(1, 2))
    j = landmark_jitter(points, ok)
    return {"frames": len(points), "frames_tracked": int(ok.sum()), "tracked_share": float(ok.mean()),
            "jitter_median_interocular_pct": float(100 * np.median(j)) if len(j) else None,
            "jitter_mean_interocular_pct": float(100 * np.mean(j)) if len(j) else None,
            "ms_per_frame": 1000 * seconds / len(points), **(extra or {})}


def _to_face_frame(points: np.ndarray, ref: np.ndarray, mean_c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``points`` and ``ref`` (L, 2) mapped by the inverse of the similarity taking ``mean_c`` onto ``ref``."""
    from hcap.face.tracking import similarity_to

    a, b, tx, ty = similarity_to(mean_c, ref)
    n = a * a + b * b

    def inv(q):
        d = q - [tx, ty]
        return np.stack([(a * d[:, 0] + b * d[:, 1]) / n, (-b * d[:, 0] + a * d[:, 1]) / n], axis=1)

    return inv(points), inv(ref)


def agreement(points: np.ndarray, ref: np.ndarray, inner: slice = slice(17, 68)) -> dict:
    """How a track (T, 68, 2) follows a reference track (MediaPipe's 68 subset), frame by frame.

    Both are brought into the reference face's frame (the similarity from the reference's mean
    shape removed), each point's mean offset over the video is removed (the two markups differ:
    MediaPipe's vertices are not the iBUG points), and the mean remaining distance of the inner
    points (brows, nose, eyes, mouth: MediaPipe's jaw vertices are not the 2D contour) is divided
    by the eye distance: % per frame, mean and median.  Smoothing that lags or a track that drifts
    shows here; noise that smoothing removes does not.  Also the mouth opening (inner and outer
    lip gaps / eye distance): its correlation with the reference's and its lag behind it (frames;
    peak of the cross-correlation of the two signals' frame differences, parabola-refined).
    """
    ok = np.all(np.isfinite(points), axis=(1, 2)) & np.all(np.isfinite(ref), axis=(1, 2))
    mean = ref[ok].mean(axis=0)
    mean_c = mean - mean.mean(axis=0)
    pairs = [_to_face_frame(points[t], ref[t], mean_c) for t in np.flatnonzero(ok)]
    d = np.stack([p - r for p, r in pairs])[:, inner]
    d -= d.mean(axis=0)
    e = np.linalg.norm(d, axis=2).mean(axis=1) / float(np.linalg.norm(mean_c[36] - mean_c[45]))

    def mouth(p):
        return (np.linalg.norm(p[:, 62] - p[:, 66], axis=1) + np.linalg.norm(p[:, 51] - p[:, 57], axis=1)) \
            / np.linalg.norm(p[:, 36] - p[:, 45], axis=1)

    ma, mb = mouth(points[ok]), mouth(ref[ok])
    da, db = np.diff(ma), np.diff(mb)
    lags = np.arange(-6, 7)
    cc = np.array([np.dot(da[max(0, k):len(da) + min(0, k)], db[max(0, -k):len(db) - max(0, k)]) for k in lags])
    i = int(np.argmax(cc))
    lag = float(lags[i])
    if 0 < i < len(cc) - 1:
        lag += 0.5 * (cc[i - 1] - cc[i + 1]) / (cc[i - 1] - 2 * cc[i] + cc[i + 1])
    return {"agreement_mean_interocular_pct": float(100 * e.mean()), "agreement_median_interocular_pct": float(100 * np.median(e)),
            "mouth_opening_correlation": float(np.corrcoef(ma, mb)[0, 1]), "mouth_lag_frames": lag}


def _run_tracker(tracker, frames) -> tuple[np.ndarray, np.ndarray, dict]:
    """(points, raw points (T, 68, 2), NaN where lost; timing and re-detection counts) of one tracker over frames."""
    pts, raw = np.full((len(frames), 68, 2), np.nan), np.full((len(frames), 68, 2), np.nan)
    t0, c0, redetect = time.perf_counter(), time.process_time(), 0
    for k, img in enumerate(frames):
        r = tracker.update(img)
        redetect += r.redetected
        if not r.lost:
            pts[k], raw[k] = r.points, r.raw_points
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    return pts, raw, {"seconds": seconds, "redetections": int(redetect), "cpu_ms_per_frame": 1000 * cpu / len(frames)}


# The tracker's settings compared in the video part: its default, raw, flip-averaged, and the former
# start from the previous shape (track_start="previous").
TRACKER_VARIANTS = {
    "hcap tracker": {},
    "hcap tracker, raw": {"smoothing": False},
    "hcap tracker, flip-averaged": {"flip_average": True},
    "hcap tracker, from the previous shape": {"track_start": "previous"},
}


def bench_video(model: str, video: Path, n_jitter: int = 1200) -> dict:
    from hcap.face.landmarks import LandmarkDetector, to_gray_u8
    from hcap.face.tracking import LandmarkTracker

    import cv2

    frames = read_video(video, n_jitter)
    det = LandmarkDetector(model, threads=1)
    out = {"video": str(video), "jitter_frames": len(frames)}
    mp_points = None
    if args_mp_python := mediapipe_python():
        name = "MediaPipe Face Mesh (video mode, 68 of 468)"
        out[name], mp_points = run_mediapipe(args_mp_python, video, len(frames))
    for name, kw in TRACKER_VARIANTS.items():
        pts, raw, info = _run_tracker(LandmarkTracker(det, **kw), frames)
        seconds = info.pop("seconds")
        out[name] = _track_summary(pts, seconds, info)
        if name == "hcap tracker":   # how far the smoothing moves the points from the cascade's
            iod = np.linalg.norm(raw[:, 36] - raw[:, 45], axis=1)
            behind = np.linalg.norm(pts - raw, axis=2).mean(axis=1) / iod
            out[name]["behind_raw_median_interocular_pct"] = float(100 * np.nanmedian(behind))
        if mp_points is not None:
            out[name]["vs_mediapipe"] = agreement(pts, mp_points)
    # the whole video, streamed: the share of frames with a tracked face
    tracker, cap = LandmarkTracker(det), cv2.VideoCapture(os.fspath(video))
    n, tracked, t_track = 0, 0, 0.0
    while True:
        ok, img = cap.read()
        if not ok:
            break
        t = time.perf_counter()
        tracked += not tracker.update(img).lost
        t_track += time.perf_counter() - t
        n += 1
    cap.release()
    out["hcap tracker"]["all_frames"] = {"frames": n, "tracked": tracked, "tracked_share": tracked / max(n, 1),
                                         "ms_per_frame": 1000 * t_track / max(n, 1)}
    if importlib.util.find_spec("dlib") is not None and DLIB_SHIPPED.is_file():
        import dlib

        hog, pred = dlib.get_frontal_face_detector(), dlib.shape_predictor(os.fspath(DLIB_SHIPPED))
        pts = np.full((len(frames), 68, 2), np.nan)
        t0 = time.perf_counter()
        for k, img in enumerate(frames):
            g = to_gray_u8(img)
            rects = hog(g, 0) or hog(g, 1)
            if rects:
                r = max(rects, key=lambda q: q.area())
                sp = pred(g, r)
                pts[k] = [[sp.part(i).x, sp.part(i).y] for i in range(68)]
        name = "dlib (HOG + shipped model each frame)"
        out[name] = _track_summary(pts, time.perf_counter() - t0)
        if mp_points is not None:
            out[name]["vs_mediapipe"] = agreement(pts, mp_points)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--parts", nargs="+", default=["static", "small", "video"], choices=["static", "small", "video"])
    ap.add_argument("--ert", default=str(BUILD / "landmarks68_ert.onnx"))
    ap.add_argument("--lbf", default=str(BUILD / "landmarks68_lbf.onnx"))
    ap.add_argument("--also", nargs="+", default=None, metavar="NAME=ONNX",
                    help="also run these cascades (raw, one face a call and batched) in the static part, e.g. the "
                         "previously shipped model or a candidate, listed as 'hcap NAME'")
    ap.add_argument("--model", default="default", help="the model of the small-face and video parts")
    ap.add_argument("--dlib-trained", default=str(BUILD / "dlib_peer" / "dlib_trained_68.dat"))
    ap.add_argument("--train-dlib", default=None, metavar="JSON",
                    help="first train dlib's peer on hcap's training faces with these options (JSON)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default=str(REPO_ROOT / "benchmarks" / "results" / "bench_landmarks.json"))
    args = ap.parse_args()
    data = shared_data_dir()
    test_dir = data / "faces68" / "test"
    if not test_dir.is_dir():
        raise SystemExit(f"{test_dir} not found (shared data)")
    if args.train_dlib:
        from hcap.face.landmarks import FLIP_68
        from training.cli import LandmarksConfig, load_training_set

        cfg = LandmarksConfig()
        ts = load_training_set(data / "faces68" / "train", n_jobs=2, detection_cache=BUILD / "detections.json",
                               boxes=cfg.boxes)
        xml = write_dlib_training_xml(ts, Path(args.dlib_trained).parent, FLIP_68, cfg.ert.annotation_offset_x,
                                      ts.convention.offset[0])
        train_dlib_peer(xml, Path(args.dlib_trained), json.loads(args.train_dlib))
    out_path = Path(args.out)
    res = json.loads(out_path.read_text()) if out_path.is_file() else {}
    kept = res.get("static", {}).get("not_rerun", {})   # models an earlier run already kept, with their run's date
    earlier = {"models": {name: (r, res.get("date")) for name, r in res.get("static", {}).get("models", {}).items()}}
    earlier["models"].update({name: (r, kept.get("date")) for name, r in kept.get("models", {}).items()})
    # the run each part's figures come from (a run of some parts keeps the others' figures and dates)
    keys = {"static": "static", "small": "small_faces", "video": "video"}
    part_dates = res.get("part_dates") or {p: res.get("date") for p, k in keys.items() if k in res}
    now = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    part_dates.update({p: now for p in args.parts})
    res.update({"date": now, "part_dates": part_dates, "machine": platform.processor() or platform.machine(),
                "cpus": os.cpu_count(), "load_average": os.getloadavg(), "repeats": args.repeats,
                "note": "a shared host (2 cores, several jobs): wall clock includes other jobs' time; CPU time is this process's"})
    if "static" in args.parts:
        res["static"] = bench_static(args, test_dir)
        # models whose files this run did not have (an ERT or dlib-trainer build elsewhere): their last
        # figures, kept apart with their run's date, never mixed into this run's table
        missing = {k: v for k, v in earlier["models"].items() if k not in res["static"]["models"]}
        if missing:
            dates = sorted({d for _, d in missing.values() if d})
            res["static"]["not_rerun"] = {"date": " / ".join(dates), "models": {k: r for k, (r, _) in missing.items()}}
        plot_ced(res["static"], out_path.with_name(out_path.stem + "_ced.png"))
        for name, r in res["static"]["models"].items():
            a, sp = r["accuracy"], r["speed"]
            print(f"{name:28s} NME ip {a['nme_interpupil']:.2f} % io {a['nme_interocular']:.2f} % fail@8 "
                  f"{100 * a['failure_08']:.1f} % | single {sp['single_ms_per_face_cpu']:.3f} ms CPU "
                  f"({sp['single_ms_per_face_wall']:.3f} wall) | batched {sp.get('batched_faces_per_s_cpu', float('nan')):.0f} "
                  f"faces/s CPU | {r.get('model_mb', '-')} MB | train {r.get('train_minutes', 'n/a')} min")
    if "small" in args.parts:
        res["small_faces"] = bench_small(args.model, test_dir)
        for k, v in res["small_faces"].items():
            print(f"small faces {k}: found {100 * v['found_share']:.1f} %, NME on found {v['nme_interpupil_found']}")
    if "video" in args.parts:
        res["video"] = bench_video(args.model, data / "real" / "talking_face_video" / "franck.mp4")
        for k, v in res["video"].items():
            if isinstance(v, dict):
                vm = v.get("vs_mediapipe")
                print(f"video {k}: tracked {100 * v['tracked_share']:.1f} %, jitter {v['jitter_median_interocular_pct']:.3f} %, "
                      f"{v['ms_per_frame']:.2f} ms/frame wall" + (f", {v['cpu_ms_per_frame']:.2f} CPU" if "cpu_ms_per_frame" in v else "")
                      + (f" | vs MediaPipe {vm['agreement_mean_interocular_pct']:.2f} %, mouth r {vm['mouth_opening_correlation']:.2f}"
                         f" lag {vm['mouth_lag_frames']:.2f} frames" if vm else ""))
    res["load_average_end"] = os.getloadavg()
    from hcap.io import write_text_atomic

    write_text_atomic(out_path, json.dumps(res, indent=1))
    print(f"-> {out_path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
