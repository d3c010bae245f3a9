"""Live capture (``realtime``): where the body fit starts afresh the face camera's view of that frame
decides the facing (:class:`hcap.capture.frame_pass.FaceLook`), unless ``[body] facing`` is set."""

from __future__ import annotations

import math
import shutil
from dataclasses import replace

import cv2
import numpy as np
import pytest
import torch

from hcap.body.depth import segment_take
from hcap.body.energies import PosePriorEnergy
from hcap.body.model import SkinnedBody
from hcap.body.prior import PosePrior
from hcap.body.track import BodySequence, BodyTracker, TrackConfig
from hcap.camera import Rig
from hcap.capture import CaptureConfig, capture, fit_rig_to_images, state_path
from hcap.synthetic.depth import Room, SensorModel, render_depth, rotate_motion
from hcap.synthetic.session import SimConfig, build_world, simulate

SMALL = SimConfig(seconds=1.5, offset_s=0.2, depth_size=(160, 120), n_boards=16)
FRAMES = 6   # the first frames: the fresh fit and a few after it


def _torso_yaw_deg(body, q) -> float:
    """Yaw of the torso about the camera's up (-y): 0 facing the camera, +-180 its back to it."""
    with torch.no_grad():
        J = body(torch.from_numpy(np.asarray(q, np.float32)[None])).joints[0].double().numpy()
    names = list(map(str, body.joint_names))
    lat = J[names.index("LeftArm")] - J[names.index("RightArm")] + J[names.index("LeftUpLeg")] - J[names.index("RightUpLeg")]
    fwd = np.cross(lat, [0.0, -1.0, 0.0])
    return math.degrees(math.atan2(fwd[0], -fwd[2]))


@pytest.fixture(scope="module")
def sessions(tmp_path_factory):
    """A simulated session (the person faces both cameras) and the same with its depth re-rendered
    with the body turned half round on the spot: there the depth says "away" while the face camera
    still sees the face."""
    root = tmp_path_factory.mktemp("facing")
    simulate(root / "facing", SMALL, progress=False)
    turned = root / "turned"
    shutil.copytree(root / "facing", turned)
    world = build_world(SMALL)
    b = world.body
    q = world.pose(np.arange(FRAMES) / SMALL.fps_kinect)
    half_turn = np.diag([-1.0, 1.0, -1.0])           # about the model's up, through the origin (the root)
    q = rotate_motion(q, b.rest_joints[0].double().numpy(), half_turn)
    room, rng = Room(floor_y=0.0, wall_z=-1.5), np.random.default_rng(0)
    for k in range(FRAMES):
        r = render_depth(b, q[k], world.depth_camera, world.kinect_from_model, room, SensorModel(), rng)
        cv2.imwrite(str(turned / "depth" / f"{k:06d}.png"), np.round(r.depth_m * 1000).clip(0, 65535).astype(np.uint16))
    return root / "facing", turned


def _live(session, out, **body):
    cfg = CaptureConfig(overlays=False, realtime=True, body=TrackConfig(**body))
    return capture(session, out, cfg, resume=False, progress=False, max_frames=FRAMES)


def _depth_alone(session, out, cfg: CaptureConfig) -> np.ndarray:
    """The live pass's body poses (F, D) without the face camera: capture's own loop (segments cut in
    turn, one BodySequence) on the depth frames, with capture's rig (``out/rig.json``)."""
    body = SkinnedBody.load(cfg.body_model)
    prior = PosePriorEnergy.from_pose_prior(PosePrior.load(cfg.pose_prior))
    rig = fit_rig_to_images(Rig.load(out / "rig.json"), SMALL.color_size, SMALL.depth_size, "rig")
    tracker = BodyTracker(body, rig.depth, prior, cfg.body)
    seq = BodySequence(tracker, reseed=cfg.body_reseed)
    files = sorted((session / "depth").glob("*.png"))[:FRAMES]
    return np.stack([seq.step(f.segment).estimate for f in segment_take(files, rig.depth, cfg.body.depth)])


def test_live_capture_obeys_the_face_camera_against_the_depth_and_the_setting_over_both(sessions, tmp_path):
    _, turned = sessions
    body = SkinnedBody.load("default")
    live = _live(turned, tmp_path / "live")
    q = live.params["q_depth_body_per_frame"]
    alone = _depth_alone(turned, tmp_path / "live", CaptureConfig(realtime=True))
    # Depth alone fits the turned body turned (its back to the camera); the face camera sees the face
    # on the first frame, and the fit there faces it, and the frames after go on from it.
    assert abs(_torso_yaw_deg(body, alone[0])) > 120
    assert not live.params["landmarks_lost"][0]
    assert all(abs(_torso_yaw_deg(body, qk)) < 45 for qk in q), [_torso_yaw_deg(body, qk) for qk in q]
    # The user's setting wins over the face camera.
    away = _live(turned, tmp_path / "away", facing="away").params["q_depth_body_per_frame"]
    assert all(abs(_torso_yaw_deg(body, qk)) > 120 for qk in away)


@pytest.mark.slow
def test_offline_capture_takes_the_facing_from_the_face_detector(sessions, tmp_path):
    _, turned = sessions
    body = SkinnedBody.load("default")
    cfg = CaptureConfig(overlays=False)
    res = capture(turned, tmp_path / "offline", cfg, resume=False, progress=False, max_frames=FRAMES)
    seen = [bool(np.load(state_path(tmp_path / "offline", k))["face_seen"]) for k in range(FRAMES)]
    assert all(seen)                       # pass 1 looked on every frame (the offline body's hints)
    assert all(abs(_torso_yaw_deg(body, qk)) < 45 for qk in res.params["q_depth_body_per_frame"])


def test_a_face_that_agrees_with_the_depth_changes_no_pose_bit_for_bit(sessions, tmp_path):
    facing, _ = sessions
    live = _live(facing, tmp_path / "live")
    assert not live.params["landmarks_lost"][0]                 # the face seen: the hint "toward" given
    alone = _depth_alone(facing, tmp_path / "live", CaptureConfig(realtime=True))
    assert abs(_torso_yaw_deg(SkinnedBody.load("default"), alone[0])) < 45   # ... as the depth says
    assert np.array_equal(live.params["q_depth_body_per_frame"], alone)
