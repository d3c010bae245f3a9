"""Rebuild the shipped 68-point landmark model ``hcap/assets/landmarks68.onnx``.

    python scripts/build_landmarks_default.py [--jobs 2] [--work DIR] [--regressor ert|lbf]

Trains the cascade ``configs/landmarks.toml`` names (``regressor``; ``--regressor`` overrides) on
``faces68/train`` of the shared data (2012 faces of the 300-W LFPW/HELEN/AFW training sets;
research-use terms, see the model card), measures it on ``faces68/test`` with the runtime's own
boxes, and writes the ONNX graph with the measured figures in its metadata.  For ERT it also
measures what the compact leaves cost: the same trees with their leaf vectors uncompressed
(float64, all 136 coordinates) against the shipped int16 64-component form, on the test faces.
Equivalent to::

    hcap-train landmarks ../shared/data/faces68/train --config configs/landmarks.toml --out WORK/landmarks68_ert.npz
    hcap landmarks eval ../shared/data/faces68/test --model WORK/landmarks68_ert.onnx --out WORK/eval_ert.json

The npz, the logs and the evaluation stay in ``--work`` (default ``build/landmarks68``); only the
ONNX ships.  A model already in ``--work`` trained with the same parameters on the same faces is
reused (``--retrain`` forces a new fit).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

log = logging.getLogger("build_landmarks_default")


def load_model(path: Path):
    import numpy as np

    from training.ert import ERTRegressor
    from training.lbf import LBFRegressor

    with np.load(path, allow_pickle=False) as z:
        fmt = json.loads(str(z["meta_json"])).get("format")
    return (ERTRegressor if fmt == "hcap-ert" else LBFRegressor).load(path)


def train_or_reuse(cfg, ts, work: Path, jobs: int, retrain: bool):
    """The fitted cascade of ``cfg``: from ``work`` when its parameters and faces match, else trained now."""
    from training.cli import make_regressor

    model = make_regressor(cfg, n_jobs=jobs)
    path = work / f"landmarks68_{cfg.regressor}.npz"
    params = {k: v for k, v in model.get_params().items() if k not in ("n_jobs", "progress")}
    if path.is_file() and not retrain:
        old = load_model(path)
        same = json.loads(json.dumps({k: v for k, v in old.get_params().items() if k not in ("n_jobs", "progress")})) == \
            json.loads(json.dumps(params))
        if same and old.metadata_.get("training_set", {}).get("faces") == len(ts.images):
            log.info("reusing %s (same parameters, same %d faces)", path, len(ts.images))
            return old, path
    t0 = time.perf_counter()
    model.fit(ts.images, ts.boxes, ts.shapes, box_offset_x=ts.convention.offset[0])
    meta = {**ts.box_metadata(),
            "training_set": {"name": "faces68/train (300-W: LFPW train, HELEN train partial, AFW)", "faces": len(ts.images),
                             "detected": int(ts.detected.sum()),
                             "license": "iBUG 300-W annotations: non-commercial research use only"},
            "train_seconds_fit": time.perf_counter() - t0}
    model.save(path, **meta)
    model.metadata_ = meta
    return model, path


def compression_cost(model, test_dir: Path) -> dict | None:
    """ERT only: test NME of the same trees with uncompressed leaves (float, all 2L) against the stored int16 PCA form.

    The uncompressed leaves are recomputed from the stored ones' definition: not available after the
    fit, so this refits nothing and returns None unless the model kept ``leaf_values_`` (fit in this run).
    """
    if not hasattr(model, "leaf_values_"):
        return None
    import numpy as np

    from hcap.face.face_detect import match_detection, make_face_detector
    from hcap.face.landmarks import nme, to_gray_u8
    from training.data import read_dataset

    det = make_face_detector(model_conv(model), model_conv(model, "fallback_box_convention"))
    grays, boxes, gts = [], [], []
    for a in read_dataset(test_dir):
        g = to_gray_u8(a.image)
        b = det.detect(g)
        k = match_detection(b, a.points, model_conv(model))
        if k is not None:
            grays.append(g)
            boxes.append(b[k].astype(np.float32).astype(np.float64))
            gts.append(a.points)
    boxes, gts = np.stack(boxes), np.stack(gts)
    stored = model.predict(grays, boxes)
    full = model.predict(grays, boxes, uncompressed=True)
    return {"faces": len(gts), "nme_interpupil_stored": float(100 * nme(stored, gts).mean()),
            "nme_interpupil_uncompressed": float(100 * nme(full, gts).mean()),
            "stored": f"int16, {model.n_components or 2 * model.n_points_} principal directions a stage",
            "uncompressed": "float64, all 2L coordinates (the same trees)"}


def model_conv(model, key: str = "box_convention"):
    from hcap.face.face_detect import BoxConvention

    d = model.metadata_.get(key)
    return BoxConvention.from_dict(d) if d else None


def remeasure(path: Path, test_dir: Path, work: Path) -> int:
    """Rewrite the ``test_set`` figures of the exported model ``path`` from a new evaluation (the graph unchanged)."""
    import onnx

    from hcap.cli.landmarks import evaluate
    from hcap.io import write_bytes_atomic, write_text_atomic

    result = evaluate(test_dir, path)
    m = onnx.load(str(path))
    props = {p.key: p.value for p in m.metadata_props}
    meta = json.loads(props["hcap_lbf"])
    meta["test_set"] = {"name": "faces68/test (300-W LFPW test)",
                        **{k: result[k] for k in ("nme_interpupil", "nme_interocular", "auc_08", "failure_08", "failure_10",
                                                  "faces", "detected", "ms_per_face")}}
    for p in m.metadata_props:
        if p.key == "hcap_lbf":
            p.value = json.dumps(meta)
    write_bytes_atomic(path, m.SerializeToString())
    write_text_atomic(work / "eval_remeasured.json", json.dumps(result, indent=1))
    log.info("%s: test NME inter-pupil %.3f %%, detected %d of %d (metadata rewritten)", path, result["nme_interpupil"],
             result["detected"], result["faces"])
    return 0


def main() -> int:
    from export.onnx_cascade import export_onnx
    from hcap._shared import shared_data_dir
    from hcap.cli.landmarks import evaluate
    from hcap.config import load_config
    from hcap.io import write_text_atomic
    from training.cli import LandmarksConfig, load_training_set

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--work", default=str(ROOT / "build" / "landmarks68"))
    ap.add_argument("--out", default=str(ROOT / "hcap" / "assets" / "landmarks68.onnx"))
    ap.add_argument("--config", default=str(ROOT / "configs" / "landmarks.toml"))
    ap.add_argument("--regressor", choices=["ert", "lbf"], default=None, help="override the config's regressor")
    ap.add_argument("--retrain", action="store_true", help="fit even when a matching model is in --work")
    ap.add_argument("--remeasure", action="store_true",
                    help="no training: re-evaluate the model at --out with the current runtime (detector) and "
                         "rewrite the test figures in its metadata")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    data = shared_data_dir() / "faces68"
    if args.remeasure:
        return remeasure(Path(args.out), data / "test", work)

    t0 = time.perf_counter()
    cfg = load_config(LandmarksConfig, args.config, regressor=args.regressor)
    ts = load_training_set(data / "train", n_jobs=args.jobs, detection_cache=work / "detections.json", boxes=cfg.boxes)
    model, npz = train_or_reuse(cfg, ts, work, args.jobs, args.retrain)
    meta = dict(model.metadata_)
    log.info("model %s (%.0f s)", npz, time.perf_counter() - t0)

    tmp_onnx = work / f"landmarks68_{cfg.regressor}.onnx"
    export_onnx(model, tmp_onnx, metadata=meta)
    result = evaluate(data / "test", tmp_onnx)
    summary = {k: result[k] for k in ("nme_interpupil", "nme_interocular", "auc_08", "failure_08", "failure_10", "faces",
                                      "detected", "ms_per_face")}
    meta["test_set"] = {"name": "faces68/test (300-W LFPW test)", **summary}
    cost = compression_cost(model, data / "test")
    if cost:
        meta["leaf_compression"] = cost
        log.info("leaf compression: test NME %.3f %% stored vs %.3f %% uncompressed", cost["nme_interpupil_stored"],
                 cost["nme_interpupil_uncompressed"])
    export_onnx(model, args.out, metadata=meta)
    write_text_atomic(work / f"eval_{cfg.regressor}.json", json.dumps({**result, "leaf_compression": cost}, indent=1))
    log.info("wrote %s (%s, %.1f MB): test NME inter-pupil %.2f %%, inter-ocular %.2f %%, detected %d of %d",
             args.out, cfg.regressor, Path(args.out).stat().st_size / 1e6, summary["nme_interpupil"],
             summary["nme_interocular"], summary["detected"], summary["faces"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
