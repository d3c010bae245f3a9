"""The fast depth preprocessing gives the segmentation of the implementation it replaced.

The reference is the frozen copy of the earlier ``segment_person`` kept in ``benchmarks/bench_depth.py``
(the benchmark times the two side by side).  Compared on the real frames in ``../shared/data/depth``
and on synthetic renders (``hcap.synthetic.depth``): masks equal or IoU >= 0.995, the head centre within
1 mm, points, normals, contour and size identical where the masks agree.
"""

from __future__ import annotations

import importlib.util
import json

import cv2
import numpy as np
import pytest

from hcap._shared import REPO_ROOT
from hcap.body.depth.components import _depth_components, _median
from hcap.body.depth.features import _percentiles
from hcap.body.depth.segment import _part_area
from hcap.body.depth import (
    DepthConfig,
    NoPersonError,
    attach_fragments,
    depth_components,
    head_center,
    segment_person,
    silhouette_contour,
)
from hcap.camera import Camera
from hcap.errors import InputError


def _reference():
    spec = importlib.util.spec_from_file_location("bench_depth", REPO_ROOT / "benchmarks" / "bench_depth.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


REF = _reference()
KINECT = Camera(np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]]), size=(640, 480))


def _assert_same(old, new):
    inter, union = (old.mask & new.mask).sum(), (old.mask | new.mask).sum()
    assert inter / union >= 0.995
    assert np.linalg.norm(new.head_center - old.head_center) < 1e-3
    if np.array_equal(old.mask, new.mask):
        # Same silhouette: everything computed from it is the same, bit for bit (the normals up to
        # the rounding of the box filter's running sums, which start elsewhere on the cropped image).
        assert np.array_equal(new.points, old.points) and new.points.dtype == np.float32
        assert np.array_equal(new.pixels, old.pixels)
        assert np.array_equal(new.contour, old.contour)
        assert np.array_equal(np.isnan(new.normals), np.isnan(old.normals))
        ok = np.isfinite(old.normals)
        assert np.allclose(new.normals[ok], old.normals[ok], atol=1e-6)
        assert new.height_m == pytest.approx(old.height_m, abs=1e-9)
        assert new.width_m == pytest.approx(old.width_m, abs=1e-9)
    else:
        # Points agree where the masks agree.
        both = old.mask & new.mask
        k_old = both[old.pixels[:, 1].astype(int), old.pixels[:, 0].astype(int)]
        k_new = both[new.pixels[:, 1].astype(int), new.pixels[:, 0].astype(int)]
        assert np.array_equal(old.points[k_old], new.points[k_new])
    assert (old.floor is None) == (new.floor is None)
    if old.floor is not None:
        assert np.array_equal(old.floor.normal, new.floor.normal) and old.floor.offset == new.floor.offset
    assert np.array_equal(old.depth_m, new.depth_m)


def _realsense_camera(shared_data) -> Camera:
    devices = json.loads((shared_data("depth/realsense_d415_person") / "device_repository.json").read_text())
    dev = next(d for d in devices if d["Device"] == "M11")
    k = next(v for e in dev["Depth Intrinsics"] for key, v in e.items() if key == "1280x720")
    return Camera(np.array(k).reshape(3, 3), size=(1280, 720)).scaled((640, 360))


@pytest.mark.parametrize("select", ["nearest", "largest"])
@pytest.mark.parametrize("normals", [True, False])
def test_real_frames_same_segmentation(shared_data, select, normals):
    cfg = DepthConfig(select=select, normals=normals)
    raw = cv2.imread(str(shared_data("depth/kinect_v1_five_people/five_people_depth_mm.png")), cv2.IMREAD_UNCHANGED)
    frames = [(raw, KINECT)]
    cam = _realsense_camera(shared_data)
    for f in ("0_M11_depth_0.png", "0_M11_depth_1.png"):
        frames.append((cv2.imread(str(shared_data("depth/realsense_d415_person") / f), cv2.IMREAD_UNCHANGED), cam))
    for raw, cam in frames:
        _assert_same(REF.old_segment_person(raw, cam, cfg), segment_person(raw, cam, cfg))
        # The floor held fixed (as the tracker and the capture do after the first frame).
        floor = segment_person(raw, cam, cfg).floor
        _assert_same(REF.old_segment_person(raw, cam, cfg, floor=floor), segment_person(raw, cam, cfg, floor=floor))


