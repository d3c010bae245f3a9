"""Rebuild the shipped 68-point landmark model ``hcap/assets/landmarks68.onnx``.

    python scripts/build_landmarks_default.py [--jobs 2] [--work DIR]

Trains the LBF cascade with ``configs/lbf.toml`` on ``faces68/train`` of the shared data (2012
faces of the 300-W LFPW/HELEN/AFW training sets; research-use terms, see the model card), measures
it on ``faces68/test`` with the runtime's own boxes, and writes the ONNX graph with the measured
figures in its metadata.  Equivalent to::

    hcap-train landmarks ../shared/data/faces68/train --config configs/lbf.toml --out WORK/landmarks68.npz
    hcap landmarks eval ../shared/data/faces68/test --model WORK/landmarks68.onnx --out WORK/eval.json

The npz and the logs stay in ``--work`` (default ``build/landmarks68``); only the ONNX ships.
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


def main() -> int:
    from export.onnx_lbf import export_onnx
    from hcap._shared import shared_data_dir
    from hcap.cli.landmarks import evaluate
    from hcap.config import load_config, to_dict
    from hcap.io import write_text_atomic
    from training.cli import BoxesConfig, LBFConfig, load_training_set
    from training.lbf import LBFRegressor

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--work", default=str(ROOT / "build" / "landmarks68"))
    ap.add_argument("--out", default=str(ROOT / "hcap" / "assets" / "landmarks68.onnx"))
    ap.add_argument("--config", default=str(ROOT / "configs" / "lbf.toml"))
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    data = shared_data_dir() / "faces68"

    t0 = time.perf_counter()
    cfg = load_config(LBFConfig, args.config, section="lbf")
    box_cfg = load_config(BoxesConfig, args.config, section="boxes")
    ts = load_training_set(data / "train", n_jobs=args.jobs, detection_cache=work / "detections.json", boxes=box_cfg)
    params = to_dict(cfg)
    params["radii"] = tuple(params["radii"])
    model = LBFRegressor(**params, n_jobs=args.jobs)
    model.fit(ts.images, ts.boxes, ts.shapes, box_offset_x=ts.convention.offset[0])
    train_s = time.perf_counter() - t0
    meta = {**ts.box_metadata(),
            "training_set": {"name": "faces68/train (300-W: LFPW train, HELEN train partial, AFW)", "faces": len(ts.images),
                             "detected": int(ts.detected.sum()),
                             "license": "iBUG 300-W annotations: non-commercial research use only"},
            "train_seconds_total": train_s}
    model.save(work / "landmarks68.npz", **meta)
    log.info("trained in %.0f s (detection + fit)", train_s)

    model.metadata_ = meta
    tmp_onnx = work / "landmarks68.onnx"
    export_onnx(model, tmp_onnx)
    result = evaluate(data / "test", tmp_onnx)
    summary = {k: result[k] for k in ("nme_interpupil", "nme_interocular", "auc_08", "failure_08", "failure_10", "faces",
                                      "detected", "ms_per_face")}
    meta["test_set"] = {"name": "faces68/test (300-W LFPW test)", **summary}
    export_onnx(model, args.out, metadata=meta)
    write_text_atomic(work / "eval.json", json.dumps(result, indent=1))
    log.info("wrote %s (%.1f MB): test NME inter-pupil %.2f %%, inter-ocular %.2f %%, detected %d of %d",
             args.out, Path(args.out).stat().st_size / 1e6, summary["nme_interpupil"], summary["nme_interocular"],
             summary["detected"], summary["faces"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
