"""Rig calibration: the OpenCV stereo sample's published figures, rendered boards with known poses,
and the bad-input errors of ``hcap calibrate``."""

from __future__ import annotations

import json
import logging

import cv2
import numpy as np
import pytest

from hcap.calib import (
    CalibrationConfig,
    Chessboard,
    DetectionConfig,
    calibrate_rig,
    find_corners,
    read_gray,
    rotation_angle_deg,
)
from hcap.synthetic.chessboard import project_corners, random_rig_poses, render_chessboard, rotation
from hcap.camera import Camera, Rig
from hcap.cli import main
from hcap.errors import InputError

BOARD = Chessboard(9, 6, 0.025)


def _pairs(folder):
    return sorted(folder.glob("left*.jpg")), sorted(folder.glob("right*.jpg"))


def _within(measured, reference, rel=0.02):
    return abs(measured - reference) <= rel * abs(reference)


# -- real data: OpenCV's stereo sample -----------------------------------------------------------


@pytest.fixture(scope="module")
def reference_result():
    from hcap._shared import shared_data_dir

    folder = shared_data_dir() / "calib/opencv_stereo"
    if not folder.is_dir():
        return None
    left, right = _pairs(folder)
    cfg = CalibrationConfig(detection=DetectionConfig(subpix_window=11, adaptive_window=False))
    return calibrate_rig(left, right, BOARD, config=cfg)


def test_reproduces_opencv_stereo_reference(shared_data, reference_result):
    """Each camera alone ~0.41 / 0.46 px, stereo with fixed intrinsics 0.447 px, baseline 3.345
    squares (83.6 mm), rotation 0.31 deg: all within 2 % (OpenCV sample's 11 px window)."""
    shared_data("calib/opencv_stereo")
    r = reference_result
    assert len(r.views) == 13 and r.dropped == []
    assert _within(r.color.camera.rms_px, 0.41), r.color.camera.rms_px
    assert _within(r.depth.camera.rms_px, 0.46), r.depth.camera.rms_px
    assert _within(r.stereo.rms_px, 0.447), r.stereo.rms_px
    assert _within(r.stereo.baseline_m / BOARD.square_m, 3.345), r.stereo.baseline_m
    assert _within(r.stereo.baseline_m * 1000, 83.6)
    assert _within(r.stereo.rotation_deg, 0.31), r.stereo.rotation_deg
    # The right camera sits to the right of the left one: depth-camera x of the colour origin < 0.
    assert r.rig.depth_from_color[0, 3] < -0.08


def test_readme_flags0_left_alone_is_the_5px_window(shared_data):
    """The data README's 'left alone, flags 0: 0.1963 px, fx 532.8' comes from a 5 px sub-pixel window."""
    from hcap.calib import calibrate_camera

    left, _ = _pairs(shared_data("calib/opencv_stereo"))
    det = DetectionConfig(subpix_window=5, adaptive_window=False)
    corners = [find_corners(read_gray(f), BOARD, det) for f in left]
    cal = calibrate_camera(corners, BOARD, (640, 480), flags=0)
    assert _within(cal.camera.rms_px, 0.1963), cal.camera.rms_px
    assert abs(cal.camera.fx - 532.8) < 0.5 and abs(cal.camera.fy - 532.9) < 0.5
    assert abs(cal.camera.cx - 342.5) < 0.5 and abs(cal.camera.cy - 233.9) < 0.5


def test_reference_matches_direct_opencv(shared_data, reference_result):
    """Independent reference: plain cv2 calls on the same corners give the same camera."""
    shared_data("calib/opencv_stereo")
    r = reference_result
    obj = [BOARD.object_points().astype(np.float32)] * len(r.color_corners)
    rms, K, dist, _, _ = cv2.calibrateCamera(obj, [c.astype(np.float32) for c in r.color_corners], (640, 480), None, None)
    assert abs(rms - r.color.camera.rms_px) < 1e-6
    assert np.allclose(K, r.rig.color.K, rtol=1e-6)


