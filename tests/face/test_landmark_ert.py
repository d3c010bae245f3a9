"""ERT cascade: training on a small real subset, shared augmentation, compact leaves, ONNX parity and contract.

The fit (150 real 300-W training faces, 3 stages of 40 trees) keeps the run short; the shipped
model is measured on the whole test set by the benchmark and the slow test of test_landmarks.py.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def ert_model(tmp_path_factory, shared_data):
    from training.cli import load_training_set
    from training.ert import ERTRegressor

    ts = load_training_set(shared_data("faces68") / "train", n_jobs=2, limit=150, progress=False)
    model = ERTRegressor(n_stages=3, n_trees=40, n_init=4, n_components=24, annotation_offset_x=1.06, progress=False, seed=2)
    model.fit(ts.images, ts.boxes, ts.shapes, box_offset_x=ts.convention.offset[0])
    model.metadata_ = {**ts.box_metadata(), "training_set": {"name": "150 faces of faces68/train"}}
    path = tmp_path_factory.mktemp("ert") / "small.npz"
    model.save(path, **model.metadata_)
    return model, ts, path


@pytest.fixture(scope="module")
def test_faces(shared_data):
    from training.cli import load_training_set

    return load_training_set(shared_data("faces68") / "test", limit=40, progress=False)


def test_ert_improves_on_the_mean_shape_on_unseen_faces(ert_model, test_faces):
    from hcap.face.landmarks import nme
    from training.lbf import denormalise_shapes

    model, _, _ = ert_model
    pred = model.predict(test_faces.images, test_faces.boxes)
    start = denormalise_shapes(np.broadcast_to(model.mean_shape_, pred.shape), test_faces.boxes)
    e_pred, e_start = nme(pred, test_faces.shapes).mean(), nme(start, test_faces.shapes).mean()
    assert e_pred < 0.75 * e_start, (e_pred, e_start)
    # the training error falls stage by stage
    assert all(b < a for a, b in zip(model.train_nme_, model.train_nme_[1:]))


def test_compact_leaves_cost_little(ert_model, test_faces):
    from hcap.face.landmarks import nme

    model, _, _ = ert_model
    assert all(0.99 < e <= 1.0 for e in model.compression_energy_)
    stored = nme(model.predict(test_faces.images, test_faces.boxes), test_faces.shapes).mean()
    full = nme(model.predict(test_faces.images, test_faces.boxes, uncompressed=True), test_faces.shapes).mean()
    assert abs(stored - full) < 0.05 * full, (stored, full)


def test_ert_is_reproducible_and_npz_round_trips(ert_model):
    from training.ert import ERTRegressor

    model, ts, path = ert_model
    with np.load(path, allow_pickle=False) as z:
        assert json.loads(str(z["meta_json"]))["format"] == "hcap-ert"
    loaded = ERTRegressor.load(path)
    imgs, boxes = ts.images[:5], ts.boxes[:5]
    np.testing.assert_array_equal(loaded.predict(imgs, boxes), model.predict(imgs, boxes))
    again = ERTRegressor(**model.get_params()).fit(ts.images, ts.boxes, ts.shapes, box_offset_x=ts.convention.offset[0])
    np.testing.assert_array_equal(again.predict(imgs, boxes), model.predict(imgs, boxes))


def test_ert_onnx_matches_native_predictor(ert_model, tmp_path):
    from export.onnx_cascade import export_onnx
    from hcap.face.landmarks import LandmarkDetector

    model, ts, _ = ert_model
    path = tmp_path / "ert.onnx"
    export_onnx(model, path)
    det = LandmarkDetector(path)
    assert det.metadata["regressor"] == "ert"
    native = model.predict(ts.images[:20], ts.boxes[:20].astype(np.float32).astype(np.float64))
    single = np.stack([det.fit(ts.images[k], ts.boxes[k:k + 1])[0] for k in range(20)])
    assert np.abs(single - native).max() <= 0.01
    batched = np.concatenate(det.fit_batch(ts.images[:20], [ts.boxes[k:k + 1] for k in range(20)]))
    assert np.abs(batched - native).max() <= 0.01
    # tracking start shapes go through the graph the same way
    init = model.predict(ts.images[:3], ts.boxes[:3]) + 1.5
    init_n = (init - ts.boxes[:3, None, :2]) / ts.boxes[:3, None, 2:]
    native_t = model.predict(ts.images[:3], ts.boxes[:3].astype(np.float32).astype(np.float64),
                             init=init_n.astype(np.float32).astype(np.float64))
    onnx_t = np.stack([det.fit(ts.images[k], ts.boxes[k:k + 1], init=init[k:k + 1])[0] for k in range(3)])
    assert np.abs(onnx_t - native_t).max() <= 0.01


def test_bare_onnxruntime_from_the_documented_contract(ert_model, tmp_path, shared_data):
    """docs/landmarks.md's contract alone: grey = cv2 BGR2GRAY, box (x, y, w, h) with w = right - left + 1, mean shape in the metadata."""
    import dlib
    import onnxruntime as ort

    from export.onnx_cascade import export_onnx
    from hcap.face.landmarks import LandmarkDetector

    model, _, _ = ert_model
    path = tmp_path / "ert.onnx"
    export_onnx(model, path)
    img = cv2.imread(str(sorted(shared_data("faces68/test").glob("*.jpg"))[3]), cv2.IMREAD_COLOR)
    grey = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    r = dlib.get_frontal_face_detector()(grey, 0)[0]
    box = np.array([[r.left(), r.top(), r.right() - r.left() + 1, r.bottom() - r.top() + 1]], np.float32)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    meta = json.loads(sess.get_modelmeta().custom_metadata_map["hcap_lbf"])
    init = np.asarray(meta["mean_shape"], np.float32)[None]
    pts = sess.run(["points"], {"image": grey[None], "boxes": box, "image_index": np.zeros(1, np.int64), "init_shape": init})[0]
    np.testing.assert_allclose(pts, LandmarkDetector(path).fit(img, box), atol=1e-4)


