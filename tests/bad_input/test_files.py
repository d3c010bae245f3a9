"""Damaged files of every format, through the commands that read them: npz (models, priors, bodies),
npy, ONNX metadata, .pts, timestamps CSV, BVH, camera JSON, depth frames, images."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest

from hcap.body.model import SkinnedBody


# -- npz / npy ----------------------------------------------------------------------------------
def _damaged_stream(path: Path) -> None:
    """A compressed npz whose deflate stream is broken in the middle of its biggest member."""
    data = bytearray(path.read_bytes())
    with zipfile.ZipFile(path) as zf:
        info = max(zf.infolist(), key=lambda i: i.compress_size)
    start = info.header_offset + 30 + len(info.filename.encode()) + len(info.extra)
    mid = start + info.compress_size // 2
    data[mid:mid + 64] = bytes(64)
    path.write_bytes(bytes(data))


def _huge_header(path: Path) -> None:
    """An npz whose member's header declares 1 TiB of data it does not hold."""
    a = np.zeros(4)
    import io

    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": "<f8", "fortran_order": False, "shape": (2**37,)})
    buf.write(a.tobytes())
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("rest_vertices.npy", buf.getvalue())


def _npz_variant(kind: str, path: Path, good: dict) -> str:
    """Write a bad npz of ``kind`` at ``path``; returns what the error line must say."""
    if kind == "not_a_zip":
        path.write_text("hello")
        return "not a readable .npz"
    if kind == "empty":
        path.write_bytes(b"")
        return "not a readable .npz"
    if kind == "truncated":
        np.savez_compressed(path, **good)
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
        return "not a readable .npz"
    if kind == "damaged_stream":
        np.savez_compressed(path, **good)
        _damaged_stream(path)
        return "damaged member"
    if kind == "pickled":
        np.savez(path, **{k: np.array([{"x": 1}], dtype=object) for k in good})
        return "Python objects"
    if kind == "huge_header":
        _huge_header(path)
        return "declares"
    if kind == "missing_keys":
        np.savez(path, something=np.zeros(3))
        return "missing"
    if kind == "folder":
        path.mkdir()
        return "file not found"
    raise ValueError(kind)


NPZ_KINDS = ["not_a_zip", "empty", "truncated", "damaged_stream", "pickled", "huge_header", "missing_keys", "folder"]


@pytest.fixture(scope="module")
def good_body():
    return SkinnedBody.load("default").to_arrays()


@pytest.fixture(scope="module")
def good_prior():
    from hcap.body.prior import read_prior_npz

    return dict(read_prior_npz(Path(__import__("hcap").__file__).parent / "assets" / "pose_prior_cmu.npz"))


@pytest.mark.parametrize("kind", NPZ_KINDS)
def test_body_npz_for_track(kind, depth_clip, good_body, tmp_path, bad):
    p = tmp_path / "body.npz"
    says = _npz_variant(kind, p, good_body)
    out = tmp_path / "out"
    line = bad(["body", "track", depth_clip / "depth", "--intrinsics", depth_clip / "intrinsics.json", "--body", p,
                "--out", out], [p], outputs=[out])
    assert says in line


@pytest.mark.parametrize("kind", NPZ_KINDS)
def test_prior_npz_for_track(kind, depth_clip, good_prior, tmp_path, bad):
    p = tmp_path / "prior.npz"
    says = _npz_variant(kind, p, good_prior)
    if kind == "huge_header":
        says = "declares"
    out = tmp_path / "out"
    line = bad(["body", "track", depth_clip / "depth", "--intrinsics", depth_clip / "intrinsics.json", "--prior", p,
                "--out", out], [p], outputs=[out])
    assert says in line


@pytest.mark.parametrize("kind", NPZ_KINDS)
def test_body_npz_for_fit_prior(kind, good_body, files, tmp_path, bad):
    p = tmp_path / "body.npz"
    says = _npz_variant(kind, p, good_body)
    out = tmp_path / "prior.npz"
    line = bad(["body", "fit-prior", files / "clip.bvh", "--body", p, "--out", out], [p], outputs=[out])
    assert says in line


