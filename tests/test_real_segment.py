"""Segments that are not a person, on the real frames: flagged by the segment's own surface."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

import real_frames as rf
from hcap.body.segment_check import check_segment, planar_share
from hcap.body.depth import DepthConfig, segment_person
from hcap.errors import InputError


def test_board_held_in_front_is_flagged_flat(shared_data):
    (raw0, raw1), cam = rf.realsense(shared_data)
    board = segment_person(raw1, cam)          # "nearest": the board held before the body
    assert not board.is_person
    assert any(p.startswith("flat") for p in board.problems), board.problems
    assert planar_share(board.points, 0.02) > 0.95
    assert segment_person(raw0, cam).is_person  # the same person without the board


def test_furniture_picked_as_largest_is_flagged(shared_data):
    (raw0, _), cam = rf.realsense(shared_data)
    seg = segment_person(raw0, cam, DepthConfig(select="largest"))   # the chair and shelves behind
    assert not seg.is_person
    assert any(p.startswith("cluttered") for p in seg.problems), seg.problems


def test_every_real_person_passes(shared_data):
    # The checks must not refuse people: all five Kinect people one by one, the twelve arm poses
    # (where a person is found), every turntable frame, the RealSense person.
    raw, _, cam = rf.five_people(shared_data)
    segs = [segment_person(rf.one_of_five(raw, k), cam) for k in range(5)]
    raws, cam_sk = rf.skeltrack(shared_data)
    for r in raws:
        try:
            segs.append(segment_person(r, cam_sk))
        except InputError:
            pass                                   # 4 of 12: the person is cut by the data's own depth cut
    assert len(segs) >= 5 + 8
    cam_tt = rf.turntable_camera()
    for f in rf.turntable_files(shared_data):
        segs.append(segment_person(cv2.imread(str(f), cv2.IMREAD_UNCHANGED), cam_tt))
    assert len(segs) >= 5 + 8 + 100
    shares = np.array([check_segment(s.points, s.mask).planar_share for s in segs])
    bad = [i for i, s in enumerate(segs) if not s.is_person]
    assert bad == [], [segs[i].problems for i in bad]
    assert shares.max() < 0.8 and shares.min() > 0.18      # margins to the thresholds (0.85, 0.15)


def test_object_scans_have_no_person(shared_data):
    raws, cam = rf.objects(shared_data)
    for r in raws:
        for select in ("nearest", "largest"):
            with pytest.raises(InputError, match="no person found"):
                segment_person(r, cam, DepthConfig(select=select))
