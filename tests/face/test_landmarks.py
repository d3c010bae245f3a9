"""Landmark regressor: readers, boxes, LBF training on a small real subset, ONNX parity, runtime input handling, eval.

The small-subset fit (60 real 300-W faces, 2 stages) keeps the default run fast; the shipped model
is evaluated on the whole real test set in the slow run.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from hcap.errors import InputError
from hcap.face.face_detect import (HOG_CONVENTION, BoxConvention, DlibHogFaceDetector, FallbackFaceDetector, HaarFaceDetector,
                                   box_from_landmarks, box_relative_to_landmarks, convert_box, iou, make_face_detector,
                                   match_detection)
from training.data import read_dataset, read_pts

ROOT = Path(__file__).resolve().parents[2]
DEFAULT_MODEL = ROOT / "hcap" / "assets" / "landmarks68.onnx"


# --------------------------------------------------------------------------- readers

def test_pts_is_one_based(shared_data):
    folder = shared_data("faces68/test")
    pts_file = sorted(folder.glob("*.pts"))[0]
    raw = [ln.split() for ln in pts_file.read_text().splitlines()[3:71]]
    first = np.array([float(v) for v in raw[0]])
    pts = read_pts(pts_file)
    assert pts.shape == (68, 2)
    np.testing.assert_allclose(pts[0], first - 1.0)


def test_readers_agree_across_formats(tmp_path, shared_data):
    folder = shared_data("faces68/test")
    anns = read_dataset(folder)[:3]
    # the same faces as dlib imglab XML, JSON and CSV (all 0-based)
    xml = ["<dataset><images>"]
    for a in anns:
        parts = "".join(f"<part name='{k:02d}' x='{x}' y='{y}'/>" for k, (x, y) in enumerate(a.points))
        xml.append(f"<image file='{a.image}'><box top='0' left='0' width='10' height='10'>{parts}</box></image>")
    xml.append("</images></dataset>")
    (tmp_path / "x" ).mkdir()
    (tmp_path / "x" / "faces.xml").write_text("".join(xml))
    (tmp_path / "j").mkdir()
    (tmp_path / "j" / "faces.json").write_text(json.dumps([{"image": str(a.image), "points": a.points.tolist()} for a in anns]))
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "faces.csv").write_text("image," + ",".join(f"x{k},y{k}" for k in range(68)) + "\n" + "\n".join(
        str(a.image) + "," + ",".join(repr(float(v)) for v in a.points.reshape(-1)) for a in anns))
    for sub in ("x", "j", "c"):
        got = read_dataset(tmp_path / sub)
        assert [g.image for g in got] == [a.image for a in anns]
        for g, a in zip(got, anns):
            np.testing.assert_allclose(g.points, a.points)


def test_reader_errors_name_the_file(tmp_path):
    bad = tmp_path / "a.pts"
    bad.write_text("version: 1\nn_points: 3\n{\n1 2\n3 4\n}\n")
    (tmp_path / "a.jpg").write_bytes(b"")
    with pytest.raises(InputError, match="a.pts: n_points says 3"):
        read_dataset(tmp_path)
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "c.pts").write_text("version: 1\nn_points: 1\n{\n1 2\n}\n")
    with pytest.raises(InputError, match="no image"):
        read_dataset(tmp_path / "b")
    with pytest.raises(InputError, match="no such file"):
        read_dataset(tmp_path / "missing")


# --------------------------------------------------------------------------- boxes

def test_box_convention_round_trip():
    rng = np.random.default_rng(1)
    pts = rng.uniform(50, 150, size=(68, 2))
    conv = BoxConvention(offset=(0.02, -0.15), scale=1.19)
    box = box_from_landmarks(pts, conv)
    off, sc = box_relative_to_landmarks(box, pts)
    np.testing.assert_allclose(off, conv.offset, atol=1e-12)
    assert sc == pytest.approx(conv.scale)


@pytest.mark.parametrize("kind", ["haar", "hog"])
def test_detectors_find_real_faces_and_match_annotations(shared_data, kind):
    anns = read_dataset(shared_data("faces68/test"))[:12]
    det = HaarFaceDetector() if kind == "haar" else DlibHogFaceDetector()
    matched = 0
    for a in anns:
        boxes = det.detect(cv2.imread(str(a.image), cv2.IMREAD_GRAYSCALE))
        k = match_detection(boxes, a.points)
        if k is not None:
            matched += 1
            centre = boxes[k, :2] + boxes[k, 2:] / 2
            # the box centre lies within a quarter of the face size of the landmarks' centre
            assert np.linalg.norm(centre - a.points.mean(axis=0)) < 0.25 * boxes[k, 2]
    assert matched >= 10


def _measured(kind: str, anns) -> tuple[BoxConvention, list]:
    """A detector's convention measured on faces ``anns`` (as training does), and its matched boxes (None if missed)."""
    from training.boxes import match_boxes

    det = HaarFaceDetector() if kind == "haar" else DlibHogFaceDetector()
    dets = [det.detect(cv2.imread(str(a.image), cv2.IMREAD_GRAYSCALE)) for a in anns]
    shapes = np.stack([a.points for a in anns])
    tb = match_boxes(dets, shapes, det.conv)
    return tb.convention, [tb.boxes[k] if tb.detected[k] else None for k in range(len(anns))]


