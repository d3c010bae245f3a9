""":mod:`hcap.body.track.offline`: the passes, the refinement, the choice over the take and the smoothing,
the same through ``BodyTracker.fit`` and ``track_folder``."""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest

from hcap.body.depth import segment_person, segment_take
from hcap.body.energies import PosePriorEnergy
from hcap.body.evaluate import mpjpe
from hcap.body.track import BodyTracker, TrackConfig, choose_passes, track_folder
from hcap.camera import Camera
from hcap.config import load_config
from hcap.synthetic.depth import SynthConfig, synthesize

from ._helpers import _same_outputs, _small_clip


def test_cli_track_reports_per_frame_the_pass_that_explains_the_depth_better(tmp_path, shared_data, body, prior):
    """passes: frames the first (forward) pass keeps are the forward-only run's, bit for bit; the
    frames a later pass took are explained better by its pose than by the forward one."""
    d, cfg = _small_clip(tmp_path, shared_data, frames=8)
    fwd_cfg = tmp_path / "forward.toml"
    cfg.write_text(cfg.read_text() + "refine_iterations = 0\n")   # (it would mix each frame's neighbours in)
    fwd_cfg.write_text(cfg.read_text() + "passes = 1\n")
    track_folder(d / "depth", d / "intrinsics.json", tmp_path / "fwd", config_path=fwd_cfg)
    info = track_folder(d / "depth", d / "intrinsics.json", tmp_path / "both", config_path=cfg)
    with np.load(tmp_path / "fwd" / "pose.npz") as a, np.load(tmp_path / "both" / "pose.npz") as b:
        q_fwd, q_both, which, which_fwd = a["q_per_frame"], b["q_per_frame"], b["pass_index"], a["pass_index"]
    assert not which_fwd.any() and set(which.tolist()) <= set(range(TrackConfig().passes))
    assert info["from_later_passes"] == [int((which == p).sum()) for p in range(1, TrackConfig().passes)]
    back = which > 0
    assert 0 < back.sum() < len(back), which              # the first and a later pass win frames on this clip
    assert np.array_equal(q_both[~back], q_fwd[~back])
    assert not np.allclose(q_both[back], q_fwd[back])
    cam = Camera.load(d / "intrinsics.json")
    tr = BodyTracker(body, cam, PosePriorEnergy.from_pose_prior(prior), load_config(TrackConfig, cfg))
    files = sorted((d / "depth").glob("*.png"))
    floor = segment_person(cv2.imread(str(files[0]), cv2.IMREAD_UNCHANGED), cam).floor
    for i in np.flatnonzero(back):
        seg = segment_person(cv2.imread(str(files[i]), cv2.IMREAD_UNCHANGED), cam, floor=floor)
        assert tr.choose_pose(seg, [q_fwd[i], q_both[i]], key=i) == 1, i


def test_passes_chosen_over_the_take_make_no_frame_by_frame_comparison(tmp_path, shared_data, monkeypatch):
    """With every pass's pose refined and the passes chosen over the take (the defaults), a later
    pass's fit is not compared with the pose reported so far (choose_pose): the choice over the take
    replaces those poses.  The result is the one the comparisons gave."""
    import hcap.body.track as tracking

    d, cfg = _small_clip(tmp_path, shared_data, frames=6)
    calls = []
    choose = tracking.BodyTracker.choose_pose
    monkeypatch.setattr(tracking.BodyTracker, "choose_pose", lambda self, *a, **k: calls.append(1) or choose(self, *a, **k))
    track_folder(d / "depth", d / "intrinsics.json", tmp_path / "plain", config_path=cfg)
    assert not calls
    step = tracking.TrackingPass.step
    monkeypatch.setattr(tracking.TrackingPass, "step", lambda self, *a: step(self, *a[:4], True))
    track_folder(d / "depth", d / "intrinsics.json", tmp_path / "compared", config_path=cfg)
    assert len(calls) == 6 * (TrackConfig().passes - 1)
    _same_outputs(tmp_path / "plain", tmp_path / "compared")


