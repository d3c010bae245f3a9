"""session.toml and the settings TOMLs: every value type- and range-checked with its key named,
through ``hcap capture`` (nothing written into --out), and every field of every settings dataclass."""

from __future__ import annotations

import dataclasses
import typing
from pathlib import Path

import cv2
import numpy as np
import pytest

BASE = {
    "session": {"format": '"hcap.session"', "version": "1"},
    "face": {"video": '"face"', "fps": "30.0"},
    "kinect": {"color": '"kinect_color"', "depth": '"depth"', "fps": "30.0", "depth_scale_m": "0.001"},
    "calibration": {"color": '"calib/color"', "depth": '"calib/kinect"', "board": '"9x6"', "square_m": "0.025"},
}


def _toml(tables: dict) -> str:
    out = []
    for t, kv in tables.items():
        out.append(f"[{t}]")
        out += [f"{k} = {v}" for k, v in kv.items()]
    return "\n".join(out) + "\n"


@pytest.fixture
def session(tmp_path):
    """A session folder whose recordings exist (tiny images: the checks come before any is decoded)."""
    s = tmp_path / "sess"
    img = np.full((24, 32), 80, np.uint8)
    for d in ("face", "kinect_color", "depth", "calib/color", "calib/kinect"):
        (s / d).mkdir(parents=True)
        cv2.imwrite(str(s / d / "000000.png"), img if d != "depth" else img.astype(np.uint16) * 10)
    (s / "ts.csv").write_text("0.0\n0.033\n")

    def write(changes: dict | None = None, text: str | None = None) -> Path:
        tables = {t: dict(kv) for t, kv in BASE.items()}
        for (t, k), v in (changes or {}).items():
            if v is None:
                tables[t].pop(k, None)
            else:
                tables.setdefault(t, {})[k] = v
        (s / "session.toml").write_text(text if text is not None else _toml(tables))
        return s / "session.toml"
    write()
    return write


# (table, key, TOML value, what the line must say)
VALUES = [
    ("session", "version", '"abc"', "[session] version must be a whole number"),
    ("session", "version", "1.5", "[session] version must be a whole number"),
    ("session", "version", "0", "[session] version must be a whole number >= 1"),
    ("session", "version", "2", "newer than this hcap reads"),
    ("session", "format", '"other"', "not an hcap session"),
    ("session", "format", "3", "[session] format must be a string"),
    ("session", "name", "[1, 2]", "[session] name must be a string"),
    ("face", "video", "3", "[face] video must be a string"),
    ("face", "video", '""', "[face] video is empty"),
    ("face", "video", "true", "[face] video must be a string"),
    ("face", "fps", "0", "[face] fps must be positive"),
    ("face", "fps", "-30", "[face] fps must be positive"),
    ("face", "fps", '"30"', "[face] fps must be a number"),
    ("face", "fps", "nan", "[face] fps must be a finite number"),
    ("face", "fps", "inf", "[face] fps must be a finite number"),
    ("face", "fps", "true", "[face] fps must be a number"),
    ("face", "timestamps", "12", "[face] timestamps must be a string"),
    ("kinect", "depth", "5", "[kinect] depth must be a string"),
    ("kinect", "depth", "[]", "[kinect] depth must be a string"),
    ("kinect", "depth", '"ts.csv"', "must be a folder of depth images"),
    ("kinect", "fps", "0", "[kinect] fps must be positive"),
    ("kinect", "fps", '"fast"', "[kinect] fps must be a number"),
    ("kinect", "fps", "-1e9", "[kinect] fps must be positive"),
    ("kinect", "depth_scale_m", "0", "[kinect] depth_scale_m must be positive"),
    ("kinect", "depth_scale_m", "-0.001", "[kinect] depth_scale_m must be positive"),
    ("kinect", "depth_scale_m", '"mm"', "[kinect] depth_scale_m must be a number"),
    ("kinect", "color", "7", "[kinect] color must be a string"),
    ("kinect", "timestamps", "{a = 1}", "[kinect] timestamps must be a string"),
    ("kinect", "depth_timestamps", "3", "[kinect] depth_timestamps must be a string"),
    ("calibration", "board", '"9by6"', "board must look like '9x6'"),
    ("calibration", "board", '"1x6"', "2 to 100 inner corners"),
    ("calibration", "board", '"9x6x2"', "board must look like '9x6'"),
    ("calibration", "board", "96", "board must be a string"),
    ("calibration", "board", '"100000x6"', "2 to 100 inner corners"),
    ("calibration", "square_m", "0", "[calibration] square_m must be positive"),
    ("calibration", "square_m", "-0.025", "[calibration] square_m must be positive"),
    ("calibration", "square_m", '"big"', "[calibration] square_m must be a number"),
    ("calibration", "color", "[]", "[calibration] color must be a folder"),
    ("calibration", "color", "[1, 2]", "[calibration] color must be a folder"),
    ("calibration", "depth", "5", "[calibration] depth must be a folder"),
    ("calibration", "depth_intrinsics", "5", "[calibration] depth_intrinsics must be a string"),
    ("calibration", "rig", "false", "[calibration] rig must be a string"),
    ("sync", "offset_s", '"x"', "[sync] offset_s must be a number"),
    ("sync", "offset_s", "nan", "[sync] offset_s must be a finite number"),
    ("sync", "rate", "0", "[sync] rate must be positive"),
    ("sync", "rate", "-1.0", "[sync] rate must be positive"),
    ("face", "extra", "1", "unknown key 'extra' in [face]"),
    ("extra", "x", "1", "unknown table [extra]"),
]