def test_convert_box_maps_haar_boxes_onto_hog_boxes(shared_data):
    """A Haar box converted to the HOG convention lies where HOG put its box (real faces, both detectors)."""
    anns = read_dataset(shared_data("faces68/test"))[:40]
    haar_conv, haar = _measured("haar", anns)
    hog_conv, hog = _measured("hog", anns)
    assert hog_conv.detector.startswith("dlib-hog") and haar_conv.scale > hog_conv.scale  # Haar boxes are larger
    raw, conv = [], []
    for a, b in zip(haar, hog):
        if a is not None and b is not None:
            raw.append(iou(a, b))
            conv.append(iou(convert_box(a, haar_conv, hog_conv), b))
    assert len(conv) >= 30
    # measured on these 40 faces: median IoU 0.73 raw, 0.80 converted (the two detectors' boxes
    # relate to the landmarks with their own spread, so the conversion cannot be exact)
    assert np.median(conv) > 0.75 and np.median(conv) > np.median(raw) + 0.05, (np.median(raw), np.median(conv))
    # and back: converting twice is the identity
    box = np.array([10.0, 20.0, 100.0, 100.0])
    np.testing.assert_allclose(convert_box(convert_box(box, haar_conv, hog_conv), hog_conv, haar_conv), box, atol=1e-9)


def test_fallback_detector_takes_over_where_hog_finds_nothing(shared_data, monkeypatch):
    """A face HOG does not find (here: no upsampling, faces below ~80 px) is found by the Haar fallback, boxed in HOG's convention."""
    import hcap.face.face_detect as fd

    haar_conv = dataclasses_replace(BoxConvention(), offset=(-0.004, -0.149), scale=1.188)
    hog_conv = dataclasses_replace(HOG_CONVENTION, offset=(-0.012, -0.099), scale=1.076)
    a = read_dataset(shared_data("faces68/test"))[0]
    gray = cv2.imread(str(a.image), cv2.IMREAD_GRAYSCALE)
    small = cv2.resize(gray, None, fx=0.25, fy=0.25, interpolation=cv2.INTER_AREA)
    pts = a.points * 0.25
    assert len(DlibHogFaceDetector(hog_conv, retry_upsample=False).detect(small)) == 0
    # (with its upsampling pass HOG finds this face itself: test_landmark_tracking.py)
    assert len(DlibHogFaceDetector(hog_conv).detect(small)) == 1
    det = make_face_detector(hog_conv, haar_conv)
    assert isinstance(det, FallbackFaceDetector)
    det.primary.retry_upsample = False        # the case of a face HOG does not find
    boxes = det.detect(small)
    raw = HaarFaceDetector(haar_conv).detect(small)
    assert len(boxes) == len(raw) >= 1
    k = match_detection(boxes, pts, hog_conv)
    assert k is not None
    np.testing.assert_allclose(boxes[k], convert_box(raw[k], haar_conv, hog_conv))
    # where HOG finds the face, its own box is returned
    full = det.detect(gray)
    np.testing.assert_array_equal(full, DlibHogFaceDetector(hog_conv).detect(gray))
    # without dlib: the fallback alone, converted (and a HOG model without a fallback is an error)
    monkeypatch.setattr(fd, "dlib_available", lambda: False)
    alone = make_face_detector(hog_conv, haar_conv)
    np.testing.assert_allclose(alone.detect(small), boxes)
    with pytest.raises(RuntimeError, match="dlib-bin"):
        make_face_detector(hog_conv)


