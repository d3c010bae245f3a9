"""The face camera decides the facing where depth alone gets it wrong, on the real turntable.

Each turntable frame (a Kinect-type RGB-D camera, registered colour) is fitted afresh, as a body
found again is (:meth:`BodyTracker.relocate`: a fresh fit without limb re-seeding), once by depth
alone and once with the hint capture's live pass gives it (:class:`hcap.capture.frame_pass.FaceLook`:
the face detector run where the depth head projects in the frame's colour).  The registered colour
stands in for the face camera (the same intrinsics, no offset between the two).
"""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest
import torch

import real_frames as rf
from hcap.body.depth import segment_person
from hcap.body.energies import PosePriorEnergy
from hcap.body.model import SkinnedBody
from hcap.body.prior import PosePrior
from hcap.body.track import BodyTracker, TrackConfig
from hcap.camera import Rig
from hcap.capture.config import LandmarkTrackConfig
from hcap.capture.frame_pass import FaceLook, HeadInColor
from hcap.capture.landmarks import head_guided_tracker
from hcap.capture.timing import StageTimer
from hcap.face.landmarks import LandmarkDetector
from hcap.face.sources import load_face_model
from hcap.io.frames import FaceFrames, ImageFolder


class Turntable:
    """The turntable's frames with the parts capture's live pass runs on them."""

    def __init__(self, shared_data):
        torch.set_num_threads(1)
        self.files = rf.turntable_files(shared_data)
        self.camera = rf.turntable_camera()
        body = SkinnedBody.load("default")
        self.tracker = BodyTracker(body, self.camera, PosePriorEnergy.from_pose_prior(PosePrior.load("default")),
                                   TrackConfig())
        self.sampling = self.tracker.sampling_state
        face = load_face_model("default")
        with torch.no_grad():
            mean = face.landmarks(face.id_mean[None], face.exp_mean[None])[0].double().numpy()
        # the registered colour: the depth camera's intrinsics, no offset
        self.head = HeadInColor(face.head_centre(), mean, Rig(depth=self.camera, color=self.camera),
                                body.joint_index("Head"))
        self.detector = LandmarkDetector("default")
        colour = [str(f).replace("_depth.png", ".jpg") for f in self.files]
        self.faces = FaceFrames(ImageFolder(colour, fps=30.0))

    def segment(self, i: int):
        return segment_person(cv2.imread(str(self.files[i]), cv2.IMREAD_UNCHANGED), self.camera)

    def look(self, i: int, seg) -> FaceLook:
        """Frame ``i``'s face look as capture's live pass makes it on a fresh start (no shape tracked)."""
        marks = head_guided_tracker(self.detector, LandmarkTrackConfig())
        return FaceLook(self.faces, i, marks, i, self.head, self.tracker, seg, StageTimer())

    def fresh_fit(self, seg):
        """A fresh fit as a body found again gets one (the same point sampling on every frame)."""
        self.tracker.sampling_state = self.sampling
        return self.tracker.track_frame(seg, reseed=False)

    def yaw_error_deg(self, i: int, fit) -> float:
        yaw = rf.torso_yaw_deg(self.tracker.joints(fit.estimate[None]), self.tracker.body.joint_names)[0]
        return float(abs(rf.wrap_deg(yaw - rf.turntable_reference_yaw_deg(self.files[i]))))

    def frame(self, i: int) -> dict:
        """Frame ``i``: its reference yaw, the face camera's hint, and the torso yaw errors of a fresh
        fit by depth alone and with the hint (the same fit when there is none)."""
        seg = self.segment(i)
        alone = self.fresh_fit(seg)
        look = self.look(i, seg)
        hinted = self.fresh_fit(replace(seg, facing=look))
        return dict(ref=rf.turntable_reference_yaw_deg(self.files[i]), hint=look.facing,
                    alone=self.yaw_error_deg(i, alone), hinted=self.yaw_error_deg(i, hinted),
                    same=bool(np.array_equal(alone.estimate, hinted.estimate)))


@pytest.fixture(scope="module")
def turntable(shared_data):
    return Turntable(shared_data)


# Frame 82 (turned 67 degrees from the camera): depth alone fits it back to front; frame 50 shows
# the back of the head (no face); frame 0 the face (depth alone is right there).
@pytest.mark.parametrize("i", [82, 50, 0])
def test_the_face_camera_corrects_the_facing_depth_alone_gets_wrong_and_gives_no_hint_from_the_back(turntable, i):
    r = turntable.frame(i)
    if i == 82:
        assert r["alone"] > 150, r                       # depth alone: its back to the camera
        assert r["hint"] == "toward" and r["hinted"] < 20, r
    elif i == 50:
        assert abs(r["ref"]) > 170 and r["hint"] == "" and r["same"], r
    else:
        assert r["hint"] == "toward" and r["alone"] < 20 and r["same"], r   # agreeing: bit for bit


@pytest.mark.slow
def test_through_the_full_turn_the_face_camera_fixes_every_wrong_facing_it_sees_and_never_misleads(turntable):
    """All 100 frames, each fitted afresh: the face camera gives "toward" only where the person is
    turned less than 90 degrees from it (never from the back), every frame it gives it on comes out
    within 20 degrees of the reference, and the frames depth alone fitted back to front among them
    are all corrected."""
    rows = [turntable.frame(i) for i in range(len(turntable.files))]
    ref = np.array([r["ref"] for r in rows])
    hint = np.array([r["hint"] == "toward" for r in rows])
    alone, hinted = np.array([r["alone"] for r in rows]), np.array([r["hinted"] for r in rows])
    wrong_alone, wrong_hinted = alone > 90, hinted > 90
    print(f"\nturntable, 100 frames fitted afresh: depth alone back to front on {wrong_alone.sum()} "
          f"({np.flatnonzero(wrong_alone).tolist()}); the face camera's hint on {hint.sum()} frames "
          f"(|reference yaw| {np.abs(ref[hint]).min():.0f}-{np.abs(ref[hint]).max():.0f} deg), none of "
          f"{(np.abs(ref) > 90).sum()} turned away; with the hint back to front on {wrong_hinted.sum()} "
          f"({np.flatnonzero(wrong_hinted).tolist()}); within 20 deg: depth alone {np.mean(alone < 20):.0%}, "
          f"with the hint {np.mean(hinted < 20):.0%}")
    assert not hint[np.abs(ref) > 90].any()                            # no wrong hint from the back
    assert (hinted[hint] < 20).all(), hinted[hint]
    assert (wrong_alone & hint).sum() >= 2                              # the cases it corrects
    assert not (wrong_hinted & hint).any()
    assert all(r["same"] for r in rows if not r["hint"])               # no hint: depth alone's fit
    assert wrong_hinted.sum() < wrong_alone.sum()
