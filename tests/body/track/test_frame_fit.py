""":mod:`hcap.body.track.frame_fit`: one frame's fit and the polish against the ground truth of rendered
held-out CMU motion."""

from __future__ import annotations

import logging
import math

import cv2
import numpy as np
import pytest
import torch

from hcap.body.depth import segment_person
from hcap.body.energies import PosePriorEnergy
from hcap.body.evaluate import evaluate_files, mpjpe
from hcap.body.lbs import axis_angle_to_matrix
from hcap.body.track import (
    BodyTracker,
    TrackConfig,
    facing_camera_rotation,
    track_folder,
    world_from_camera,
)
from hcap.camera import Camera
from hcap.synthetic.depth import SynthConfig, synthesize


def test_facing_rotation_and_world_frame():
    from hcap.body.depth import FloorPlane

    R = axis_angle_to_matrix(torch.tensor(facing_camera_rotation(np.array([0.0, -1, 0]), np.array([0.5, 0.2, 3.0])))).numpy()
    assert np.allclose(R @ [0, 1, 0], [0, -1, 0], atol=1e-9)     # model up -> camera up
    front = R @ [0, 0, 1]
    assert front[2] < -0.98                                        # faces back at the camera
    floor = FloorPlane(np.array([0.0, -np.cos(0.2), -np.sin(0.2)]), 1.1)
    M = world_from_camera(floor)
    on_floor = -1.1 * floor.normal + np.array([0.3, 0.0, 0.0])
    assert abs((M @ np.append(on_floor, 1))[1]) < 1e-9             # the floor is y = 0
    assert np.allclose(M[:3, :3] @ M[:3, :3].T, np.eye(3))


