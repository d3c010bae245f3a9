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
