""":mod:`hcap.body.track.config`: the shipped config is the defaults; settings out of range are errors."""

from __future__ import annotations

import dataclasses
import tomllib

import pytest

from hcap._shared import REPO_ROOT
from hcap.body.track import BodyTracker, TrackConfig, track_folder
from hcap.camera import Camera
from hcap.config import load_config
from hcap.errors import InputError

from ._helpers import _small_clip


def test_shipped_config_matches_the_defaults():
    path = REPO_ROOT / "configs" / "body_track.toml"
    data = tomllib.loads(path.read_text())
    default = TrackConfig()
    loaded = load_config(TrackConfig, path)
    assert dataclasses.asdict(loaded) == dataclasses.asdict(default)
    # Every key of the file is a real option with the default's value (the method's weights among them).
    flat = dataclasses.asdict(default)
    for k, v in data.items():
        if isinstance(v, dict):
            for kk, vv in v.items():
                assert flat[k][kk] == vv, (k, kk)
        else:
            assert flat[k] == (list(v) if isinstance(v, list) else v) or tuple(v) == flat[k], k
    assert dataclasses.astuple(default.weights) == (1.0, 0.01, 3.0, 20.0, 1.0)
    assert data["weights"] == {"icp": 1.0, "smooth": 0.01, "silhouette": 3.0, "bound": 20.0, "prior": 1.0}


def test_unknown_config_key_is_an_input_error(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[weights]\nicpp = 2.0\n")
    with pytest.raises(InputError, match="unknown option 'weights.icpp'"):
        load_config(TrackConfig, p)


def test_tangent_weights_must_lie_between_plane_and_point(body):
    cam = Camera.from_focal(262.5, (320, 240))
    for bad in ({"data_tangent_weight": 1.5}, {"refine_tangent_weight": -0.1}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            BodyTracker(body, cam, None, TrackConfig(**bad))


def test_a_bad_choice_jump_weight_is_an_error_naming_the_config(body, tmp_path, shared_data):
    cam = Camera.from_focal(262.5, (320, 240))
    for bad in (-0.01, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="choice_jump_weight must be a finite number >= 0"):
            BodyTracker(body, cam, None, TrackConfig(choice_jump_weight=bad))
    d, _ = _small_clip(tmp_path, shared_data, frames=2)
    cfg = tmp_path / "bad.toml"
    cfg.write_text("choice_jump_weight = -1.0\n")
    with pytest.raises(InputError, match="bad.toml.*choice_jump_weight"):
        track_folder(d / "depth", d / "intrinsics.json", tmp_path / "out", config_path=cfg)
