"""End to end: a simulated session captured, its outputs, lost frames, resume, bad input, the demo."""

from __future__ import annotations

import csv
import json
import shutil

import cv2
import numpy as np
import pytest

from hcap.capture import CaptureConfig, LandmarkTrackConfig, capture, face_frame_index
from hcap.merge import world_from_camera
from hcap.cli import main
from hcap.errors import InputError
from hcap.session import load_session
from hcap.synthetic.session import SimConfig, simulate

# The default long-focus framing (the face ~250-300 px wide) with a short take and a small depth image.
# 16 chessboard views: the long-focus framing's small board (5x4 corners) calibrates to ~1 mm from
# 16 views, ~4-6 mm from 8.
SMALL = SimConfig(seconds=1.5, offset_s=0.2, depth_size=(160, 120), n_boards=16)


def _need_parts():
    from hcap.face.landmarks import LandmarkDetector
    from hcap.face.model import BilinearFaceModel

    BilinearFaceModel.load("default")   # shipped assets: missing is a failure, not a skip
    LandmarkDetector("default")


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    _need_parts()
    out = tmp_path_factory.mktemp("cap") / "session"
    simulate(out, SMALL, progress=False)
    return out


@pytest.fixture(scope="module")
def captured(session, tmp_path_factory):
    out = tmp_path_factory.mktemp("cap") / "out"
    res = capture(session, out, CaptureConfig(compare_color_only=True), resume=False, progress=False)
    return out, res


def test_outputs_exist_and_agree(session, captured):
    from hcap.body.bvh import read_bvh
    from hcap.outputs import read_expressions_csv

    out, res = captured
    n = int(round(SMALL.seconds * SMALL.fps_kinect))
    for name in ("capture.bvh", "expressions.csv", "params.npz", "capture.glb", "report.html", "frames.csv",
                 "face_overlay.webm", "depth_overlay.webm", "expressions.json", "sync.json", "rig.json", "summary.json"):
        assert (out / name).is_file(), name
    p = res.params
    assert p["q_depth"].shape == (n, 3 + 3 * 31) and len(p["face_R"]) == n and p["blendshapes"].shape == (n, 52)
    assert read_bvh(out / "capture.bvh").num_frames == n
    tc, vals, cols = read_expressions_csv(out / "expressions.csv")
    assert len(tc) == n and cols[-9:][0] == "HeadYaw"
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") >= 4  # sync, residuals, timing, stills
    # The exported blendshapes are the fitted ones.
    jaw = cols.index("JawOpen")
    names = list(p["expression_names"])
    assert np.allclose(vals[:, jaw], p["blendshapes"][:, names.index("jawOpen")], atol=1e-6)
    # Every frame has a row in frames.csv, flagged or not: none dropped.
    rows = list(csv.DictReader(open(out / "frames.csv")))
    assert len(rows) == n
    assert [int(r["face_lost"]) for r in rows] == p["face_lost"].astype(int).tolist()


def test_capture_recovers_the_truth(session, captured):
    from hcap.synthetic.demo import evaluate

    out, res = captured
    fig = evaluate(session, out)
    assert fig["sync_error_frames"] < 0.1
    assert fig["calib_baseline_error_mm"] < 5.0
    assert fig["landmark_frames"] >= 0.5 * fig["frames"]
    # The method's claims: the face camera's head rotation beats the body's own; the depth prior beats
    # colour alone on the face's distance.
    assert fig["head_rot_error_deg_merged"] < fig["head_rot_error_deg_body_only"]
    assert fig["face_z_error_mm_depth_prior"] < fig["face_z_error_mm_color_only"]


def test_capture_tracks_the_body_offline_by_default_and_live_with_realtime(session, captured, tmp_path):
    """By default capture's body is what ``hcap body track`` (the offline passes, refinement, choice of
    pass and smoothing) makes of the same depth frames, bit for bit (capture's passes on 2 processes
    where the host has 2 cores, ``hcap body track``'s here on one); ``realtime`` keeps the live
    forward tracker's poses of the first pass (stored in both modes as ``q_depth_body_live``)."""
    from hcap.body.track import track_folder

    assert not CaptureConfig().realtime
    out, res = captured
    from hcap.camera import Rig
    from hcap.capture import fit_rig_to_images

    # the depth camera as capture used it: the calibrated rig rescaled to the depth frames' size
    rig = fit_rig_to_images(Rig.load(out / "rig.json"), SMALL.color_size, SMALL.depth_size, "rig")
    rig.depth.save(tmp_path / "depth_camera.json")
    track_folder(session / "depth", tmp_path / "depth_camera.json", tmp_path / "track", workers=1)
    tracked = np.load(tmp_path / "track" / "pose.npz")
    assert np.array_equal(res.params["q_depth_body"], tracked["q"])
    assert np.array_equal(res.params["q_depth_body_per_frame"], tracked["q_per_frame"])
    live = capture(session, tmp_path / "live", CaptureConfig(overlays=False, realtime=True), resume=False, progress=False)
    assert np.array_equal(live.params["q_depth_body"], res.params["q_depth_body_live"])
    assert not np.allclose(live.params["q_depth_body"], res.params["q_depth_body"], atol=1e-3)