def dataclasses_replace(obj, **kw):
    import dataclasses

    return dataclasses.replace(obj, **kw)


# --------------------------------------------------------------------------- training + export

@pytest.fixture(scope="module")
def small_model(tmp_path_factory, shared_data):
    """An LBF cascade fitted on 150 real training faces (3 small stages): fast, but it must learn."""
    from training.cli import load_training_set
    from training.lbf import LBFRegressor

    data = shared_data("faces68")
    ts = load_training_set(data / "train", n_jobs=2, limit=150, progress=False)
    model = LBFRegressor(n_stages=3, n_trees=3, tree_depth=4, n_pool=24, n_candidates=120, radii=(0.3, 0.2, 0.12),
                         n_init=3, ridge_alpha=2.0, n_components=24, n_jobs=2, progress=False, seed=3)
    model.fit(ts.images, ts.boxes, ts.shapes, box_offset_x=ts.convention.offset[0])
    model.metadata_ = {**ts.box_metadata(), "training_set": {"name": "150 faces of faces68/train"}}
    path = tmp_path_factory.mktemp("lbf") / "small.npz"
    model.save(path, **model.metadata_)
    return model, ts, path


def test_lbf_improves_on_the_mean_shape_on_unseen_faces(small_model):
    from hcap.face.landmarks import nme
    from training.cli import load_training_set
    from training.lbf import denormalise_shapes
    from hcap._shared import shared_data_dir

    model, _, _ = small_model
    test = load_training_set(shared_data_dir() / "faces68" / "test", limit=40, progress=False)
    pred = model.predict(test.images, test.boxes)
    start = denormalise_shapes(np.broadcast_to(model.mean_shape_, pred.shape), test.boxes)
    e_pred = nme(pred, test.shapes).mean()
    e_start = nme(start, test.shapes).mean()
    assert e_pred < 0.8 * e_start, (e_pred, e_start)


def test_fit_is_reproducible_and_npz_round_trips(small_model):
    from training.lbf import LBFRegressor

    model, ts, path = small_model
    with np.load(path, allow_pickle=False) as z:  # no pickle needed to read it
        assert "meta_json" in z
    loaded = LBFRegressor.load(path)
    imgs, boxes = ts.images[:5], ts.boxes[:5]
    np.testing.assert_array_equal(loaded.predict(imgs, boxes), model.predict(imgs, boxes))
    again = LBFRegressor(**{**model.get_params(), "n_jobs": 1}).fit(ts.images, ts.boxes, ts.shapes,
                                                                    box_offset_x=ts.convention.offset[0])
    np.testing.assert_array_equal(again.predict(imgs, boxes), model.predict(imgs, boxes))


def test_onnx_matches_native_predictor(small_model, tmp_path):
    from export.onnx_cascade import export_onnx
    from hcap.face.landmarks import LandmarkDetector

    model, ts, _ = small_model
    onnx_path = tmp_path / "small.onnx"
    export_onnx(model, onnx_path)
    det = LandmarkDetector(onnx_path)
    # single calls, and one batched call over images of different sizes
    native = model.predict(ts.images[:20], ts.boxes[:20].astype(np.float32).astype(np.float64))
    single = np.stack([det.fit(ts.images[k], ts.boxes[k:k + 1])[0] for k in range(20)])
    np.testing.assert_allclose(single, native, atol=1e-3)
    batched = np.concatenate(det.fit_batch(ts.images[:20], [ts.boxes[k:k + 1] for k in range(20)]))
    np.testing.assert_allclose(batched, native, atol=1e-3)
    assert det.metadata["box_convention"]["scale"] == pytest.approx(ts.convention.scale)
    # the model's detector is the one it was trained with (HOG), with the Haar fallback behind it
    assert ts.convention.kind == "dlib-hog" and ts.fallback_convention.kind == "opencv-haar"
    assert isinstance(det.detector, DlibHogFaceDetector) and det.detector.conv == ts.convention
    # the Haar fallback only when asked (it boxes textures as faces: test_landmark_tracking.py)
    chained = LandmarkDetector(onnx_path, haar_fallback=True)
    assert isinstance(chained.detector, FallbackFaceDetector) and chained.detector.conv == ts.convention
    assert chained.detector.fallback.conv == ts.fallback_convention


