"""Property-based fuzzing of the parsers (hypothesis): whatever the bytes, a parser returns a valid
result or raises :class:`~hcap.errors.InputError` naming the file, never another exception.

Derandomized (the same examples every run, so CI is reproducible) and without an example database
(nothing written into the checkout).
"""

from __future__ import annotations

import io
import json
import math
import os
import tempfile
import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hcap.errors import InputError

from .test_files import GOOD_BVH, GOOD_PTS, _onnx_with_metadata, _pts

FUZZ = settings(max_examples=150, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


def _mutations(seed: str | bytes):
    """Texts near ``seed``: characters replaced, deleted, inserted or the file cut short."""
    seed_b = seed.encode() if isinstance(seed, str) else seed

    @st.composite
    def mutate(draw):
        data = bytearray(seed_b)
        for _ in range(draw(st.integers(1, 6))):
            op = draw(st.sampled_from(["replace", "delete", "insert", "cut", "dup"]))
            if not data:
                break
            i = draw(st.integers(0, len(data) - 1))
            if op == "replace":
                data[i] = draw(st.integers(0, 255))
            elif op == "delete":
                del data[i:i + draw(st.integers(1, 8))]
            elif op == "insert":
                data[i:i] = draw(st.sampled_from([b" ", b"\n", b"nan", b"-", b"{", b"}", b"1e308", b"x", b"\x00"]))
            elif op == "cut":
                del data[i:]
            else:
                j = draw(st.integers(i, min(len(data), i + 40)))
                data[i:i] = data[i:j]
        return bytes(data)

    return mutate()


def _tmpfile(data: bytes, suffix: str) -> Path:
    fd, name = tempfile.mkstemp(suffix=suffix)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    return Path(name)


# -- BVH --------------------------------------------------------------------------------------------
@FUZZ
@given(st.one_of(_mutations(GOOD_BVH), st.text(max_size=300)))
def test_bvh_parser(data):
    from hcap.body.bvh import read_bvh

    p = _tmpfile(data if isinstance(data, bytes) else data.encode(), ".bvh")
    try:
        bvh = read_bvh(p)
    except InputError as exc:
        assert exc.source.startswith(str(p))
    else:
        assert bvh.num_frames >= 1 and np.all(np.isfinite(bvh.motion))
    finally:
        p.unlink()


# -- .pts (both readers) ----------------------------------------------------------------------------
@FUZZ
@given(st.one_of(_mutations(_pts(GOOD_PTS)), st.binary(max_size=200)))
def test_pts_readers(data):
    from hcap.face.fitting import read_landmarks
    from training.data import read_pts

    p = _tmpfile(data, ".pts")
    try:
        for reader in (read_pts, read_landmarks):
            try:
                pts = reader(p)
            except InputError as exc:
                assert exc.source == str(p)
            else:
                assert pts.ndim == 2 and pts.shape[1] == 2 and np.all(np.isfinite(pts))
    finally:
        p.unlink()


# -- timestamps CSV ---------------------------------------------------------------------------------
@FUZZ
@given(st.one_of(_mutations("t_ms\n0\n33.3\n66.7\n100\n"), _mutations("0.0\n0.033\n0.066\n"), st.binary(max_size=120)))
def test_timestamps_parser(data):
    from hcap.io.frames import read_timestamps_csv

    p = _tmpfile(data, ".csv")
    try:
        t = read_timestamps_csv(p)
    except InputError as exc:
        assert exc.source == str(p)
    else:
        assert t.ndim == 1 and len(t) >= 1 and np.all(np.isfinite(t)) and np.all(np.diff(t) > 0)
    finally:
        p.unlink()


# -- npz --------------------------------------------------------------------------------------------
def _good_npz(compressed: bool) -> bytes:
    buf = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(buf, mean=np.linspace(0, 1, 300), names=np.array(["a", "b"]),
                                                      k=np.array(3))
    return buf.getvalue()


@FUZZ
@given(st.one_of(_mutations(_good_npz(True)), _mutations(_good_npz(False))))
def test_npz_reader(data):
    from hcap.io.arrays import read_npz

    p = _tmpfile(data, ".npz")
    try:
        try:
            arrays = read_npz(p, "a test file")
            for k in arrays:
                a = arrays[k]
                assert isinstance(a, np.ndarray)
        except InputError as exc:
            assert exc.source == str(p)
    finally:
        p.unlink()


# -- session.toml ---------------------------------------------------------------------------------------
_SCALARS = st.one_of(st.integers(-3, 3), st.floats(allow_nan=True, allow_infinity=True), st.booleans(),
                     st.sampled_from(["face", "depth", "", "9x6", "1x1", "hcap.session", "/etc/hostname", "../x"]),
                     st.lists(st.sampled_from(["a.png", "face", ""]), max_size=3))


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v == math.inf else ("-inf" if v == -math.inf else repr(v)))
    if isinstance(v, (int,)):
        return str(v)
    if isinstance(v, str):
        return json.dumps(v)
    return "[" + ", ".join(_toml_value(x) for x in v) + "]"


