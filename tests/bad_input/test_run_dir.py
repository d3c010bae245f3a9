"""One run per output folder (the lock), the resumable state's lifecycle, content fingerprints and
checkpoint field checks (hcap.io.run_dir, hcap.io.fingerprint, hcap.io.outputs.OutputGuard)."""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from hcap.io.fingerprint import FrameHashes, Field, check_arrays, file_fingerprint, fingerprint_mismatch, run_fingerprint
from hcap.io.outputs import OutputGuard
from hcap.io.run_dir import LOCK_NAME, RunLock, RunLockedError, StateDir

HOLD = """
import sys, time
from hcap.io.run_dir import RunLock
lock = RunLock(sys.argv[1]).acquire()
print("held", flush=True)
time.sleep(120)
"""


def _holder(out):
    p = subprocess.Popen([sys.executable, "-c", HOLD, str(out)], stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "held"
    return p


def test_lock_refuses_a_second_run_and_names_the_holder(tmp_path):
    p = _holder(tmp_path / "out")
    try:
        with pytest.raises(RunLockedError, match=f"another hcap run \\(process {p.pid} on"):
            RunLock(tmp_path / "out").acquire()
    finally:
        p.kill()
        p.wait()


def test_lock_of_a_killed_run_is_taken_over(tmp_path):
    """A run killed with SIGKILL leaves its lock file; the kernel dropped its flock, so the next run goes on."""
    p = _holder(tmp_path / "out")
    p.send_signal(signal.SIGKILL)
    p.wait()
    assert (tmp_path / "out" / LOCK_NAME).exists()       # the stale file is still there ...
    with RunLock(tmp_path / "out") as lock:               # ... and taken over, not waited on
        assert lock.held
        assert json.loads((tmp_path / "out" / LOCK_NAME).read_text())["pid"] == os.getpid()
    assert not (tmp_path / "out" / LOCK_NAME).exists()


def test_lock_file_with_garbage_is_taken_over(tmp_path):
    (tmp_path / LOCK_NAME).write_bytes(b"\x00garbage")
    with RunLock(tmp_path):
        pass


def test_second_cli_run_into_one_out_is_refused(depth_clip, tmp_path, bad):
    out = tmp_path / "out"
    p = _holder(out)
    try:
        (out / "joints.npy").write_bytes(b"the first run's")
        line = bad(["body", "track", depth_clip / "depth", "--intrinsics", depth_clip / "intrinsics.json", "--out", out],
                   [out], outputs=[out])
        assert "another hcap run" in line and f"process {p.pid}" in line
    finally:
        p.kill()
        p.wait()


@pytest.mark.parametrize("command", ["capture", "simulate", "demo"])
def test_second_run_refused_for_every_locked_command(command, tmp_path, bad):
    out = tmp_path / "out"
    p = _holder(out)
    try:
        argv = {"capture": ["capture", tmp_path / "sess", "--out", out], "simulate": ["simulate", "--out", out],
                "demo": ["demo", "--out", out]}[command]
        line = bad(argv, [out], outputs=[out])
        assert "another hcap run" in line
    finally:
        p.kill()
        p.wait()


# -- the state folder -------------------------------------------------------------------------------
def _fp(tmp_path, content=b"frame", settings=None):
    f = tmp_path / "input.bin"
    if not f.exists() or f.read_bytes() != content:
        f.write_bytes(content)
    return run_fingerprint({"input": f}, settings or {"k": 1})


def test_state_resumes_only_the_same_run(tmp_path, caplog):
    state = StateDir(tmp_path)
    assert state.open(_fp(tmp_path)) is False              # nothing to resume: a fresh state
    state.file("frame_000000.npz").write_bytes(b"x")
    assert state.open(_fp(tmp_path)) is True               # same inputs and settings: resumed
    assert state.file("frame_000000.npz").exists()
    with caplog.at_level(logging.WARNING, logger="hcap.io.run_dir"):
        assert state.open(_fp(tmp_path, b"another take")) is False
    assert "input 'input' (input.bin) has changed" in caplog.text and "starting afresh" in caplog.text
    assert not state.file("frame_000000.npz").exists()     # the stale state is gone
    state.file("frame_000000.npz").write_bytes(b"x")
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="hcap.io.run_dir"):
        assert state.open(_fp(tmp_path, b"another take", {"k": 2})) is False
    assert "the settings differ" in caplog.text