def test_mirror_augmentation_is_an_involution(shared_data):
    from hcap.face.landmarks import FLIP_68
    from training.augment import initial_shapes, mirror_faces
    from training.data import read_pts

    pts = read_pts(sorted(shared_data("faces68/test").glob("*.pts"))[0])[None]
    box = np.array([[10.0, 20.0, 100.0, 100.0]])
    w = np.array([200])
    ms, mb = mirror_faces(pts, box, w, FLIP_68, annotation_offset_x=1.0, box_offset_x=0.02)
    # eye corners swap sides: the mirrored left outer corner is the original right outer corner, mirrored
    assert ms[0, 36, 0] == pytest.approx(199 - pts[0, 45, 0] + 2.0)
    back, bb = mirror_faces(ms, mb, w, FLIP_68, annotation_offset_x=1.0, box_offset_x=0.02)
    np.testing.assert_allclose(back, pts)
    np.testing.assert_allclose(bb, box)
    rng = np.random.default_rng(0)
    gt = rng.uniform(0.2, 0.8, size=(30, 68, 2))
    init = initial_shapes(gt, gt.mean(axis=0), 5, rng, 0.08, 0.05, 10.0)
    assert init.shape == (30, 5, 68, 2)
    np.testing.assert_array_equal(init[:, 0], np.broadcast_to(gt.mean(axis=0), (30, 68, 2)))
    assert not np.allclose(init[:, 1], init[:, 2])


