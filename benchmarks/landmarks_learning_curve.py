"""Learning curve of the 68-point LBF landmark regressor: test NME against the number of training faces.

    python benchmarks/landmarks_learning_curve.py [--sizes 125 250 500 1000 1500 2012] [--seeds 0 1]
        [--jobs 2] [--work build/lm_curve] [--plot benchmarks/results/landmarks_learning_curve.png]

The LBF recipe (``configs/landmarks.toml``'s ``[lbf]``, unchanged, model seed included) is trained on nested
random subsets of ``faces68/train`` (subset seed ``s``: the first N faces of one fixed permutation
of the 2012, so each subset contains the smaller ones) and evaluated on ``faces68/test`` exactly
as the benchmark does (:func:`hcap.cli.landmarks.evaluate`: the runtime's own HOG boxes, Haar
fallback, NME over the detected faces).  The boxes of the training faces are the shipped model's
chain (detector boxes of all 2012 faces, conventions measured on all 2012; only the faces no
detector found use the convention, so a subset shares 4 numbers with the full set).  Sizes up to
``--seeds-upto`` are trained once per seed in ``--seeds`` (the spread of the subset draw); larger
ones with the first seed.  The full set (N = 2012) reuses the shipped model's npz when its
parameters equal the config's (``--full-model``) instead of retraining it.

Also measured per run: the training-set NME (the fitted model on its own training faces and
boxes, numpy predictor) and, for N < 2012, the NME on the training faces left out of the subset
(same distribution as training, never seen).  A training NME far below the test NME that does
not rise with N means the cascade can fit more than the data teach it: data-limited, not
capacity-limited.

Fit: ``NME = a N^-b`` (least squares in log-log) and ``NME = a N^-b + c`` (c >= 0), and the N at
which each reaches ``--target`` (3.5 %).  Uncertainty by a paired bootstrap: test faces resampled
with replacement (the same draw for every run) and, per size, the seeds resampled; percentiles of
the refitted N.  Each run's result is written to the JSON as soon as it is done and runs already
in the JSON (same config) are skipped on a rerun.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tqdm.auto import tqdm  # noqa: E402

from export.onnx_cascade import export_onnx  # noqa: E402  - from the repository, after the path above
from hcap._shared import shared_data_dir  # noqa: E402
from hcap.cli.landmarks import evaluate  # noqa: E402
from hcap.config import load_config, to_dict  # noqa: E402
from hcap.io import atomic_path, write_text_atomic  # noqa: E402
from training.cli import BoxesConfig, LBFConfig, load_training_set  # noqa: E402
from training.lbf import FLIP_68, LBFRegressor, normalise_shapes  # noqa: E402

log = logging.getLogger("landmarks_learning_curve")


def power_law(n, a, b):
    return a * np.power(n, -b)


def power_law_floor(n, a, b, c):
    return a * np.power(n, -b) + c


def fit_curves(n: np.ndarray, y: np.ndarray, target: float) -> dict:
    """Both fits of NME ``y`` (%) against training faces ``n``, and the N each says reaches ``target``."""
    from scipy.optimize import curve_fit

    out = {}
    slope, icpt = np.polyfit(np.log(n), np.log(y), 1)
    a, b = float(np.exp(icpt)), float(-slope)
    out["power"] = {"a": a, "b": b, "n_at_target": float((a / target) ** (1 / b)) if b > 0 else float("inf")}
    try:
        (a2, b2, c2), _ = curve_fit(power_law_floor, n, y, p0=(max(a, 1e-6), float(np.clip(b, 1e-3, 4.9)), 0.5 * float(y.min())),
                                    bounds=([0, 0, 0], [np.inf, 5, np.inf]), maxfev=20000)
        n_t = float((a2 / (target - c2)) ** (1 / b2)) if c2 < target and b2 > 0 else float("inf")
        out["power_floor"] = {"a": float(a2), "b": float(b2), "c": float(c2), "n_at_target": n_t}
    except RuntimeError:
        out["power_floor"] = {"a": None, "b": None, "c": None, "n_at_target": None}
    for v in out.values():  # JSON: an unreachable target (floor above it) is null
        if v["n_at_target"] is not None and not np.isfinite(v["n_at_target"]):
            v["n_at_target"] = None
    return out


def bootstrap(runs: list[dict], target: float, n_boot: int, seed: int = 0) -> dict:
    """Percentiles of the fitted parameters and N(target) under a paired test-face + seed bootstrap."""
    rng = np.random.default_rng(seed)
    per_face = np.array([[np.nan if v is None else v for v in r["per_face_nme_interpupil"]] for r in runs])  # (R, F)
    ok = np.isfinite(per_face).all(axis=0)
    per_face = per_face[:, ok]
    sizes = np.array([r["n_train"] for r in runs])
    groups = {n: np.flatnonzero(sizes == n) for n in np.unique(sizes)}
    res = {"power": {"b": [], "n_at_target": []}, "power_floor": {"b": [], "c": [], "n_at_target": []}}
    for _ in range(n_boot):
        faces = rng.integers(0, per_face.shape[1], per_face.shape[1])
        rows = np.concatenate([rng.choice(g, size=len(g), replace=True) for g in groups.values()])
        y = per_face[rows][:, faces].mean(axis=1)
        f = fit_curves(sizes[rows].astype(float), y, target)
        res["power"]["b"].append(f["power"]["b"])
        res["power"]["n_at_target"].append(np.inf if f["power"]["n_at_target"] is None else f["power"]["n_at_target"])
        for k in ("b", "c", "n_at_target"):
            v = f["power_floor"][k]
            failed = f["power_floor"]["a"] is None  # no fit (excluded), not an unreachable target (inf)
            res["power_floor"][k].append(np.nan if failed else (np.inf if v is None else v))
    q = (5, 16, 50, 84, 95)
    summary = {"n_boot": n_boot, "percentiles": list(q)}
    for model, d in res.items():
        summary[model] = {}
        for k, v in d.items():
            v = np.asarray(v, float)
            v = v[~np.isnan(v)]
            fin = v[np.isfinite(v)]
            summary[model][k] = [float(x) for x in np.percentile(fin, q)] if len(fin) else None
            if k == "n_at_target":
                summary[model]["fits"] = int(len(v))
                summary[model]["fraction_unreachable"] = float(np.isinf(v).mean()) if len(v) else None
                # Percentiles with the unreachable draws as +inf (order statistics; null = unreachable).
                pct = np.percentile(np.where(np.isfinite(v), v, np.inf), q, method="inverted_cdf")
                summary[model]["n_at_target_with_inf"] = [float(x) if np.isfinite(x) else None for x in pct]
    return summary


def config_key(params: dict) -> str:
    return hashlib.sha256(json.dumps(params, sort_keys=True).encode()).hexdigest()[:16]


def train_nme(model, images, boxes, shapes) -> float:
    """Inter-pupil NME (%) of the fitted model on faces with the given boxes (numpy predictor)."""
    from hcap.face.landmarks import nme

    pred = model.predict(images, boxes)
    return float(100 * nme(pred, shapes, "interpupil").mean())


def nme_by_source(model, ts, idx: np.ndarray) -> dict:
    """Inter-pupil NME (%) and face count per source database (file-name prefix: lfpw, helen, afw) of faces ``idx``."""
    from hcap.face.landmarks import nme

    if len(idx) == 0:
        return {}
    pred = model.predict([ts.images[i] for i in idx], ts.boxes[idx])
    err = 100 * nme(pred, ts.shapes[idx], "interpupil")
    src = np.array([Path(ts.paths[i]).name.split("_")[0] for i in idx])
    return {str(k): {"nme_interpupil": float(err[src == k].mean()), "faces": int((src == k).sum())} for k in sorted(set(src))}


def subset(n_all: int, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Training faces (the first n of the seed's permutation: nested across n) and the faces left out."""
    perm = np.random.default_rng(1000 + seed).permutation(n_all)
    return np.sort(perm[:n]), np.sort(perm[n:])