def test_float32_pool_geometry_rounds_as_onnxruntime():
    """The numpy twin of the graph's float32 pool coordinates rounds every value as onnxruntime does.

    Independent reference: a one-node MatMul graph run by onnxruntime itself, (B, 2, 2) x (2, L*P)
    float32 as in each stage, against the twin's arithmetic; and the twin's pixels against the
    float64 training geometry (they may differ only where a coordinate lies within float32
    rounding of a pixel boundary).
    """
    import onnxruntime as ort
    from onnx import TensorProto, helper, numpy_helper

    from training.lbf import nearest_pixel_index, pool_coords_f32, pool_pixel_coords, pool_pixel_index_f32

    rng = np.random.default_rng(5)
    n, n_points, n_pool = 32, 68, 48
    offsets = rng.uniform(-0.3, 0.3, (2, n_points, n_pool))
    graph = helper.make_graph([helper.make_node("MatMul", ["R", "off"], ["y"])], "g",
                              [helper.make_tensor_value_info("R", TensorProto.FLOAT, ["B", 2, 2])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)],
                              [numpy_helper.from_array(offsets.reshape(2, -1).astype(np.float32), "off")])
    m = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    m.ir_version = 9
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    sess = ort.InferenceSession(m.SerializeToString(), opts, providers=["CPUExecutionProvider"])
    shapes = rng.uniform(0.1, 0.9, (n, n_points, 2))
    a, b = rng.uniform(0.8, 1.2, n), rng.uniform(-0.3, 0.3, n)
    boxes = np.column_stack([rng.uniform(-50, 200, (n, 2)), rng.uniform(40, 400, (n, 2))])
    r = np.stack([np.column_stack([a * boxes[:, 2], -b * boxes[:, 2]]), np.column_stack([b * boxes[:, 3], a * boxes[:, 3]])], axis=1)
    ro = sess.run(None, {"R": r.astype(np.float32)})[0].reshape(n, 2, n_points, n_pool)
    x32, y32 = pool_coords_f32(shapes, offsets, a, b, boxes)
    for k, coords in ((0, x32), (1, y32)):  # bit for bit: the same float32 values
        centre = (shapes[:, :, k] * boxes[:, 2 + k, None] + (boxes[:, k, None] + 0.5)).astype(np.float32)[..., None]
        np.testing.assert_array_equal(coords, ro[:, k] + centre)
    big = np.full(n, 10 ** 6)
    xi, yi = pool_pixel_index_f32(shapes, offsets, a, b, boxes, big, big)
    np.testing.assert_array_equal(xi, np.maximum(x32, 0).astype(np.int64))
    # against the float64 geometry of training: the same pixels but for float32 rounding at boundaries
    x, y = pool_pixel_coords(shapes, offsets, a, b, boxes)
    x64, y64 = nearest_pixel_index(x, y, big[:, None, None], big[:, None, None])
    assert (x64 != xi).mean() < 1e-3 and (y64 != yi).mean() < 1e-3
    assert np.abs(x64 - xi).max() <= 1 and np.abs(y64 - yi).max() <= 1


def test_landmarks_config_file_is_the_dataclass_defaults():
    from hcap.config import load_config
    from training.cli import LandmarksConfig

    assert load_config(LandmarksConfig, ROOT / "configs" / "landmarks.toml") == LandmarksConfig()


