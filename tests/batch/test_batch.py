"""hcap batch: simulated sessions on a local Ray with two workers against sequential ``hcap capture``
runs (bit for bit), a corrupt take reported beside finished ones, a worker killed mid-take retried,
reruns skipping finished takes, the fingerprint, and a missing Ray."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from hcap.batch.takes import TakeSpec, fingerprint
from hcap.cli import main
from hcap.synthetic.session import SimConfig, simulate

# Tiny sessions: 30 Kinect frames of 160x120 depth, 6 chessboard pairs (a capture takes ~6 s).
TINY = SimConfig(seconds=1.0, offset_s=0.2, depth_size=(160, 120), n_boards=6)
NAMES = ("take_a", "take_b", "take_c")
# What a capture writes that holds its run's timings (compared apart, or not at all).
TIMED = {"summary.json", "report.html", "params.npz"}
BATCH_FILES = {"batch_take.json", "batch.log", "error.log"}


def _need_ray():
    try:
        import ray  # noqa: F401
    except ImportError:
        if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
            pytest.fail("ray is not installed (it is in the test extra: pip install -e '.[test]')")
        pytest.skip("ray is not installed (pip install -e '.[batch]')")


@pytest.fixture(scope="module")
def sessions(tmp_path_factory):
    root = tmp_path_factory.mktemp("batch_sessions")
    for seed, name in enumerate(NAMES):
        simulate(root / name, replace(TINY, seed=seed), progress=False)
    return root


@pytest.fixture(scope="module")
def sequential(sessions, tmp_path_factory):
    """Three ``hcap capture`` runs one after the other, each its own process."""
    out = tmp_path_factory.mktemp("batch_sequential")
    for name in NAMES:
        subprocess.run([sys.executable, "-m", "hcap", "-q", "capture", str(sessions / name), "--out", str(out / name)],
                       check=True, stdout=subprocess.DEVNULL)
    return out


def _frames(path: Path) -> list[bytes]:
    import cv2

    cap, out = cv2.VideoCapture(str(path)), []
    while True:
        ok, img = cap.read()
        if not ok:
            break
        out.append(img.tobytes())
    cap.release()
    assert out, f"{path}: no frames decoded"
    return out


def assert_same_outputs(a: Path, b: Path) -> None:
    """Every output of capture ``a`` is in ``b`` with the same bytes (params.npz: the same arrays but
    the per-frame stage times; summary.json: the same figures but the times)."""
    files = {p.name for p in a.iterdir() if p.is_file()} - BATCH_FILES
    assert files == {p.name for p in b.iterdir() if p.is_file()} - BATCH_FILES
    for name in sorted(files - TIMED):
        if name.endswith(".webm"):
            # FFmpeg's WebM muxer writes random track UIDs into every file (two hcap capture runs of a
            # take differ there too): the videos are compared by their decoded frames.
            assert _frames(a / name) == _frames(b / name), name
        else:
            assert (a / name).read_bytes() == (b / name).read_bytes(), name
    with np.load(a / "params.npz", allow_pickle=False) as za, np.load(b / "params.npz", allow_pickle=False) as zb:
        assert set(za.files) == set(zb.files)
        for k in za.files:
            if k != "frame_seconds":
                assert za[k].dtype == zb[k].dtype and za[k].tobytes() == zb[k].tobytes(), k
    sa, sb = (json.loads((d / "summary.json").read_text()) for d in (a, b))
    for k in ("frames", "face_lost_frames", "body_lost_frames", "landmark_lost_frames", "face_rmse_px_median",
              "sync_offset_s", "sync_rate", "calibration"):
        assert sa[k] == sb[k], k


def _descendants() -> set[int]:
    """The processes under this one, but multiprocessing's resource tracker (started by the first
    spawned process of an in-process ``hcap body track --realtime`` and kept for the interpreter's life)."""
    from hcap.batch.runner import _proc_stat

    pids = {int(d) for d in os.listdir("/proc") if d.isdigit()}
    parent = {p: st[0] for p in pids if (st := _proc_stat(p)) is not None}
    found, grew = set(), True
    while grew:
        grew = False
        for p, pp in parent.items():
            if (pp == os.getpid() or pp in found) and p not in found:
                found.add(p)
                grew = True

    def tracker(pid: int) -> bool:
        try:
            return b"resource_tracker" in Path(f"/proc/{pid}/cmdline").read_bytes()
        except OSError:
            return True   # (gone)
    return {p for p in found if not tracker(p)}


@pytest.fixture(scope="module")
def batched(sessions, tmp_path_factory):
    """``hcap batch 'SESSIONS/take_*' --out OUT --workers 2`` (the glob expanded by hcap)."""
    _need_ray()
    out = tmp_path_factory.mktemp("batch_out")
    rc = main(["-q", "batch", str(sessions / "take_*"), "--out", str(out), "--workers", "2"])
    return out, rc


