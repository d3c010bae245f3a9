""":mod:`hcap.body.track.checkpoint`: an interrupted ``hcap body track`` resumes to the same outputs."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from hcap.body.track import TrackConfig, track_folder
from hcap.errors import InputError

from ._helpers import _same_outputs, _small_clip


@pytest.mark.parametrize("realtime", [False, True])
def test_cli_track_resumes_after_an_interruption(realtime, tmp_path, shared_data, caplog):
    """In the default run and in --realtime (its depth read by a worker process, from the saved silhouette)."""
    # At 320x240 (the person has more points than TrackConfig.n_points: each frame's are drawn at random)
    d, cfg = _small_clip(tmp_path, shared_data, frames=6, size=(320, 240))
    frames = sorted((d / "depth").glob("*.png"))
    good = frames[4].read_bytes()
    frames[4].write_bytes(b"not a png")           # the run stops here with a clear error ...
    out = tmp_path / "out"
    with pytest.raises(InputError, match="frame 4 could not be decoded"):
        track_folder(d / "depth", d / "intrinsics.json", out, config_path=cfg, checkpoint_every=2, realtime=realtime)
    assert (out / "track_checkpoint.npz").exists() and not (out / "joints.npy").exists()
    frames[4].write_bytes(good)                   # ... and, repaired, resumes from its last finished frame
    with caplog.at_level(logging.INFO, logger="hcap.body.track"):
        track_folder(d / "depth", d / "intrinsics.json", out, config_path=cfg, checkpoint_every=2, realtime=realtime)
    assert any("resuming from frame 4 of 6" in r.getMessage() for r in caplog.records)
    track_folder(d / "depth", d / "intrinsics.json", tmp_path / "fresh", config_path=cfg, realtime=realtime)
    # the uninterrupted run's result exactly: the tracker's sampling, its re-seeding schedule and the
    # previous frame's silhouette were saved with the poses
    _same_outputs(out, tmp_path / "fresh")


@pytest.mark.parametrize("stage", ["pass", "refine"])
def test_cli_track_resumes_in_a_later_stage(stage, tmp_path, shared_data, caplog, monkeypatch):
    """A run interrupted (Ctrl-C) in its second, backward pass or in the refinement resumes there,
    not from frame 0, and gives the uninterrupted run's result."""
    import hcap.body.track as tracking

    d, cfg = _small_clip(tmp_path, shared_data, frames=6, size=(320, 240))
    track_folder(d / "depth", d / "intrinsics.json", tmp_path / "whole", config_path=cfg)
    # (a frame's refinement refines every pass's pose: one refine_candidates call a frame)
    owner, name = (tracking.TrackingPass, "step") if stage == "pass" else (tracking.BodyTracker, "refine_candidates")
    original, calls = getattr(owner, name), []

    def interrupted(self, *args, **kwargs):
        calls.append(1)
        if len(calls) == 4:
            raise KeyboardInterrupt
        return original(self, *args, **kwargs)

    out = tmp_path / "out"
    monkeypatch.setattr(owner, name, interrupted)
    with pytest.raises(KeyboardInterrupt):
        track_folder(d / "depth", d / "intrinsics.json", out, config_path=cfg, checkpoint_every=1)
    resumed_calls = []

    def counted(self, *args, **kwargs):
        resumed_calls.append(1)
        return original(self, *args, **kwargs)

    monkeypatch.setattr(owner, name, counted)
    expected_index = 1 if stage == "pass" else TrackConfig().passes   # the refinement follows the passes
    with np.load(out / "track_checkpoint.npz") as z:
        assert int(z["pass_index"]) == expected_index and int(z["pass_done"]) == 3 and len(z["q"]) == 6
    with caplog.at_level(logging.INFO, logger="hcap.body.track"):
        track_folder(d / "depth", d / "intrinsics.json", out, config_path=cfg, checkpoint_every=1)
    passes = TrackConfig().passes
    message = f"resuming pass 2 of {passes} after 3 of its frames" if stage == "pass" else "resuming the refinement after 3"
    assert any(message in r.getMessage() for r in caplog.records)
    # Only what was left is done again: pass 2's frames 2-0 and the six of each pass after it, or the
    # refinement's frames 3-5.
    assert len(resumed_calls) == (3 + 6 * (passes - 2) if stage == "pass" else 3), len(resumed_calls)
    _same_outputs(out, tmp_path / "whole")


@pytest.mark.slow
def test_cli_track_restarts_from_an_unusable_checkpoint(tmp_path, shared_data, caplog):
    """A truncated or incomplete checkpoint (a run killed mid-write where renames are not atomic, a
    file from another version) is warned about by name and the run starts afresh: never a zipfile
    traceback, never a resume from half a state."""
    d, cfg = _small_clip(tmp_path, shared_data, frames=4)
    fresh = tmp_path / "fresh"
    track_folder(d / "depth", d / "intrinsics.json", fresh, config_path=cfg)
    expected = np.load(fresh / "joints.npy")
    # A real checkpoint: a run stopped by a broken frame 3 after checkpointing frames 0-2.
    frames = sorted((d / "depth").glob("*.png"))
    good = frames[3].read_bytes()
    frames[3].write_bytes(b"not a png")
    with pytest.raises(InputError):
        track_folder(d / "depth", d / "intrinsics.json", tmp_path / "stopped", config_path=cfg, checkpoint_every=1)
    frames[3].write_bytes(good)
    real = tmp_path / "stopped" / "track_checkpoint.npz"
    with np.load(real, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    assert len(arrays["q"]) == 3 and arrays["sequence_history"].shape == (2, arrays["q"].shape[1])
    assert arrays["previous_mask"].shape == (120, 160) and arrays["sequence_recent"].shape == (3, 4)
    broken = {
        "truncated": lambda p: p.write_bytes(real.read_bytes()[: real.stat().st_size // 2]),
        "incomplete": lambda p: np.savez(p, **{k: v for k, v in arrays.items() if k != "energy"}),
        # (a checkpoint of an earlier version, before the sequence's state was saved)
        "earlier version": lambda p: np.savez(p, **{k: v for k, v in arrays.items() if k != "sequence_recent"}),
        "ragged": lambda p: np.savez(p, **{**arrays, "q": arrays["q"][:2]}),
        "bad history": lambda p: np.savez(p, **{**arrays, "sequence_history": arrays["sequence_history"][:, :5]}),
        "bad recent": lambda p: np.savez(p, **{**arrays, "sequence_recent": arrays["sequence_recent"][:, :3]}),
        "bad sampling": lambda p: np.savez(p, **{**arrays, "sequence_sampling": np.array('{"bit_generator": "MT"}')}),
        "mask of another size": lambda p: np.savez(p, **{**arrays, "previous_mask": arrays["previous_mask"][:60]}),
    }
    for name, write in broken.items():
        out = tmp_path / name
        out.mkdir()
        ckpt = out / "track_checkpoint.npz"
        write(ckpt)
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="hcap.body.track"):
            track_folder(d / "depth", d / "intrinsics.json", out, config_path=cfg)
        warned = [r.getMessage() for r in caplog.records if "starting from frame 0" in r.getMessage()]
        assert len(warned) == 1 and str(ckpt) in warned[0], (name, warned)
        assert np.allclose(np.load(out / "joints.npy"), expected, atol=1e-6), name
        assert not ckpt.exists()
