"""The synthetic sensor models against the real frames' statistics: the same measures, both sides."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

import real_frames as rf
from hcap.body.model import SkinnedBody
from hcap.camera import Camera
from hcap.synthetic.depth import Room, SensorModel, look_at, render_depth


def quantisation_step_mm(depth_mm: np.ndarray, lo_mm: float, hi_mm: float) -> float:
    """Median gap between the distinct readings in [lo, hi) mm."""
    v = np.unique(depth_mm[(depth_mm >= lo_mm) & (depth_mm < hi_mm)].astype(np.float64))
    return float(np.median(np.diff(v))) if len(v) > 3 else float("nan")


def flying_share(depth_mm: np.ndarray, jump_m: float = 0.3, off_rel: float = 0.05) -> float:
    """Share of the readings at a depth jump (> jump_m within 5x5) that lie more than ``off_rel`` of
    the near side's depth from both sides (beyond the disparity steps and noise there)."""
    z = depth_mm.astype(np.float32) / 1000.0
    valid = z > 0
    k = np.ones((5, 5), np.uint8)
    zmax = cv2.dilate(np.where(valid, z, 0.0), k)
    zmin = -cv2.dilate(np.where(valid, -z, -100.0), k)
    jump = valid & (zmax - zmin > jump_m)
    off = off_rel * np.maximum(zmin, 0.5)
    fly = jump & (z - zmin > off) & (zmax - z > off)
    return float(fly.sum() / max(jump.sum(), 1))


@pytest.fixture(scope="module")
def kinect_render():
    # The default body 2.7 m before a Kinect v1 (640x480, f = 525), a wall 1.5 m behind it.
    body = SkinnedBody.load("default")
    cam = Camera.from_focal(525.0, (640, 480))
    M = look_at(np.array([0.0, 1.0, 2.7]), np.array([0.0, 0.9, 0.0]))
    r = render_depth(body, body.zero_pose(1), cam, M, Room(wall_z=-1.5), SensorModel.kinect_v1(), rng=0)
    return np.round(r.depth_m * 1000).astype(np.uint16), r


def test_kinect_v1_disparity_steps_match_the_real_frame(shared_data, kinect_render):
    raw, _, _ = rf.five_people(shared_data)
    synth, _ = kinect_render
    # The person at ~2.7 m and the wall at ~4.2 m in the render; the real people and room at the same depths.
    for lo, hi in ((2500, 2900), (4000, 4400)):
        real, ours = quantisation_step_mm(raw, lo, hi), quantisation_step_mm(synth, lo, hi)
        assert np.isfinite(real) and np.isfinite(ours)
        assert abs(ours - real) <= max(2.0, 0.15 * real), (lo, real, ours)
    # The plain Gaussian model reads every millimetre: the steps it lacks are real.
    assert quantisation_step_mm(raw, 2500, 2900) >= 15


def test_kinect_v1_flying_pixels_match_the_real_frame(shared_data, kinect_render):
    raw, _, _ = rf.five_people(shared_data)
    synth, _ = kinect_render
    real, ours = flying_share(raw), flying_share(synth)
    assert 0.02 < real < 0.1                  # measured: 5.0 %
    assert abs(ours - real) < 0.015, (real, ours)
    # Without flying pixels the render has almost none: the model adds what the sensor shows.
    body = SkinnedBody.load("default")
    cam = Camera.from_focal(525.0, (640, 480))
    M = look_at(np.array([0.0, 1.0, 2.7]), np.array([0.0, 0.9, 0.0]))
    plain = render_depth(body, body.zero_pose(1), cam, M, Room(wall_z=-1.5),
                         SensorModel(disparity_step_per_m2=2.85e-3), rng=0)
    assert flying_share(np.round(plain.depth_m * 1000).astype(np.uint16)) < 0.5 * real


def test_realsense_speckle_holes_match_the_real_frame(shared_data):
    from hcap.body.depth import segment_person
    from hcap.synthetic.depth import apply_sensor_model, pixel_rays

    (raw0, _), cam = rf.realsense(shared_data)
    seg = segment_person(raw0, cam)
    inner = cv2.erode(seg.mask.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
    real_holes = float(((raw0 == 0) & inner).sum() / inner.sum())
    # A flat surface at the person's depth through the D415 model: its holes are the speckle alone.
    rays = pixel_rays(cam)
    normals = np.broadcast_to([0.0, 0.0, -1.0], rays.shape)
    out = apply_sensor_model(np.full(rays.shape[:2], 1.26), normals, rays, SensorModel.realsense_d415(),
                             np.random.default_rng(0))
    ours = float((out == 0).mean())
    kinect = float((apply_sensor_model(np.full(rays.shape[:2], 1.26), normals, rays, SensorModel.kinect_v1(),
                                       np.random.default_rng(0)) == 0).mean())
    assert 0.05 < real_holes < 0.2
    assert abs(ours - real_holes) < 0.04, (real_holes, ours)
    assert kinect < 0.01