def _parse_args() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[125, 250, 500, 1000, 1500, 2012])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1], help="subset seeds")
    ap.add_argument("--seeds-upto", type=int, default=1000, help="sizes up to this get every seed, larger the first")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--work", default=str(ROOT / "build" / "lm_curve"))
    ap.add_argument("--config", default=str(ROOT / "configs" / "landmarks.toml"))
    ap.add_argument("--full-model", default=str(ROOT / "build" / "landmarks68" / "landmarks68_hog.npz"),
                    help="the shipped model's npz, reused for N = all faces when its parameters are the config's")
    ap.add_argument("--detections", default=str(ROOT / "build" / "lbf_hog" / "buildA" / "detections.json"),
                    help="detection cache of the shipped build (read; copied into --work)")
    ap.add_argument("--target", type=float, default=3.5, help="NME (%%) whose training-set size the fit estimates")
    ap.add_argument("--n-boot", type=int, default=2000)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "landmarks_learning_curve.json"))
    ap.add_argument("--plot", default=str(ROOT / "benchmarks" / "results" / "landmarks_learning_curve.png"))
    args = ap.parse_args()
    return args


def _load_avg():
    try:
        return [float(v) for v in Path("/proc/loadavg").read_text().split()[:3]]
    except OSError:
        return None


