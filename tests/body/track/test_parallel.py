""":mod:`hcap.body.track.parallel`: the offline passes on more than one process give the serial poses,
records and checkpoints, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

import hcap.body.track.parallel as parallel
from hcap.body.energies import PosePriorEnergy
from hcap.body.track import BodyTracker, TrackConfig, track_files, track_folder
from hcap.body.track.checkpoint import take_fingerprint
from hcap.body.track.parallel import default_workers, plan_work
from hcap.camera import Camera

from ._helpers import _same_outputs, _small_clip


def test_passes_on_two_processes_give_the_serial_outputs_bit_for_bit(tmp_path, shared_data):
    """Every output of ``hcap body track`` (joints, each array of pose.npz: poses, per-frame poses,
    the pass each frame reports, records) is the serial run's on 2 processes (this one and a worker)."""
    d, cfg = _small_clip(tmp_path, shared_data, frames=6)
    info = {w: track_folder(d / "depth", d / "intrinsics.json", tmp_path / f"w{w}", config_path=cfg, workers=w)
            for w in (1, 2)}
    assert info[1]["from_later_passes"] == info[2]["from_later_passes"]
    _same_outputs(tmp_path / "w1", tmp_path / "w2")


def test_facing_hints_reach_the_passes_a_worker_tracks(tmp_path, shared_data, body, prior):
    """Capture's facing hints (here "away" on every frame, against the render's facing) decide every
    pass's fresh fit on a worker process as in the serial driver: each pass's poses are the serial ones."""
    d, _ = _small_clip(tmp_path, shared_data, frames=6)
    cam = Camera.load(d / "intrinsics.json")
    files = sorted((d / "depth").glob("*.png"))
    cfg = TrackConfig(first_iterations=12)
    facing = ["away"] * len(files)
    fp = take_fingerprint(files, cam, cfg, "default", "default", facing)
    runs = {}
    for w in (1, 2):
        tr = BodyTracker(body, cam, PosePriorEnergy.from_pose_prior(prior), cfg)
        runs[w] = track_files(tr, files, tmp_path / f"w{w}" / "ckpt.npz", fp, facing=facing, workers=w)
    (q1, p1), (q2, p2) = runs[1], runs[2]
    assert p1.n_passes > 1 and np.array_equal(q1, q2)
    assert np.array_equal(p1.cand_q, p2.cand_q)            # every pass's pose of every frame
    for k in p1.cand:
        assert np.array_equal(p1.cand[k], p2.cand[k]), k


@pytest.mark.slow
def test_passes_on_three_processes_give_the_serial_outputs_bit_for_bit(tmp_path, shared_data):
    """... and on 3 (a worker refines pass 1, which this process tracked)."""
    d, cfg = _small_clip(tmp_path, shared_data, frames=8)
    for w in (1, 3):
        track_folder(d / "depth", d / "intrinsics.json", tmp_path / f"w{w}", config_path=cfg, workers=w)
    _same_outputs(tmp_path / "w1", tmp_path / "w3")


@pytest.mark.slow
def test_a_parallel_run_stopped_in_the_refinement_resumes_to_the_serial_result(tmp_path, shared_data, monkeypatch):
    """The checkpoint a parallel run writes once its later passes are merged is one the serial driver
    resumes from (here: after the refinement failed), and the resumed run gives the uninterrupted
    serial run's outputs."""
    d, cfg = _small_clip(tmp_path, shared_data, frames=8)
    track_folder(d / "depth", d / "intrinsics.json", tmp_path / "serial", config_path=cfg, workers=1)

    def broken(*args, **kwargs):
        raise RuntimeError("stopped in the refinement")

    with monkeypatch.context() as m:
        m.setattr(parallel, "refine_passes", broken)
        with pytest.raises(RuntimeError, match="stopped in the refinement"):
            track_folder(d / "depth", d / "intrinsics.json", tmp_path / "resumed", config_path=cfg, workers=2)
    with np.load(tmp_path / "resumed" / "track_checkpoint.npz") as z:
        # the last later pass merged (the refinement's start is the next stage)
        assert int(z["pass_index"]) == TrackConfig().passes - 1 and int(z["pass_done"]) == 8
    track_folder(d / "depth", d / "intrinsics.json", tmp_path / "resumed", config_path=cfg, workers=1)
    _same_outputs(tmp_path / "serial", tmp_path / "resumed")


@pytest.mark.parametrize("n, passes, first", [(2, [1, 2, 3, 4], 1.0), (3, [1, 2, 3, 4], 1.0), (2, [3, 4], 0.0),
                                              (4, [1, 2], 0.5), (2, [], 0.0)])
def test_plan_work_gives_every_pass_and_refinement_to_one_process_and_balances_them(n, passes, first):
    refine = [0, *range(1, 5)]
    tracks, refines = plan_work(n, passes, refine, first)
    assert sorted(p for t in tracks for p in t) == passes
    assert sorted(p for r in refines for p in r) == refine
    loads = [len(t) + len(r) + (first if k == 0 else 0.0) for k, (t, r) in enumerate(zip(tracks, refines))]
    assert max(loads) - min(loads) <= 1.0


def test_default_workers_start_none_for_a_short_take_or_one_pass():
    assert default_workers(parallel.MIN_FRAMES_FOR_WORKERS - 1, 5) == 1
    assert default_workers(1000, 1) == 1
    assert 1 <= default_workers(1000, 5) <= 2