def test_default_procedure_on_real_data(shared_data):
    """The default (window shrunk on small squares) keeps all views and agrees on the baseline."""
    left, right = _pairs(shared_data("calib/opencv_stereo"))
    r = calibrate_rig(left, right, BOARD)
    assert len(r.views) == 13
    assert abs(r.stereo.baseline_m * 1000 - 83.6) < 1.0
    assert r.stereo.rms_px < 0.447  # the 11 px window on foreshortened squares inflates the RMS
    s = r.spread.summary()
    assert s["translation_rms_mm"] < 3.0 and s["rotation_rms_deg"] < 0.5


def test_corner_order_is_canonical_under_rotation(shared_data):
    """The same board rotated by 180 degrees gives the same corner order (stereo pairs must agree)."""
    f = shared_data("calib/opencv_stereo") / "left03.jpg"
    g = read_gray(f)
    c = find_corners(g, BOARD)
    c180 = find_corners(np.ascontiguousarray(g[::-1, ::-1]), BOARD)
    h, w = g.shape
    back = np.stack([w - 1 - c180[:, 0], h - 1 - c180[:, 1]], 1)
    assert np.abs(back - c).max() < 0.2


def test_partial_board_is_not_a_detection(shared_data):
    """OpenCV finds an 8x6 pattern inside the 9x6 board in 25 of 26 images; hcap rejects it as part
    of a larger board in most of them, and never rejects the whole 9x6 board."""
    from hcap.calib.board import LARGER_BOARD, detect_corners

    files = sorted(shared_data("calib/opencv_stereo").glob("*.jpg"))
    grays = [read_gray(f) for f in files]
    assert all(detect_corners(g, BOARD)[0] is not None for g in grays)
    small = Chessboard(8, 6, 0.025)
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    opencv_found = sum(cv2.findChessboardCorners(g, small.pattern_size, None, flags)[0] for g in grays)
    rejected = sum(detect_corners(g, small)[1] == LARGER_BOARD for g in grays)
    assert opencv_found >= 20 and rejected >= 0.8 * opencv_found


# -- rendered rig with known truth ---------------------------------------------------------------

COLOR = Camera(np.array([[1000.0, 0, 481.2], [0, 999.5, 268.9], [0, 0, 1]]), [-0.12, 0.09, 0.0007, -0.0004, 0.0], (960, 540))
DEPTH = Camera(np.array([[505.3, 0, 322.3], [0, 505.9, 290.1], [0, 0, 1]]), [0.08, -0.15, 0.001, -0.0005, 0.03], (640, 576))
TRUE_M = np.eye(4)
TRUE_M[:3, :3] = rotation([0.3, 1.0, 0.2], 1.5)
TRUE_M[:3, 3] = [-0.062, 0.004, 0.002]


def _render_views(seed, n_views):
    rng = np.random.default_rng(seed)
    poses = random_rig_poses(COLOR, DEPTH, TRUE_M, BOARD, n_views, distance_m=(0.35, 0.65), rng=rng)
    # Mild optical blur and sensor noise; 6x6 supersampling keeps rendering aliasing below the noise.
    kw = dict(supersample=6, blur_sigma_px=0.6, noise_std=1.0, rng=rng)
    color = [render_chessboard(COLOR, BOARD, p, **kw) for p in poses]
    depth = [render_chessboard(DEPTH, BOARD, TRUE_M @ p, **kw) for p in poses]
    return poses, color, depth


@pytest.fixture(scope="module")
def rendered():
    return _render_views(1, 12)


def _pose_error(M):
    dt_mm = np.linalg.norm(M[:3, 3] - TRUE_M[:3, 3]) * 1000
    dr_deg = rotation_angle_deg(M[:3, :3] @ TRUE_M[:3, :3].T)
    return dt_mm, dr_deg


def test_rendered_corners_match_truth(rendered):
    poses, color, depth = rendered
    for p, c_img, d_img in zip(poses[:3], color, depth):
        for cam, P, img in ((COLOR, p, c_img), (DEPTH, TRUE_M @ p, d_img)):
            err = np.linalg.norm(find_corners(img, BOARD) - project_corners(cam, BOARD, P), axis=1)
            assert err.max() < 0.3 and np.sqrt(np.mean(err**2)) < 0.1