@pytest.mark.slow
def test_batch_outputs_are_sequential_captures_bit_for_bit(batched, sequential):
    out, rc = batched
    assert rc == 0
    for name in NAMES:
        assert_same_outputs(sequential / name, out / name)
    assert not _descendants(), "a Ray process outlived the batch"


@pytest.mark.slow
def test_batch_json_and_html_sum_the_takes_up(batched, sequential):
    out, _ = batched
    summary = json.loads((out / "batch.json").read_text())
    assert summary["counts"] == {"takes": 3, "done": 3, "skipped": 0, "failed": 0}
    assert summary["workers"] == 2 and summary["cluster"] == "local Ray, 2 workers"
    takes = {t["name"]: t for t in summary["takes"]}
    assert list(takes) == list(NAMES)
    for name in NAMES:
        t = takes[name]
        ref = json.loads((sequential / name / "summary.json").read_text())
        assert t["status"] == "done" and t["attempts"] == 1 and t["error"] is None
        assert t["frames"] == ref["frames"] == 30
        for k in ("face_lost_frames", "body_lost_frames", "landmark_lost_frames"):
            assert t["figures"][k] == ref[k]
        rows = (sequential / name / "frames.csv").read_text().splitlines()[1:]
        assert t["figures"]["interpolated_frames"] == sum(r.endswith(",1") for r in rows)
        assert t["report"] == f"{name}/report.html" and (out / t["report"]).is_file()
        assert t["peak_rss_mb"] > 100
    html = (out / "batch.html").read_text()
    for name in NAMES:
        assert f"href='{name}/report.html'" in html


@pytest.mark.slow
def test_rerun_skips_finished_takes_and_a_changed_take_runs_again(batched, sessions):
    out, _ = batched
    before = {n: (out / n / "capture.bvh").stat().st_mtime_ns for n in NAMES}
    rc = main(["-q", "batch", *(str(sessions / n) for n in NAMES), "--out", str(out), "--workers", "2"])
    assert rc == 0
    summary = json.loads((out / "batch.json").read_text())
    assert summary["counts"]["skipped"] == 3
    assert {n: (out / n / "capture.bvh").stat().st_mtime_ns for n in NAMES} == before
    # Another setting is another fingerprint: that batch captures every take again (here one).
    rc = main(["-q", "batch", str(sessions / NAMES[0]), "--out", str(out), "--workers", "1", "--max-frames", "12"])
    assert rc == 0
    t = json.loads((out / "batch.json").read_text())["takes"][0]
    assert t["status"] == "done" and t["frames"] == 12 and not t["resumed"]


def _kill_mid_take(take_out: Path, at_frame: int, killed: dict) -> threading.Thread:
    """A thread that kills the worker process running the take in ``take_out`` (SIGKILL, as a lost
    node or the OOM killer would) once its capture has finished ``at_frame`` frames."""

    def watch():
        deadline = time.monotonic() + 600
        while time.monotonic() < deadline and "pid" not in killed:
            try:
                marker = json.loads((take_out / "batch_take.json").read_text())
            except (OSError, ValueError):
                marker = {}
            if marker.get("status") == "running" and (take_out / ".state" / f"frame_{at_frame:06d}.npz").is_file():
                from hcap.batch.runner import _proc_stat

                pid = int(marker["pid"])
                killed["children"] = {int(d) for d in os.listdir("/proc") if d.isdigit()
                                      and (st := _proc_stat(int(d))) is not None and st[0] == pid}
                os.kill(pid, signal.SIGKILL)
                killed["pid"] = pid
                return
            time.sleep(0.02)

    t = threading.Thread(target=watch, daemon=True)
    t.start()
    return t