@pytest.mark.parametrize("table,key,value,says", VALUES, ids=[f"{t}.{k}={v}" for t, k, v, _ in VALUES])
def test_session_value_checked_with_its_key_named(table, key, value, says, session, tmp_path, bad):
    toml = session({(table, key): value})
    out = tmp_path / "out"
    line = bad(["capture", toml.parent, "--out", out], [toml.name if "folder of depth" not in says else "ts.csv"],
               outputs=[out, toml.parent])
    assert says in line


MISSING = [
    ({("face", "video"): '"nowhere.avi"'}, "nowhere.avi", "face video not found"),
    ({("kinect", "depth"): '"nodepth"'}, "nodepth", "depth folder not found"),
    ({("kinect", "color"): '"nocolor.avi"'}, "nocolor.avi", "not found"),
    ({("kinect", "color"): None}, "session.toml", "[sync] offset_s"),
    ({("calibration", "color"): '["calib/color/000000.png", "calib/color/nope.png"]'}, "nope.png", "calibration view not found"),
    ({("calibration", "rig"): '"rig.json"'}, "rig.json", "rig file not found"),
    ({("calibration", "color"): None}, "session.toml", "no calibration"),
    ({("face", "timestamps"): '"no.csv"'}, "no.csv", "file not found"),
    ({("calibration", "depth_intrinsics"): '"k.json"'}, "k.json", "file not found"),
    ({("face", "video"): None}, "session.toml", "[face] needs 'video'"),
    ({("kinect", "depth"): None}, "session.toml", "[kinect] needs 'depth'"),
]


@pytest.mark.parametrize("changes,name,says", MISSING, ids=[m[1] + "-" + m[2][:20] for m in MISSING])
def test_session_missing_recording_named(changes, name, says, session, tmp_path, bad):
    toml = session(changes)
    out = tmp_path / "out"
    line = bad(["capture", toml.parent, "--out", out], [name], outputs=[out, toml.parent])
    assert says in line


TEXTS = [
    ("[session\nversion = 1\n", "invalid TOML"),
    ("kinect = 3\n[face]\nvideo = \"face\"\n", "'kinect' must be a table"),
    ("root:$6$Qw8LmZ3p$xyz:19000:0:99999:7:::\n", "invalid TOML"),
    ("", "[face] needs 'video'"),
]


@pytest.mark.parametrize("text,says", TEXTS, ids=["syntax", "not-a-table", "shadow-like", "empty"])
def test_session_file_that_is_not_a_session(text, says, session, tmp_path, bad):
    toml = session(text=text)
    out = tmp_path / "out"
    line = bad(["capture", toml, "--out", out], [toml.name], outputs=[out], must_not_contain=("Qw8LmZ3p",))
    assert says in line


def test_session_binary_file(session, tmp_path, bad):
    toml = session()
    toml.write_bytes(bytes(range(256)) * 8)
    line = bad(["capture", toml, "--out", tmp_path / "out"], [toml.name], outputs=[tmp_path / "out"])
    assert "not UTF-8 text" in line