def test_rendered_rig_recovers_relative_pose(rendered):
    """Two cameras of different resolutions: relative pose within 1 mm and 0.1 degree."""
    _, color, depth = rendered
    r = calibrate_rig(color, depth, BOARD)
    dt_mm, dr_deg = _pose_error(r.rig.depth_from_color)
    assert dt_mm < 1.0 and dr_deg < 0.1, (dt_mm, dr_deg)
    assert r.rig.color.size == (960, 540) and r.rig.depth.size == (640, 576)
    assert np.allclose(r.rig.color.K, COLOR.K, rtol=2e-3, atol=1.0)
    assert np.allclose(r.rig.depth.K, DEPTH.K, rtol=2e-3, atol=1.0)
    assert r.stereo.rms_px < 0.1
    assert r.outliers == []


def test_rendered_rig_with_given_depth_intrinsics(rendered):
    from hcap.calib import RigCalibrator

    _, color, depth = rendered
    r = RigCalibrator(board=(9, 6), square_m=0.025, depth_camera=DEPTH).fit(color, depth).result_
    assert not r.depth.calibrated and np.array_equal(r.rig.depth.K, DEPTH.K)
    dt_mm, dr_deg = _pose_error(r.rig.depth_from_color)
    assert dt_mm < 1.0 and dr_deg < 0.1, (dt_mm, dr_deg)
    assert r.rig.extra["depth_intrinsics"] == "given"


def test_swapped_pair_is_flagged_and_dropped(rendered):
    """A colour view paired with the wrong depth view is flagged; dropping it restores the pose."""
    _, color, depth = rendered
    depth = list(depth)
    depth[3], depth[4] = depth[4], depth[3]
    r = calibrate_rig(color, depth, BOARD)
    assert {"color[3]", "color[4]"} <= set(r.outliers)
    r2 = calibrate_rig(color, depth, BOARD, config=CalibrationConfig(drop_outliers=True))
    dt_mm, dr_deg = _pose_error(r2.rig.depth_from_color)
    assert dt_mm < 1.0 and dr_deg < 0.1, (dt_mm, dr_deg)
    unused = [v.color for v in r2.views if not v.used]
    assert {"color[3]", "color[4]"} <= set(unused)


def test_large_image_detected_downscaled_refined_at_full_size():
    cam = Camera.from_focal(2600.0, (2560, 1440))
    from hcap.synthetic.chessboard import board_facing_pose

    P = board_facing_pose(BOARD, 0.9, (20, -15, 10))
    img = render_chessboard(cam, BOARD, P, supersample=4, blur_sigma_px=0.8, noise_std=1.0)
    c = find_corners(img, BOARD, DetectionConfig(detect_max_side=1280))
    err = np.linalg.norm(c - project_corners(cam, BOARD, P), axis=1)
    assert err.max() < 0.15, err.max()


def test_fixed_11px_window_fails_on_small_squares_where_adaptive_does_not():
    """Why the window shrinks by default: rendered depth views with ~12-20 px squares."""
    rng = np.random.default_rng(7)
    poses = random_rig_poses(COLOR, DEPTH, TRUE_M, BOARD, 6, distance_m=(0.8, 1.0), rng=rng)
    worst_fixed = worst_adaptive = 0.0
    for p in poses:
        img = render_chessboard(DEPTH, BOARD, TRUE_M @ p, supersample=4, blur_sigma_px=0.6, noise_std=1.0, rng=rng)
        truth = project_corners(DEPTH, BOARD, TRUE_M @ p)
        a = find_corners(img, BOARD)
        f = find_corners(img, BOARD, DetectionConfig(adaptive_window=False))
        worst_adaptive = max(worst_adaptive, np.linalg.norm(a - truth, axis=1).max())
        if f is not None:
            worst_fixed = max(worst_fixed, np.linalg.norm(f - truth, axis=1).max())
    assert worst_adaptive < 0.4
    assert worst_fixed > 1.0


@pytest.mark.slow
@pytest.mark.parametrize("seed", [2, 3, 4])
def test_rendered_rig_more_seeds(seed):
    _, color, depth = _render_views(seed, 12)
    dt_mm, dr_deg = _pose_error(calibrate_rig(color, depth, BOARD).rig.depth_from_color)
    assert dt_mm < 1.0 and dr_deg < 0.1, (dt_mm, dr_deg)


# -- CLI -----------------------------------------------------------------------------------------