def test_body_with_nan_vertices(good_body, depth_clip, tmp_path, bad):
    p = tmp_path / "body.npz"
    arrays = dict(good_body)
    arrays["rest_vertices"] = arrays["rest_vertices"].copy()
    arrays["rest_vertices"][3, 1] = np.nan
    np.savez(p, **arrays)
    line = bad(["body", "track", depth_clip / "depth", "--intrinsics", depth_clip / "intrinsics.json", "--body", p,
                "--out", tmp_path / "out"], [p], outputs=[tmp_path / "out"])
    assert "NaN" in line


def test_unused_huge_member_is_never_read(good_body, tmp_path):
    """A member nobody asks for costs nothing: a body file with 64 MiB of junk loads without reading it."""
    from hcap.io.arrays import read_npz

    p = tmp_path / "body.npz"
    np.savez(p, **good_body, junk=np.zeros(8 * 2**20))
    arrays = read_npz(p, "a body file", required=("rest_vertices",))
    assert arrays.nbytes("junk") == 64 * 2**20 and "junk" not in arrays._cache
    SkinnedBody.load(p)


def test_member_over_the_size_limit(tmp_path):
    from hcap.errors import InputError
    from hcap.io.arrays import read_npz

    p = tmp_path / "a.npz"
    np.savez(p, big=np.zeros(2**18))
    with pytest.raises(InputError, match="over the 1 MiB limit"):
        read_npz(p, "a test file", max_bytes=2**20)


NPY_KINDS = [("text", b"hello", "not a readable .npy"), ("empty", b"", "not a readable .npy"),
             ("truncated", None, "not a readable .npy"), ("pickled", "pickle", "not a readable .npy"),
             ("npz", "npz", "an .npz archive")]


@pytest.mark.parametrize("kind,content,says", NPY_KINDS, ids=[k for k, _, _ in NPY_KINDS])
def test_npy_for_body_eval(kind, content, says, depth_clip, tmp_path, bad):
    p = tmp_path / "pred.npy"
    if content is None:
        np.save(p, np.load(depth_clip / "gt_joints.npy"))
        p.write_bytes(p.read_bytes()[:200])
    elif content == "pickle":
        np.save(p, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    elif content == "npz":
        np.savez(p.with_suffix(""), a=np.zeros(2))
        p.with_suffix(".npz").rename(p)
    else:
        p.write_bytes(content)
    out = tmp_path / "e.json"
    line = bad(["body", "eval", p, depth_clip / "gt_joints.npy", "--out", out], [p], outputs=[out])
    assert says in line


# -- ONNX metadata ----------------------------------------------------------------------------------
def _onnx_with_metadata(path: Path, meta: str | None) -> None:
    import onnx
    from onnx import TensorProto, helper

    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [1])
    model = helper.make_model(helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "g", [x], [y]),
                              opset_imports=[helper.make_opsetid("", 17)])
    if meta is not None:
        model.metadata_props.add(key="hcap_lbf", value=meta)
    onnx.save(model, str(path))


MEAN = [[float(i), float(i % 7)] for i in range(68)]
ONNX_CASES = [
    ("bad_json", "{not json", "not JSON"),
    ("json_list", "[1, 2, 3]", "not a JSON object"),
    ("no_mean_shape", json.dumps({"box_convention": {}}), "no mean_shape"),
    ("mean_shape_text", json.dumps({"mean_shape": "abc"}), "mean_shape"),
    ("mean_shape_1d", json.dumps({"mean_shape": [1, 2, 3]}), "mean_shape must be (L, 2)"),
    ("mean_shape_nan", json.dumps({"mean_shape": [[float("nan"), 0]] * 68}), "mean_shape must be (L, 2)"),
    ("mean_shape_ragged", json.dumps({"mean_shape": [[1, 2], [3]]}), "mean_shape"),
    ("box_convention_list", json.dumps({"mean_shape": MEAN, "box_convention": [1, 2]}), "box convention"),
    ("box_convention_unknown_key", json.dumps({"mean_shape": MEAN, "box_convention": {"nope": 1}}), "box convention"),
    ("no_metadata", None, "no 'hcap_lbf' metadata"),
    ("not_onnx", "BYTES", "cannot read ONNX model"),
]


@pytest.mark.parametrize("name,meta,says", ONNX_CASES, ids=[c[0] for c in ONNX_CASES])
def test_onnx_model_metadata(name, meta, says, files, tmp_path, bad):
    p = tmp_path / "model.onnx"
    if meta == "BYTES":
        p.write_bytes(b"\x08\x01garbage" * 50)
    else:
        _onnx_with_metadata(p, meta)
    out = tmp_path / "points.json"
    for sub in (["landmarks", "detect", files / "img.png"], ["landmarks", "eval", files]):
        line = bad([*sub, "--model", p, "--out", out], [p], outputs=[out])
        assert says in line


