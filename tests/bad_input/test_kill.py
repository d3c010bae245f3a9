"""Killed runs: no process left after SIGKILL of the command, the lock taken over by the next run,
and a resume that starts afresh when the recording changed under the same names."""

from __future__ import annotations

import logging
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from ._procs import alive, descendants


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    """Tracking settings for runs that only need to stop and resume: no refinement, no smoothing."""
    p = tmp_path_factory.mktemp("quick") / "quick.toml"
    p.write_text("first_iterations = 12\nrefine_iterations = 0\noutput_smoothing_frames = 0.0\n")
    return p


def _long_take(depth_clip: Path, dest: Path, n: int) -> Path:
    """``n`` frames made of the clip's frames in turn (a take long enough to be killed in)."""
    dest.mkdir(parents=True)
    src = sorted((depth_clip / "depth").glob("*.png"))
    for k in range(n):
        shutil.copyfile(src[k % len(src)], dest / f"{k:06d}.png")
    return dest


def _kill_when_working(argv: list[str], ready, timeout: float = 120.0) -> set[int]:
    """Start ``python -m hcap argv``; once ``ready(pid)`` holds, SIGKILL it; its descendants then."""
    p = subprocess.Popen([sys.executable, "-m", "hcap", *map(str, argv)], stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL)
    deadline = time.time() + timeout
    try:
        while not ready(p.pid):
            assert p.poll() is None, "the run ended before it could be killed"
            assert time.time() < deadline, "the run never got to work"
            time.sleep(0.1)
        kids = descendants(p.pid)
        p.send_signal(signal.SIGKILL)
        p.wait()
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    return kids


def _wait_gone(kids: set[int], seconds: float = 10.0) -> set[int]:
    deadline = time.time() + seconds
    while alive(kids) and time.time() < deadline:
        time.sleep(0.1)
    left = alive(kids)
    for k in left:
        os.kill(k, signal.SIGKILL)
    return left


def test_sigkill_of_realtime_track_leaves_no_process(depth_clip, fast_track_config, tmp_path):
    depth = _long_take(depth_clip, tmp_path / "depth", 400)
    out = tmp_path / "out"

    def working(pid):   # the depth worker and the resource tracker are up, and frames are being fitted
        return len(descendants(pid)) >= 2 and (out / ".hcap.lock").exists()

    kids = _kill_when_working(["body", "track", depth, "--intrinsics", depth_clip / "intrinsics.json", "--out", out,
                               "--config", fast_track_config, "--realtime"], working)
    assert len(kids) >= 2
    assert not _wait_gone(kids), "a process of the killed run is still running"
    # The killed run's lock is stale: the next run takes it over (and is not refused).
    from hcap.cli import main

    assert main(["body", "track", str(depth), "--intrinsics", str(depth_clip / "intrinsics.json"), "--out", str(out),
                 "--config", str(fast_track_config), "--realtime", "--frames", "6"]) == 0
    assert (out / "joints.npy").is_file() and not (out / ".hcap.lock").exists()


def _replace_take(depth: Path) -> None:
    """Another take under the same names: the frames in reverse order (the same person, moving back)."""
    files = sorted(depth.glob("*.png"))
    data = [f.read_bytes() for f in files]
    for f, d in zip(files, reversed(data)):
        f.write_bytes(d)


def test_track_resume_after_a_change_of_recording_starts_afresh(depth_clip, quick, tmp_path, caplog):
    """A stopped run's checkpoint, then the take replaced by another under the same names: the next run
    warns and tracks the new take from frame 0, giving the fresh run's outputs."""
    from hcap.body.track import track_folder
    from hcap.errors import InputError

    depth = _long_take(depth_clip, tmp_path / "depth", 6)
    good = (depth / "000004.png").read_bytes()
    (depth / "000004.png").write_bytes(b"broken")
    out = tmp_path / "out"
    kw = dict(config_path=quick, checkpoint_every=2, realtime=True)
    with pytest.raises(InputError):
        track_folder(depth, depth_clip / "intrinsics.json", out, **kw)
    assert (out / "track_checkpoint.npz").exists()
    (depth / "000004.png").write_bytes(good)
    _replace_take(depth)                            # another take under the same names
    with caplog.at_level(logging.INFO):
        track_folder(depth, depth_clip / "intrinsics.json", out, **kw)
    text = caplog.text
    assert "resuming from frame" not in text, text
    assert "starting from frame 0" in text
    track_folder(depth, depth_clip / "intrinsics.json", tmp_path / "fresh", **kw)
    assert np.array_equal(np.load(out / "joints.npy"), np.load(tmp_path / "fresh" / "joints.npy"))