def test_cli_on_real_data(shared_data, tmp_path, capsys):
    folder = shared_data("calib/opencv_stereo")
    out, png = tmp_path / "rig.json", tmp_path / "calib.png"
    rc = main(["calibrate", "--color", str(folder / "left*.jpg"), "--depth", str(folder / "right*.jpg"),
               "--board", "9x6", "--square", "0.025", "--out", str(out), "--report", str(png), "--fixed-window"])
    assert rc == 0
    d = json.loads(out.read_text())
    for cam in ("color", "depth"):
        assert set(d[cam]) >= {"K", "dist", "size", "rms_px"} and d[cam]["size"] == [640, 480]
    assert _within(d["color"]["rms_px"], 0.41) and _within(d["depth"]["rms_px"], 0.46)
    assert _within(d["stereo_rms_px"], 0.447)
    M = np.array(d["depth_from_color"])
    assert M.shape == (4, 4) and _within(np.linalg.norm(M[:3, 3]) * 1000, 83.6)
    assert len(d["views"]) == 13 and d["views"][0]["color"].endswith("left01.jpg")
    assert {"color_rms_px", "depth_rms_px", "stereo_rms_px", "translation_delta_mm", "rotation_delta_deg", "outlier"} <= set(d["views"][0])
    assert d["board"] == {"cols": 9, "rows": 6, "square_m": 0.025}
    assert set(d["spread"]) >= {"translation_rms_mm", "rotation_rms_deg"}
    assert len(d["color_files"]) == 13 and d["dropped"] == []
    assert Rig.load(out).baseline_m == pytest.approx(np.linalg.norm(M[:3, 3]))
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "baseline 83.6" in capsys.readouterr().out


@pytest.fixture(scope="module")
def rendered_files(rendered, tmp_path_factory):
    root = tmp_path_factory.mktemp("rendered")
    (root / "color").mkdir()
    (root / "depth").mkdir()
    _, color, depth = rendered
    for i, (c, d) in enumerate(zip(color, depth)):
        cv2.imwrite(str(root / "color" / f"view{i:02d}.png"), c)
        # The depth camera's infrared stream: 16-bit with a 10-bit range.
        cv2.imwrite(str(root / "depth" / f"view{i:02d}.png"), (d.astype(np.uint16) * 4))
    return root


def test_cli_rendered_with_depth_intrinsics(rendered_files, tmp_path):
    DEPTH.save(tmp_path / "depth_camera.json")
    out = tmp_path / "rig.json"
    rc = main(["calibrate", "--color", str(rendered_files / "color"), "--depth", str(rendered_files / "depth"),
               "--out", str(out), "--depth-intrinsics", str(tmp_path / "depth_camera.json")])
    assert rc == 0
    rig = Rig.load(out)
    assert np.allclose(rig.depth.K, DEPTH.K) and rig.color.size == (960, 540)
    dt_mm, dr_deg = _pose_error(rig.depth_from_color)
    assert dt_mm < 1.0 and dr_deg < 0.1


def test_cli_drops_view_without_board_with_warning(rendered_files, tmp_path, caplog, capsys):
    blank = rendered_files / "depth_blank"
    blank.mkdir(exist_ok=True)
    for f in sorted((rendered_files / "depth").glob("*.png")):
        img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        if f.name == "view05.png":
            img = np.full_like(img, 400)
        cv2.imwrite(str(blank / f.name), img)
    out = tmp_path / "rig.json"
    with caplog.at_level(logging.WARNING):
        rc = main(["calibrate", "--color", str(rendered_files / "color"), "--depth", str(blank), "--out", str(out)])
    assert rc == 0
    assert any("view05.png" in r.getMessage() and "dropping" in r.getMessage() for r in caplog.records)
    d = json.loads(out.read_text())
    assert len(d["views"]) == 11 and d["dropped"][0].endswith("depth_blank/view05.png")


# -- bad input -----------------------------------------------------------------------------------


def _blank_images(folder, n, size=(320, 240)):
    folder.mkdir()
    for i in range(n):
        cv2.imwrite(str(folder / f"{i:02d}.png"), np.full(size[::-1], 100 + i, np.uint8))
    return folder


