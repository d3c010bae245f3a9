"""Facing hints (``PersonSegment.facing``): what another sensor saw decides a fresh fit's facing
(capture's face camera: "toward"), unless ``TrackConfig.facing`` is set; without one nothing changes."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from hcap.body.depth import segment_person
from hcap.body.energies import PosePriorEnergy
from hcap.body.track import BodyTracker, TrackConfig, track_files
from hcap.body.track.checkpoint import take_fingerprint
from hcap.camera import Camera

from ._helpers import _small_clip


def _torso_yaw_deg(tr, q):
    """Yaw of the torso about the camera's up (-y): 0 facing the camera, +-180 its back to it."""
    J = tr.joints(np.asarray(q)[None])[0]
    names = list(map(str, tr.body.joint_names))
    lat = J[names.index("LeftArm")] - J[names.index("RightArm")] + J[names.index("LeftUpLeg")] - J[names.index("RightUpLeg")]
    fwd = np.cross(lat, [0.0, -1.0, 0.0])
    return float(np.degrees(np.arctan2(fwd[0], -fwd[2])))


@pytest.fixture(scope="module")
def small(tmp_path_factory, shared_data):
    d, _ = _small_clip(tmp_path_factory.mktemp("facing"), shared_data, frames=3, size=(160, 120))
    return d


def test_a_facing_hint_decides_a_fresh_fit_unless_the_setting_does(body, prior, small):
    cam = Camera.load(small / "intrinsics.json")
    seg = segment_person(cv2.imread(str(small / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED), cam)
    pe = PosePriorEnergy.from_pose_prior(prior)
    fast = dict(first_iterations=12)
    auto = BodyTracker(body, cam, pe, TrackConfig(**fast))
    # No hint: both facings fitted, the depth decides (the render faces the camera).
    plain = auto.track_frame(seg, reseed=False)
    assert plain.facing == "toward" and np.isfinite(plain.facing_margin)
    assert abs(_torso_yaw_deg(auto, plain.estimate)) < 45
    # A hint against it is obeyed: one facing fitted, the same fit as the setting would make.
    hinted = auto.track_frame(replace(seg, facing="away"), reseed=False)
    forced = BodyTracker(body, cam, pe, TrackConfig(facing="away", **fast)).track_frame(seg, reseed=False)
    assert hinted.facing == "away" and np.isnan(hinted.facing_margin)
    assert np.array_equal(hinted.estimate, forced.estimate)
    assert abs(_torso_yaw_deg(auto, hinted.estimate)) > 120
    # A hint that agrees with the depth gives the no-hint fit bit for bit.
    assert np.array_equal(auto.track_frame(replace(seg, facing="toward"), reseed=False).estimate, plain.estimate)
    # The user's setting wins over the hint.
    toward = BodyTracker(body, cam, pe, TrackConfig(facing="toward", **fast))
    assert toward.track_frame(replace(seg, facing="away"), reseed=False).facing == "toward"
    with pytest.raises(ValueError, match="facing must be"):
        auto.track_frame(replace(seg, facing="sideways"), reseed=False)


def test_track_files_sets_the_hints_on_the_frames_and_in_the_fingerprint(body, prior, small, tmp_path):
    cam = Camera.load(small / "intrinsics.json")
    files = sorted((small / "depth").glob("*.png"))
    cfg = TrackConfig(first_iterations=12, passes=1, refine_iterations=0)
    fp = take_fingerprint(files, cam, cfg, "default", "default")
    assert take_fingerprint(files, cam, cfg, "default", "default", ["", "", ""]) == fp    # no hint: unchanged
    assert take_fingerprint(files, cam, cfg, "default", "default", ["away", "", ""]) != fp

    def run(facing, name):
        tr = BodyTracker(body, cam, PosePriorEnergy.from_pose_prior(prior), cfg)
        return tr, track_files(tr, files, tmp_path / name / "ckpt.npz", fp, facing=facing)[0]

    tr, plain = run(None, "plain")
    _, empty = run(["", "", ""], "empty")
    _, away = run(["away", "", ""], "away")
    assert np.array_equal(plain, empty)                      # all "" is no hint
    assert abs(_torso_yaw_deg(tr, plain[0])) < 45
    assert abs(_torso_yaw_deg(tr, away[0])) > 120            # the first frame's fresh fit obeyed it
    with pytest.raises(ValueError, match="3 files"):
        run(["away"], "short")