def _training_set(args, work: Path, data: Path):
    """The recipe (LBF and boxes config), its key, and the boxed training set."""
    cfg = load_config(LBFConfig, args.config, section="lbf")
    box_cfg = load_config(BoxesConfig, args.config, section="boxes")
    params = to_dict(cfg)
    params["radii"] = tuple(params["radii"])
    key = config_key({"lbf": {k: list(v) if isinstance(v, tuple) else v for k, v in params.items()},
                      "boxes": to_dict(box_cfg)})
    cache = work / "detections.json"
    if not cache.exists() and Path(args.detections).is_file():
        write_text_atomic(cache, Path(args.detections).read_text())
    ts = load_training_set(data / "train", n_jobs=args.jobs, detection_cache=cache, boxes=box_cfg)
    return params, box_cfg, key, ts


def _plan(args, n_all: int) -> list[tuple[int, int]]:
    plan = []
    for n in sorted(set(min(s, n_all) for s in args.sizes)):
        for s in (args.seeds if n <= args.seeds_upto else args.seeds[:1]):
            if n == n_all and s != args.seeds[0]:
                continue
            plan.append((n, s))
    # Seed order first (a complete chain of one seed before the second), small sizes first.
    plan.sort(key=lambda p: (args.seeds.index(p[1]), p[0]))
    return plan