@pytest.mark.slow
def test_lost_face_frames_are_flagged_and_interpolated(session, tmp_path):
    from scipy.spatial.transform import Rotation, Slerp

    # The face leaves the view between the two flashes: those face frames show an empty grey scene.
    sess = tmp_path / "session"
    shutil.copytree(session, sess)
    cap = cv2.VideoCapture(str(sess / "face.avi"))
    frames = []
    while True:
        ok, img = cap.read()
        if not ok:
            break
        frames.append(img)
    gone = range(22, 30)
    w = cv2.VideoWriter(str(sess / "face.avi"), cv2.VideoWriter_fourcc(*"MJPG"), SMALL.fps_face, SMALL.color_size)
    for i, img in enumerate(frames):
        w.write(np.full_like(img, 100) if i in gone else img)
    w.release()
    res = capture(sess, tmp_path / "out", CaptureConfig(overlays=False), resume=False, progress=False)
    p = res.params
    n = len(p["times_s"])
    no_face = np.isin(p["face_frame"], list(gone))
    assert no_face.sum() >= 6 and n == int(round(SMALL.seconds * SMALL.fps_kinect))
    assert p["landmarks_lost"][no_face].all() and p["face_lost"][no_face].all()
    # Interpolated across the gap (slerp between the fitted frames either side), flagged, never NaN.
    ok = np.flatnonzero(~p["face_lost"])
    k = np.flatnonzero(no_face)
    a, b = ok[ok < k[0]][-1], ok[ok > k[-1]][0]
    R = Rotation.from_rotvec(p["face_R"][[a, b]])
    want = Slerp([a, b], R)(k).as_rotvec()
    assert np.allclose(p["face_R"][k], want, atol=1e-6) and np.all(np.isfinite(p["face_T"]))
    rows = list(csv.DictReader(open(tmp_path / "out" / "frames.csv")))
    assert len(rows) == n and all(rows[j]["interpolated"] == "1" for j in k)


@pytest.mark.slow
def test_resume_continues_from_the_last_finished_frame(session, captured, tmp_path):
    out = tmp_path / "out"
    first = capture(session, out, CaptureConfig(overlays=False), resume=True, progress=False, max_frames=10)
    assert first.summary["resumed_from"] == 0 and len(first.params["times_s"]) == 10
    stamp = (out / ".state" / "frame_000005.npz").stat().st_mtime_ns
    # A crash between frames leaves finished frames behind; the next run picks up after them.
    res = capture(session, out, CaptureConfig(overlays=False), resume=True, progress=False, max_frames=10)
    assert res.summary["resumed_from"] == 10
    assert (out / ".state" / "frame_000005.npz").stat().st_mtime_ns == stamp
    # Changing what is captured (more frames) starts again rather than mixing runs.
    full = capture(session, out, CaptureConfig(overlays=False), resume=True, progress=False)
    assert full.summary["resumed_from"] == 0
    ref = captured[1].params
    assert np.allclose(full.params["q_depth_body"], ref["q_depth_body"], atol=1e-5)


def test_a_resumed_capture_gives_the_uninterrupted_result(tmp_path):
    """A capture stopped mid-way (the states of its later frames gone) resumes after its last finished
    frame and gives the uninterrupted run's parameters bit for bit.  At 320x240 each frame's depth
    points are drawn at random: the body's point sampling, re-seeding schedule and silhouette are in
    the frame's state (before, a resumed run's body differed by up to 0.2 rad)."""
    from dataclasses import replace

    from hcap.capture import state_path

    session = tmp_path / "session"
    simulate(session, replace(SMALL, depth_size=(320, 240)), progress=False)
    cfg = CaptureConfig(overlays=False)
    whole = capture(session, tmp_path / "whole", cfg, resume=False, progress=False, max_frames=10)
    shutil.copytree(tmp_path / "whole", tmp_path / "stopped")
    for k in range(5, 10):
        state_path(tmp_path / "stopped", k).unlink()
    res = capture(session, tmp_path / "stopped", cfg, resume=True, progress=False, max_frames=10)
    assert res.summary["resumed_from"] == 5
    assert set(res.params) == set(whole.params)
    for k, v in whole.params.items():
        v = np.asarray(v)
        if k != "frame_seconds":   # (timings)
            assert np.array_equal(np.asarray(res.params[k]), v, equal_nan=v.dtype.kind == "f"), k