@pytest.mark.parametrize("manifest", [b"garbage", b"\xff\xfe", b"[]", b'{"format": "hcap.state", "fingerprint": 3}',
                                      b'{"format": "other", "fingerprint": {}}'],
                         ids=["garbage", "binary", "list", "bad-fingerprint", "other-format"])
def test_damaged_manifest_starts_afresh_never_blocks(manifest, tmp_path, caplog):
    state = StateDir(tmp_path)
    state.open(_fp(tmp_path))
    state.file("frame_000000.npz").write_bytes(b"x")
    state.manifest_path.write_bytes(manifest)
    with caplog.at_level(logging.WARNING, logger="hcap.io.run_dir"):
        assert state.open(_fp(tmp_path)) is False
    assert "not resuming" in caplog.text
    assert sorted(p.name for p in state.path.iterdir()) == ["run.json"]
    assert state.open(_fp(tmp_path)) is True   # and the next run resumes from the new manifest


def test_state_without_manifest_is_cleared(tmp_path, caplog):
    state = StateDir(tmp_path)
    state.path.mkdir()
    state.file("frame_000003.npz").write_bytes(b"x")
    with caplog.at_level(logging.WARNING, logger="hcap.io.run_dir"):
        assert state.open(_fp(tmp_path)) is False
    assert "no manifest" in caplog.text


def test_state_removed_after_success_unless_kept(tmp_path):
    state = StateDir(tmp_path)
    state.open(_fp(tmp_path))
    state.finish(keep=True)
    assert state.path.is_dir()
    state.finish()
    assert not state.path.exists()


# -- fingerprints -----------------------------------------------------------------------------------
def test_fingerprint_is_content_not_time(tmp_path):
    f = tmp_path / "a.png"
    f.write_bytes(b"one")
    a = run_fingerprint({"a": f}, {})
    os.utime(f, (1, 1))                                     # touched (or copied without -p): same bytes
    assert fingerprint_mismatch(a, run_fingerprint({"a": f}, {})) is None
    f.write_bytes(b"two")                                   # same size, other bytes
    assert "has changed" in fingerprint_mismatch(a, run_fingerprint({"a": f}, {}))
    assert fingerprint_mismatch(a, run_fingerprint({"a": None}, {})) == "input 'a' was removed"
    b = run_fingerprint({}, {}, lazy={"depth": [tmp_path / "0.png", tmp_path / "1.png"]})
    assert "the files of 'depth' differ" in fingerprint_mismatch(b, run_fingerprint({}, {}, lazy={"depth": [tmp_path / "0.png"]}))
    assert "another version" in fingerprint_mismatch({**a, "code": "0+old"}, a)


def test_folder_fingerprint_sees_a_replaced_file(tmp_path):
    d = tmp_path / "calib"
    d.mkdir()
    (d / "0.png").write_bytes(b"board")
    a = file_fingerprint(d)
    (d / "0.png").write_bytes(b"BOARD")
    assert a["blake2b"] != file_fingerprint(d)["blake2b"]


def test_frame_hashes_find_the_first_changed_frame(tmp_path):
    files = []
    hashes = FrameHashes()
    for k in range(5):
        f = tmp_path / f"{k:06d}.png"
        f.write_bytes(bytes([k]) * 100)
        files.append(f)
        hashes.add(f)
    saved = hashes.as_array()
    assert FrameHashes.first_changed(saved[:3], files) is None    # later frames may change freely
    files[2].write_bytes(b"another take")
    assert FrameHashes.first_changed(saved, files) == 2
    assert FrameHashes.first_changed(saved[:2], files) is None
    files[1].unlink()
    assert FrameHashes.first_changed(saved, files) == 1
    assert FrameHashes.first_changed(saved, files[:3]) == 3


SPEC = {"q": Field(shape=("F", 4)), "tracked": Field(shape=("F",), kind="b", finite=False),
        "pass_index": Field(shape=(), kind="i", low=0, high=5), "energy": Field(shape=("F",), low=0.0),
        "floor": Field(shape=(4,), optional=True), "sampling": Field(shape=(), kind="U", finite=False)}


def _good():
    return {"q": np.zeros((3, 4)), "tracked": np.ones(3, bool), "pass_index": np.array(2), "energy": np.ones(3),
            "sampling": np.array("{}")}


