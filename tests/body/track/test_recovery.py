""":mod:`hcap.body.track.recovery`: limb re-seeding and relocation bring a lost limb or body back."""

from __future__ import annotations

import cv2
import numpy as np
import torch

from hcap.body.depth import segment_person
from hcap.body.energies import PosePriorEnergy
from hcap.body.track import BodyTracker, TrackConfig
from hcap.camera import Camera
from hcap.synthetic.depth import SynthConfig, synthesize


def test_reseeding_brings_back_a_lost_arm(body, prior, arm_out_frame):
    cam = Camera.load(arm_out_frame / "intrinsics.json")
    q_gt = np.load(arm_out_frame / "gt_pose.npz")["q_camera"][0]
    gt = np.load(arm_out_frame / "gt_joints.npy")[0]
    seg = segment_person(cv2.imread(str(arm_out_frame / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED), cam)
    pe = PosePriorEnergy.from_pose_prior(prior)
    tr = BodyTracker(body, cam, pe, TrackConfig())
    # The tracker's belief: the true pose but the left arm where the prior holds a lost arm (its mean).
    li = list(tr.config.reseed_limbs).index("LeftShoulder")
    limb = tr._limbs[li]
    q_lost = q_gt.copy()
    q_lost[limb.columns.numpy()] = limb.angles[0].numpy()
    hand = body.joint_index("LeftHand")

    def hand_error(q):
        return float(np.linalg.norm(tr.joints(q[None])[0, hand] - gt[hand]))

    plain = tr.fit_frame(seg, q_lost, q_lost)
    assert hand_error(plain.q) > 0.25                  # the plain fit keeps the arm lost (~47 cm off)
    assert tr.unexplained_points(tr.frame_data(seg), plain.q).mean() > tr.config.reseed_unexplained
    kept = tr.track_frame(seg, q_lost, q_lost)
    assert kept.reseed_tried and kept.reseeded == 1 + li
    assert hand_error(kept.q) < 0.05                   # back on the data (~1.4 cm)
    off = BodyTracker(body, cam, pe, TrackConfig(reseed_unexplained=0.0)).track_frame(seg, q_lost, q_lost)
    assert not off.reseed_tried and hand_error(off.q) > 0.25
    # A frame the pose explains is left alone.
    fine = tr.track_frame(seg, q_gt, q_gt)
    assert not fine.reseed_tried and hand_error(fine.q) < 0.05


def test_choose_pose_prefers_the_pose_the_depth_shows(body, prior, arm_out_frame):
    """The pose the depth shows beats one with the arm where a lost arm sits, in either order;
    choosing does not move the tracker's own sampling."""
    cam = Camera.load(arm_out_frame / "intrinsics.json")
    q_gt = np.load(arm_out_frame / "gt_pose.npz")["q_camera"][0]
    seg = segment_person(cv2.imread(str(arm_out_frame / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED), cam)
    tr = BodyTracker(body, cam, PosePriorEnergy.from_pose_prior(prior), TrackConfig())
    limb = tr._limbs[list(tr.config.reseed_limbs).index("LeftShoulder")]
    q_lost = q_gt.copy()
    q_lost[limb.columns.numpy()] = limb.angles[0].numpy()      # the arm at the prior's mean
    state = tr._rng.bit_generator.state
    assert tr.choose_pose(seg, [q_lost, q_gt], key=3) == 1
    assert tr.choose_pose(seg, [q_gt, q_lost], key=3) == 0
    assert tr._rng.bit_generator.state == state
    assert tr.choose_pose(seg, [q_lost]) == 0


def test_refined_candidates_score_the_true_arm_below_a_lost_one(body, prior, arm_out_frame):
    """Of two passes' poses, one with the arm where a lost arm sits, the refinement's scores favour
    the refined true one, in either order, and each refined pose is what refine() makes of it."""
    cam = Camera.load(arm_out_frame / "intrinsics.json")
    q_gt = np.load(arm_out_frame / "gt_pose.npz")["q_camera"][0]
    seg = segment_person(cv2.imread(str(arm_out_frame / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED), cam)
    pe = PosePriorEnergy.from_pose_prior(prior)

    def tracker():   # (refinements draw the frame's points from the tracker's generator: fresh ones)
        return BodyTracker(body, cam, pe, TrackConfig())

    tr = tracker()
    limb = tr._limbs[list(tr.config.reseed_limbs).index("LeftShoulder")]
    q_lost = q_gt.copy()
    q_lost[limb.columns.numpy()] = limb.angles[0].numpy()
    hand = body.joint_index("LeftHand")
    gt = np.load(arm_out_frame / "gt_joints.npy")[0]
    no_prev = [(None, None)] * 2
    qs, scores = tr.refine_candidates(seg, [q_lost, q_gt], no_prev, key=4)
    same = tracker()
    refined = [same.refine(seg, q_lost), same.refine(seg, q_gt)]
    assert int(np.argmin(scores)) == 1 and np.array_equal(qs[1], refined[1]) and np.array_equal(qs[0], refined[0])
    assert np.linalg.norm(tr.joints(qs[1][None])[0, hand] - gt[hand]) < 0.05
    assert np.linalg.norm(tr.joints(refined[0][None])[0, hand] - gt[hand]) > 0.15   # refined, still lost
    qs2, scores2 = tracker().refine_candidates(seg, [q_gt, q_lost], no_prev, key=4)
    assert int(np.argmin(scores2)) == 0 and np.linalg.norm(tr.joints(qs2[0][None])[0, hand] - gt[hand]) < 0.05
    qs1, scores1 = tracker().refine_candidates(seg, [q_lost], no_prev[:1])
    assert len(scores1) == 1 and np.isfinite(scores1[0]) and np.array_equal(qs1[0], tracker().refine(seg, q_lost))


def test_first_frame_reseeding_finds_the_limbs_the_rest_pose_left(body, prior, tmp_path, shared_data):
    """A salsa turn's first frame (held-out salsa_27, source frame 480): fitted from the rest pose
    alone, an arm stays down by the body; rounds of re-seeding bring the limbs onto the data."""
    import dataclasses

    synthesize(shared_data("mocap/cmu_daz/salsa_27.bvh"), tmp_path, frames=1, config=SynthConfig(size=(320, 240), start=480))
    cam = Camera.load(tmp_path / "intrinsics.json")
    gt = np.load(tmp_path / "gt_joints.npy")[0]
    seg = segment_person(cv2.imread(str(tmp_path / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED), cam)
    pe = PosePriorEnergy.from_pose_prior(prior)

    def mpjpe(rounds):
        tr = BodyTracker(body, cam, pe, dataclasses.replace(TrackConfig(), first_reseed_rounds=rounds))
        fit = tr.track_frame(seg)
        return float(np.linalg.norm(tr.joints(fit.q[None])[0] - gt, axis=-1).mean()), fit

    before, _ = mpjpe(0)
    after, fit = mpjpe(TrackConfig().first_reseed_rounds)
    assert before > 0.09                 # measured 112 mm
    assert after < 0.05 and fit.reseeded > 0   # measured 34 mm


def test_directed_candidates_aim_the_limb_at_the_unexplained_points(body, prior, arm_out_frame):
    from hcap.body.track import FrameData

    cam = Camera.load(arm_out_frame / "intrinsics.json")
    q = np.load(arm_out_frame / "gt_pose.npz")["q_camera"][0]
    tr = BodyTracker(body, cam, PosePriorEnergy.from_pose_prior(prior), TrackConfig())
    J = tr.joints(q[None])[0]
    for limb in tr._limbs:
        ball, _, end = limb.joints
        target = J[ball] + np.array([0.3, -0.2, -0.25])
        pts = (target + np.random.default_rng(0).normal(0, 0.01, (20, 3))).astype(np.float32)
        frame = FrameData(None, pts, torch.from_numpy(pts), pts, None, None)
        angles = tr.directed_limb_candidates(frame, q, np.ones(20, bool), limb)
        assert angles.shape == (3, 9)
        moved = q.copy()
        moved[limb.columns.numpy()] = angles[0].numpy()
        J2 = tr.joints(moved[None])[0]
        d = J2[end] - J2[ball]
        # Straightened and pointing at the far points; the ball joint itself stays put.
        assert np.dot(d, target - J[ball]) / np.linalg.norm(d) / np.linalg.norm(target - J[ball]) > 0.999
        assert np.linalg.norm(J2[ball] - J[ball]) < 1e-5
        far = FrameData(None, pts + 5.0, torch.from_numpy(pts + 5.0), pts, None, None)
        assert tr.directed_limb_candidates(far, q, np.ones(20, bool), limb).shape[0] == 0   # out of reach
        # Points within the lower segment's reach: that segment alone turned at its joint onto them.
        _, child, _ = limb.joints
        low = J[child] + 0.8 * np.linalg.norm(J[end] - J[child]) * np.array([0.6, -0.48, -0.64])
        pts = (low + np.random.default_rng(1).normal(0, 0.005, (20, 3))).astype(np.float32)
        near = FrameData(None, pts, torch.from_numpy(pts), pts, None, None)
        angles = tr.directed_limb_candidates(near, q, np.ones(20, bool), limb)
        assert angles.shape == (5, 9)
        moved = q.copy()
        moved[limb.columns.numpy()] = angles[3].numpy()
        J2 = tr.joints(moved[None])[0]
        d = J2[end] - J2[child]
        assert np.dot(d, low - J[child]) / np.linalg.norm(d) / np.linalg.norm(low - J[child]) > 0.99
        assert np.linalg.norm(J2[child] - J[child]) < 1e-5   # the upper segment as it was


def test_a_lost_body_is_found_again(body, prior, clip):
    cam = Camera.load(clip / "intrinsics.json")
    q_gt = np.load(clip / "gt_pose.npz")["q_camera"]
    gt = np.load(clip / "gt_joints.npy")
    seg = segment_person(cv2.imread(str(clip / "depth" / "000006.png"), cv2.IMREAD_UNCHANGED), cam)
    pe = PosePriorEnergy.from_pose_prior(prior)
    # The previous poses a metre to the side of the person, and moving away fast.
    q1, q2 = q_gt[5].copy(), q_gt[4].copy()
    q1[0] += 1.0
    q2[0] += 0.5
    cfg = TrackConfig()
    tr = BodyTracker(body, cam, pe, cfg)
    plain = tr.fit_frame(seg, q1, q2)
    # No data reach the body: the plain fit stays lost.
    assert tr.unexplained_points(tr.frame_data(seg), plain.q).mean() > cfg.relocate_unexplained
    found = tr.track_frame(seg, q1, q2)
    assert found.relocated and found.unexplained < 0.05
    assert np.linalg.norm(tr.joints(found.q[None])[0, 0] - gt[6, 0]) < 0.10
    off = BodyTracker(body, cam, pe, TrackConfig(relocate_unexplained=0.0)).track_frame(seg, q1, q2)
    assert not off.relocated and np.linalg.norm(tr.joints(off.q[None])[0, 0] - gt[6, 0]) > 0.5


def test_first_frame_finds_a_raised_forearm_whatever_points_are_drawn(body, prior, tmp_path, shared_data):
    """salsa_27 from source frame 740: fitted from the rest pose, the left upper arm lies on its data
    but the forearm folds across the chest under the raised hand (~67 mm).  Re-seeding aimed by the
    lower segment brings it up for any draw of the frame's points (seeds) and of the prior's; aimed
    by the upper segment alone it hung on the draw (3 of 8 point draws kept the fold)."""
    import dataclasses

    # the whole window (the camera is placed for its motion), its first frame fitted
    synthesize(shared_data("mocap/cmu_daz/salsa_27.bvh"), tmp_path, frames=90, config=SynthConfig(size=(320, 240), start=740))
    cam = Camera.load(tmp_path / "intrinsics.json")
    gt = np.load(tmp_path / "gt_joints.npy")[0]
    seg = segment_person(cv2.imread(str(tmp_path / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED), cam,
                         TrackConfig().depth)
    pe = PosePriorEnergy.from_pose_prior(prior)
    hand = body.joint_index("LeftHand")

    def fit(**cfg):
        tr = BodyTracker(body, cam, pe, dataclasses.replace(TrackConfig(), **cfg))
        j = tr.joints(tr.track_frame(seg).estimate[None])[0]
        return float(np.linalg.norm(j - gt, axis=-1).mean()), float(np.linalg.norm(j[hand] - gt[hand]))

    folded, folded_hand = fit(first_reseed_rounds=0)
    assert folded > 0.05 and folded_hand > 0.2, (folded, folded_hand)   # measured 67 mm, the hand 30 cm off
    errs = [fit(seed=s) for s in range(4)]
    assert max(e for e, _ in errs) < 0.03 and max(h for _, h in errs) < 0.08, errs   # measured 17-21 mm
