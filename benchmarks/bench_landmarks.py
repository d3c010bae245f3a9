"""Benchmark of the 2D landmark regressor: accuracy on the real 300-W LFPW test faces and speed,
side by side with dlib's 68-point ERT model when it is installed.

    python benchmarks/bench_landmarks.py [--model default|PATH] [--repeats 5]

Accuracy (faces68/test, 224 faces): each face boxed by the runtime's own detector (the model's box
convention: dlib's HOG detector for the default model, the Haar cascade where HOG finds nothing);
NME inter-pupil / inter-ocular in percent over the faces detected, AUC@0.08, failure rates at 8 %
and 10 %, detection rate.  Face detection alone: ms per test image (median over 3 passes) of the
HOG detector (no upsampling, as the model uses it) and the Haar cascade (equalised input).
Speed (onnxruntime, ONE thread, after detection): ``single`` = one face per call, median ms over
all detected test faces; ``batched`` = all detected faces in one call (images padded to a common
size), faces/s.  Medians over ``--repeats``; each is given by wall clock and by this process's CPU
time (on a shared machine the wall clock includes time other jobs held the core).
Peer: dlib's ``shape_predictor_68_face_landmarks.dat`` (``pip install dlib-bin
face-recognition-models``; not a project dependency) with dlib's HOG face boxes, the boxes it was
trained with, on the same images in the same run.  Writes ``benchmarks/results/bench_landmarks.json``.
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


def _timed(fn, repeats):
    """(median wall s, median CPU s) of ``fn()`` over repeats."""
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return statistics.median(wall), statistics.median(cpu)


def bench_hcap(model: str, test_dir: Path, repeats: int) -> dict:
    from hcap.cli.landmarks import evaluate
    from hcap.face.face_detect import match_detection
    from hcap.face.landmarks import LandmarkDetector, to_gray_u8
    from training.data import read_dataset

    acc = evaluate(test_dir, model, threads=1, progress=False)
    det = LandmarkDetector(model, threads=1)
    grays, boxes = [], []
    for a in read_dataset(test_dir):
        g = to_gray_u8(a.image)
        b = det.detector.detect(g)
        k = match_detection(b, a.points, det.convention)
        if k is not None:
            grays.append(g)
            boxes.append(b[k:k + 1].astype(np.float32))
    n = len(grays)

    def single():
        for g, b in zip(grays, boxes):
            det.fit(g, b)

    # the raw session call, inputs prepared (what "after detection" costs a pipeline that has them)
    from hcap.face.landmarks import pad_stack

    stack = pad_stack(grays)
    allb = np.concatenate(boxes)
    idx = np.arange(n, dtype=np.int64)
    feeds1 = [(g[None], b, np.zeros(1, np.int64)) for g, b in zip(grays, boxes)]

    def single_raw():
        for im, b, i in feeds1:
            det.run(im, b, i)

    def batched():
        det.run(stack, allb, idx)

    single(), batched()  # warm up
    w1, c1 = _timed(single, repeats)
    w1r, c1r = _timed(single_raw, repeats)
    wb, cb = _timed(batched, repeats)
    size_mb = det.path.stat().st_size / 1e6
    return {
        "model": str(det.path), "model_mb": round(size_mb, 2),
        "accuracy": {k: acc[k] for k in ("faces", "detected", "detection_rate", "nme_interpupil", "nme_interocular",
                                         "median_nme_interpupil", "auc_08", "failure_08", "failure_10",
                                         "failure_08_all", "failure_10_all")},
        "speed": {"faces": n,
                  "single_ms_per_face_wall": 1000 * w1 / n, "single_ms_per_face_cpu": 1000 * c1 / n,
                  "single_raw_ms_per_face_wall": 1000 * w1r / n, "single_raw_ms_per_face_cpu": 1000 * c1r / n,
                  "batched_faces_per_s_wall": n / wb, "batched_faces_per_s_cpu": n / max(cb, 1e-9),
                  "detect_ms_per_image": acc["ms_detect_per_image"]},
    }


def bench_detectors(test_dir: Path, repeats: int = 3) -> dict:
    """ms per image of each face detector on the test images (median over ``repeats`` passes)."""
    import cv2

    from hcap.face.face_detect import DlibHogFaceDetector, HaarFaceDetector, dlib_available
    from training.data import read_dataset

    grays = [cv2.imread(str(a.image), cv2.IMREAD_GRAYSCALE) for a in read_dataset(test_dir)]
    dets = {"opencv-haar": HaarFaceDetector()}
    if dlib_available():
        dets["dlib-hog"] = DlibHogFaceDetector()
    out = {}
    for name, det in dets.items():
        def run(det=det):
            for g in grays:
                det.detect(g)
        w, c = _timed(run, repeats)
        out[name] = {"ms_per_image_wall": 1000 * w / len(grays), "ms_per_image_cpu": 1000 * c / len(grays)}
    out["images"] = len(grays)
    out["image_size"] = [int(np.median([g.shape[0] for g in grays])), int(np.median([g.shape[1] for g in grays]))]
    return out


def bench_dlib(test_dir: Path, repeats: int) -> dict | None:
    if importlib.util.find_spec("dlib") is None or importlib.util.find_spec("face_recognition_models") is None:
        return None
    import cv2
    import dlib

    from hcap.face.landmarks import nme
    from training.data import read_dataset

    # face_recognition_models imports pkg_resources, gone from new setuptools: find the file directly
    spec = importlib.util.find_spec("face_recognition_models")
    model_path = Path(spec.origin).parent / "models" / "shape_predictor_68_face_landmarks.dat"
    hog = dlib.get_frontal_face_detector()
    predictor = dlib.shape_predictor(os.fspath(model_path))
    anns = read_dataset(test_dir)
    items, gts, preds = [], [], []
    for a in anns:
        img = cv2.imread(str(a.image), cv2.IMREAD_GRAYSCALE)
        rects = hog(img, 1)  # one upsampling, as in dlib's face_landmark_detection example
        best = None
        for r in rects:  # the detection containing the annotated face's centre, largest first
            cx, cy = a.points.mean(axis=0)
            if r.left() <= cx <= r.right() and r.top() <= cy <= r.bottom():
                if best is None or r.area() > best.area():
                    best = r
        if best is None:
            continue
        sp = predictor(img, best)
        items.append((img, best))
        gts.append(a.points)
        preds.append(np.array([[sp.part(k).x, sp.part(k).y] for k in range(68)], float))
    gt, pr = np.stack(gts), np.stack(preds)
    e_ip, e_io = nme(pr, gt, "interpupil"), nme(pr, gt, "interocular")

    def run():
        for img, r in items:
            predictor(img, r)

    w, c = _timed(run, repeats)
    return {"model": "dlib shape_predictor_68_face_landmarks.dat (ERT, iBUG 300-W), dlib HOG boxes",
            "dlib": dlib.__version__,
            "accuracy": {"faces": len(anns), "detected": len(items), "detection_rate": len(items) / len(anns),
                         "nme_interpupil": float(100 * e_ip.mean()), "nme_interocular": float(100 * e_io.mean()),
                         "failure_08": float((e_ip > 0.08).mean()), "failure_10": float((e_ip > 0.10).mean())},
            "speed": {"single_ms_per_face_wall": 1000 * w / len(items), "single_ms_per_face_cpu": 1000 * c / len(items)}}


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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="default")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default=str(REPO_ROOT / "benchmarks" / "results" / "bench_landmarks.json"))
    args = ap.parse_args()
    test_dir = shared_data_dir() / "faces68" / "test"
    if not test_dir.is_dir():
        raise SystemExit(f"{test_dir} not found (shared data)")
    res = {"machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
           "load_average": os.getloadavg(), "repeats": args.repeats,
           "hcap": bench_hcap(args.model, test_dir, args.repeats)}
    res["detectors"] = bench_detectors(test_dir)
    peer = bench_dlib(test_dir, args.repeats)
    res["dlib"] = peer
    res["load_average_end"] = os.getloadavg()  # a shared machine: the load before and after the run
    h = res["hcap"]
    print(f"hcap LBF ({h['model_mb']} MB): NME inter-pupil {h['accuracy']['nme_interpupil']:.2f} %, inter-ocular "
          f"{h['accuracy']['nme_interocular']:.2f} %, AUC@0.08 {h['accuracy']['auc_08']:.3f}, failure@8 % "
          f"{100 * h['accuracy']['failure_08']:.1f} %, detected {h['accuracy']['detected']}/{h['accuracy']['faces']}")
    s = h["speed"]
    print(f"  single: {s['single_ms_per_face_wall']:.3f} ms/face wall ({s['single_ms_per_face_cpu']:.3f} CPU); raw session "
          f"{s['single_raw_ms_per_face_wall']:.3f} ms ({s['single_raw_ms_per_face_cpu']:.3f} CPU); batched: "
          f"{s['batched_faces_per_s_wall']:.0f} faces/s wall ({s['batched_faces_per_s_cpu']:.0f} CPU)")
    d = res["detectors"]
    print("face detection: " + ", ".join(f"{k} {v['ms_per_image_wall']:.1f} ms/image ({v['ms_per_image_cpu']:.1f} CPU)"
                                          for k, v in d.items() if isinstance(v, dict)) + f" (median image {d['image_size']})")
    if peer:
        pa, ps = peer["accuracy"], peer["speed"]
        print(f"dlib ERT: NME inter-pupil {pa['nme_interpupil']:.2f} %, inter-ocular {pa['nme_interocular']:.2f} %, "
              f"detected {pa['detected']}/{pa['faces']}; {ps['single_ms_per_face_wall']:.3f} ms/face wall "
              f"({ps['single_ms_per_face_cpu']:.3f} CPU)")
        res["ratios"] = {
            "nme_interpupil_hcap_over_dlib": h["accuracy"]["nme_interpupil"] / pa["nme_interpupil"],
            "single_speedup_cpu_dlib_over_hcap": ps["single_ms_per_face_cpu"] / s["single_ms_per_face_cpu"]}
        print(f"  ratios: NME hcap/dlib {res['ratios']['nme_interpupil_hcap_over_dlib']:.2f}, "
              f"speed (CPU time) hcap is {res['ratios']['single_speedup_cpu_dlib_over_hcap']:.1f}x dlib single")
    else:
        print("dlib not installed: no peer (pip install dlib-bin face-recognition-models)")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    from hcap.io import write_text_atomic

    write_text_atomic(out, json.dumps(res, indent=1))
    print(f"-> {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