def test_track_folder_and_body_tracker_fit_report_the_same_poses(tmp_path, shared_data, body, prior):
    """The library's whole-take fit and ``hcap body track`` run the same passes and refinement (every
    pass's pose refined, the chosen pass recorded): the same poses and pass per frame."""
    d, cfg = _small_clip(tmp_path, shared_data, frames=6)
    track_folder(d / "depth", d / "intrinsics.json", tmp_path / "out", config_path=cfg)
    cam = Camera.load(d / "intrinsics.json")
    config = load_config(TrackConfig, cfg)
    segs, seg, floor = [], None, None
    for f in sorted((d / "depth").glob("*.png")):
        seg = segment_person(cv2.imread(str(f), cv2.IMREAD_UNCHANGED), cam, config.depth, floor=floor, previous=seg)
        floor = seg.floor if floor is None else floor
        segs.append(seg)
    tr = BodyTracker(body, cam, PosePriorEnergy.from_pose_prior(prior), config).fit(segs)
    with np.load(tmp_path / "out" / "pose.npz") as z:
        assert np.allclose(z["q_per_frame"], tr.poses_per_frame_, atol=1e-9)
        assert np.allclose(z["q"], tr.poses_, atol=1e-9)             # smoothed over time by both
        assert np.array_equal(z["pass_index"], tr.pass_index_) and len(set(tr.pass_index_.tolist())) > 1


@pytest.mark.parametrize("settings", ["", "refine_every_pass = false\n"])
def test_cli_track_a_take_that_starts_before_the_person_is_in_view(settings, tmp_path, shared_data, body, prior):
    """Frames before the first person (a take started on the empty room) hold the pose its first
    frame reports, not tracked; the frames from it on are those of the take started there (with the
    refinement of every pass's pose and with that of the reported pose only)."""
    d, cfg = _small_clip(tmp_path, shared_data, frames=6)
    cfg.write_text(cfg.read_text() + settings)
    files = sorted((d / "depth").glob("*.png"))
    later = tmp_path / "from2"
    later.mkdir()
    for f in files[2:]:
        shutil.copy(f, later / f.name)
    for f in files[:2]:
        cv2.imwrite(str(f), np.full((120, 160), 3000, np.uint16))   # a wall at 3 m, nobody
    track_folder(d / "depth", d / "intrinsics.json", tmp_path / "all", config_path=cfg)
    track_folder(later, d / "intrinsics.json", tmp_path / "late", config_path=cfg)
    with np.load(tmp_path / "all" / "pose.npz") as a, np.load(tmp_path / "late" / "pose.npz") as b:
        assert a["tracked"].tolist() == [False, False, True, True, True, True]
        assert np.array_equal(a["q_per_frame"][2:], b["q_per_frame"])
        assert np.array_equal(a["q_per_frame"][0], b["q_per_frame"][0]) and np.array_equal(a["q_per_frame"][1], b["q_per_frame"][0])
        assert np.isnan(a["head_center"][:2]).all() and np.isfinite(a["q"]).all()
        q_cli = a["q_per_frame"]
    assert np.isfinite(np.load(tmp_path / "all" / "joints.npy")).all()
    # The library's whole-take fit holds them the same way.
    cam = Camera.load(d / "intrinsics.json")
    config = load_config(TrackConfig, cfg)
    segs = [f.segment for f in segment_take(files, cam, config.depth)]
    tr = BodyTracker(body, cam, PosePriorEnergy.from_pose_prior(prior), config).fit(segs)
    assert np.allclose(tr.poses_per_frame_, q_cli, atol=1e-9) and [f.tracked for f in tr.fits_] == [False, False] + [True] * 4
    with pytest.raises(ValueError, match="no frame has a person"):
        BodyTracker(body, cam, PosePriorEnergy.from_pose_prior(prior), config).fit([None, None])