BROKEN = [
    ({"pass_index": np.array(99)}, "pass_index is 99, outside [0, 5]"),
    ({"pass_index": np.array(-1)}, "pass_index is -1, outside [0, 5]"),
    ({"pass_index": np.array(2.5)}, "pass_index has type float64, not integer"),
    ({"q": np.full((3, 4), np.nan)}, "q holds NaN or infinity"),
    ({"q": np.zeros((3, 5))}, "q has shape [3, 5], not ['F', 4]"),
    ({"q": np.zeros((4, 4))}, "tracked has 3 along axis 0, not 4 (F)"),
    ({"q": np.zeros(12)}, "q has 1 dimensions, not 2"),
    ({"energy": -np.ones(3)}, "energy is -1.0, outside [0, inf]"),
    ({"energy": np.array([1.0, np.inf, 1.0])}, "energy holds NaN or infinity"),
    ({"floor": np.zeros(3)}, "floor has shape [3], not [4]"),
    ({"sampling": np.array(3)}, "sampling has type int64, not text"),
    ({"q": None}, "q is missing"),
]


@pytest.mark.parametrize("change,why", BROKEN, ids=[w.split(",")[0][:30] for _, w in BROKEN])
def test_checkpoint_fields_checked_one_by_one(change, why):
    arrays = _good()
    for k, v in change.items():
        if v is None:
            arrays.pop(k)
        else:
            arrays[k] = v
    assert check_arrays(arrays, SPEC) == why
    assert check_arrays(_good(), SPEC) is None


# -- a failed run's outputs ---------------------------------------------------------------------------
def test_guard_removes_only_what_the_run_made(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "mine.txt").write_text("before")
    with pytest.raises(RuntimeError):
        with OutputGuard([out, tmp_path / "report.png"], keep=(".state",)):
            (out / "sync.json").write_text("{}")
            (out / "sub").mkdir()
            (out / "sub" / "x").write_text("x")
            (out / ".state").mkdir()
            (out / ".state" / "frame_000000.npz").write_bytes(b"progress")
            (tmp_path / "report.png").write_bytes(b"png")
            raise RuntimeError("stopped")
    assert sorted(p.name for p in out.iterdir()) == [".state", "mine.txt"]   # the resumable state stays
    assert not (tmp_path / "report.png").exists()