def test_no_board_anywhere(tmp_path, capsys):
    a, b = _blank_images(tmp_path / "a", 4), _blank_images(tmp_path / "b", 4, (160, 120))
    rc = main(["calibrate", "--color", str(a), "--depth", str(b), "--out", str(tmp_path / "rig.json")])
    err = capsys.readouterr().err
    assert rc == 1 and "no 9x6 chessboard found in any of the 4 colour and 4 depth images" in err
    assert len(err.strip().splitlines()) == 1 and not (tmp_path / "rig.json").exists()


def test_fewer_than_three_usable_pairs(shared_data, tmp_path, capsys):
    left, right = _pairs(shared_data("calib/opencv_stereo"))
    rc = main(["calibrate", "--color", *map(str, left[:2]), "--depth", *map(str, right[:2]), "--out", str(tmp_path / "r.json")])
    assert rc == 1 and "only 2 usable pairs" in capsys.readouterr().err
    # Three pairs, but the board is missing in one depth image: 2 usable pairs, named in the error.
    depth = [read_gray(right[0]), read_gray(right[1]), np.full((480, 640), 128, np.uint8)]
    with pytest.raises(InputError, match="only 2 usable pairs.*need at least 3"):
        calibrate_rig(left[:3], depth, BOARD)


def test_mismatched_counts(shared_data, tmp_path, capsys):
    left, right = _pairs(shared_data("calib/opencv_stereo"))
    rc = main(["calibrate", "--color", *map(str, left), "--depth", *map(str, right[:-1]), "--out", str(tmp_path / "r.json")])
    err = capsys.readouterr().err
    assert rc == 1 and "12 depth images but 13 colour images" in err


def test_wrong_board_size(shared_data, tmp_path, capsys):
    folder = shared_data("calib/opencv_stereo")
    args = ["calibrate", "--color", str(folder / "left*.jpg"), "--depth", str(folder / "right*.jpg"), "--out", str(tmp_path / "r.json")]
    # Smaller than the board: OpenCV finds 8x6 inside the 9x6 board; hcap says the board is larger.
    assert main(args + ["--board", "8x6"]) == 1
    assert "chessboard is larger than 8x6" in capsys.readouterr().err
    # Larger than the board: found nowhere (9x7), or in a stray image only (OpenCV "finds" 10x6 once).
    assert main(args + ["--board", "9x7"]) == 1
    assert "no 9x7 chessboard found" in capsys.readouterr().err
    assert main(args + ["--board", "10x6"]) == 1
    err = capsys.readouterr().err
    assert "only 0 usable pairs" in err and "is --board right?" in err
    # Not a board size at all: a usage error.
    with pytest.raises(SystemExit) as exc:
        main(args + ["--board", "9"])
    assert exc.value.code == 2


def test_depth_intrinsics_of_other_size(shared_data, tmp_path, capsys):
    folder = shared_data("calib/opencv_stereo")
    Camera.from_focal(500.0, (1280, 720)).save(tmp_path / "cam.json")
    rc = main(["calibrate", "--color", str(folder / "left*.jpg"), "--depth", str(folder / "right*.jpg"),
               "--out", str(tmp_path / "r.json"), "--depth-intrinsics", str(tmp_path / "cam.json")])
    assert rc == 1 and "intrinsics are for 1280x720 images but the depth images are 640x480" in capsys.readouterr().err


def test_missing_paths_and_config(tmp_path, capsys):
    assert main(["calibrate", "--color", str(tmp_path / "nope"), "--depth", str(tmp_path), "--out", str(tmp_path / "r.json")]) == 1
    assert "file not found" in capsys.readouterr().err
    (tmp_path / "bad.toml").write_text("min_pairs = 5\nsubpix = 3\n")
    _blank_images(tmp_path / "a", 1)
    assert main(["calibrate", "--color", str(tmp_path / "a"), "--depth", str(tmp_path / "a"), "--out", str(tmp_path / "r.json"),
                 "--config", str(tmp_path / "bad.toml")]) == 1
    assert "unknown option 'subpix'" in capsys.readouterr().err


def test_shipped_config_loads():
    from pathlib import Path

    from hcap.config import load_config

    cfg = load_config(CalibrationConfig, Path(__file__).resolve().parents[2] / "configs" / "calibrate.toml")
    assert cfg == CalibrationConfig()
