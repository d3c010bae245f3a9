"""The landmark tracker on the real talking-face video, detection on small faces and depth images, one output format.

Real data: ``real/talking_face_video/franck.mp4`` (FGNet talking face), ``faces68/test``, every depth
image in shared.  The benchmark (benchmarks/bench_landmarks.py) measures the full figures.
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
def detector():
    from hcap.face.landmarks import LandmarkDetector

    return LandmarkDetector("default")


@pytest.fixture(scope="module")
def video_frames(shared_data):
    cap = cv2.VideoCapture(str(shared_data("real/talking_face_video/franck.mp4")))
    frames = []
    while len(frames) < 200:
        ok, img = cap.read()
        assert ok
        frames.append(img)
    cap.release()
    return frames


def test_tracker_follows_the_real_video_and_smoothing_lowers_jitter(detector, video_frames):
    from hcap.face.tracking import LandmarkTracker, landmark_jitter

    runs = {}
    for smooth in (True, False):
        tracker = LandmarkTracker(detector, smoothing=smooth)
        res = [tracker.update(f) for f in video_frames]
        assert sum(not r.lost for r in res) >= 0.99 * len(res)
        assert sum(r.redetected for r in res) <= 3          # tracked, not re-detected every frame
        assert all(0.0 < r.score <= 1.0 for r in res if not r.lost)
        runs[smooth] = np.stack([r.points for r in res])
    j_smooth, j_raw = np.median(landmark_jitter(runs[True])), np.median(landmark_jitter(runs[False]))
    assert j_smooth < 0.7 * j_raw, (j_smooth, j_raw)
    # smoothing must not drag the points away from the cascade's: within 3 % of the eye distance
    iod = np.linalg.norm(runs[False][:, 36] - runs[False][:, 45], axis=1)
    lag = np.linalg.norm(runs[True] - runs[False], axis=2).mean(axis=1) / iod
    assert np.median(lag) < 0.03, np.median(lag)


def test_tracking_from_the_mean_shape_stays_with_the_face_as_detection_sees_it(detector, video_frames):
    """Each frame's cascade starts from the mean shape under the previous shape's similarity: the
    shape follows what a fresh detection of the frame finds; started from the previous shape, it
    locks into its own past errors (a mouth left open) and drifts away."""
    from hcap.face.tracking import LandmarkTracker

    fresh = np.stack([detector.detect(f).points[0] for f in video_frames])
    iod = np.linalg.norm(fresh[:, 36] - fresh[:, 45], axis=1)
    off = {}
    for mode in ("aligned", "mean", "previous"):
        tracker = LandmarkTracker(detector, smoothing=False, track_start=mode)
        raw = np.stack([tracker.update(f).raw_points for f in video_frames])
        off[mode] = float(np.median(np.linalg.norm(raw - fresh, axis=2).mean(axis=1) / iod))
    assert off["aligned"] < 0.025 and off["mean"] < 0.025, off          # measured 0.014 (200 frames)
    assert off["previous"] > 2 * max(off["aligned"], off["mean"]), off
    with pytest.raises(ValueError, match="track_start"):
        LandmarkTracker(detector, track_start="last")


def test_flip_averaged_tracking_lowers_the_raw_jitter(detector, video_frames):
    from hcap.face.tracking import LandmarkTracker, landmark_jitter

    jit = {}
    for flip in (False, True):
        tracker = LandmarkTracker(detector, smoothing=False, flip_average=flip)
        jit[flip] = float(np.median(landmark_jitter(np.stack([tracker.update(f).raw_points for f in video_frames]))))
    assert jit[True] < 0.85 * jit[False], jit


def test_tracker_hint_accepts_the_right_place_and_rejects_a_wrong_one(detector, video_frames):
    from hcap.face.tracking import LandmarkTracker

    first = LandmarkTracker(detector).update(video_frames[0])
    assert not first.lost
    good = detector.box_from_points(first.raw_points)
    # capture's settings: no search of the whole image, the hint's region only
    tracker = LandmarkTracker(detector, max_residual=0.25, min_contrast=8.0, detect_without_hint=False, smoothing=False)
    r = tracker.update(video_frames[1], hint=good)
    assert not r.lost and r.redetected
    assert np.linalg.norm(r.points.mean(0) - first.raw_points.mean(0)) < 5
    r2 = tracker.update(video_frames[2], hint=good)
    assert not r2.lost and not r2.redetected
    far = np.array([2.0, 2.0, 0.6 * good[2], 0.6 * good[3]], np.float32)   # top-left corner, smaller
    r3 = tracker.update(video_frames[3], hint=far)
    # the real face is not where the hint says: never returned (capture then tries the hint box itself)
    assert r3.redetected
    assert r3.lost or np.linalg.norm(r3.raw_points.mean(0) - first.raw_points.mean(0)) > good[2] / 2
    _, res = tracker.check(first.raw_points, cv2.cvtColor(video_frames[0], cv2.COLOR_BGR2GRAY),
                           np.array([[far[0], far[1]], [far[0] + far[2], far[1] + far[3]]]))
    assert _ == "away from the hint"
    # a resumed tracker goes on exactly as the running one
    again = LandmarkTracker(detector, max_residual=0.25, min_contrast=8.0, detect_without_hint=False, smoothing=False)
    tracker.reset()
    tracker.update(video_frames[1], hint=good)
    again.set_state(tracker.state())
    np.testing.assert_array_equal(again.update(video_frames[2]).raw_points, tracker.update(video_frames[2]).raw_points)
    # a tracked face on a blank frame is lost for its contrast; then, without a hint and without
    # the whole-image search, it stays lost
    assert tracker.update(np.zeros_like(video_frames[4])).reason == "low contrast"
    assert tracker.update(video_frames[4]).reason == "no face found"


def test_small_faces_are_found_with_the_upsampling_pass(detector, shared_data):
    from hcap.face.face_detect import RETRY_THRESHOLD, match_detection
    from hcap.face.landmarks import nme
    from training.data import read_dataset

    anns = read_dataset(shared_data("faces68/test"))[:40]
    found, errs = 0, []
    for a in anns:
        g = cv2.imread(str(a.image), cv2.IMREAD_GRAYSCALE)
        s = 20.0 / np.linalg.norm(a.points[36] - a.points[45])
        small = cv2.resize(g, (round(g.shape[1] * s), round(g.shape[0] * s)), interpolation=cv2.INTER_AREA)
        pts = (a.points + 0.5) * [small.shape[1] / g.shape[1], small.shape[0] / g.shape[0]] - 0.5
        faces = detector.detect(small)
        k = match_detection(faces.boxes, pts, detector.convention)
        if k is not None:
            found += 1
            errs.append(nme(faces.points[k][None], pts[None])[0])
            assert faces.scores[k] > RETRY_THRESHOLD   # HOG's SVM margin, above the upsampled pass's threshold
    assert found >= 0.9 * len(anns), found
    assert np.mean(errs) < 0.10, np.mean(errs)


def test_small_faces_gain_from_flip_averaging_at_their_scale(detector, shared_data):
    """Faces under FLIP_BELOW_PX are fitted flip-averaged, the annotations' offset scaled to the face:
    lower error than without (and than with the offset in training-scale pixels)."""
    from hcap.face.face_detect import match_detection
    from hcap.face.landmarks import LandmarkDetector, nme
    from training.data import read_dataset

    plain = LandmarkDetector("default", flip_below_px=0)
    fixed = LandmarkDetector("default", flip_below_px=1e9)
    # the former mirror: the offset in training-scale pixels whatever the face's size
    fixed.annotation_offset = lambda w: np.full(np.shape(w), fixed.annotation_offset_x)
    errs = {"default": [], "plain": [], "fixed": []}
    for a in read_dataset(shared_data("faces68/test"))[:60]:
        g = cv2.imread(str(a.image), cv2.IMREAD_GRAYSCALE)
        s = 32.0 / np.linalg.norm(a.points[36] - a.points[45])
        small = cv2.resize(g, (round(g.shape[1] * s), round(g.shape[0] * s)), interpolation=cv2.INTER_AREA)
        pts = (a.points + 0.5) * [small.shape[1] / g.shape[1], small.shape[0] / g.shape[0]] - 0.5
        boxes = detector.detect_faces(small)
        k = match_detection(boxes, pts, detector.convention)
        if k is None:
            continue
        box = boxes[k:k + 1]
        assert box[0, 2] < detector.flip_below_px
        for name, det in (("default", detector), ("plain", plain), ("fixed", fixed)):
            errs[name].append(float(nme(det.fit(small, box), pts[None])[0]))
    m = {k: float(np.mean(v)) for k, v in errs.items()}
    assert len(errs["default"]) >= 55, len(errs["default"])
    assert m["default"] < m["plain"] - 0.001 and m["default"] < m["fixed"] - 0.002, m


def test_restarted_multi_start_fit_is_more_accurate(shared_data):
    from hcap.face.face_detect import match_detection
    from hcap.face.landmarks import LandmarkDetector, nme
    from training.data import read_dataset

    fast, accurate = LandmarkDetector("default"), LandmarkDetector("default", flip_average=True, n_starts=5, restarts=1)
    e_fast, e_acc = [], []
    for a in read_dataset(shared_data("faces68/test"))[:60]:
        g = cv2.imread(str(a.image), cv2.IMREAD_GRAYSCALE)
        boxes = fast.detect_faces(g)
        k = match_detection(boxes, a.points, fast.convention)
        if k is not None:
            e_fast.append(float(nme(fast.fit(g, boxes[k:k + 1]), a.points[None])[0]))
            e_acc.append(float(nme(accurate.fit(g, boxes[k:k + 1]), a.points[None])[0]))
    assert len(e_fast) >= 55
    assert np.mean(e_acc) < np.mean(e_fast) - 0.003, (np.mean(e_acc), np.mean(e_fast))
    with pytest.raises(ValueError, match="n_starts"):
        LandmarkDetector("default", n_starts=0)


def _depth_images(shared_data, every: int):
    root = shared_data("depth")
    files = sorted(root.rglob("*.png")) + sorted(root.rglob("*.tif*"))
    files += sorted(shared_data("real/person_turntable_kinect/frames").glob("*depth*"))[::every]
    out = []
    for f in files:
        im = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        if im is not None and im.dtype == np.uint16 and im.ndim == 2:
            out.append((f, im))
    assert len(out) >= 5
    return out


def _no_face_on_depth(detector, images):
    for f, im in images:
        d = im.astype(np.float64)
        v = d[d > 0]
        lo, hi = (np.percentile(v, 1), np.percentile(v, 99)) if v.size else (0.0, 1.0)
        stretched = np.clip((d - lo) / max(hi - lo, 1.0) * 255, 0, 255).astype(np.uint8)
        for view in (stretched, (im // 257).astype(np.uint8)):
            assert len(detector.detect_faces(view)) == 0, f


def test_no_false_face_on_depth_images(detector, shared_data):
    _no_face_on_depth(detector, _depth_images(shared_data, every=25))


@pytest.mark.slow
def test_no_false_face_on_any_depth_image(detector, shared_data):
    _no_face_on_depth(detector, _depth_images(shared_data, every=1))


def test_no_false_face_on_the_kinect_object_frames(detector, shared_data):
    frames = [f for f in sorted(shared_data("depth/kinect_v1_objects").iterdir())
              if (im := cv2.imread(str(f), cv2.IMREAD_UNCHANGED)) is not None and im.dtype == np.uint8]
    assert frames
    for f in frames:
        assert len(detector.detect_faces(cv2.imread(str(f), cv2.IMREAD_GRAYSCALE))) == 0, f


def _hcap(*args):
    return subprocess.run([sys.executable, "-m", "hcap", *map(str, args)], capture_output=True, text=True, cwd=ROOT)


def test_landmarks_detect_refuses_a_depth_map(tmp_path, shared_data):
    depth = shared_data("depth/kinect_v1_five_people/five_people_depth_mm.png")
    r = _hcap("landmarks", "detect", depth, "--out", tmp_path / "p.json")
    assert r.returncode == 1 and str(depth) in r.stderr and "depth map" in r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "p.json").exists()


def test_detect_output_feeds_face_fit(tmp_path, shared_data):
    images = sorted(shared_data("faces68/test").glob("*.jpg"))[:3]
    out = tmp_path / "points.json"
    r = _hcap("landmarks", "detect", *images, "--out", out)
    assert r.returncode == 0, r.stderr
    doc = json.loads(out.read_text())
    assert doc["format"] == "hcap-landmarks" and all(f["score"] > 0 for im in doc["images"] for f in im["faces"])
    fit = tmp_path / "fit.json"
    r = _hcap("face", "fit", "--landmarks", out, "--focal", "1000", "--out", fit)
    assert r.returncode == 0, r.stderr
    frames = json.loads(fit.read_text())["frames"]
    assert len(frames) == sum(bool(im["faces"]) for im in doc["images"]) >= 2
    assert all(f["rmse_px"] < 8.0 for f in frames)


def test_landmarks_track_writes_the_same_format(tmp_path, shared_data):
    from hcap.face.landmarks import read_landmarks_output

    out = tmp_path / "track.json"
    r = _hcap("landmarks", "track", shared_data("real/talking_face_video/franck.mp4"), "--frames", 30, "--out", out)
    assert r.returncode == 0, r.stderr
    entries = read_landmarks_output(out)
    assert len(entries) >= 29 and entries[0].points.shape == (68, 2) and entries[0].width == 360
    r = _hcap("landmarks", "track", tmp_path / "missing.mp4", "--out", out)
    assert r.returncode == 1 and "missing.mp4" in r.stderr