def test_real_frames_without_person_same_error(shared_data):
    cam = Camera(np.array([[525.0, 0, 320], [0, 525.0, 240], [0, 0, 1]]), size=(640, 480))
    for f in sorted(shared_data("depth/kinect_v1_objects").glob("*_depth.tiff")):
        raw = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        with pytest.raises(NoPersonError) as old:
            REF.old_segment_person(raw, cam, source=f)
        with pytest.raises(NoPersonError) as new:
            segment_person(raw, cam, source=f)
        assert str(new.value) == str(old.value)


@pytest.fixture(scope="module")
def synth_frames(tmp_path_factory, shared_data):
    """``synth_frames(size)`` -> (camera, raw frames): renders of a held-out CMU clip (noise, holes, floor
    and wall): 24 at 320x240 (the tracker's size), 8 at 640x480; rendered once per size."""
    from hcap.synthetic.depth import SynthConfig, synthesize

    bvh = shared_data("mocap/cmu_3dsmax/bvh11_131_03.bvh")
    cache = {}

    def get(size):
        if size not in cache:
            n, start = (24, 120) if size == (320, 240) else (8, 400)
            d = tmp_path_factory.mktemp(f"synth{size[0]}")
            synthesize(bvh, d, frames=n, config=SynthConfig(size=size, start=start, seed=3))
            raws = [cv2.imread(str(f), cv2.IMREAD_UNCHANGED) for f in sorted((d / "depth").glob("*.png"))]
            cache[size] = (Camera.load(d / "intrinsics.json"), raws)
        return cache[size]

    return get


@pytest.mark.parametrize("size", [(320, 240), pytest.param((640, 480), marks=pytest.mark.slow)])
@pytest.mark.parametrize("normals", [False, True])
def test_synthetic_frames_same_segmentation(synth_frames, size, normals):
    cam, raws = synth_frames(size)
    cfg = DepthConfig(normals=normals)
    f_old = f_new = None
    for raw in raws:
        old = REF.old_segment_person(raw, cam, cfg, floor=f_old)
        new = segment_person(raw, cam, cfg, floor=f_new)
        f_old, f_new = f_old or old.floor, f_new or new.floor
        _assert_same(old, new)


def test_synthetic_frames_other_configs_same_segmentation(synth_frames):
    cam, raws = synth_frames((320, 240))
    for cfg in (DepthConfig(floor=False), DepthConfig(select="largest"), DepthConfig(bridge_px=0)):
        for raw in raws[::6]:
            old, err_old = _run(REF.old_segment_person, raw, cam, cfg)
            new, err_new = _run(segment_person, raw, cam, cfg)
            assert err_new == err_old
            if old is not None:
                _assert_same(old, new)


def _run(f, *args, **kwargs):
    try:
        return f(*args, **kwargs), None
    except InputError as exc:
        return None, str(exc)