def test_landmarks_eval_when_no_face_is_found(files, tmp_path, capsys):
    """A grey image annotated with a face: none is found; the run reports it and exits 0 (no traceback)."""
    from hcap.cli import main

    pts = "version: 1\nn_points: 68\n{\n" + "\n".join(f"{40 + i % 17 * 3} {30 + i // 17 * 10}" for i in range(68)) + "\n}\n"
    (files / "img.pts").write_text(pts)
    out = tmp_path / "eval.json"
    capsys.readouterr()
    assert main(["landmarks", "eval", str(files), "--out", str(out), "--plot", str(tmp_path / "ced.png")]) == 0
    printed = capsys.readouterr()
    assert "no face detected in 1 annotated faces" in printed.out and "Traceback" not in printed.err
    res = json.loads(out.read_text())
    assert res["detected"] == 0 and res["failure_08_all"] == 1.0 and (tmp_path / "ced.png").is_file()


# -- .pts -------------------------------------------------------------------------------------------
def _pts(points) -> str:
    return "version: 1\nn_points: %d\n{\n%s\n}\n" % (len(points), "\n".join(f"{x} {y}" for x, y in points))


GOOD_PTS = [(20 + (i % 17) * 7.0, 20 + (i // 17) * 20.0) for i in range(68)]
PTS_CASES = [
    ("nan", _pts([(float("nan"), 1.0)] + GOOD_PTS[1:]), "NaN"),
    ("inf", _pts(GOOD_PTS[:5] + [(float("inf"), 2.0)] + GOOD_PTS[6:]), "NaN or infinite"),
    ("no_braces", "version: 1\nn_points: 68\n" + "\n".join(f"{x} {y}" for x, y in GOOD_PTS), None),
    ("non_numeric", _pts(GOOD_PTS).replace("20.0 20.0", "abc def", 1), None),
    ("67_points", _pts(GOOD_PTS[:67]), None),
    ("empty", "", None),
    ("open_brace_only", "version: 1\n{\n1 2\n", None),
    ("binary", "BINARY", None),
    ("collapsed", _pts([(5.0, 5.0)] * 68), None),
    ("one_coordinate", _pts(GOOD_PTS).replace("20.0 20.0", "20.0", 1), None),
]


@pytest.mark.parametrize("name,text,says", PTS_CASES, ids=[c[0] for c in PTS_CASES])
def test_pts_for_face_fit(name, text, says, tmp_path, bad):
    p = tmp_path / "face.pts"
    if text == "BINARY":
        p.write_bytes(bytes(range(256)))
    else:
        p.write_text(text)
    out = tmp_path / "fit.json"
    line = bad(["face", "fit", "--landmarks", p, "--focal", "1000", "--size", "640", "480", "--out", out], [p], outputs=[out])
    if says:
        assert says in line


@pytest.mark.parametrize("name,text,says", PTS_CASES + [("n_points_mismatch", _pts(GOOD_PTS).replace("n_points: 68", "n_points: 60"), "n_points says 60")],
                         ids=[c[0] for c in PTS_CASES] + ["n_points_mismatch"])
def test_pts_for_training(name, text, says, files, tmp_path, bad):
    data = tmp_path / "faces"
    data.mkdir()
    (data / "a.png").write_bytes((files / "img.png").read_bytes())
    p = data / "a.pts"
    if text == "BINARY":
        p.write_bytes(bytes(range(256)))
    else:
        p.write_text(text)
    if name in ("collapsed", "67_points", "one_coordinate"):
        pytest.skip("a training set's shapes are checked by count and value, not face plausibility")
    out = tmp_path / "model.npz"
    line = bad(["landmarks", data, "--out", out, "--detector", "opencv-haar"], [p], outputs=[out], program="hcap-train")
    if says:
        assert says in line


@pytest.mark.parametrize("argv,says", [(["--limit", "0"], "--limit"), (["--limit", "-3"], "--limit"),
                                       (["--limit", "x"], "--limit"), (["--jobs", "0"], "--jobs")],
                         ids=["limit0", "limit-3", "limitx", "jobs0"])
def test_training_limits_are_usage_errors(argv, says, files, tmp_path, bad):
    out = tmp_path / "model.npz"
    bad(["landmarks", files, "--out", out, *argv], [says], outputs=[out], program="hcap-train", code=2)


# -- timestamps CSV ---------------------------------------------------------------------------------
TS_CASES = [
    ("empty", "", "timestamp file is empty"),
    ("header_unknown", "when,what\n1,2\n", "no time column"),
    ("non_numeric", "0.0\nabc\n", "must be numbers"),
    ("decreasing", "0.0\n0.1\n0.05\n", "must increase"),
    ("repeated", "0.0\n0.0\n", "must increase"),
    ("nan", "0.0\nnan\n", "NaN or infinity"),
    ("inf", "0.0\ninf\n", "NaN or infinity"),
    ("binary", b"\xff\xfe\x00\x01" * 64, "not a timestamp CSV"),
    ("nul", b"0.0\n\x000.1\n", None),
    ("secret", "root:$6$TOPSECRET:19000:0:99999:7:::\n", "no time column"),
    ("header_only", "t_s\n", "no timestamps after its header"),
    ("short_rows", "t_ms,frame\n1\n", None),
]


@pytest.mark.parametrize("name,text,says", TS_CASES, ids=[c[0] for c in TS_CASES])
def test_timestamps_for_sync(name, text, says, files, tmp_path, bad):
    frames = tmp_path / "frames"
    frames.mkdir()
    for k in range(3):
        cv2.imwrite(str(frames / f"{k:03d}.png"), np.full((24, 32), 10 * k, np.uint8))
    p = tmp_path / "ts.csv"
    p.write_bytes(text if isinstance(text, bytes) else text.encode())
    out = tmp_path / "sync.json"
    line = bad(["sync", frames, frames, "--timestamps-a", p, "--fps-b", "30", "--out", out, "--plot", tmp_path / "s.png"],
               [p], outputs=[out, tmp_path / "s.png"], must_not_contain=("TOPSECRET",))
    if says:
        assert says in line


def test_timestamps_a_folder(files, tmp_path, bad):
    out = tmp_path / "sync.json"
    bad(["sync", files, files, "--timestamps-a", files, "--fps-b", "30", "--out", out], [files], outputs=[out])


# -- BVH --------------------------------------------------------------------------------------------
GOOD_BVH = ("HIERARCHY\nROOT hip\n{\n OFFSET 0 0 0\n CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation "
            "Yrotation\n JOINT knee\n {\n  OFFSET 0 -10 0\n  CHANNELS 3 Zrotation Xrotation Yrotation\n  End Site\n"
            "  {\n   OFFSET 0 -10 0\n  }\n }\n}\nMOTION\nFrames: 2\nFrame Time: 0.0333\n0 0 0 0 0 0 0 0 0\n"
            "1 0 0 0 0 0 10 0 0\n")
BVH_CASES = [
    ("hello", "hello\n"),
    ("secret", "root:$6$TOPSECRET:19000:0:99999:7:::\n"),
    ("empty", ""),
    ("binary", "BINARY"),
    ("truncated", GOOD_BVH[:60]),
    ("nan_offset", GOOD_BVH.replace("OFFSET 0 -10 0", "OFFSET nan -10 0", 1)),
    ("channels_count", GOOD_BVH.replace("CHANNELS 3 Zrotation", "CHANNELS 4 Zrotation", 1)),
    ("unknown_channel", GOOD_BVH.replace("Zrotation Xrotation Yrotation\n  End", "Wrotation Xrotation Yrotation\n  End", 1)),
    ("frames_short", GOOD_BVH.replace("Frames: 2", "Frames: 3")),
    ("frame_values", GOOD_BVH.replace("1 0 0 0 0 0 10 0 0", "1 0 0 0 0 0 10 0")),
    ("frame_time_zero", GOOD_BVH.replace("Frame Time: 0.0333", "Frame Time: 0")),
    ("frame_time_text", GOOD_BVH.replace("Frame Time: 0.0333", "Frame Time: soon")),
    ("no_motion", GOOD_BVH.split("MOTION")[0]),
    ("twice_named", GOOD_BVH.replace("JOINT knee", "JOINT hip")),
    ("no_root", GOOD_BVH.replace("ROOT hip", "JOINT hip")),
    ("value_text", GOOD_BVH.replace("1 0 0 0 0 0 10 0 0", "1 0 0 0 0 x 10 0 0")),
]


@pytest.mark.parametrize("name,text", BVH_CASES, ids=[c[0] for c in BVH_CASES])
@pytest.mark.parametrize("command", ["fit-prior", "synth"])
def test_bvh(command, name, text, tmp_path, bad):
    p = tmp_path / "clip.bvh"
    if text == "BINARY":
        p.write_bytes(bytes(range(256)) * 4)
    else:
        p.write_text(text)
    if command == "fit-prior":
        out = tmp_path / "prior.npz"
        argv = ["body", "fit-prior", p, "--out", out]
    else:
        out = tmp_path / "synth"
        argv = ["body", "synth", "--motion", p, "--out", out, "--frames", "2"]
    bad(argv, [p.name], outputs=[out], must_not_contain=("TOPSECRET",))


# -- camera JSON ------------------------------------------------------------------------------------
CAMERA_CASES = [
    ("not_json", "{fx: 1"), ("list", "[1, 2]"), ("empty", ""), ("missing_fx", json.dumps({"fy": 1, "cx": 1, "cy": 1})),
    ("negative_fx", json.dumps({"fx": -200, "fy": 200, "cx": 80, "cy": 60, "width": 160, "height": 120})),
    ("nan_fx", '{"fx": NaN, "fy": 200, "cx": 80, "cy": 60, "width": 160, "height": 120}'),
    ("text_fx", json.dumps({"fx": "two hundred", "fy": 200, "cx": 80, "cy": 60, "width": 160, "height": 120})),
    ("zero_size", json.dumps({"fx": 200, "fy": 200, "cx": 80, "cy": 60, "width": 0, "height": 120})),
    ("binary", "BINARY"),
    ("secret", "root:$6$TOPSECRET:19000:0:99999:7:::\n"),
]


@pytest.mark.parametrize("name,text", CAMERA_CASES, ids=[c[0] for c in CAMERA_CASES])
def test_camera_json_for_track(name, text, depth_clip, tmp_path, bad):
    p = tmp_path / "cam.json"
    if text == "BINARY":
        p.write_bytes(bytes(range(256)))
    else:
        p.write_text(text)
    out = tmp_path / "out"
    bad(["body", "track", depth_clip / "depth", "--intrinsics", p, "--out", out], [p], outputs=[out],
        must_not_contain=("TOPSECRET",))


# -- depth frames and images --------------------------------------------------------------------------
DEPTH_CASES = ["not_png", "eight_bit", "other_size", "empty_folder", "colour"]


@pytest.mark.parametrize("kind", DEPTH_CASES)
def test_depth_frames_for_track(kind, depth_clip, fast_track_config, tmp_path, bad):
    d = tmp_path / "depth"
    d.mkdir()
    names = sorted((depth_clip / "depth").glob("*.png"))
    for f in names[:3]:
        (d / f.name).write_bytes(f.read_bytes())
    bad_file = d / names[1].name
    if kind == "not_png":
        bad_file.write_bytes(b"not a png")
    elif kind == "eight_bit":
        cv2.imwrite(str(bad_file), np.full((120, 160), 7, np.uint8))
    elif kind == "other_size":
        cv2.imwrite(str(bad_file), np.full((60, 80), 1500, np.uint16))
    elif kind == "colour":
        cv2.imwrite(str(bad_file), np.full((120, 160, 3), 7, np.uint8))
    else:
        for f in d.iterdir():
            f.unlink()
        bad_file = d
    out = tmp_path / "out"
    bad(["body", "track", d, "--intrinsics", depth_clip / "intrinsics.json", "--out", out, "--config", fast_track_config],
        [bad_file.name], outputs=[out])
    assert not out.exists() or sorted(p.name for p in out.iterdir()) == ["track_checkpoint.npz"]


@pytest.mark.parametrize("kind", ["text", "empty", "truncated_png"])
def test_images_for_landmarks_detect(kind, files, tmp_path, bad):
    p = tmp_path / "face.png"
    if kind == "text":
        p.write_text("hello")
    elif kind == "empty":
        p.write_bytes(b"")
    else:
        p.write_bytes((files / "img.png").read_bytes()[:40])
    out = tmp_path / "points.json"
    bad(["landmarks", "detect", p, "--out", out, "--overlay", tmp_path / "ov"], [p], outputs=[out, tmp_path / "ov"])