def _one_run(args, n: int, s: int, ts, params: dict, work: Path, data: Path) -> dict:
    """Train (or reuse) the model on the subset ``N{n}_s{s}`` and evaluate it; the run's record."""
    name = f"N{n}_s{s}"
    t0 = time.perf_counter()
    n_all = len(ts.images)
    idx, rest = subset(n_all, n, s)
    images = [ts.images[i] for i in idx]
    reused = False
    model = None
    if n == n_all and Path(args.full_model).is_file():
        m = LBFRegressor.load(args.full_model)
        recipe = {k: v for k, v in LBFRegressor(**params).get_params().items() if k not in ("n_jobs", "progress")}
        same = json.dumps(m.metadata_["params"], sort_keys=True) == json.dumps(recipe, sort_keys=True)
        # The same boxes chain: the mean shape is the mean of the box-normalised training shapes
        # (and their mirror images), so it matches only if every box matches.
        w = np.array([im.shape[1] for im in ts.images], float)
        mshape = ts.shapes[:, m.flip_permutation or FLIP_68].copy()
        mshape[..., 0] = (w[:, None] - 1) - mshape[..., 0] + 2 * m.annotation_offset_x
        mbox = ts.boxes.copy()
        mbox[:, 0] = w - (ts.boxes[:, 0] + ts.boxes[:, 2]) + 2 * ts.convention.offset[0] * ts.boxes[:, 2]
        mean = normalise_shapes(np.concatenate([ts.shapes, mshape]), np.concatenate([ts.boxes, mbox])).mean(axis=0)
        same_boxes = bool(np.allclose(mean, m.mean_shape_, atol=1e-12, rtol=0))
        log.info("full model %s: parameters %s, boxes chain %s", args.full_model,
                 "equal" if same else "DIFFERENT", "equal" if same_boxes else "DIFFERENT")
        if same and same_boxes:
            model, reused = m, True
    saved = work / f"{name}.npz"
    if model is None and saved.is_file():  # trained by an interrupted run: its fit is kept
        model = LBFRegressor.load(saved)
        log.info("%s: reusing the fit in %s", name, saved)
    if model is None:
        model = LBFRegressor(**params, n_jobs=args.jobs, progress=False)
        model.fit(images, ts.boxes[idx], ts.shapes[idx], box_offset_x=ts.convention.offset[0])
        model.save(saved, subset_seed=s, n_train=n, **ts.box_metadata())
        fit_s = model.fit_seconds_
    else:  # the fit time of the earlier run (the shipped model's: with --jobs 1 beside other work)
        fit_s = model.metadata_.get("fit_seconds")
    model.metadata_ = {**ts.box_metadata(), "training_set": {"name": f"faces68/train subset {name}", "faces": n}}
    onnx = work / f"{name}.onnx"
    export_onnx(model, onnx)
    ev = evaluate(data / "test", onnx, threads=1, progress=False)
    tr = train_nme(model, images, ts.boxes[idx], ts.shapes[idx])
    ho = train_nme(model, [ts.images[i] for i in rest], ts.boxes[rest], ts.shapes[rest]) if len(rest) else None
    run = {"n_train": n, "subset_seed": s, "reused_shipped_model": reused,
           "fit_seconds": None if fit_s is None else round(float(fit_s), 1),
           "load_average": _load_avg(),
           "test_nme_interpupil": ev["nme_interpupil"], "test_median_nme_interpupil": ev["median_nme_interpupil"],
           "test_nme_interocular": ev["nme_interocular"], "test_failure_08": ev["failure_08"],
           "test_auc_08": ev["auc_08"], "test_detected": ev["detected"], "test_faces": ev["faces"],
           "train_nme_interpupil": tr, "heldout_train_nme_interpupil": ho, "heldout_train_faces": int(len(rest)),
           "per_face_nme_interpupil": ev["per_face_nme_interpupil"]}
    onnx.unlink()
    log.info("%s: test NME %.2f %% (train %.2f %%, held-out train %s), %.0f s (fit and evaluation), load %s", name,
             run["test_nme_interpupil"], tr, "-" if ho is None else f"{ho:.2f} %", time.perf_counter() - t0, run["load_average"])
    return run


def _add_by_source(args, doc: dict, ts, n_all: int, work: Path, out: Path) -> None:
    """Per source database (LFPW is the test set's): the runs' models on their own and on the
    left-out training faces (added after the runs; the numpy predictor of the current code)."""
    for name, run in doc["runs"].items():
        if "by_source" in run:
            continue
        n, s = run["n_train"], run["subset_seed"]
        path = Path(args.full_model) if run["reused_shipped_model"] else work / f"{name}.npz"
        if not path.is_file():
            continue
        model = LBFRegressor.load(path)
        idx, rest = subset(n_all, n, s)
        run["by_source"] = {"train": nme_by_source(model, ts, idx), "left_out": nme_by_source(model, ts, rest)}
        log.info("%s by source: %s", name, run["by_source"])
        write_text_atomic(out, json.dumps(doc, indent=1, allow_nan=False))