def test_refine_brings_tracked_poses_nearer_the_truth_and_zero_iterations_is_identity(body, prior, clip):
    """The offline refinement of a tracked take (each frame against the refined ones before it) is
    nearer the truth than the estimates it starts from; with 0 iterations it returns them."""
    cam = Camera.load(clip / "intrinsics.json")
    gt = np.load(clip / "gt_joints.npy")
    segs, floor = [], None
    for k in range(12):
        segs.append(segment_person(cv2.imread(str(clip / "depth" / f"{k:06d}.png"), cv2.IMREAD_UNCHANGED), cam,
                                   floor=floor))
        floor = segs[-1].floor
    tr = BodyTracker(body, cam, PosePriorEnergy.from_pose_prior(prior), TrackConfig(passes=1, refine_iterations=0))
    est = tr.fit(segs).poses_per_frame_
    refiner = BodyTracker(body, cam, PosePriorEnergy.from_pose_prior(prior), TrackConfig())
    refined = est.copy()
    for i, seg in enumerate(segs):
        refined[i] = refiner.refine(seg, est[i], refined[i - 1] if i else None, refined[i - 2] if i > 1 else None)
    before, after = mpjpe(tr.joints(est), gt).mean_mm, mpjpe(tr.joints(refined), gt).mean_mm
    assert after < 0.9 * before, (before, after)
    assert np.array_equal(tr.refine(segs[3], est[3], est[2], est[1]), est[3])


def test_smooth_poses_filters_rotations_as_rotations(clip):
    from scipy.ndimage import gaussian_filter1d
    from scipy.spatial.transform import Rotation

    from hcap.body.track import smooth_poses

    # About one axis the quaternion filter is the plain filter of the angle.
    q = np.zeros((9, 9))
    q[:, 7] = np.linspace(0.2, 1.0, 9) + 0.05 * (-1) ** np.arange(9)
    assert np.allclose(smooth_poses(q, 1.0)[:, 7], gaussian_filter1d(q[:, 7], 1.0, mode="nearest"), atol=2e-3)
    # A spin through pi flips the axis-angle's sign; the rotations stay continuous.
    ang = np.linspace(np.pi - 0.3, np.pi + 0.3, 9)
    spin = np.zeros((9, 6))
    spin[:, 3:] = Rotation.from_euler("y", ang[:, None]).as_rotvec()
    got = Rotation.from_rotvec(smooth_poses(spin, 1.0)[:, 3:])
    want = Rotation.from_euler("y", gaussian_filter1d(ang, 1.0, mode="nearest")[:, None])
    assert (got * want.inv()).magnitude().max() < 2e-3
    # Noisy ground-truth poses of the clip come out nearer the truth.
    q_gt = np.load(clip / "gt_pose.npz")["q_camera"]
    noisy = q_gt + np.random.default_rng(0).normal(0.0, 0.03, q_gt.shape)
    def err(x):
        return np.abs(x - q_gt).mean()
    assert err(smooth_poses(noisy, 1.0)) < 0.7 * err(noisy)


