""":mod:`hcap.body.track.sequence`: a take's frame-to-frame state, saved and resumed exactly."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from hcap.body.depth import segment_person, segment_take
from hcap.body.energies import PosePriorEnergy
from hcap.body.track import BodyTracker, TrackConfig
from hcap.camera import Camera


def test_body_sequence_state_goes_on_exactly_as_the_sequence(body, prior, clip, tmp_path):
    """A sequence rebuilt from its saved state (npz, no pickle) on a fresh tracker has the same poses,
    recent fits and point sampling, and fits the next frames bit for bit as the original does."""
    from hcap.body.track import BodySequence, reseed_due

    cam = Camera.load(clip / "intrinsics.json")
    segs = [f.segment for f in segment_take(sorted((clip / "depth").glob("*.png"))[:6], cam, TrackConfig().depth)]
    pe = PosePriorEnergy.from_pose_prior(prior)
    seq = BodySequence(BodyTracker(body, cam, pe, TrackConfig()))
    for seg in segs[:4]:
        seq.step(seg)
    np.savez(tmp_path / "state.npz", **seq.state())
    with np.load(tmp_path / "state.npz", allow_pickle=False) as z:
        state = {k: z[k] for k in z.files}
    fresh = BodyTracker(body, cam, pe, TrackConfig())
    # Each frame's points are drawn by a generator seeded with those points (the same depth, the same
    # draw), not by the tracker's running one: four frames drawn leave it as a fresh tracker's.
    assert fresh.sampling_state == seq.tracker.sampling_state
    assert np.array_equal(fresh.frame_data(segs[4]).points_np, seq.tracker.frame_data(segs[4]).points_np)
    assert not np.array_equal(fresh.frame_data(segs[4]).points_np, fresh.frame_data(segs[3]).points_np)
    resumed = BodySequence.from_state(fresh, state)
    assert resumed.recent == seq.recent and len(seq.recent) == 4
    assert np.array_equal(resumed.history, seq.history) and np.array_equal(resumed.last_estimate, seq.last_estimate)
    assert fresh.sampling_state == seq.tracker.sampling_state
    for seg in segs[4:]:
        assert np.array_equal(resumed.step(seg).q, seq.step(seg).q)
    # A re-seeding tried in vain on the last frame holds the next try off in the resumed run too.
    vain = {**state, "recent": np.array([[1.0, 0.01, 1.0, 0.0]])}
    assert reseed_due(BodySequence.from_state(fresh, state).recent, 3)
    assert not reseed_due(BodySequence.from_state(fresh, vain).recent, 3)
    with pytest.raises(ValueError, match="history has shape"):
        BodySequence.from_state(fresh, {**state, "history": state["history"][:, :5]})
    with pytest.raises(ValueError, match="lacks recent"):
        BodySequence.from_state(fresh, {k: v for k, v in state.items() if k != "recent"})
    with pytest.raises(ValueError, match="sampling"):
        BodySequence.from_state(fresh, {**state, "sampling": np.array("[1, 2]")})


def test_no_velocity_across_a_reseeded_limb_or_a_relocated_body(body, prior, arm_out_frame, clip):
    """After a frame re-seeds a limb, the next frame starts that limb where it was found (the last two
    poses agree on its angles; the rest keeps its velocity); after a relocation, the whole body."""
    from hcap.body.track import BodySequence

    cam = Camera.load(arm_out_frame / "intrinsics.json")
    q_gt = np.load(arm_out_frame / "gt_pose.npz")["q_camera"][0]
    seg = segment_person(cv2.imread(str(arm_out_frame / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED), cam)
    pe = PosePriorEnergy.from_pose_prior(prior)
    tr = BodyTracker(body, cam, pe, TrackConfig())
    li = list(tr.config.reseed_limbs).index("LeftShoulder")
    cols = tr._limbs[li].columns.numpy()
    q_lost = q_gt.copy()
    q_lost[cols] = tr._limbs[li].angles[0].numpy()
    q_before = q_lost.copy()
    q_before[cols] += 0.05                    # the lost arm was moving
    seq = BodySequence(tr, np.stack([q_before, q_lost]))
    fit = seq.step(seg)
    assert fit.reseeded == 1 + li
    older, newer = seq.history
    assert np.array_equal(newer, fit.q) and np.array_equal(older[cols], fit.q[cols])
    others = np.setdiff1d(np.arange(len(q_lost)), cols)
    assert np.array_equal(older[others], q_lost[others])

    cam = Camera.load(clip / "intrinsics.json")
    q_gt = np.load(clip / "gt_pose.npz")["q_camera"]
    seg = segment_person(cv2.imread(str(clip / "depth" / "000006.png"), cv2.IMREAD_UNCHANGED), cam)
    q1, q2 = q_gt[5].copy(), q_gt[4].copy()   # a metre to the side and moving away (see the test above)
    q1[0] += 1.0
    q2[0] += 0.5
    seq = BodySequence(BodyTracker(body, cam, pe, TrackConfig()), np.stack([q2, q1]))
    fit = seq.step(seg)
    assert fit.relocated and np.array_equal(seq.history, np.stack([fit.q, fit.q]))


def test_reseed_schedule_retries_later():
    from hcap.body.track import FrameFit, reseed_due

    def fit(share=0.002, tried=False, kept=0):
        return FrameFit(q=np.zeros(3), energy=0.0, iterations=2, icp_rms_m=0.01, unexplained=share,
                        reseed_tried=tried, reseeded=kept)

    cfg = TrackConfig()
    assert reseed_due([], cfg.reseed_retry_every)
    assert not reseed_due([fit(), fit(0.03, tried=True)], 3)            # a vain try one frame ago
    assert not reseed_due([fit(0.03, tried=True), fit()], 3)            # ... two frames ago
    assert reseed_due([fit(0.03, tried=True), fit(), fit()], 3)         # ... three: due again
    assert reseed_due([fit(), fit(0.03, tried=True, kept=1)], 3)        # a try that brought a limb back


def test_still_depth_is_told_from_motion_through_the_sensor_noise(body):
    """depth_is_still on the Kinect noise model: the same body rendered again with fresh noise is
    still at 2.5-4 m; the body stepped 5 cm sideways is not."""
    from hcap.body.track.sequence import depth_is_still, depth_signature
    from hcap.synthetic.depth import KINECT_V1_FOCAL_640, Room, SensorModel, look_at, render_depth

    cfg = TrackConfig()
    cam = Camera.from_focal(KINECT_V1_FOCAL_640, (640, 480)).scaled((320, 240))
    q = body.zero_pose().numpy().reshape(-1)
    stepped = q.copy()
    stepped[0] += 0.05
    rng = np.random.default_rng(3)
    for dist in (2.5, 4.0):
        M = look_at(np.array([0.0, 1.0, dist]), np.array([0.0, 0.9, 0.0]))

        def sig(pose):
            r = render_depth(body, pose, cam, M, Room(floor_y=0.0, wall_z=-1.0), SensorModel.kinect_v1(), rng)
            seg = segment_person(np.round(r.depth_m * 1000).astype(np.uint16), cam)
            return depth_signature(seg, cfg.still_block_px)

        a, b, c = sig(q), sig(q), sig(stepped)
        args = (cfg.still_changed_share, cfg.still_coverage, cfg.still_depth_m)
        assert depth_is_still(a, b, *args), dist
        assert not depth_is_still(a, c, *args), dist


def test_a_repeated_frame_starts_from_the_last_pose(body, prior, clip):
    """On a frame repeated, the sequence fits from the last pose with E_smooth held there (no
    velocity); on a frame the body moved in (the clip's body creeps ~1.3 mm a frame: frame 11 is
    ~14 mm on) from the constant-velocity guess again."""
    from hcap.body.track import BodySequence

    cam = Camera.load(clip / "intrinsics.json")
    segs = [segment_person(cv2.imread(str(clip / "depth" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED), cam) for i in (0, 11)]
    tr = BodyTracker(body, cam, PosePriorEnergy.from_pose_prior(prior), TrackConfig(first_iterations=12))
    seq = BodySequence(tr, reseed=False)
    q0 = seq.step(segs[0]).q
    q1 = seq.step(segs[0]).q
    q2 = seq.step(segs[0]).q
    assert np.array_equal(q2, tr.track_frame(segs[0], q1, q1, reseed=False).q)
    assert not np.array_equal(q2, tr.track_frame(segs[0], q1, q0, reseed=False).q)
    q3 = seq.step(segs[1]).q
    assert np.array_equal(q3, tr.track_frame(segs[1], q2, q1, reseed=False).q)