@pytest.mark.slow
def test_depth_prefetch_gives_the_same_fits(session, tmp_path):
    assert CaptureConfig().prefetch_depth
    # the first pass's per-frame fits (realtime: capture reports them), the depth segmented in the
    # worker process or in turn
    res = {prefetch: capture(session, tmp_path / f"out{prefetch}", CaptureConfig(overlays=False, prefetch_depth=prefetch,
                                                                             realtime=True),
                             resume=False, progress=False, max_frames=12) for prefetch in (True, False)}
    assert np.array_equal(res[False].params["q_depth_body_per_frame"], res[True].params["q_depth_body_per_frame"])


def test_scaled_roi_search_finds_the_same_faces_and_boxes_that_fit_as_well(shared_data):
    """Re-detection searches a copy of the ROI scaled to the default face size (96 px): on real faces
    (300-W test) it finds the faces the full-resolution search finds, with boxes the landmarks fit
    from as well."""
    from hcap.capture import head_guided_tracker
    from hcap.face.landmarks import LandmarkDetector
    from training.data import read_dataset

    det = LandmarkDetector("default")
    px = LandmarkTrackConfig().roi_face_px
    found, err, widths = {0: 0, px: 0}, {0: [], px: []}, []
    for a in read_dataset(shared_data("faces68/test"))[:60]:
        img = cv2.imread(str(a.image), cv2.IMREAD_GRAYSCALE)
        roi = det.box_from_points(a.points).astype(np.float32)
        widths.append(roi[2])
        boxes = {px: head_guided_tracker(det, LandmarkTrackConfig(roi_face_px=px)).boxes_in_roi(img, roi) for px in found}
        iod = np.linalg.norm(a.points[36:42].mean(0) - a.points[42:48].mean(0))
        for px, b in boxes.items():
            found[px] += bool(b)
            if b and all(boxes.values()):
                p = np.asarray(det.fit(img, b[0])).reshape(-1, 2)
                err[px].append(np.linalg.norm(p - a.points, axis=1).mean() / iod)
    assert np.median(widths) > 1.3 * px                    # most faces are large enough to be scaled
    assert found[px] >= found[0] - 1 and found[0] >= 50
    assert np.mean(err[px]) <= 1.1 * np.mean(err[0])


def test_session_errors_name_the_file(tmp_path):
    with pytest.raises(InputError, match="session file not found"):
        load_session(tmp_path)
    (tmp_path / "session.toml").write_text('[face]\nvideo = "f.avi"\n[kinect]\ndepth = "d"\nbogus = 1\n')
    with pytest.raises(InputError, match="unknown key 'bogus'"):
        load_session(tmp_path)
    (tmp_path / "session.toml").write_text('[face]\nvideo = "f.avi"\n[kinect]\ndepth = "d"\n')
    with pytest.raises(InputError, match="f.avi: face video not found"):
        load_session(tmp_path)


def test_cli_exit_codes(tmp_path, capsys):
    assert main(["capture", str(tmp_path / "nope"), "--out", str(tmp_path / "o")]) == 1
    assert "session file not found" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["simulate"])
    assert e.value.code == 2
    assert main(["simulate", "--out", str(tmp_path / "s"), "--seconds", "-1"]) == 1