def test_session_timestamps_naming_a_private_file_are_not_echoed(session, tmp_path, bad):
    """``timestamps = "<some file>"``: the line names the file and never prints its first line."""
    secret = tmp_path / "secret.txt"
    secret.write_text("root:$6$SECRETHASH:19000:0:99999:7:::\nbin:*:19000\n")
    toml = session({("face", "timestamps"): f'"{secret}"'})
    out = tmp_path / "out"
    line = bad(["capture", toml.parent, "--out", out], [secret], outputs=[out], must_not_contain=("SECRETHASH", "root:"))
    assert "no time column" in line


# -- settings TOML through hcap capture (its config is read after the session) ---------------------
CAPTURE_CONFIG = [
    ('threads = "many"', "option 'threads' must be a whole number"),
    ("threads = 0", "option 'threads' must be in [1, 256]"),
    ("threads = 1.5", "option 'threads' must be a whole number"),
    ("[landmarks]\nredetect_every = -1", "option 'landmarks.redetect_every' must be >= 0"),
    ('overlays = "yes"', "option 'overlays' must be true or false"),
    ("face_max_rmse_iod = nan", "option 'face_max_rmse_iod' must be a finite number"),
    ("[landmarks]\nmax_scale = 0.5", "option 'landmarks.max_scale' must be >= 1"),
    ("[body]\npasses = \"five\"", "option 'body.passes' must be a whole number"),
    ("landmarks = 3", "option 'landmarks' must be a table"),
    ("pose_prior = 3", "option 'pose_prior' must be a string"),
    ("prior_refits = 1000", "option 'prior_refits' must be in [0, 100]"),
    ("nonsense = 1", "unknown option 'nonsense'"),
]


@pytest.mark.parametrize("text,says", CAPTURE_CONFIG, ids=[t for t, _ in CAPTURE_CONFIG])
def test_capture_settings_checked_with_the_key_named(text, says, session, tmp_path, bad):
    toml = session()
    cfg = tmp_path / "capture.toml"
    cfg.write_text(text + "\n")
    out = tmp_path / "out"
    line = bad(["capture", toml.parent, "--out", out, "--config", cfg], [cfg], outputs=[out])
    assert says in line


# -- every field of every settings dataclass: a value of the wrong type is refused by key ----------
def _config_classes():
    from hcap.body.fusion import ScanConfig
    from hcap.body.scan_rig import RigConfig
    from hcap.body.track import TrackConfig
    from hcap.calib import CalibrationConfig
    from hcap.capture import CaptureConfig
    from hcap.face.fitting import FitConfig
    from hcap.sync import SyncConfig
    from hcap.synthetic.depth import SynthConfig
    from training.cli import BoxesConfig, LBFConfig

    return [TrackConfig, SyncConfig, CalibrationConfig, SynthConfig, FitConfig, CaptureConfig, ScanConfig, RigConfig,
            LBFConfig, BoxesConfig]


def _wrong_value(hint):
    """A TOML-able value that is not of type ``hint`` (None: no simple wrong value)."""
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin is typing.Literal:
        return "not-one-of-them"
    if origin in (typing.Union, __import__("types").UnionType):
        base = [a for a in args if a is not type(None)]
        return _wrong_value(base[0]) if len(base) == 1 else None
    base = origin or hint
    if dataclasses.is_dataclass(base):
        return 5
    return {bool: "yes", int: "many", float: "fast", str: 5, tuple: 5, list: 5}.get(base)


def _field_cases():
    cases = []
    for cls in _config_classes():
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            v = _wrong_value(hints.get(f.name))
            if v is not None:
                cases.append((cls, f.name, v))
    return cases


FIELD_CASES = _field_cases()


@pytest.mark.parametrize("cls,name,value", FIELD_CASES, ids=[f"{c.__name__}.{n}" for c, n, _ in FIELD_CASES])
def test_every_settings_field_is_type_checked(cls, name, value, tmp_path):
    from hcap.config import load_config
    from hcap.errors import InputError

    p = tmp_path / "c.toml"
    p.write_text(f"{name} = {value!r}\n".replace("'", '"'))
    with pytest.raises(InputError) as err:
        load_config(cls, p)
    assert err.value.source == str(p) and f"'{name}'" in err.value.problem