def test_parts_same_on_random_scenes():
    # Blocky random depth with holes: many parts, gaps to bridge, fragments beside larger parts.
    rng = np.random.default_rng(1)
    for trial in range(20):
        h, w = 60, 80
        d = np.kron(rng.uniform(1.0, 4.0, (h // 4, w // 4)), np.ones((4, 4))).astype(np.float32)
        d += rng.normal(0, 0.01, d.shape).astype(np.float32)
        d[rng.random(d.shape) < 0.15] = 0
        mask = (d > 0) & (rng.random(d.shape) < 0.95)
        for bridge in (0, 3, 5):
            lab_old, n_old = REF.old_depth_components(d, mask, 0.04, bridge, 0.1)
            lab_new, n_new = depth_components(d, mask, 0.04, bridge, 0.1)
            assert n_new == n_old and np.array_equal(lab_new, lab_old)
            # The boxes hold their labels; the measured counts and areas are those of whole-image bincounts.
            _, _, boxes, counts = _depth_components(d, mask, 0.04, bridge, 0.1)
            measured = np.where(mask, lab_old, 0)
            ref_counts = np.bincount(measured.ravel(), minlength=n_old + 1)
            ref_counts[0] = 0
            assert np.array_equal(counts, ref_counts)
            ref_area = np.bincount(measured.ravel(), weights=d.ravel().astype(np.float64) ** 2, minlength=n_old + 1) / 7.0
            for lab in range(1, n_old + 1):
                y0, y1, x0, x1 = boxes[lab]
                inside = np.zeros(d.shape, bool)
                inside[y0:y1, x0:x1] = True
                assert not np.any((lab_old == lab) & ~inside)
                assert _part_area(lab_old, mask, d, lab, boxes[lab], 7.0) == ref_area[lab]
        counts = np.bincount(lab_old.ravel())
        counts[0] = 0
        person = int(np.argmax(counts))
        assert np.array_equal(attach_fragments(lab_old, person, d, 3), REF.old_attach_fragments(lab_old, person, d, 3))
        m = lab_old == person
        assert np.array_equal(silhouette_contour(m), REF.old_silhouette_contour(m))
        ys, xs = np.nonzero(m)
        pts = np.stack([xs * 0.01, ys * 0.01, d[ys, xs]], 1)
        px = np.stack([xs, ys], 1).astype(np.float32)
        up = np.array([0.0, -1.0, 0.0])
        assert np.array_equal(head_center(pts, px, up, (w, h), 0.1), REF.old_head_center(pts, px, up, (w, h), 0.1))


def test_subset_bound_never_rules_out_a_part_the_percentiles_keep():
    # The wall short-cut in _pick_person: from a grid subset it may only reject parts whose full
    # 0.5-99.5 percentile extent exceeds the limits.  Parts straddling the limit (2.0-2.6 m wide
    # against max_width 2.2 m, heavy tails) exercise both answers.
    from hcap.body.depth.segment import _points_at, _surely_too_big

    rng = np.random.default_rng(4)
    cfg = DepthConfig()
    up, horiz = np.array([0.0, -1.0, 0.0]), np.array([1.0, 0.0, 0.0])
    fired = 0
    for trial in range(200):
        h, w = 120, 160
        depth = np.full((h, w), 3.0, np.float32)
        rx = (np.linspace(-0.5, 0.5, w) * rng.uniform(0.7, 0.9)).astype(np.float32)
        ry = (np.linspace(-0.4, 0.4, h) * rng.uniform(0.3, 0.7)).astype(np.float32)
        depth += rng.standard_t(2, depth.shape).astype(np.float32) * 0.02
        part = rng.random((h, w)) < rng.uniform(0.5, 1.0)
        ys, xs = np.nonzero(part)
        pts = _points_at(depth, rx, ry, ys, xs)
        width = np.percentile(pts @ horiz, 99.5) - np.percentile(pts @ horiz, 0.5)
        height = np.percentile(pts @ up, 99.5) - np.percentile(pts @ up, 0.5)
        st = int(rng.integers(2, 6))
        sy, sx = np.nonzero(part[::st, ::st])
        if _surely_too_big(depth, rx, ry, sy * st, sx * st, len(ys), up, horiz, cfg):
            fired += 1
            assert width > cfg.max_width_m or height > cfg.max_height_m
    assert fired > 20  # the short-cut does fire on clearly too wide parts


def test_median_is_numpy_median():
    rng = np.random.default_rng(5)
    for _ in range(2000):
        v = (rng.random(int(rng.integers(1, 400))) * 6).astype(np.float32)
        v = np.round(v, int(rng.integers(1, 4))).astype(np.float32)   # ties, as mm depths have
        assert _median(v) == float(np.median(v))


def test_percentiles_are_numpy_percentiles():
    rng = np.random.default_rng(6)
    for _ in range(3000):
        n = int(rng.integers(1, 3000))
        v = (rng.standard_t(3, (n, 2)) * rng.uniform(0.01, 3)).astype(np.float32).astype(np.float64)
        v = np.round(v, int(rng.integers(2, 8)))
        assert np.array_equal(_percentiles(v, (0.5, 99.5)), np.percentile(v, [0.5, 99.5], axis=0))
        assert _percentiles(v[:, 1], (99.5,))[0] == np.percentile(v[:, 1], 99.5)
