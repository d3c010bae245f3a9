""":mod:`hcap.body.track.folder` and ``hcap body track``/``eval``: outputs, the take's segmentation
(also in a worker process), threads, bad input."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
import torch

from hcap.body.depth import NoPersonError, SegmentWorker, segment_person, segment_take
from hcap.body.energies import PosePriorEnergy
from hcap.body.evaluate import mpjpe
from hcap.body.track import BodyTracker, TrackConfig
from hcap.camera import Camera
from hcap.cli import main
from hcap.errors import InputError

from ._helpers import _same_segment, _small_clip


def test_segment_worker_gives_the_frames_of_segment_take(clip, tmp_path):
    cam = Camera.load(clip / "intrinsics.json")
    files = sorted((clip / "depth").glob("*.png"))
    nobody = tmp_path / "nobody.png"                        # a valid frame without a person: a wall at 4 m
    cv2.imwrite(str(nobody), np.full((240, 320), 4000, np.uint16))
    take = files[:5] + [nobody] + files[5:8]
    in_turn = list(segment_take(take, cam))
    with SegmentWorker(take, cam, ahead=2) as worker:
        worked = list(worker)
    assert [f.index for f in worked] == [f.index for f in in_turn] == list(range(len(take)))
    assert in_turn[5].segment is None and isinstance(in_turn[5].no_person, NoPersonError)
    assert "no person" in str(in_turn[5].no_person) and "nobody.png" in str(in_turn[5].no_person)
    assert [str(f.no_person) for f in worked] == [str(f.no_person) for f in in_turn]
    assert type(worked[5].no_person) is NoPersonError                  # (it crossed the pipe as itself)
    assert all(_same_segment(a.segment, b.segment) for a, b in zip(worked, in_turn))
    assert in_turn[4].segment.floor is not None             # a floor was found (and then held)
    # some frames, and a given floor and previous segment, as a resumed run passes them
    part = list(SegmentWorker(take, cam, floor=in_turn[1].segment.floor, previous=in_turn[1].segment, frames=range(2, 5)))
    assert [f.index for f in part] == [2, 3, 4]
    assert all(_same_segment(a.segment, b.segment) for a, b in zip(part, in_turn[2:5]))


def test_segment_take_reads_frames_in_the_order_given(clip):
    # hcap body track's later passes read the take backwards and in other orders: each frame is cut
    # with the segment of the frame read before it.
    cam = Camera.load(clip / "intrinsics.json")
    files = sorted((clip / "depth").glob("*.png"))[:5]
    got = list(segment_take(files, cam, frames=[3, 1, 2]))
    assert [f.index for f in got] == [3, 1, 2]
    raw = lambda k: cv2.imread(str(files[k]), cv2.IMREAD_UNCHANGED)
    s3 = segment_person(raw(3), cam)
    s1 = segment_person(raw(1), cam, floor=s3.floor, previous=s3)
    s2 = segment_person(raw(2), cam, floor=s3.floor, previous=s1)
    assert all(_same_segment(a.segment, b) for a, b in zip(got, (s3, s1, s2)))


def test_segment_worker_started_before_its_take_is_known(clip):
    # hcap capture starts the worker's process first and hands it the take at pass 1.
    cam = Camera.load(clip / "intrinsics.json")
    files = sorted((clip / "depth").glob("*.png"))[:4]
    with SegmentWorker() as worker:
        with pytest.raises(RuntimeError, match="submit"):
            next(worker)
        with pytest.raises(TypeError, match="camera"):
            worker.submit(files, None)
        got = list(worker.submit(files, cam))
        with pytest.raises(RuntimeError, match="one take"):
            worker.submit(files, cam)
    assert all(_same_segment(a.segment, b.segment) for a, b in zip(got, segment_take(files, cam), strict=True))


def test_segment_worker_raises_a_bad_frame_after_the_frames_before_it(clip, tmp_path):
    cam = Camera.load(clip / "intrinsics.json")
    files = sorted((clip / "depth").glob("*.png"))
    bad = tmp_path / "000003.png"
    bad.write_bytes(b"not a png")
    worker = SegmentWorker(files[:3] + [bad] + files[3:6], cam)
    got = [next(worker).index for _ in range(3)]
    with pytest.raises(InputError, match=r"000003\.png.*could not be decoded"):
        next(worker)
    assert got == [0, 1, 2]
    with pytest.raises(StopIteration):                     # closed after the error
        next(worker)


def test_segment_worker_that_dies_is_an_error_not_a_hang(clip):
    cam = Camera.load(clip / "intrinsics.json")
    files = sorted((clip / "depth").glob("*.png"))
    worker = SegmentWorker(files, cam, ahead=1)
    next(worker)
    worker._process.kill()
    with pytest.raises(RuntimeError, match="worker stopped.*__main__"):
        for _ in files:
            next(worker)


def test_cli_track_writes_outputs_and_eval_reads_them(tmp_path, shared_data, capsys, body):
    from hcap.body.bvh import read_bvh

    d, cfg = _small_clip(tmp_path, shared_data)
    out = tmp_path / "out"
    rc = main(["body", "track", str(d / "depth"), "--intrinsics", str(d / "intrinsics.json"), "--out", str(out),
               "--config", str(cfg)])
    assert rc == 0
    joints = np.load(out / "joints.npy")
    assert joints.shape == (6, body.num_joints, 3) and joints.dtype == np.float32
    with np.load(out / "pose.npz", allow_pickle=False) as z:
        assert z["q"].shape == (6, body.pose_dim)
        assert z["tracked"].all() and z["head_center"].shape == (6, 3)
        assert list(z["joint_names"]) == body.joint_names
        q = z["q"]
        M = z["world_from_camera"]
    # joints.npy is the body posed by pose.npz, in depth-camera space.
    assert np.allclose(body(torch.from_numpy(q).float()).joints.numpy(), joints, atol=1e-5)
    # The head centre P_depth lies near the tracked head joint.
    with np.load(out / "pose.npz", allow_pickle=False) as z:
        assert np.median(np.linalg.norm(z["head_center"] - joints[:, body.joint_index("Head")], axis=1)) < 0.15
    # motion.bvh reads back with every frame and joint, and its hips follow the tracked root in the floor frame.
    bvh = read_bvh(out / "motion.bvh")
    assert bvh.num_frames == 6 and bvh.names == body.joint_names
    hips_world = (joints[:, 0] @ M[:3, :3].T + M[:3, 3]) * 100.0
    assert np.allclose(bvh.global_positions()[:, 0], hips_world, atol=0.5)
    assert not (out / "track_checkpoint.npz").exists()
    capsys.readouterr()
    rc = main(["body", "eval", str(out / "joints.npy"), str(d / "gt_joints.npy"), "--out", str(tmp_path / "e.json")])
    printed = capsys.readouterr().out
    assert rc == 0 and printed.startswith("MPJPE ")
    res = json.loads((tmp_path / "e.json").read_text())
    direct = mpjpe(joints, np.load(d / "gt_joints.npy"))
    assert math.isclose(res["mpjpe_mm"], direct.mean_mm, rel_tol=1e-6)
    assert f"{direct.mean_mm:.1f}" in printed and len(res["per_joint_mm"]) == body.num_joints


def test_cli_track_runs_torch_on_the_threads_asked_and_restores_them(tmp_path, shared_data, monkeypatch):
    import hcap.body.track as tracking

    d, cfg = _small_clip(tmp_path, shared_data, frames=2)
    seen, real = [], tracking.track_folder

    def recording(*args, **kwargs):
        seen.append(torch.get_num_threads())
        return real(*args, **kwargs)

    monkeypatch.setattr(tracking, "track_folder", recording)
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        for extra, expected in (([], 1), (["--threads", "2"], 2)):
            rc = main(["body", "track", str(d / "depth"), "--intrinsics", str(d / "intrinsics.json"), "--config",
                       str(cfg), "--passes", "1", "--out", str(tmp_path / f"o{expected}"), *extra])
            assert rc == 0 and seen[-1] == expected and torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
    assert (tmp_path / "o1" / "joints.npy").is_file()


def test_cli_track_realtime_gives_the_live_trackers_poses(tmp_path, clip, body, prior, capsys):
    """--realtime: the forward tracker's own estimates, frame by frame (what hcap capture and the
    frame-rate benchmark run), with no refinement and no smoothing; it takes no other pass count."""
    from hcap.body.track import BodySequence

    out = tmp_path / "rt"
    assert main(["body", "track", str(clip / "depth"), "--intrinsics", str(clip / "intrinsics.json"), "--out", str(out),
                 "--realtime"]) == 0
    cam = Camera.load(clip / "intrinsics.json")
    seq = BodySequence(BodyTracker(body, cam, PosePriorEnergy.from_pose_prior(prior), TrackConfig()))
    live = [seq.step(f.segment).estimate for f in segment_take(sorted((clip / "depth").glob("*.png")), cam,
                                                                  TrackConfig().depth)]
    with np.load(out / "pose.npz") as z:
        assert np.array_equal(z["q_per_frame"], np.stack(live)) and np.array_equal(z["q"], z["q_per_frame"])
        assert not z["pass_index"].any()
    assert np.array_equal(np.load(out / "joints.npy"), seq.tracker.joints(np.stack(live)).astype(np.float32))
    capsys.readouterr()
    assert main(["body", "track", str(clip / "depth"), "--intrinsics", str(clip / "intrinsics.json"), "--out",
                 str(tmp_path / "x"), "--realtime", "--passes", "3"]) == 1
    assert "--realtime tracks in one forward pass" in capsys.readouterr().err


def test_cli_track_picks_the_depth_files_of_a_real_kinect_folder(tmp_path, shared_data, capsys):
    """The real Kinect v1 frame of five people sits beside its colour image: the whole folder is
    refused naming the colour file, --pattern picks the depth, and the nearest person is posed (the
    head joint by the head the segmentation found, the model within a few cm of the depth)."""
    d = shared_data("depth/kinect_v1_five_people")
    K = tmp_path / "kinect.json"
    Camera(np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]]), size=(640, 480)).save(K)
    assert main(["body", "track", str(d), "--intrinsics", str(K), "--out", str(tmp_path / "all")]) == 1
    assert "five_people_rgb.png" in capsys.readouterr().err
    out = tmp_path / "depth"
    assert main(["body", "track", str(d), "--pattern", "*depth*", "--intrinsics", str(K), "--out", str(out)]) == 0
    with np.load(out / "pose.npz") as z:
        head = np.load(out / "joints.npy")[0, list(z["joint_names"]).index("Head")]
        assert z["tracked"].all() and z["frames"].tolist() == ["five_people_depth_mm.png"]
        assert np.linalg.norm(head - z["head_center"][0]) < 0.15 and z["icp_rms_m"][0] < 0.06


def test_cli_bad_input(tmp_path, shared_data, capsys):
    d, cfg = _small_clip(tmp_path, shared_data, frames=2)
    wrong = tmp_path / "wrong.json"
    Camera.from_focal(525.0, (640, 480)).save(wrong)
    rc = main(["body", "track", str(d / "depth"), "--intrinsics", str(wrong), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 1 and "depth image is 160x120 but the intrinsics are for 640x480" in err
    rc = main(["body", "track", str(d / "depth"), "--intrinsics", str(d / "intrinsics.json"), "--passes", "0",
               "--out", str(tmp_path / "o0")])
    assert rc == 1 and "--passes" in (err := capsys.readouterr().err) and "whole number >= 1, got 0" in err
    rc = main(["body", "track", str(d / "depth"), "--intrinsics", str(d / "intrinsics.json"), "--threads", "0",
               "--out", str(tmp_path / "t0")])
    assert rc == 1 and "--threads" in (err := capsys.readouterr().err) and "whole number >= 1, got 0" in err
    # Depth saved as float metres (a 32-bit float TIFF) is refused with the fix named.
    fdir = tmp_path / "float"
    fdir.mkdir()
    cv2.imwrite(str(fdir / "0.tiff"), np.full((120, 160), 2.5, np.float32))
    rc = main(["body", "track", str(fdir), "--intrinsics", str(d / "intrinsics.json"), "--out", str(tmp_path / "o2")])
    assert rc == 1 and "metres" in capsys.readouterr().err
    # All-zero frames and frames with no person.
    for name, img in (("zero", np.zeros((120, 160), np.uint16)), ("empty", np.full((120, 160), 3000, np.uint16))):
        zd = tmp_path / name
        zd.mkdir()
        cv2.imwrite(str(zd / "0.png"), img)
        rc = main(["body", "track", str(zd), "--intrinsics", str(d / "intrinsics.json"), "--out", str(tmp_path / name / "o")])
        msg = capsys.readouterr().err
        assert rc == 1 and ("all pixels are 0" in msg if name == "zero" else "no person found" in msg)
    # Re-seeding limbs the body does not have, or joints that do not start a limb: the config file named.
    for limbs, words in ((["Foo"], "has no joint 'Foo'"), (["Head"], "'Head' does not start a limb")):
        bad = tmp_path / f"limbs_{limbs[0]}.toml"
        bad.write_text(f"reseed_limbs = {json.dumps(limbs)}\n")
        rc = main(["body", "track", str(d / "depth"), "--intrinsics", str(d / "intrinsics.json"), "--config", str(bad),
                   "--out", str(tmp_path / "o3")])
        msg = capsys.readouterr().err
        assert rc == 1 and str(bad) in msg and words in msg


def test_eval_bad_input(tmp_path, capsys):
    a = tmp_path / "a.npy"
    b = tmp_path / "b.npy"
    np.save(a, np.zeros((5, 31, 3), np.float32))
    np.save(b, np.zeros((4, 31, 3), np.float32))
    assert main(["body", "eval", str(a), str(b)]) == 1
    assert "same frames and joints" in capsys.readouterr().err
    bad = np.zeros((5, 31, 3), np.float32)
    bad[1, 2, 0] = np.nan
    np.save(b, bad)
    assert main(["body", "eval", str(a), str(b)]) == 1
    assert "NaN" in capsys.readouterr().err
    assert main(["body", "eval", str(a), str(tmp_path / "missing.npy")]) == 1
    assert "file not found" in capsys.readouterr().err
