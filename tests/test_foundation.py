"""Core types, readers and the CLI contract."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from hcap.camera import Camera, Rig, invert_rigid
from hcap.config import load_config
from hcap.errors import InputError
from hcap.io import open_depth, open_frames, read_timestamps_csv


def _rot(axis, deg):
    return cv2.Rodrigues(np.asarray(axis, float) / np.linalg.norm(axis) * np.deg2rad(deg))[0]


def test_rig_json_roundtrip(tmp_path):
    M = np.eye(4)
    M[:3, :3] = _rot([0.2, 1.0, 0.1], 7.0)
    M[:3, 3] = [0.08, -0.01, 0.02]
    rig = Rig(Camera.from_focal(1800, (1280, 720)), Camera(np.array([[525, 0, 319.5], [0, 525, 239.5], [0, 0, 1]]), [0.1, -0.2, 0, 0], (640, 480), 0.3), M, 0.45, {"views": [1, 2]})
    rig.save(tmp_path / "rig.json")
    back = Rig.load(tmp_path / "rig.json")
    assert np.allclose(back.depth_from_color, M)
    assert np.allclose(back.depth.dist, [0.1, -0.2, 0, 0])
    assert back.color.size == (1280, 720) and back.depth.rms_px == 0.3
    assert back.extra["views"] == [1, 2]
    assert np.allclose(back.color_from_depth @ M, np.eye(4))
    d = json.loads((tmp_path / "rig.json").read_text())
    assert d["format"] == "hcap.rig" and d["version"] == 1


def test_rig_rejects_bad_files(tmp_path):
    p = tmp_path / "rig.json"
    p.write_text("{not json")
    with pytest.raises(InputError, match="rig.json: not valid JSON"):
        Rig.load(p)
    p.write_text(json.dumps({"color": {"K": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "size": [10, 10]}}))
    with pytest.raises(InputError, match="missing key 'depth'"):
        Rig.load(p)
    bad = np.eye(4)
    bad[0, 0] = 2.0
    p.write_text(json.dumps({"color": Camera.from_focal(500, (64, 48)).to_dict(), "depth": Camera.from_focal(500, (64, 48)).to_dict(), "depth_from_color": bad.tolist()}))
    with pytest.raises(InputError, match="rigid"):
        Rig.load(p)


def test_camera_project_backproject_and_undistort():
    cam = Camera(np.array([[500.0, 0, 320], [0, 510, 240], [0, 0, 1]]), [-0.2, 0.05, 0.001, -0.001], (640, 480))
    rng = np.random.default_rng(0)
    X = np.c_[rng.uniform(-0.3, 0.3, (50, 2)), rng.uniform(1, 3, 50)]
    uv = cam.project(X)
    assert np.allclose(cam.backproject(uv, X[:, 2]), X)
    # Distort with OpenCV (independent reference), then undistort back.
    dist_px = cv2.projectPoints(X, np.zeros(3), np.zeros(3), cam.K, cam.dist)[0].reshape(-1, 2)
    assert np.abs(cam.undistort_pixels(dist_px) - uv).max() < 1e-3
    # Scaling the image by 2 doubles pixel coordinates in the pixel-centre convention.
    big = cam.scaled((1280, 960))
    assert np.allclose(big.project(X), (uv + 0.5) * 2 - 0.5)


def test_camera_intrinsics_forms(tmp_path):
    p = tmp_path / "K.json"
    p.write_text(json.dumps({"fx": 525, "fy": 525, "cx": 319.5, "cy": 239.5, "width": 640, "height": 480}))
    cam = Camera.load(p)
    assert cam.fx == 525 and cam.size == (640, 480)
    p.write_text(json.dumps({"fx": 525, "cx": 1, "cy": 1}))
    with pytest.raises(InputError, match="size"):
        Camera.load(p)
    assert abs(invert_rigid(np.eye(4))).sum() == 4


def test_image_folder_reports_unreadable_frame(tmp_path):
    for i in range(3):
        cv2.imwrite(str(tmp_path / f"f{i:03d}.png"), np.full((8, 8, 3), i * 40, np.uint8))
    (tmp_path / "f001.png").write_bytes(b"garbage")
    src = open_frames(tmp_path, fps=30)
    it = iter(src)
    f0 = next(it)
    assert f0.index == 0 and f0.time_s == 0.0 and f0.image.shape == (8, 8, 3)
    with pytest.raises(InputError, match=r"f001.png: frame 1 could not be decoded"):
        next(it)


def test_timestamps_csv_and_video(tmp_path, shared_data):
    ts = tmp_path / "t.csv"
    ts.write_text("frame,timestamp_ms\n0,0\n1,33.4\n2,66.7\n")
    assert np.allclose(read_timestamps_csv(ts), [0, 0.0334, 0.0667])
    ts.write_text("0.0\n0.5\n0.4\n")
    with pytest.raises(InputError, match="increase"):
        read_timestamps_csv(ts)
    src = open_frames(shared_data("video/vtest.avi"))
    assert src.fps == pytest.approx(10.0) and len(src) == 795
    n = sum(1 for _ in zip(range(5), src))
    assert n == 5


def test_depth_folder(tmp_path):
    d = np.zeros((4, 5), np.uint16)
    d[1, 2] = 1500
    cv2.imwrite(str(tmp_path / "0000.png"), d)
    src = open_depth(tmp_path)
    frame = next(iter(src))
    assert frame.image.dtype == np.float32 and frame.image[1, 2] == pytest.approx(1.5)
    assert src.read_raw(0).dtype == np.uint16 and src.read_raw(0)[1, 2] == 1500   # as stored, not metres
    colour = tmp_path / "colour"
    colour.mkdir()
    cv2.imwrite(str(colour / "0000.png"), np.zeros((4, 5, 3), np.uint8))
    with pytest.raises(InputError, match=r"0000.png: depth frame 0 has 3 channels"):
        open_depth(colour).read_raw(0)
    cv2.imwrite(str(tmp_path / "0001.tiff"), np.ones((4, 5), np.float32))
    with pytest.raises(InputError, match="0001.tiff: depth frame 1 is float32"):
        list(open_depth(tmp_path))


def test_config_unknown_key_is_an_error(tmp_path):
    from dataclasses import dataclass

    @dataclass
    class Cfg:
        lam: float = 1.0

    p = tmp_path / "c.toml"
    p.write_text("lam = 2.0\n")
    assert load_config(Cfg, p).lam == 2.0
    p.write_text("lamm = 2.0\n")
    with pytest.raises(InputError, match="unknown option 'lamm'"):
        load_config(Cfg, p)


def test_cli_usage_and_version():
    r = subprocess.run([sys.executable, "-m", "hcap", "--version"], capture_output=True, text=True)
    assert r.returncode == 0 and "hcap" in r.stdout
    r = subprocess.run([sys.executable, "-m", "hcap", "no-such-command"], capture_output=True, text=True)
    assert r.returncode == 2


def test_atomic_write_keeps_umask_permissions(tmp_path):
    import os

    from hcap.io import write_text_atomic

    old = os.umask(0o022)
    try:
        write_text_atomic(tmp_path / "out.txt", "x")
    finally:
        os.umask(old)
    assert (tmp_path / "out.txt").read_text() == "x"
    assert (tmp_path / "out.txt").stat().st_mode & 0o777 == 0o644
    assert [p.name for p in tmp_path.iterdir()] == ["out.txt"]  # no temporary left behind


def test_numpy_inputs_are_read_with_errors_naming_the_file(tmp_path):
    from hcap.body.fusion import TSDFVolume
    from hcap.body.model import SkinnedBody
    from hcap.body.prior import PosePrior
    from hcap.io import read_npy, read_npz

    good = tmp_path / "good.npz"
    np.savez(good, a=np.arange(4), b=np.eye(2))
    assert set(read_npz(good, required=["a"])) == {"a", "b"}
    pickled = tmp_path / "pickled.npz"
    np.savez(pickled, a=np.array([{"x": 1}], dtype=object))      # object arrays need pickle: refused
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(good.read_bytes()[:40])
    for path, problem in ((tmp_path / "none.npz", "file not found"), (pickled, "not a readable .npz"),
                          (truncated, "not a readable .npz"), (good, "missing tsdf")):
        with pytest.raises(InputError, match=problem) as err:
            TSDFVolume.load(path)
        assert err.value.source == str(path)
    with pytest.raises(InputError, match="not a pose prior: missing mean"):
        PosePrior.load(good)
    with pytest.raises(InputError, match="body"):
        SkinnedBody.load(good)
    np.save(tmp_path / "a.npy", np.zeros(3))
    assert read_npy(tmp_path / "a.npy").shape == (3,)
    with pytest.raises(InputError, match="not a readable .npy"):
        read_npy(good)
