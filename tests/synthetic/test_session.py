"""Synthetic sessions: layout, and the truth checked against independent measurements of the renders."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from hcap.synthetic.session import SimConfig, board_image, flash_light, simulate

# The default long-focus framing (the face ~250-300 px wide) with a short take and a small depth image;
# the head turns faster than the demo's (yaw period 1.2 s), so the flashes light a moving face.
SMALL = SimConfig(seconds=1.5, offset_s=0.2, depth_size=(160, 120), n_boards=8, head_yaw_period_s=1.2,
                  flashes_s=(0.25, 1.1))


def face_model_or_skip():
    from hcap.face.model import BilinearFaceModel

    return BilinearFaceModel.load("default")   # a shipped asset: missing is a failure, not a skip


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    model = face_model_or_skip()
    out = tmp_path_factory.mktemp("sim") / "session"
    summary = simulate(out, SMALL, face=model, progress=False)
    with np.load(out / "truth.npz", allow_pickle=False) as z:
        truth = {k: z[k] for k in z.files}
    return out, summary, truth, model


def _frames(path):
    cap = cv2.VideoCapture(str(path))
    out = []
    while True:
        ok, img = cap.read()
        if not ok:
            break
        out.append(img)
    return out


def test_layout_and_session_file(session):
    from hcap.session import load_session

    out, summary, truth, _ = session
    s = load_session(out)
    assert s.face_video.is_file() and s.kinect_color.is_file() and s.depth.is_dir()
    assert len(s.calib_color) == len(s.calib_depth) == SMALL.n_boards
    n_k = int(round(SMALL.seconds * SMALL.fps_kinect))
    assert len(list(s.depth.glob("*.png"))) == n_k == summary["kinect_frames"] == len(truth["q_depth"])
    assert len(_frames(s.face_video)) == summary["face_frames"] == len(truth["face_R"])
    assert s.board == SMALL.board and s.square_m == SMALL.square_m


def test_depth_shows_the_true_body(session):
    from hcap.body.depth import segment_person
    from hcap.camera import Camera

    out, _, truth, _ = session
    cam = Camera(truth["K_depth"], size=tuple(truth["depth_size"]))
    raw = cv2.imread(str(out / "depth" / "000010.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16
    seg = segment_person(raw, cam)
    head = truth["joints_depth"][10, list(truth["joint_names"]).index("Head")]
    # The depth head centre lies within a head's size of the true head joint.
    assert np.linalg.norm(seg.head_center - head) < 0.15
    # The person's points lie on the true surface: their median depth matches the root's within 0.3 m.
    assert abs(float(np.median(seg.points[:, 2])) - truth["joints_depth"][10, 0, 2]) < 0.3


def test_face_truth_matches_the_model_and_the_image(session):
    out, _, truth, model = session
    from hcap.camera import Camera

    cam = Camera(truth["K_color"], size=tuple(truth["color_size"]))
    f = 20
    # Independent re-projection of the model's landmarks at the true pose and weights.
    with torch.no_grad():
        L = model.landmarks(torch.from_numpy(truth["w_id"]).float()[None],
                            torch.from_numpy(truth["w_exp"][f]).float()[None])[0].double().numpy()
    uv = cam.project(L @ truth["face_R"][f].T + truth["face_T"][f])
    assert np.abs(uv - truth["landmarks_2d"][f]).max() < 1e-3
    # The rendered face covers its landmarks: inside their hull the image differs from the background.
    frames = _frames(out / "face.avi")
    img = frames[f].astype(np.float32)
    hull = cv2.convexHull(uv.astype(np.int32))
    mask = np.zeros(img.shape[:2], np.uint8)
    cv2.fillConvexPoly(mask, hull, 1)
    # The blendshape truth decodes back through the model's own factor.
    bs = model.blendshape_weights(torch.from_numpy(truth["w_exp"]).float()).double().numpy()
    assert np.abs(bs - truth["blendshapes"]).max() < 1e-3
    assert mask.sum() > 500
    # Skin is brighter in red than blue (BGR): the face, not the grey wall, is inside the hull.
    inside = img[mask.astype(bool)]
    assert inside[:, 2].mean() > inside[:, 0].mean() + 20


def test_flashes_light_both_streams_at_the_true_times(session):
    out, _, truth, _ = session
    for name, fps, onsets in (("face.avi", SMALL.fps_face, truth["flashes_face_s"]),
                              ("kinect_color.avi", SMALL.fps_kinect, truth["flashes_kinect_s"])):
        means = np.array([f.mean() for f in _frames(out / name)])
        lit = np.array([flash_light(i / fps, 1 / fps, onsets) for i in range(len(means))])
        assert lit.max() == pytest.approx(1.0)
        # Fully lit frames are far brighter than unlit ones; brightness rises with the lit share.
        assert means[lit > 0.99].min() > means[lit == 0].max() + 10
        assert np.corrcoef(lit, means)[0, 1] > 0.9


def test_chessboards_are_found_where_the_truth_puts_them(session):
    from hcap.calib import Chessboard, find_corners
    from hcap.synthetic.chessboard import project_corners
    from hcap.camera import Camera

    out, _, truth, _ = session
    board = Chessboard(*SMALL.board, SMALL.square_m)
    cams = {"color": (Camera(truth["K_color"], size=tuple(truth["color_size"])), np.eye(4)),
            "kinect": (Camera(truth["K_kinect640"], size=(640, 480)), truth["depth_from_color"])}
    for sub, (cam, M) in cams.items():
        for i in range(SMALL.n_boards):
            img = cv2.imread(str(out / "calib" / sub / f"view_{i:02d}.png"), cv2.IMREAD_GRAYSCALE)
            corners = find_corners(img, board)
            assert corners is not None, f"{sub} view {i}"
            want = project_corners(cam, board, M @ truth["board_to_color"][i])
            assert np.abs(corners - want).max() < 0.5, f"{sub} view {i}"


def test_board_image_is_the_calibration_renderer(tmp_path):
    # Two independent renderers of one board pose agree to a fraction of a grey level on average.
    from hcap.calib import Chessboard
    from hcap.synthetic.chessboard import board_facing_pose, render_chessboard
    from hcap.camera import Camera

    cam = Camera.from_focal(500.0, (320, 240))
    board = Chessboard(5, 4, 0.04)
    pose = board_facing_pose(board, 1.0, (10.0, -15.0, 5.0))
    ours = board_image(cam, 5, 4, 0.04, pose, supersample=4).astype(float)
    ref = render_chessboard(cam, board, pose, dark=25.0, light=235.0, background=110.0).astype(float)
    assert np.mean(np.abs(ours - ref)) < 6.0


def test_flash_sync_of_the_two_streams_is_within_a_tenth_of_a_frame(session):
    """hcap sync on the session's two colour streams: each flash's onset within 0.1 frame of the truth
    (the head turning in the long-focus view moves a fifth of its pixels a frame, during the flashes too)."""
    from hcap.sync import synchronize

    out, _, truth, _ = session
    res = synchronize(out / "face.avi", out / "kinect_color.avi")
    err_face = np.abs(np.asarray(res.events_a_s) - truth["flashes_face_s"]) * SMALL.fps_face
    err_kinect = np.abs(np.asarray(res.events_b_s) - truth["flashes_kinect_s"]) * SMALL.fps_kinect
    assert err_face.max() < 0.1 and err_kinect.max() < 0.1, (err_face, err_kinect)
    assert res.offset_s == pytest.approx(float(truth["sync_offset_s"]), abs=0.1 / SMALL.fps_kinect)


def test_shipped_landmark_detector_finds_the_simulated_face(session):
    from hcap.face.landmarks import LandmarkDetector

    out, _, truth, _ = session
    det = LandmarkDetector("default")
    frames = _frames(out / "face.avi")
    errs = []
    for f in range(0, len(frames), 5):
        if not truth["face_visible"][f]:
            continue
        gt = truth["landmarks_2d"][f]
        # The box the model's own detector would give this face (the tracker's re-detection box).
        pts = det.fit(frames[f], det.box_from_points(gt)[None])[0]
        iod = np.linalg.norm(gt[36] - gt[45])
        errs.append(np.linalg.norm(pts - gt, axis=1).mean() / iod)
    assert len(errs) >= 5
    assert np.median(errs) < 0.10, errs


def test_capture_landmark_tracker_follows_the_simulated_face_within_5_percent(session):
    """Capture's tracker through the whole face video, given a hint as far off as the depth-placed
    mean face is when the body's head rotation is 20 degrees wrong (0.4 face sizes): no frame lost,
    mean error <= 5 % inter-ocular (it drifted to 8.7 % when each frame started from the last
    shape, and dropped the face for the hint box at 0.35 face sizes)."""
    from hcap.capture.config import LandmarkTrackConfig
    from hcap.capture.landmarks import head_guided_tracker
    from hcap.face.landmarks import LandmarkDetector

    out, _, truth, _ = session
    tracker = head_guided_tracker(LandmarkDetector("default"), LandmarkTrackConfig())
    errs = []
    for f, img in enumerate(_frames(out / "face.avi")):
        gt = truth["landmarks_2d"][f]
        size = np.ptp(gt, axis=0).max()
        r = tracker.update(img, hint=gt + np.array([0.3, -0.25]) * size, frame=f)
        assert not r.lost, (f, r.reason)
        errs.append(np.linalg.norm(r.points - gt, axis=1).mean() / np.linalg.norm(gt[36] - gt[45]))
    assert np.mean(errs) <= 0.05, np.round(errs, 3)


def test_the_face_camera_frames_the_face_as_a_long_focus_rig_does(session):
    """The face 250-400 px wide in the 640x480 view, wholly inside it, and moving within it as the head moves."""
    _, _, truth, _ = session
    lm = truth["landmarks_2d"]
    width = np.linalg.norm(lm[:, 0] - lm[:, 16], axis=1)
    assert width.min() >= 250 and width.max() <= 400
    assert truth["face_visible"].all()
    centre = lm.mean(1)
    assert np.ptp(centre, axis=0).max() > 30          # it moves, not a face pinned to the centre


def test_the_expressions_exercise_what_68_landmarks_can_see(session):
    """Jaw, mouth corners (left and right apart), stretch, lips, brows and blinks all move in the truth;
    the channels the landmarks cannot see (hcap.face.expressions.UNOBSERVABLE) stay 0."""
    from hcap.face.expressions import UNOBSERVABLE

    _, _, truth, _ = session
    names = [str(n) for n in truth["expression_names"]]
    b = truth["blendshapes"]
    for n in ("jawOpen", "mouthSmileLeft", "mouthSmileRight", "mouthStretchLeft", "mouthStretchRight", "mouthPucker",
              "browInnerUp", "browDownLeft", "browDownRight", "eyeBlinkLeft", "eyeBlinkRight"):
        assert np.ptp(b[:, names.index(n)]) > 0.2, n
    left, right = b[:, names.index("mouthSmileLeft")], b[:, names.index("mouthSmileRight")]
    assert np.abs(left - right).max() > 0.1             # the corners move apart, not as one channel
    assert np.all(b[:, [names.index(n) for n in UNOBSERVABLE]] == 0)
    assert b.min() >= 0 and b.max() <= 1