def test_first_frame_from_rest_pose_finds_the_person(body, prior, clip):
    cam = Camera.load(clip / "intrinsics.json")
    gt = np.load(clip / "gt_joints.npy")
    seg = segment_person(cv2.imread(str(clip / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED), cam)
    tr = BodyTracker(body, cam, PosePriorEnergy.from_pose_prior(prior))
    q0 = tr.initial_pose(seg)
    start = mpjpe(tr.joints(q0[None]), gt[:1]).mean_mm
    fit = tr.fit_frame(seg)
    got = mpjpe(tr.joints(fit.q[None]), gt[:1])
    assert got.mean_mm < 45.0 and got.mean_mm < start / 2
    # The torso and legs, which the camera sees well, are within a few centimetres.
    core = [body.joint_index(n) for n in ("Hips", "Spine1", "Neck", "LeftUpLeg", "RightUpLeg", "LeftLeg", "RightLeg")]
    assert got.per_joint_mm[core].max() < 60.0


def test_short_clip_tracks_to_ground_truth(body, prior, clip):
    cam = Camera.load(clip / "intrinsics.json")
    gt = np.load(clip / "gt_joints.npy")
    files = sorted((clip / "depth").glob("*.png"))
    segs, floor = [], None
    for f in files:
        s = segment_person(cv2.imread(str(f), cv2.IMREAD_UNCHANGED), cam, floor=floor)
        floor = s.floor
        segs.append(s)
    tr = BodyTracker(body, cam, PosePriorEnergy.from_pose_prior(prior)).fit(segs)
    res = mpjpe(tr.joints(tr.poses_), gt, body.joint_names)
    assert res.mean_mm < 40.0, res.mean_mm
    assert res.per_frame_mm[1:].max() < 60.0           # it does not lose the person on the way
    assert all(f.iterations >= TrackConfig().iterations for f in tr.fits_[1:])


@pytest.mark.slow
@pytest.mark.parametrize("rel", ["mocap/cmu_3dsmax/bvh11_131_03.bvh", "mocap/cmu_daz/salsa_27.bvh",
                                 "mocap/cmu_daz/martial_08.bvh", "mocap/cmu_daz/indian_14.bvh",
                                 "mocap/cmu_mb/fairmotion_01_01.bvh"])
def test_held_out_clips_meet_the_accuracy_target(rel, shared_data, tmp_path):
    """The issue's target: MPJPE <= 30 mm on 320x240 renders of CMU clips not used for the prior."""
    bvh = shared_data(rel)
    # One second in: the DAZ and MotionBuilder files open with a T-pose frame that jumps to the motion.
    synthesize(bvh, tmp_path, frames=90, config=SynthConfig(size=(320, 240), start=120))
    track_folder(tmp_path / "depth", tmp_path / "intrinsics.json", tmp_path / "out")
    res = evaluate_files(tmp_path / "out" / "joints.npy", tmp_path / "gt_joints.npy")
    logging.getLogger(__name__).info("%s: MPJPE %.1f mm", rel, res.mean_mm)
    assert res.mean_mm <= 30.0, f"{rel}: MPJPE {res.mean_mm:.1f} mm"


def test_spinning_root_stays_wrapped_and_continuous():
    from hcap.body.track import nearest_equivalent_axis_angle, wrap_axis_angle

    rng = np.random.default_rng(0)
    for _ in range(50):
        aa = rng.normal(size=3) * 3.0
        w = wrap_axis_angle(aa)
        assert np.linalg.norm(w) <= math.pi + 1e-9
        R1 = axis_angle_to_matrix(torch.from_numpy(aa)[None])[0]
        R2 = axis_angle_to_matrix(torch.from_numpy(w)[None])[0]
        assert torch.allclose(R1, R2, atol=1e-9)
        ref = aa + rng.normal(size=3) * 0.05
        near = nearest_equivalent_axis_angle(w, ref)
        assert torch.allclose(axis_angle_to_matrix(torch.from_numpy(near)[None])[0], R1, atol=1e-9)
        assert np.linalg.norm(near - ref) <= np.linalg.norm(w - ref) + 1e-9


def test_polish_step_is_the_weak_prior_step_of_the_same_linearisation(body, prior, clip):
    """The free polish (fit_frame's q_polished) equals the LM step of normal equations built with the
    prior at polish_prior_weight, at the same pose and correspondences."""
    cam = Camera.load(clip / "intrinsics.json")
    q_gt = np.load(clip / "gt_pose.npz")["q_camera"]
    seg = segment_person(cv2.imread(str(clip / "depth" / "000006.png"), cv2.IMREAD_UNCHANGED), cam)
    tr = BodyTracker(body, cam, PosePriorEnergy.from_pose_prior(prior))
    frame = tr.frame_data(seg)
    q = torch.from_numpy(q_gt[5].astype(np.float32))
    d2m, m2d, sil_sub, lin = tr._matches(q, frame, tr.config.max_match_m)
    qp, qp2 = (torch.from_numpy(q_gt[k].astype(np.float32)) for k in (5, 4))
    sil = (frame.silhouette, sil_sub, lin)
    H, g, _ = tr._normal_equations(q, d2m, m2d, sil, qp, qp2)
    Hw, gw, _ = tr._normal_equations(q, d2m, m2d, sil, qp, qp2, prior_weight=tr.config.polish_prior_weight)
    from hcap.body.track import lm_solve

    want = q.clone()
    want[tr._free] += lm_solve(Hw, gw, 1e-3)
    got = tr._polish_step(q, H, g, 1e-3)
    assert np.abs(got[6:] - want.double().numpy()[6:]).max() < 1e-4
    assert np.abs(got - q.double().numpy()).max() > 1e-3          # it does move


def test_polish_brings_the_reported_pose_nearer_the_truth(body, prior, clip):
    """Each frame fitted from its two ground-truth poses before: the method's prior holds the
    optimum off the truth, and the polished estimate is nearer it; off, the estimate is the fit."""
    cam = Camera.load(clip / "intrinsics.json")
    q_gt = np.load(clip / "gt_pose.npz")["q_camera"]
    gt = np.load(clip / "gt_joints.npy")
    segs = [segment_person(cv2.imread(str(clip / "depth" / f"{k:06d}.png"), cv2.IMREAD_UNCHANGED), cam)
            for k in range(2, 12)]
    err = {}
    for name, cfg in {"linear": TrackConfig(), "iterated": TrackConfig(polish_iterations=2),
                      "off": TrackConfig(polish_prior_weight=-1.0)}.items():
        tr = BodyTracker(body, cam, PosePriorEnergy.from_pose_prior(prior), cfg)
        fits = [tr.track_frame(s, q_gt[k + 1], q_gt[k], reseed=False) for k, s in enumerate(segs)]
        tracked = mpjpe(tr.joints(np.stack([f.q for f in fits])), gt[2:]).mean_mm
        err[name] = (tracked, mpjpe(tr.joints(np.stack([f.estimate for f in fits])), gt[2:]).mean_mm)
        if name == "off":
            assert all(f.q_polished is None and f.estimate is f.q for f in fits)
    assert err["linear"][0] == pytest.approx(err["off"][0], abs=1e-6)   # the tracked pose is untouched
    assert err["linear"][1] < 0.9 * err["linear"][0], err
    assert err["iterated"][1] < err["linear"][1], err
