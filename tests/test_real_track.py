"""The body tracker on real depth: facing, an upper body cut by the frame, still input, non-persons.

Slow cases (a take of frames) are marked ``slow``; the single-frame ones run in the default suite.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

import real_frames as rf
from hcap.body.confidence import pose_confidences
from hcap.body.depth import segment_person
from hcap.body.energies import PosePriorEnergy
from hcap.body.model import SkinnedBody
from hcap.body.prior import PosePrior
from hcap.body.track import BodySequence, BodyTracker, TrackConfig


@pytest.fixture(scope="module")
def body_and_prior():
    torch.set_num_threads(1)
    body = SkinnedBody.load("default")
    return body, PosePriorEnergy.from_pose_prior(PosePrior.load("default"))


def _tracker(body_and_prior, camera, **cfg):
    body, prior = body_and_prior
    return BodyTracker(body, camera, prior, TrackConfig(**cfg))


# (one person in the default suite, all five with -m slow: each take is a 640x480 fit of ~10-30 s)
@pytest.mark.parametrize("k", [k if k == 1 else pytest.param(k, marks=pytest.mark.slow) for k in range(5)])
def test_five_kinect_people_walking_away_are_tracked_facing_away(shared_data, body_and_prior, k):
    raw, _, cam = rf.five_people(shared_data)
    seg = segment_person(rf.one_of_five(raw, k), cam)
    tr = _tracker(body_and_prior, cam)
    fit = tr.track_frame(seg)
    yaw = rf.torso_yaw_deg(tr.joints(fit.estimate[None]), tr.body.joint_names)[0]
    assert fit.facing == "away", (fit.facing, fit.facing_margin)
    assert abs(yaw) > 120, yaw                      # the torso's back to the camera
    if k == 0:   # asked to face the camera, it does (the setting is obeyed, not second-guessed)
        forced = _tracker(body_and_prior, cam, facing="toward").track_frame(seg)
        assert forced.facing == "toward"


def test_turntable_upper_body_front_and_back_and_legs_out_of_view(shared_data, body_and_prior):
    cam = rf.turntable_camera()
    files = rf.turntable_files(shared_data)
    tr = _tracker(body_and_prior, cam)
    for i, expect in ((0, 0.0), (50, 180.0)):
        seg = segment_person(cv2.imread(str(files[i]), cv2.IMREAD_UNCHANGED), cam)
        fit = tr.track_frame(seg)
        J = tr.joints(fit.estimate[None])
        yaw = rf.torso_yaw_deg(J, tr.body.joint_names)[0]
        ref = rf.turntable_reference_yaw_deg(files[i])
        assert abs(rf.wrap_deg(yaw - expect)) < 30 and abs(rf.wrap_deg(ref - expect)) < 30, (i, yaw, ref)
        # The legs hang below the frame (the feet out of view), straight down from the hips, not
        # folded up into the torso's depth (the crumpled full body of a fit started at the centroid).
        names = list(map(str, tr.body.joint_names))
        up = np.asarray(seg.up) / np.linalg.norm(seg.up)
        for side in ("Left", "Right"):
            hip, knee, foot = (J[0, names.index(side + n)] for n in ("UpLeg", "Leg", "Foot"))
            assert (hip - knee) @ up > 0.25 and (knee - foot) @ up > 0.25, (side, hip, knee, foot)
            assert cam.project(foot[None])[0, 1] > cam.size[1]
        conf = pose_confidences(tr, [seg], fit.estimate[None])[0]
        assert conf.confidence > 0.8 and not conf.flagged, conf


def _real_frame(shared_data, name):
    """One real frame by name (five-people person k "five<k>", RealSense person "rs0", Skeltrack "sk<k>",
    turntable "tt<k>"): its person segment and camera."""
    kind = name.rstrip("0123456789")
    k = int(name[len(kind):])
    if kind == "five":
        raw, _, cam = rf.five_people(shared_data)
        return segment_person(rf.one_of_five(raw, k), cam), cam
    if kind == "rs":
        (raw, _), cam = rf.realsense(shared_data)
        return segment_person(raw, cam), cam
    if kind == "sk":
        raws, cam = rf.skeltrack(shared_data)
        return segment_person(raws[k], cam), cam
    cam = rf.turntable_camera()
    return segment_person(cv2.imread(str(rf.turntable_files(shared_data)[k]), cv2.IMREAD_UNCHANGED), cam), cam


# The still-input target on 11 real frames: every one of the five Kinect people, the RealSense
# person, three Skeltrack arm poses, the turntable's front and back.  Three failed while the fit started
# from the constant-velocity guess on still depth (five-people #4 at the image edge 14.3 mm, Skeltrack
# #0 6.3, turntable #0 8.4); those two cheapest run in the default suite (~5 s), all with -m slow.
STILL_FRAMES = ("five0", "five1", "five2", "five3", "five4", "rs0", "sk0", "sk4", "sk8", "tt0", "tt50")


@pytest.mark.parametrize("name", [n if n in ("five4", "tt0") else pytest.param(n, marks=pytest.mark.slow)
                                  for n in STILL_FRAMES])
def test_same_real_frame_repeated_gives_the_same_pose(shared_data, body_and_prior, name):
    seg, cam = _real_frame(shared_data, name)
    tr = _tracker(body_and_prior, cam)
    seq = BodySequence(tr)
    J = tr.joints(np.array([seq.step(seg).estimate for _ in range(30)]))
    motion = np.linalg.norm(np.diff(J, axis=0), axis=-1).mean(axis=-1)
    assert motion.mean() < 0.005, motion.round(4)


def _camera_json(cam, path):
    from hcap.camera import write_json

    write_json(path, {"fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy, "width": cam.size[0],
                      "height": cam.size[1]})
    return path


@pytest.mark.slow
def test_board_frame_is_held_and_flagged_and_does_not_spoil_the_person(shared_data, tmp_path):
    from hcap.body.track import track_folder

    (raw0, raw1), cam = rf.realsense(shared_data)
    intr = _camera_json(cam, tmp_path / "k.json")
    both, alone = tmp_path / "both", tmp_path / "alone"
    both.mkdir()
    alone.mkdir()
    cv2.imwrite(str(both / "0000.png"), raw0)
    cv2.imwrite(str(both / "0001.png"), raw1)        # the board held before the body
    cv2.imwrite(str(alone / "0000.png"), raw0)
    track_folder(both, intr, tmp_path / "out_both", realtime=True)
    track_folder(alone, intr, tmp_path / "out_alone", realtime=True)
    pose = np.load(tmp_path / "out_both" / "pose.npz")
    assert pose["tracked"].tolist() == [True, False]              # never tracked=True on the board
    assert pose["flagged"][1] and str(pose["flag_reason"][1]).startswith("no person: flat")
    assert pose["confidence"][0] > 0.6 and not pose["flagged"][0]
    # The person's frame is what it is alone (the board did not pull the fit).
    j_both = np.load(tmp_path / "out_both" / "joints.npy")[0]
    j_alone = np.load(tmp_path / "out_alone" / "joints.npy")[0]
    assert np.abs(j_both - j_alone).max() < 1e-6
    rows = (tmp_path / "out_both" / "frames.csv").read_text().splitlines()
    assert rows[0].startswith("frame,file,tracked,confidence") and len(rows) == 3 and ",0,," in rows[2]


def test_object_scans_are_refused_as_no_person(shared_data, tmp_path):
    from hcap.body.track import track_folder
    from hcap.errors import InputError

    raws, cam = rf.objects(shared_data)
    folder = tmp_path / "objects"
    folder.mkdir()
    for i, r in enumerate(raws):
        cv2.imwrite(str(folder / f"{i:04d}.png"), r)
    with pytest.raises(InputError, match="no person found in any of its 3 frames"):
        track_folder(folder, _camera_json(cam, tmp_path / "k.json"), tmp_path / "out", realtime=True)


@pytest.mark.slow
def test_turntable_full_turn_yaw_follows_the_reference(shared_data, tmp_path):
    """The issue's target: through the turntable's whole turn (front, back, front) the offline
    tracker's torso yaw is within 20 degrees of the reference rotation on at least 90 % of frames."""
    from hcap.body.track import track_folder

    cam = rf.turntable_camera()
    files = rf.turntable_files(shared_data)
    out = tmp_path / "track"
    track_folder(files[0].parent, _camera_json(cam, tmp_path / "k.json"), out, pattern="*_depth.png")
    J = np.load(out / "joints.npy")
    names = [str(n) for n in np.load(out / "pose.npz")["joint_names"]]
    yaw = rf.torso_yaw_deg(J, names)
    ref = np.array([rf.turntable_reference_yaw_deg(f) for f in files])
    off = np.abs(rf.wrap_deg(yaw - ref))
    assert len(J) == len(files)
    assert np.mean(off < 20.0) >= 0.9, f"within 20 deg on {np.mean(off < 20) * 100:.0f} %; off at {np.flatnonzero(off >= 20).tolist()}"