@pytest.mark.slow
def test_track_resume_with_the_same_recording_still_resumes(depth_clip, quick, tmp_path, caplog):
    """(The fingerprint must not make every resume a fresh start: same bytes, new times, resumes.)"""
    from hcap.body.track import track_folder
    from hcap.errors import InputError

    depth = _long_take(depth_clip, tmp_path / "depth", 6)
    good = (depth / "000004.png").read_bytes()
    (depth / "000004.png").write_bytes(b"broken")
    out = tmp_path / "out"
    kw = dict(config_path=quick, checkpoint_every=2, realtime=True)
    with pytest.raises(InputError):
        track_folder(depth, depth_clip / "intrinsics.json", out, **kw)
    (depth / "000004.png").write_bytes(good)
    for f in depth.iterdir():
        os.utime(f, (1, 1))
    with caplog.at_level(logging.INFO):
        track_folder(depth, depth_clip / "intrinsics.json", out, **kw)
    assert "resuming from frame 4 of 6" in caplog.text


@pytest.mark.slow
def test_track_checkpoint_with_a_doctored_pass_index_starts_afresh(depth_clip, quick, tmp_path, caplog, monkeypatch):
    """A run stopped (Ctrl-C) in its second pass leaves a later-stage checkpoint; with its pass index set
    to 99 the next run warns and starts afresh (before: resumed, and the output was 0.61 m off)."""
    import hcap.body.track as tracking
    from hcap.body.track import track_folder

    depth = _long_take(depth_clip, tmp_path / "depth", 6)
    out = tmp_path / "out"
    kw = dict(config_path=quick, checkpoint_every=1, passes=2)
    original, calls = tracking.TrackingPass.step, []

    def interrupted(self, *args, **kwargs):
        calls.append(1)
        if len(calls) == 4:
            raise KeyboardInterrupt
        return original(self, *args, **kwargs)

    monkeypatch.setattr(tracking.TrackingPass, "step", interrupted)
    with pytest.raises(KeyboardInterrupt):
        track_folder(depth, depth_clip / "intrinsics.json", out, **kw)
    monkeypatch.setattr(tracking.TrackingPass, "step", original)
    ckpt = out / "track_checkpoint.npz"
    with np.load(ckpt, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    assert int(arrays["pass_index"]) == 1 and len(arrays["q"]) == 6
    arrays["pass_index"] = np.array(99)
    np.savez(ckpt, **arrays)
    with caplog.at_level(logging.WARNING):
        track_folder(depth, depth_clip / "intrinsics.json", out, **kw)
    assert "pass_index is 99" in caplog.text and "starting from frame 0" in caplog.text
    track_folder(depth, depth_clip / "intrinsics.json", tmp_path / "fresh", **kw)
    assert np.array_equal(np.load(out / "joints.npy"), np.load(tmp_path / "fresh" / "joints.npy"))


@pytest.mark.parametrize("damage", [pytest.param("stream", marks=pytest.mark.slow),
                                    pytest.param("garbage", marks=pytest.mark.slow), "nan_poses"])
def test_damaged_track_checkpoint_never_blocks(damage, depth_clip, quick, tmp_path, caplog):
    from hcap.body.track import track_folder
    from hcap.errors import InputError

    from .test_files import _damaged_stream

    depth = _long_take(depth_clip, tmp_path / "depth", 6)
    good = (depth / "000004.png").read_bytes()
    (depth / "000004.png").write_bytes(b"broken")
    out = tmp_path / "out"
    kw = dict(config_path=quick, checkpoint_every=2, realtime=True)
    with pytest.raises(InputError):
        track_folder(depth, depth_clip / "intrinsics.json", out, **kw)
    (depth / "000004.png").write_bytes(good)
    ckpt = out / "track_checkpoint.npz"
    with np.load(ckpt, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    if damage == "stream":
        np.savez_compressed(ckpt, **arrays)
        _damaged_stream(ckpt)
    elif damage == "garbage":
        ckpt.write_bytes(os.urandom(4096))
    else:
        arrays["q"] = np.full_like(arrays["q"], np.nan)
        np.savez(ckpt, **arrays)
    with caplog.at_level(logging.WARNING):
        track_folder(depth, depth_clip / "intrinsics.json", out, **kw)
    assert "starting from frame 0" in caplog.text
    assert np.all(np.isfinite(np.load(out / "joints.npy")))


# -- capture -------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def small_session(tmp_path_factory):
    from hcap.synthetic.session import SimConfig, simulate

    out = tmp_path_factory.mktemp("kill_capture") / "session"
    simulate(out, SimConfig(seconds=1.0, offset_s=0.2, color_size=(640, 480), color_focal_px=1800.0,
                            depth_size=(160, 120), n_boards=6), progress=False)
    return out


def _stopped_capture(session, out, frames=6, keep=3):
    """A capture of ``frames`` frames whose states after the first ``keep`` are gone (a run stopped there)."""
    from hcap.capture import CaptureConfig, capture, state_path

    capture(session, out, CaptureConfig(overlays=False), resume=False, progress=False, max_frames=frames)
    for k in range(keep, frames):
        state_path(out, k).unlink()


@pytest.mark.slow
def test_capture_resume_after_a_change_of_recording_starts_afresh(small_session, tmp_path, caplog):
    """The issue's case: a session's depth frames replaced by another take under the same names, the
    capture rerun into the same --out: a warning and a fresh start, the new take's results."""
    from hcap.capture import CaptureConfig, capture

    session = tmp_path / "session"
    shutil.copytree(small_session, session)
    out = tmp_path / "out"
    _stopped_capture(session, out)
    _replace_take(session / "depth")
    with caplog.at_level(logging.WARNING):
        res = capture(session, out, CaptureConfig(overlays=False), resume=True, progress=False, max_frames=6)
    assert res.summary["resumed_from"] == 0
    assert "depth image 000000.png has changed" in caplog.text or "has changed" in caplog.text
    fresh = capture(session, tmp_path / "fresh", CaptureConfig(overlays=False), resume=False, progress=False, max_frames=6)
    assert np.allclose(res.params["q_depth_body"], fresh.params["q_depth_body"], atol=1e-6, equal_nan=True)


@pytest.mark.slow
def test_capture_resume_after_a_change_of_face_video_starts_afresh(small_session, tmp_path, caplog):
    from hcap.capture import CaptureConfig, capture

    session = tmp_path / "session"
    shutil.copytree(small_session, session)
    out = tmp_path / "out"
    _stopped_capture(session, out)
    video = next(p for p in session.iterdir() if p.name.startswith("face."))
    data = bytearray(video.read_bytes())
    data[-100:] = bytes(100)
    video.write_bytes(bytes(data))
    with caplog.at_level(logging.WARNING):
        res = capture(session, out, CaptureConfig(overlays=False), resume=True, progress=False, max_frames=6)
    assert res.summary["resumed_from"] == 0 and "input 'face_video'" in caplog.text


@pytest.mark.slow
@pytest.mark.parametrize("damage", ["garbage_run_json", "nan_pose", "damaged_stream"])
def test_damaged_capture_state_never_blocks(damage, small_session, tmp_path, caplog):
    from hcap.capture import CaptureConfig, capture, state_path

    from .test_files import _damaged_stream

    out = tmp_path / "out"
    _stopped_capture(small_session, out)
    if damage == "garbage_run_json":
        (out / ".state" / "run.json").write_bytes(b"\x00{garbage")
        resumed = 0
    else:
        p = state_path(out, 1)
        with np.load(p, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        if damage == "nan_pose":
            arrays["q"] = np.full_like(arrays["q"], np.nan)
            arrays["body_ok"] = np.array(True)
            np.savez(p, **arrays)
        else:
            np.savez_compressed(p, **arrays)   # (its biggest member, a required one, damaged)
            _damaged_stream(p)
        resumed = 1
    with caplog.at_level(logging.WARNING):
        res = capture(small_session, out, CaptureConfig(overlays=False), resume=True, progress=False, max_frames=6)
    assert res.summary["resumed_from"] == resumed, caplog.text
    assert "not resuming" in caplog.text or "resuming before it" in caplog.text


@pytest.mark.slow
def test_sigkill_of_capture_leaves_no_process(small_session, tmp_path):
    """``hcap capture`` killed mid pass 1: its depth worker and the resource tracker end with it, and the
    next run into the same --out resumes (the stale lock taken over), then removes .state."""
    from hcap.capture import state_path
    from hcap.cli import main

    out = tmp_path / "out"

    def working(pid):
        return len(descendants(pid)) >= 2 and state_path(out, 2).exists()

    kids = _kill_when_working(["capture", small_session, "--out", out, "--no-overlays"], working, timeout=300)
    assert not _wait_gone(kids), "a process of the killed capture is still running"
    assert (out / ".state").is_dir()
    assert main(["capture", str(small_session), "--out", str(out), "--no-overlays"]) == 0
    assert (out / "capture.bvh").is_file() and not (out / ".state").exists() and not (out / ".hcap.lock").exists()