def test_hcap_train_cli_trains_ert(tmp_path, shared_data):
    folder = shared_data("faces68/train")
    cfg = tmp_path / "ert.toml"
    cfg.write_text("regressor = \"ert\"\n[ert]\nn_stages = 1\nn_trees = 5\nn_init = 2\nn_components = 8\n")
    out = tmp_path / "m.npz"
    r = subprocess.run([sys.executable, "-m", "training.cli", "-q", "landmarks", str(folder), "--config", str(cfg),
                        "--out", str(out), "--limit", "12", "--onnx", str(tmp_path / "m.onnx")],
                       capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    from training.ert import ERTRegressor

    assert ERTRegressor.load(out).n_trees == 5 and (tmp_path / "m.onnx").is_file()
    bad = tmp_path / "bad.toml"
    bad.write_text("regressor = \"forest\"\n")
    r = subprocess.run([sys.executable, "-m", "training.cli", "-q", "landmarks", str(folder), "--config", str(bad),
                        "--out", str(out)], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 1 and "regressor" in r.stderr


def test_rare_expressions_get_more_start_shapes(shared_data):
    """The annotated training faces with closed eyes and wide-open mouths are the ones oversampled."""
    from training.augment import donor_shapes, eye_apertures, rare_shape_repeats
    from training.data import read_pts

    pts = np.stack([read_pts(p) for p in sorted(shared_data("faces68/train").glob("*.pts"))])
    rep = rare_shape_repeats(pts, 0.05, 4)
    assert set(np.unique(rep)) == {1, 4}
    assert 0.10 < (rep > 1).mean() < 0.25
    closed = eye_apertures(pts).min(axis=1) < 0.08          # eyes shut (54 of the 2012 faces)
    assert closed.sum() > 20 and np.all(rep[closed] == 4)
    io = np.linalg.norm(pts[:, 45] - pts[:, 36], axis=-1)
    wide_open = np.linalg.norm(pts[:, 66] - pts[:, 62], axis=-1) / io > 0.3
    assert wide_open.sum() > 10 and np.all(rep[wide_open] == 4)
    # the typical face (median eye aperture and mouth) is not
    typical = np.argmin(np.abs(eye_apertures(pts).min(axis=1) - np.median(eye_apertures(pts).min(axis=1))))
    assert rep[typical] == 1
    np.testing.assert_array_equal(rare_shape_repeats(pts, 0.05, 1), 1)     # 1: off

    rng = np.random.default_rng(0)
    gt = rng.uniform(0.2, 0.8, size=(30, 68, 2))
    faces = np.array([3, 3, 7])
    more = donor_shapes(gt, faces, gt.mean(axis=0), 4, rng, 0.08, 0.05, 10.0)
    assert more.shape == (3, 4, 68, 2)
    assert not np.allclose(more[0], more[1])                # each copy its own donors and jitter
    for k, f in enumerate(faces):                            # never the face's own shape (re-centred)
        own = gt[f] - gt[f].mean(axis=0)
        assert min(np.abs((more[k, j] - more[k, j].mean(axis=0)) - own).max() for j in range(4)) > 1e-3


def test_lbf_oversampling_adds_samples_only_for_rare_faces(shared_data):
    """rare_repeats = 1 is the plain fit (same samples); > 1 adds n_init starts per extra copy of a rare face."""
    from training.cli import load_training_set
    from training.lbf import LBFRegressor

    ts = load_training_set(shared_data("faces68") / "train", n_jobs=2, limit=60, progress=False)
    kw = dict(n_stages=1, n_trees=1, tree_depth=2, n_pool=8, n_candidates=20, radii=(0.3,), n_init=2,
              n_components=8, n_jobs=1, progress=False)
    plain = LBFRegressor(**kw).fit(ts.images, ts.boxes, ts.shapes)
    rare = LBFRegressor(**kw, rare_repeats=3).fit(ts.images, ts.boxes, ts.shapes)
    assert plain.n_samples_ == 60 * 2 * 2
    assert plain.n_samples_ < rare.n_samples_ <= plain.n_samples_ * 3
    assert (rare.n_samples_ - plain.n_samples_) % (2 * 2) == 0