def test_world_frame_and_face_frame_mapping():
    from hcap.body.depth import FloorPlane

    up = np.array([0.0, -0.96, -0.28])
    up /= np.linalg.norm(up)
    M = world_from_camera(up, floor=FloorPlane(up, 1.2))
    assert np.allclose(M[:3, :3] @ up, [0, 1, 0]) and np.isclose(np.linalg.det(M[:3, :3]), 1.0)
    # A point on the floor has world height 0; the camera is 1.2 m above it.
    on_floor = -1.2 * up + np.array([0.3, 0.0, 0.0]) - (np.array([0.3, 0.0, 0.0]) @ up) * up
    assert abs((M @ np.append(on_floor, 1))[1]) < 1e-9 and np.isclose(M[1, 3], 1.2)

    class Clock:
        def b_to_a(self, t):
            return t + 0.5

    class Src:
        fps, timestamps = 10.0, None

        def __len__(self):
            return 20

    idx = face_frame_index(np.array([0.0, 0.04, 1.0, 1.44, 1.46]), Clock(), Src())
    assert idx.tolist() == [5, 5, 15, 19, -1]

    class Stamped(Src):
        timestamps = np.array([0.0, 0.1, 0.25, 0.3, 0.5])  # irregular times from a CSV

        def __len__(self):
            return 5

    idx = face_frame_index(np.array([-0.6, -0.45, -0.3, -0.22, -0.05, 0.2]), Clock(), Stamped())
    assert idx.tolist() == [-1, 0, 2, 3, 4, -1]


@pytest.mark.slow
def test_demo_reproduces_the_method(tmp_path):
    import time

    _need_parts()
    from hcap.synthetic.demo import SUMMARY_KEYS, run_demo

    t = time.perf_counter()
    summary = run_demo(tmp_path / "demo", progress=False)
    wall = time.perf_counter() - t
    assert set(SUMMARY_KEYS) <= set(summary)
    saved = json.loads((tmp_path / "demo" / "summary.json").read_text())
    assert saved["body_mpjpe_mm"] == summary["body_mpjpe_mm"]
    assert summary["head_rot_error_deg_merged"] < summary["head_rot_error_deg_body_only"]
    assert summary["face_z_error_mm_depth_prior"] < summary["face_z_error_mm_color_only"]
    assert summary["sync_error_frames"] < 0.1 and summary["calib_baseline_error_mm"] < 5.0
    assert summary["landmark_nme"] <= 0.05        # issue 20: landmarks on the long-focus face <= 5 % inter-ocular
    assert wall < 180, f"the demo took {wall:.0f} s (limit 180 s on 2 cores)"


def test_config_file_mirrors_the_defaults():
    from pathlib import Path

    from hcap.config import load_config

    path = Path(__file__).resolve().parents[2] / "configs" / "capture.toml"
    assert load_config(CaptureConfig, path) == CaptureConfig()
    with pytest.raises(InputError, match="unknown option"):
        load_config(CaptureConfig, None, not_an_option=1)


def test_resume_stops_at_a_corrupt_or_incomplete_state_naming_it(tmp_path, caplog):
    import logging

    from hcap.capture import STATE_KEYS, read_states, state_path

    (tmp_path / ".state").mkdir()
    (tmp_path / ".state" / "run.json").write_text(json.dumps({"signature": "sig"}))
    good = {k: np.zeros(2) for k in STATE_KEYS}
    # a body of 2 pose entries: its sequence's state (hcap.body.tracking.BodySequence.state) and no silhouette
    good.update(body_history=np.zeros((2, 2)), body_last_estimate=np.zeros((1, 2)), body_recent=np.zeros((3, 4)),
                body_sampling=np.array(json.dumps(np.random.default_rng(0).bit_generator.state)),
                body_depth_signature=np.zeros((0, 0, 0), np.float32), previous_mask=np.zeros((0, 0), bool))
    for k in range(3):
        np.savez(state_path(tmp_path, k), **good)

    def read():
        return read_states(tmp_path, 3, "sig", 2, (120, 160))

    assert len(read()) == 3
    assert set(read()[0]) == set(good)
    bad = state_path(tmp_path, 1)
    truncated = state_path(tmp_path, 0).read_bytes()[:60]
    incomplete = {k: v for k, v in good.items() if k != "q_track"}
    for write, problem in ((lambda: bad.write_bytes(truncated), "not a readable .npz"),
                           (lambda: np.savez(bad, **incomplete), "missing q_track"),
                           (lambda: np.savez(bad, **{k: v for k, v in good.items() if k != "body_recent"}),
                            "missing body_recent"),
                           (lambda: np.savez(bad, **{**good, "body_history": np.zeros(2)}), "history has shape"),
                           (lambda: np.savez(bad, **{**good, "body_sampling": np.array("{}")}), "sampling"),
                           (lambda: np.savez(bad, **{**good, "previous_mask": np.zeros((60, 160), bool)}),
                            "the saved silhouette is bool [60, 160]")):
        write()
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="hcap.capture"):
            states = read()
        assert len(states) == 1        # the frames from the unusable one on are done again
        assert any(str(bad) in r.getMessage() and problem in r.getMessage() for r in caplog.records)