@pytest.mark.slow
def test_a_corrupt_take_is_reported_and_a_killed_worker_is_retried(sessions, sequential, tmp_path):
    """One batch: a take whose face video is corrupt fails with its one-line error and hides neither
    of the others; the worker of another is killed mid-take, the take is retried, resumes, and its
    outputs are still the sequential run's."""
    _need_ray()
    from hcap.batch import capture_many

    bad = tmp_path / "sessions" / "take_bad"
    shutil.copytree(sessions / NAMES[0], bad)
    (bad / "face.avi").write_bytes(np.random.default_rng(0).integers(0, 256, 5000, dtype=np.uint8).tobytes())
    out = tmp_path / "out"
    killed: dict = {}
    watcher = _kill_mid_take(out / NAMES[1], 10, killed)
    res = capture_many([bad, sessions / NAMES[1], sessions / NAMES[2]], out, workers=2, progress=False)
    watcher.join(timeout=1)
    assert "pid" in killed, "the take finished before its worker could be killed"
    t_bad, t_killed, t_other = (res[n] for n in ("take_bad", NAMES[1], NAMES[2]))
    assert t_bad.status == "failed" and t_bad.error == f"{bad / 'face.avi'}: cannot be opened as a video"
    assert t_killed.status == "done" and t_killed.attempts == 2 and t_killed.resumed
    assert t_other.status == "done" and t_other.attempts == 1
    assert_same_outputs(sequential / NAMES[1], out / NAMES[1])
    assert_same_outputs(sequential / NAMES[2], out / NAMES[2])
    summary = json.loads((out / "batch.json").read_text())
    assert summary["counts"] == {"takes": 3, "done": 2, "skipped": 0, "failed": 1}
    html = (out / "batch.html").read_text()
    assert "Failed takes" in html and "cannot be opened as a video" in html
    assert f"href='{NAMES[1]}/report.html'" in html and f"href='{NAMES[2]}/report.html'" in html
    # No process outlived the batch: neither Ray's nor the killed worker's depth-segmentation child.
    from hcap.batch.runner import _proc_stat

    assert not _descendants()
    assert not [p for p in killed["children"] if _proc_stat(p) is not None]


@pytest.mark.slow
def test_batch_track_is_body_track_bit_for_bit(tmp_path):
    """``hcap batch --track`` over two depth recordings (the layout hcap body synth writes) gives
    what ``hcap body track`` gives on each."""
    _need_ray()
    from hcap.synthetic.depth import SynthConfig, synthesize
    from hcap.synthetic.session import DEFAULT_MOTION

    clips = tmp_path / "clips"
    for i, name in enumerate(("clip_a", "clip_b")):
        synthesize(DEFAULT_MOTION, clips / name, frames=8, config=SynthConfig(size=(160, 120), start=20 * i))
        assert main(["-q", "body", "track", str(clips / name / "depth"), "--intrinsics",
                     str(clips / name / "intrinsics.json"), "--realtime", "--out", str(tmp_path / "seq" / name)]) == 0
    out = tmp_path / "out"
    assert main(["-q", "batch", "--track", str(clips / "clip_*"), "--realtime", "--out", str(out), "--workers", "2"]) == 0
    summary = json.loads((out / "batch.json").read_text())
    assert summary["counts"] == {"takes": 2, "done": 2, "skipped": 0, "failed": 0}
    for t in summary["takes"]:
        a, b = tmp_path / "seq" / t["name"], out / t["name"]
        for name in ("joints.npy", "motion.bvh"):
            assert (a / name).read_bytes() == (b / name).read_bytes(), name
        with np.load(a / "pose.npz", allow_pickle=False) as za, np.load(b / "pose.npz", allow_pickle=False) as zb:
            assert all(za[k].tobytes() == zb[k].tobytes() for k in za.files)
            assert t["figures"]["tracked"] == int(za["tracked"].sum()) and t["frames"] == 8
    assert not _descendants()


def test_fingerprint_follows_content_settings_not_place(sessions, tmp_path):
    a = TakeSpec("capture", "x", str(sessions / NAMES[2]), str(tmp_path / "o"), {"max_frames": None})
    moved = tmp_path / "elsewhere" / NAMES[2]
    shutil.copytree(sessions / NAMES[2], moved)
    b = TakeSpec("capture", "x", str(moved), str(tmp_path / "o"), {"max_frames": None})
    assert fingerprint(a) == fingerprint(b)
    assert fingerprint(a) != fingerprint(TakeSpec("capture", "x", a.source, a.out, {"max_frames": 5}))
    depth = sorted((moved / "depth").iterdir())[3]
    raw = bytearray(depth.read_bytes())
    raw[-20] ^= 1
    depth.write_bytes(bytes(raw))
    assert fingerprint(a) != fingerprint(b)


def test_missing_ray_is_one_line(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)   # (import ray raises ImportError)
    assert main(["batch", str(tmp_path), "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("hcap batch: error: ray: not installed") and ".[batch]" in err[0]


def test_bad_arguments_are_one_line(tmp_path, capsys):
    _need_ray()
    assert main(["batch", str(tmp_path / "nothing_*"), "--out", str(tmp_path / "o")]) == 1
    assert "matches no session folder" in capsys.readouterr().err
    for d in ("a/take", "b/take"):
        (tmp_path / d).mkdir(parents=True)
    assert main(["batch", str(tmp_path / "a/take"), str(tmp_path / "b/take"), "--out", str(tmp_path / "o")]) == 1
    assert "also named 'take'" in capsys.readouterr().err
    assert main(["batch", str(tmp_path / "a/take"), "--out", str(tmp_path / "o"), "--workers", "0"]) == 1