def test_refinement_with_the_plane_weighted_data_term_stays_nearer_the_truth(body, prior, shared_data, tmp_path):
    """From the true poses of a noise-free render, the refinement's energy should keep the truth: the
    point-to-point data->model half (tangent weight 1) moves the limbs to line the sparse vertices up
    with the depth, the plane-weighted one (the refinement's 0.3) much less."""
    from hcap.synthetic.depth import SensorModel

    clean = SensorModel(sigma0_m=0.0, sigma2_m=0.0, edge_drop=0.0, grazing_start_deg=89.0, grazing_end_deg=89.9,
                        projector_baseline_m=0.0)
    synthesize(shared_data("mocap/cmu_daz/martial_08.bvh"), tmp_path, frames=25,
               config=SynthConfig(size=(320, 240), start=300, sensor=clean))
    cam = Camera.load(tmp_path / "intrinsics.json")
    q_gt = np.load(tmp_path / "gt_pose.npz")["q_camera"]
    gt = np.load(tmp_path / "gt_joints.npy")
    trackers = {tw: BodyTracker(body, cam, PosePriorEnergy.from_pose_prior(prior),
                                TrackConfig(refine_iterations=16, refine_tangent_weight=tw)) for tw in (1.0, 0.3)}
    err = {tw: [] for tw in trackers}
    seg = None
    for i in range(25):
        seg = segment_person(cv2.imread(str(tmp_path / "depth" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED), cam, previous=seg)
        if i >= 2 and i % 3 == 0:
            for tw, tr in trackers.items():
                q = tr.refine(seg, q_gt[i], q_gt[i - 1], q_gt[i - 2])
                err[tw].append(mpjpe(tr.joints(q[None]), gt[i:i + 1]).mean_mm)
    mean = {tw: float(np.mean(e)) for tw, e in err.items()}
    assert mean[0.3] < 0.8 * mean[1.0], mean


def test_choose_passes_finds_the_cheapest_path_and_breaks_it_at_frames_without_candidates():
    """The Viterbi choice against brute force over every path: its cost (scores plus the weighted
    squared joint jumps between consecutive frames) is the least, on random cases with missing
    candidates and frames without any (-1, the path broken there)."""
    import itertools

    def cost(path, S, Jt, w):
        c = 0.0
        for f, p in enumerate(path):
            if p >= 0:
                c += S[p, f]
                if f and path[f - 1] >= 0:
                    c += w * ((Jt[p, f] - Jt[path[f - 1], f - 1]) ** 2).sum(-1).mean() * 1e4
        return c

    rng = np.random.default_rng(1)
    breaks = 0
    for _ in range(150):
        P, F = int(rng.integers(1, 4)), int(rng.integers(1, 6))
        S = rng.random((P, F))
        S[rng.random((P, F)) < 0.25] = np.inf
        Jt = rng.normal(size=(P, F, 2, 3)) * 0.1
        w = float(rng.choice([0.0, 0.01, 1.0]))
        got = choose_passes(S, Jt, w)
        options = [np.flatnonzero(np.isfinite(S[:, f])).tolist() or [-1] for f in range(F)]
        best = min(cost(path, S, Jt, w) for path in itertools.product(*options))
        assert cost(tuple(got), S, Jt, w) == pytest.approx(best, abs=1e-9)
        assert [g == -1 for g in got] == [opts == [-1] for opts in options]
        breaks += sum(opts == [-1] for opts in options)
    assert breaks > 10
    with pytest.raises(ValueError, match="scores must have shape"):
        choose_passes(np.zeros((2, 3)), np.zeros((2, 4, 1, 3)), 0.01)


def test_fit_smooths_a_whole_take_by_the_output_smoothing_as_track_folder_does(tmp_path, shared_data, body, prior):
    """``BodyTracker.fit`` reports a whole take's poses smoothed over time by ``output_smoothing_frames``
    (``track_folder`` always did; fit ignored it), the per-frame poses in ``poses_per_frame_``; 0 turns
    the smoothing off, and a run going on from ``q_start`` (not a whole take) is not smoothed."""
    from dataclasses import replace

    from hcap.body.track import smooth_poses

    d, cfg = _small_clip(tmp_path, shared_data, frames=6)
    cam = Camera.load(d / "intrinsics.json")
    config = replace(load_config(TrackConfig, cfg), passes=1, refine_iterations=0)
    segs = [f.segment for f in segment_take(sorted((d / "depth").glob("*.png")), cam, config.depth)]
    energy = PosePriorEnergy.from_pose_prior(prior)
    tr = BodyTracker(body, cam, energy, config).fit(segs)
    assert config.output_smoothing_frames > 0
    assert np.array_equal(tr.poses_, smooth_poses(tr.poses_per_frame_, config.output_smoothing_frames))
    assert np.abs(tr.poses_ - tr.poses_per_frame_).max() > 1e-3       # (it did smooth)
    assert np.array_equal(tr.poses_per_frame_, np.stack([f.estimate for f in tr.fits_]))
    off = BodyTracker(body, cam, energy, replace(config, output_smoothing_frames=0.0)).fit(segs)
    assert np.array_equal(off.poses_, off.poses_per_frame_) and np.array_equal(off.poses_per_frame_, tr.poses_per_frame_)
    going_on = BodyTracker(body, cam, energy, config).fit(segs[2:], q_start=tr.poses_per_frame_[:2])
    assert np.array_equal(going_on.poses_, going_on.poses_per_frame_)