def test_hcap_train_cli_writes_a_model(tmp_path, shared_data):
    folder = shared_data("faces68/train")
    cfg = tmp_path / "lbf.toml"
    cfg.write_text("regressor = \"lbf\"\n[lbf]\nn_stages = 1\nn_trees = 2\ntree_depth = 3\nn_pool = 12\nn_candidates = 30\nradii = [0.3]\n"
                   "n_init = 2\nn_components = 8\n")
    out = tmp_path / "m.npz"
    r = subprocess.run([sys.executable, "-m", "training.cli", "-q", "landmarks", str(folder), "--config", str(cfg),
                        "--out", str(out), "--limit", "12", "--onnx", str(tmp_path / "m.onnx")],
                       capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert out.is_file() and (tmp_path / "m.onnx").is_file()
    bad = tmp_path / "bad.toml"
    bad.write_text("[lbf]\nn_stagez = 1\n")
    r = subprocess.run([sys.executable, "-m", "training.cli", "-q", "landmarks", str(folder), "--config", str(bad),
                        "--out", str(out)], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 1 and "unknown option 'lbf.n_stagez'" in r.stderr


# --------------------------------------------------------------------------- runtime input handling

@pytest.fixture(scope="module")
def detector(small_model, tmp_path_factory):
    from export.onnx_cascade import export_onnx
    from hcap.face.landmarks import LandmarkDetector

    path = tmp_path_factory.mktemp("onnx") / "m.onnx"
    export_onnx(small_model[0], path)
    return LandmarkDetector(path)


def test_runtime_image_kinds_give_the_same_points(detector, shared_data):
    path = sorted(shared_data("faces68/test").glob("*.jpg"))[0]
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    gray = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    box = detector.detect_faces(gray)[:1]
    assert len(box) == 1
    ref = detector.fit(gray, box)
    from_file = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)  # files are decoded to grey directly
    np.testing.assert_array_equal(detector.fit(path, box), detector.fit(from_file, box))
    np.testing.assert_array_equal(detector.fit(bgr, box), ref)                      # BGR
    bgra = cv2.cvtColor(bgr, cv2.COLOR_BGR2BGRA)
    np.testing.assert_array_equal(detector.fit(bgra, box), ref)                     # BGRA
    np.testing.assert_array_equal(detector.fit(gray.astype(np.uint16) * 257, box), ref)  # 16-bit
    np.testing.assert_array_equal(detector.fit(gray[..., None], box), ref)          # (H, W, 1)


def test_runtime_bad_inputs_are_input_errors(detector, tmp_path):
    from hcap.face.landmarks import to_gray_u8

    broken = tmp_path / "broken.jpg"
    broken.write_bytes(b"not a jpeg")
    with pytest.raises(InputError, match="broken.jpg: cannot decode"):
        detector.detect(broken)
    with pytest.raises(InputError, match="not found"):
        detector.detect(tmp_path / "none.png")
    img = np.zeros((100, 120), np.uint8)
    with pytest.raises(InputError, match="outside the 120x100 image"):
        detector.fit(img, [[500, 500, 50, 50]])
    with pytest.raises(InputError, match="smaller than"):
        detector.fit(img, [[10, 10, 8, 8]])
    with pytest.raises(InputError, match="finite"):
        detector.fit(img, [[np.nan, 10, 50, 50]])
    with pytest.raises(InputError, match="shape"):
        to_gray_u8(np.zeros((4, 4, 2), np.uint8))
    with pytest.raises(InputError, match="unsupported pixel type"):
        to_gray_u8(np.zeros((4, 4), np.int32))
    # a box half outside the image is fine (border pixels are clamped) and gives finite points
    pts = detector.fit(img, [[-40, -40, 80, 80]])
    assert np.isfinite(pts).all()
    # no face: empty results, not an error
    faces = detector.detect(img)
    assert len(faces) == 0 and faces.points.shape == (0, detector.n_points, 2)


def test_flip_average_is_mirror_symmetric(small_model, tmp_path, shared_data):
    """Averaging with the mirrored run makes the result exactly equivariant under mirroring."""
    from export.onnx_cascade import export_onnx
    from hcap.face.landmarks import FLIP_68, LandmarkDetector

    path = tmp_path / "m.onnx"
    export_onnx(small_model[0], path)
    det = LandmarkDetector(path, flip_average=True)
    gray = cv2.imread(str(sorted(shared_data("faces68/test").glob("*.jpg"))[2]), cv2.IMREAD_GRAYSCALE)
    w = gray.shape[1]
    box = np.array([[90.0, 70.0, 200.0, 200.0]])
    pts = det.fit(gray, box)[0]
    mbox = box.copy()
    mbox[0, 0] = w - (box[0, 0] + box[0, 2]) + 2 * det.convention.offset[0] * box[0, 2]
    mpts = det.fit(np.ascontiguousarray(gray[:, ::-1]), mbox)[0]
    back = mpts[FLIP_68].copy()
    back[:, 0] = (w - 1 + 2 * det.annotation_offset(box[0, 2])) - back[:, 0]   # the model's mirror convention
    # equivariant up to the detector's own asymmetry (a shift of the mirrored box by 2 offsets)
    np.testing.assert_allclose(back, pts, atol=1e-3)
    plain = LandmarkDetector(path).fit(gray, box)[0]
    assert np.abs(plain - pts).max() > 0.01  # the averaging did something


@pytest.fixture(scope="module")
def default_detector():
    from hcap.face.landmarks import LandmarkDetector

    return LandmarkDetector("default")   # a shipped asset: missing is a failure, not a skip


def test_tracker_follows_a_shifted_face_without_redetecting(default_detector, shared_data):
    from hcap.face.tracking import LandmarkTracker

    detector = default_detector

    path = sorted(shared_data("faces68/test").glob("*.jpg"))[1]
    gray = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    tracker = LandmarkTracker(detector)
    first = tracker.update(gray)
    assert first.redetected and first.points is not None and not first.lost
    shifted = np.roll(gray, 4, axis=1)
    second = tracker.update(shifted)
    assert not second.redetected
    # the face moved 4 px right: the tracked (raw) shape moves with it (mean over the 68 points)
    shift = (second.raw_points - first.raw_points).mean(axis=0)
    assert abs(shift[0] - 4.0) < 1.5 and abs(shift[1]) < 1.5, shift
    # periodic re-detection on a blank frame finds no face and drops the track
    tracker.redetect_every = 1
    lost = tracker.update(np.zeros_like(gray))
    assert lost.redetected and lost.points is None and lost.lost and lost.reason


def test_shape_residual_separates_faces_from_noise(shared_data):
    from hcap.face.landmarks import shape_residual

    shapes = np.stack([a.points for a in read_dataset(shared_data("faces68/test"))])
    mean = shapes.mean(axis=0)
    real = shape_residual(shapes, mean)
    noise = shape_residual(np.random.default_rng(0).uniform(0, 200, size=(200, 68, 2)), mean)
    assert real.max() < 0.45 < noise.min()


# --------------------------------------------------------------------------- shipped model

@pytest.mark.slow
def test_shipped_model_on_real_test_set(shared_data, tmp_path):
    if not DEFAULT_MODEL.is_file():
        pytest.fail(f"{DEFAULT_MODEL} missing: run scripts/build_landmarks_default.py")
    out = tmp_path / "eval.json"
    r = subprocess.run([sys.executable, "-m", "hcap", "landmarks", "eval", str(shared_data("faces68/test")),
                        "--model", "default", "--out", str(out), "--plot", str(tmp_path / "ced.png")],
                       capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    res = json.loads(out.read_text())
    assert res["faces"] == 224
    assert res["detected"] >= 210
    for key in ("nme_interpupil", "nme_interocular", "auc_08", "failure_08", "failure_10", "ms_per_face"):
        assert key in res
    # the figure in the model's own metadata is what the shipped model measures
    from hcap.face.landmarks import read_model_metadata

    meta = read_model_metadata(DEFAULT_MODEL)
    assert res["nme_interpupil"] == pytest.approx(meta["test_set"]["nme_interpupil"], abs=1e-6)
    assert res["nme_interpupil"] < 6.0   # far better than the mean shape (~12 %); target is 3.5 (see docs)
    assert (tmp_path / "ced.png").stat().st_size > 1000


def test_shipped_model_exists_and_is_small():
    assert DEFAULT_MODEL.is_file() and DEFAULT_MODEL.stat().st_size < 30e6