def _fit_and_plot(args, doc: dict, plan, out: Path) -> None:
    """The power-law fits of test NME against N (with their bootstrap), written, and the plot."""
    runs = [doc["runs"][f"N{n}_s{s}"] for n, s in plan if f"N{n}_s{s}" in doc["runs"]]
    if len({r["n_train"] for r in runs}) >= 3:
        n = np.array([r["n_train"] for r in runs], float)
        y = np.array([r["test_nme_interpupil"] for r in runs])
        doc["fit"] = fit_curves(n, y, args.target)
        doc["fit"]["bootstrap"] = bootstrap(runs, args.target, args.n_boot)
        yt = np.array([r["train_nme_interpupil"] for r in runs])
        doc["fit_train_nme"] = fit_curves(n, yt, args.target)["power"]
        f = doc["fit"]
        log.info("power law: NME = %.1f N^-%.3f -> %.1f %% at N = %s (bootstrap 16-84 %%: %s)", f["power"]["a"],
                 f["power"]["b"], args.target, f["power"]["n_at_target"], f["bootstrap"]["power"]["n_at_target_with_inf"][1:4:2])
        pf = f["power_floor"]
        if pf["a"] is not None:
            log.info("with floor: NME = %.1f N^-%.3f + %.2f -> N = %s (bootstrap 16/50/84 %%: %s, unreachable in %.0f %%)",
                     pf["a"], pf["b"], pf["c"], pf["n_at_target"], f["bootstrap"]["power_floor"]["n_at_target_with_inf"][1:4],
                     100 * f["bootstrap"]["power_floor"]["fraction_unreachable"])
        write_text_atomic(out, json.dumps(doc, indent=1, allow_nan=False))
        if args.plot:
            plot(doc, runs, args.plot)


def main() -> int:
    args = _parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger("training.lbf").setLevel(logging.WARNING)
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    data = shared_data_dir() / "faces68"

    params, box_cfg, key, ts = _training_set(args, work, data)
    n_all = len(ts.images)
    log.info("faces68/train: %d faces, %d boxed by a detector", n_all, int(ts.detected.sum()))

    out = Path(args.out)
    doc = json.loads(out.read_text()) if out.is_file() else {}
    if doc.get("config_key") != key:
        doc = {}
    doc.update({"config_key": key, "config": args.config, "params": {k: list(v) if isinstance(v, tuple) else v
                                                                        for k, v in params.items()},
                "boxes": to_dict(box_cfg), "n_train_all": n_all, "target_nme": args.target,
                "command": "python benchmarks/landmarks_learning_curve.py " + " ".join(sys.argv[1:])})
    doc.setdefault("runs", {})

    plan = _plan(args, n_all)
    todo = [p for p in plan if f"N{p[0]}_s{p[1]}" not in doc["runs"]]
    log.info("%d runs planned, %d already done", len(plan), len(plan) - len(todo))
    for n, s in tqdm(todo, desc="learning curve"):
        doc["runs"][f"N{n}_s{s}"] = _one_run(args, n, s, ts, params, work, data)
        write_text_atomic(out, json.dumps(doc, indent=1, allow_nan=False))
    _add_by_source(args, doc, ts, n_all, work, out)
    _fit_and_plot(args, doc, plan, out)
    log.info("wrote %s", out)
    return 0


def plot(doc: dict, runs: list[dict], path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = np.array([r["n_train"] for r in runs], float)
    fig, ax = plt.subplots(figsize=(6, 4.5))
    ax.plot(n, [r["test_nme_interpupil"] for r in runs], "o", label="test (faces68/test, runtime boxes)")
    ax.plot(n, [r["train_nme_interpupil"] for r in runs], "s", label="own training faces")
    ho = [(r["n_train"], r["heldout_train_nme_interpupil"]) for r in runs if r["heldout_train_nme_interpupil"] is not None]
    if ho:
        ax.plot(*zip(*ho), "^", label="training faces left out")
    grid = np.geomspace(n.min(), 1e5, 100)
    f = doc["fit"]
    ax.plot(grid, power_law(grid, f["power"]["a"], f["power"]["b"]), "-", lw=1,
            label=f"{f['power']['a']:.1f} N^-{f['power']['b']:.3f}")
    pf = f["power_floor"]
    if pf["a"] is not None:
        ax.plot(grid, power_law_floor(grid, pf["a"], pf["b"], pf["c"]), "--", lw=1,
                label=f"{pf['a']:.1f} N^-{pf['b']:.3f} + {pf['c']:.2f}")
    ax.axhline(doc["target_nme"], color="k", lw=0.8, ls=":", label=f"target {doc['target_nme']} %")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("training faces N")
    ax.set_ylabel("NME inter-pupil (%)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    ax.set_title("LBF 68-point learning curve (configs/landmarks.toml)")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