def _session_tables():
    from hcap.session import _KNOWN

    keys = {t: sorted(k) + ["bogus"] for t, k in _KNOWN.items()}
    return st.dictionaries(st.sampled_from(sorted(keys) + ["extra"]),
                           st.dictionaries(st.sampled_from(sorted({k for ks in keys.values() for k in ks})), _SCALARS,
                                           max_size=6), max_size=5)


@pytest.fixture(scope="module")
def session_root(tmp_path_factory):
    import cv2

    root = tmp_path_factory.mktemp("fuzz_session")
    for d in ("face", "depth"):
        (root / d).mkdir()
        cv2.imwrite(str(root / d / "a.png"), np.zeros((8, 8), np.uint16))
    return root


@FUZZ
@given(tables=_session_tables())
def test_session_parser(tables, session_root):
    from hcap.session import Session, load_session

    text = "".join(f"[{t}]\n" + "".join(f"{k} = {_toml_value(v)}\n" for k, v in kv.items()) for t, kv in tables.items())
    p = session_root / "session.toml"
    p.write_text(text)
    try:
        s = load_session(p)
    except InputError as exc:
        assert exc.source.startswith(str(session_root)) or exc.source == str(p) or exc.source.startswith("/")
    else:
        assert isinstance(s, Session) and s.depth_scale_m > 0 and s.square_m > 0


# -- ONNX metadata ----------------------------------------------------------------------------------------
_JSON = st.recursive(st.one_of(st.none(), st.booleans(), st.integers(-5, 70), st.floats(allow_nan=True), st.text(max_size=5)),
                     lambda inner: st.one_of(st.lists(inner, max_size=4), st.dictionaries(
                         st.sampled_from(["mean_shape", "box_convention", "params", "x", "offset", "detector"]), inner,
                         max_size=4)), max_leaves=12)
_MEAN = [[float(i), float(i % 7)] for i in range(68)]


@st.composite
def _metadata(draw):
    kind = draw(st.sampled_from(["json", "text", "shaped"]))
    if kind == "text":
        return draw(st.text(max_size=40))
    doc = draw(_JSON)
    if kind == "shaped":
        doc = {"mean_shape": draw(st.sampled_from([_MEAN, _MEAN[:2], [[1, 2]] * 68, [[math.nan, 1]] * 68, "x", [1, 2]])),
               "box_convention": draw(_JSON)}
    return json.dumps(doc)


@settings(max_examples=80, deadline=None, derandomize=True, database=None)
@given(_metadata())
def test_onnx_metadata_parser(meta):
    from hcap.face.landmarks import LandmarkDetector, read_model_metadata

    d = Path(tempfile.mkdtemp())
    p = d / "m.onnx"
    _onnx_with_metadata(p, meta)
    try:
        try:
            m = read_model_metadata(p)
            LandmarkDetector(p)
        except InputError as exc:
            assert exc.source == str(p)
        else:
            assert np.asarray(m["mean_shape"]).shape[1] == 2
    finally:
        p.unlink()
        d.rmdir()


# -- camera JSON --------------------------------------------------------------------------------------------
_CAM = st.dictionaries(st.sampled_from(["fx", "fy", "cx", "cy", "width", "height", "dist", "K", "size", "format"]),
                       st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10, 10**6), st.text(max_size=4),
                                 st.lists(st.floats(-1e3, 1e3), max_size=9), st.none()), max_size=8)


@FUZZ
@given(st.one_of(_CAM.map(json.dumps), st.text(max_size=60)))
def test_camera_json_parser(text):
    from hcap.camera import Camera

    p = _tmpfile(text.encode(), ".json")
    try:
        cam = Camera.load(p)
    except InputError as exc:
        assert exc.source == str(p)
    else:
        assert cam.fx > 0 and cam.fy > 0 and all(math.isfinite(v) for v in (cam.fx, cam.fy, cam.cx, cam.cy))
    finally:
        p.unlink()


def test_mutation_strategy_changes_its_seed():
    """(The fuzzers above are only as good as their inputs: the mutations do reach bad files.)"""
    seen = set()

    @settings(max_examples=30, derandomize=True, database=None)
    @given(_mutations(GOOD_BVH))
    def collect(data):
        seen.add(data)

    collect()
    assert len(seen - {GOOD_BVH.encode()}) > 20
    with zipfile.ZipFile(io.BytesIO(_good_npz(True))) as zf:
        assert sorted(zf.namelist()) == ["k.npy", "mean.npy", "names.npy"]