def test_guard_drops_a_state_without_progress(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(RuntimeError):
        with OutputGuard([out], keep=(".state",)):
            (out / ".state").mkdir(parents=True)
            (out / ".state" / "run.json").write_text("{}")
            raise RuntimeError("stopped")
    assert not out.exists()


def test_guard_keeps_everything_on_success(tmp_path):
    with OutputGuard([tmp_path / "a.json"]):
        (tmp_path / "a.json").write_text("{}")
    assert (tmp_path / "a.json").exists()


# -- no process left --------------------------------------------------------------------------------
def test_segment_worker_ends_with_a_killed_parent():
    """SIGKILL a process that has a depth SegmentWorker: the worker and the resource tracker end too."""
    from ._procs import alive, descendants

    code = "from hcap.body.depth import SegmentWorker\nimport time\nw = SegmentWorker()\nprint('ready', flush=True)\ntime.sleep(60)\n"
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    assert p.stdout.readline().strip() == "ready"
    deadline = time.time() + 10
    while len(descendants(p.pid)) < 2 and time.time() < deadline:   # the worker and the resource tracker
        time.sleep(0.1)
    kids = descendants(p.pid)
    assert len(kids) >= 2, kids
    p.send_signal(signal.SIGKILL)
    p.wait()
    deadline = time.time() + 10
    while alive(kids) and time.time() < deadline:
        time.sleep(0.1)
    left = alive(kids)
    for k in left:
        os.kill(k, signal.SIGKILL)
    assert not left, f"left running after the parent's SIGKILL: {left}"


def test_guard_puts_back_what_a_failed_run_replaced(tmp_path):
    """Outputs of an earlier run, replaced (atomically, as hcap writes) or deleted by a run that then
    fails, come back byte for byte; what the failed run made is gone, and so is the snapshot."""
    from hcap.io.atomic import save_npz_atomic, write_text_atomic

    from .conftest import snapshot

    out = tmp_path / "out"
    (out / "overlays").mkdir(parents=True)
    write_text_atomic(out / "sync.json", '{"offset": 1}')
    save_npz_atomic(out / "params.npz", q=np.arange(4.0))
    write_text_atomic(out / "overlays" / "a.txt", "old")
    write_text_atomic(tmp_path / "report.html", "<old>")
    before = snapshot(out), snapshot(tmp_path / "report.html")
    with pytest.raises(RuntimeError):
        with OutputGuard([out, tmp_path / "report.html"], keep=(".state",)):
            write_text_atomic(out / "sync.json", '{"offset": 2}')
            save_npz_atomic(out / "params.npz", q=np.zeros(9))
            (out / "overlays" / "a.txt").unlink()
            write_text_atomic(out / "overlays" / "b.txt", "new")
            write_text_atomic(tmp_path / "report.html", "<new>")
            raise RuntimeError("stopped")
    assert (snapshot(out), snapshot(tmp_path / "report.html")) == before
    assert not any(p.name.endswith(".hcap-backup") for p in tmp_path.rglob("*"))


def test_guard_drops_its_snapshot_on_success_and_a_killed_runs_snapshot(tmp_path):
    from hcap.io.atomic import write_text_atomic

    out = tmp_path / "out"
    out.mkdir()
    write_text_atomic(out / "a.json", "1")
    (out / ".hcap-backup").mkdir()                      # left by a killed run
    (out / ".hcap-backup" / "stale.json").write_text("x")
    with OutputGuard([out]):
        write_text_atomic(out / "a.json", "2")
    assert sorted(p.name for p in out.iterdir()) == ["a.json"]
    assert (out / "a.json").read_text() == "2"


@pytest.mark.slow
def test_failed_capture_leaves_the_earlier_run_as_it_was(tmp_path, bad):
    """``hcap capture`` rerun into the folder of a finished capture, on a take whose fifth depth frame
    is damaged and one chessboard pair fewer: the run fails after rewriting rig.json, and every earlier output is
    back, byte for byte."""
    from hcap.synthetic.session import SimConfig, simulate

    session = tmp_path / "session"
    simulate(session, SimConfig(seconds=1.0, offset_s=0.2, color_size=(640, 480), color_focal_px=1800.0,
                                depth_size=(160, 120), n_boards=6), progress=False)
    out = tmp_path / "out"
    from hcap.cli import main

    assert main(["-q", "capture", str(session), "--out", str(out), "--max-frames", "6", "--no-overlays"]) == 0
    frames = sorted((session / "depth").glob("*.png"))
    frames[4].write_bytes(frames[4].read_bytes()[:200])
    from .conftest import snapshot

    def outputs():   # (the resumable state a failed run may keep, clearly named, aside)
        return {k: v for k, v in snapshot(out).items() if not k.startswith(".state")}

    before = outputs()
    for cam in ("color", "kinect"):   # (a chessboard pair fewer: the failed run's rig.json differs)
        sorted((session / "calib" / cam).glob("*.png"))[-1].unlink()
    bad(["-q", "capture", session, "--out", out, "--max-frames", "6", "--no-overlays", "--no-resume"],
        [frames[4].name])
    assert outputs() == before
    assert {"sync.json", "rig.json", "params.npz", "capture.bvh"} <= set(before)


def test_library_calls_hold_the_lock_too(depth_clip, tmp_path):
    """``track_folder`` and ``capture`` called from Python refuse a folder another process writes into,
    and leave it as it was; called inside the CLI's own lock (same thread) they share it."""
    from hcap.body.track import track_folder
    from hcap.capture import capture

    out = tmp_path / "out"
    p = _holder(out)
    try:
        with pytest.raises(RunLockedError, match=f"process {p.pid}"):
            track_folder(depth_clip / "depth", depth_clip / "intrinsics.json", out, max_frames=2)
        with pytest.raises(RunLockedError, match=f"process {p.pid}"):
            capture(tmp_path / "no_session", out)
        assert sorted(x.name for x in out.iterdir()) == [LOCK_NAME]
    finally:
        p.kill()
        p.wait()
    new = tmp_path / "new"
    with RunLock(new):
        with RunLock(new) as inner:            # re-entrant in this thread
            assert inner.held
        assert (new / LOCK_NAME).exists()      # the inner release keeps the outer lock
    assert not new.exists()                    # the folder the lock made is gone with it


def test_lock_on_a_new_folder_leaves_nothing(tmp_path):
    with RunLock(tmp_path / "new"):
        pass
    assert not (tmp_path / "new").exists()
