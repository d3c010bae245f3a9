"""Capture's landmark file (hcap capture --landmarks): the points JSON round trip, frames without points,
and bad files named in one line."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hcap.capture.landmark_file import FileLandmarks, read_landmark_track, write_landmark_track
from hcap.errors import InputError


def test_round_trip_with_missing_frames(tmp_path):
    rng = np.random.default_rng(0)
    lm = rng.uniform(100, 400, (5, 68, 2))
    lm[2] = np.nan
    write_landmark_track(tmp_path / "p.json", lm)
    back = read_landmark_track(tmp_path / "p.json", 5)
    assert np.allclose(back[[0, 1, 3, 4]], lm[[0, 1, 3, 4]], atol=1e-3)
    assert np.isnan(back[2]).all()
    marks = FileLandmarks(back, np.array([0, 2, 4, -1]))       # depth frame -> face frame
    r = marks.update(None, frame=0)
    assert not r.lost and np.allclose(r.points, lm[0], atol=1e-3)
    assert marks.update(None, frame=1).lost                     # a face frame without points
    assert marks.update(None, frame=3).lost                     # outside the face recording


def test_the_detect_commands_layout_is_read_by_position(tmp_path):
    pts = np.arange(136, dtype=float).reshape(68, 2)
    doc = {"images": [{"image": "a.png", "faces": [{"box": [0, 0, 1, 1], "points": pts.tolist()}]},
                      {"image": "b.png", "faces": []}]}
    (tmp_path / "p.json").write_text(json.dumps(doc))
    back = read_landmark_track(tmp_path / "p.json", 3)
    assert np.array_equal(back[0], pts) and np.isnan(back[1:]).all()


@pytest.mark.parametrize("doc, words", [
    ({"images": [{"frame": 9, "faces": []}]}, "frame 9"),
    ({"images": [{"frame": 0, "faces": [{"points": [[1, 2]] * 67}]}]}, "68 finite"),
    ({"images": [{"frame": 0}, {"frame": 0}]}, "twice"),
    ({"frames": []}, "'images'"),
])
def test_bad_files_are_input_errors_naming_the_file(tmp_path, doc, words):
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(doc))
    with pytest.raises(InputError) as e:
        read_landmark_track(p, 3)
    assert "bad.json" in str(e.value) and words in str(e.value)
