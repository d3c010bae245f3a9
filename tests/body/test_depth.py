"""Depth preprocessing: real Kinect v1 / RealSense frames, synthetic scenes with known truth, bad input."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from hcap.body.depth import (DepthConfig, backproject_depth, depth_components, depth_normals,
                             face_translation_prior, fit_floor_plane, overlay_image, segment_person)
from hcap.camera import Camera, Rig
from hcap.errors import InputError

KINECT = Camera(np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]]), size=(640, 480))


def _realsense_camera(shared_data) -> Camera:
    """The D415 'M11' depth intrinsics: the files are 640x360, half of the listed 1280x720 mode."""
    devices = json.loads((shared_data("depth/realsense_d415_person") / "device_repository.json").read_text())
    dev = next(d for d in devices if d["Device"] == "M11")
    k = next(v for e in dev["Depth Intrinsics"] for key, v in e.items() if key == "1280x720")
    return Camera(np.array(k).reshape(3, 3), size=(1280, 720)).scaled((640, 360))


def _largest_blob_share(mask: np.ndarray) -> float:
    n, lab = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    counts = np.bincount(lab[mask])
    return counts.max() / mask.sum()


def _angle_deg(a, b) -> float:
    return float(np.degrees(np.arccos(np.clip(abs(np.dot(a, b)) / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))


def _check_person(seg, camera, min_h, max_h):
    assert _largest_blob_share(seg.mask) > 0.97          # one connected blob
    assert min_h <= seg.height_m <= max_h
    assert 0.3 <= seg.width_m <= 1.0                       # shoulders to a swinging arm, not two people
    # The head centre is near the top of the blob, and projects into the silhouette.
    heights = seg.points @ seg.up
    h_head = seg.head_center @ seg.up
    assert np.percentile(heights, 99.5) - 0.25 <= h_head <= np.percentile(heights, 99.5) + 0.05
    u, v = camera.project(seg.head_center[None])[0].round().astype(int)
    assert cv2.dilate(seg.mask.astype(np.uint8), np.ones((9, 9), np.uint8))[v, u]
    # Normals are unit, face the camera, and mostly known.
    ok = np.isfinite(seg.normals[:, 0])
    assert ok.mean() > 0.8
    assert np.allclose(np.linalg.norm(seg.normals[ok], axis=1), 1, atol=1e-4)
    assert np.all(np.einsum("ij,ij->i", seg.normals[ok], seg.points[ok]) <= 1e-6)
    # The contour encloses the blob: its area is close to the mask's.
    assert cv2.contourArea(seg.contour.reshape(-1, 1, 2).astype(np.float32)) > 0.8 * _largest_blob_share(seg.mask) * seg.mask.sum()


def test_kinect_five_people_nearest_and_largest(shared_data, tmp_path):
    raw = cv2.imread(str(shared_data("depth/kinect_v1_five_people/five_people_depth_mm.png")), cv2.IMREAD_UNCHANGED)
    near = segment_person(raw, KINECT, DepthConfig(select="nearest"))
    large = segment_person(raw, KINECT, DepthConfig(select="largest"))
    for seg in (near, large):
        _check_person(seg, KINECT, 1.4, 2.0)
        # The floor: normal roughly vertical (camera held level), the camera ~1-1.6 m above it.
        assert _angle_deg(seg.floor.normal, [0, -1, 0]) < 10
        assert 0.9 < seg.floor.offset < 1.7
        assert seg.floor.inlier_fraction > 0.05
    # Two different people; "nearest" is nearer, "largest" covers more square metres.
    assert (near.mask & large.mask).sum() == 0
    assert np.median(near.points[:, 2]) < np.median(large.points[:, 2])
    area = lambda s: float((s.points[:, 2] ** 2).sum()) / (KINECT.fx * KINECT.fy)
    assert area(large) > area(near)
    # Tracking a still scene: the others, where the person is not, do not join it.
    for cfg, seg in ((DepthConfig(select="nearest"), near), (DepthConfig(select="largest"), large)):
        assert np.array_equal(segment_person(raw, KINECT, cfg, previous=seg).mask, seg.mask)
    # Every other reading nearer than the chosen person is floor, outside the range, or tiny specks.
    cv2.imwrite(str(tmp_path / "five_people_nearest.png"), overlay_image(near, KINECT))


def test_realsense_person(shared_data, tmp_path):
    cam = _realsense_camera(shared_data)
    raw = cv2.imread(str(shared_data("depth/realsense_d415_person/0_M11_depth_0.png")), cv2.IMREAD_UNCHANGED)
    seg = segment_person(raw, cam)
    # The person fills the frame from the top of the head down (cut off at the knees): not a
    # full-height figure, but one blob ~1 m tall, with the head (across its ring of stereo holes).
    _check_person(seg, cam, 0.8, 1.3)
    assert 1.0 < np.median(seg.points[:, 2]) < 1.5
    assert seg.mask[40, 330] and seg.mask[200, 330]           # face and belly, by inspection of the frame
    assert not seg.mask[100, 100] and not seg.mask[100, 560]   # the room on both sides
    u, v = cam.project(seg.head_center[None])[0]
    assert v < 90                                              # the head is at the top of the frame
    # Frame 1: a person holding a board in front of the body. The nearest thing is the board; it is
    # what "nearest" must pick, and it must not leak into the room behind.
    raw1 = cv2.imread(str(shared_data("depth/realsense_d415_person/0_M11_depth_1.png")), cv2.IMREAD_UNCHANGED)
    seg1 = segment_person(raw1, cam)
    assert np.percentile(seg1.points[:, 2], 95) < 1.7
    cv2.imwrite(str(tmp_path / "realsense.png"), np.hstack([overlay_image(seg, cam), overlay_image(seg1, cam)]))


def test_realsense_with_wrong_size_intrinsics(shared_data):
    raw = cv2.imread(str(shared_data("depth/realsense_d415_person/0_M11_depth_0.png")), cv2.IMREAD_UNCHANGED)
    cam_480 = Camera(np.array([[642.59, 0, 313.55], [0, 642.59, 233.29], [0, 0, 1]]), size=(640, 480))
    with pytest.raises(InputError, match=r"frame0.png: depth image is 640x360 but the intrinsics are for 640x480"):
        segment_person(raw, cam_480, source="frame0.png")


def test_scene_without_person_is_an_error(shared_data):
    # Real Kinect frames of a laptop and a box on the floor, camera looking down: no person.
    cam = Camera(np.array([[525.0, 0, 320], [0, 525.0, 240], [0, 0, 1]]), size=(640, 480))
    folder = shared_data("depth/kinect_v1_objects")
    for f in sorted(folder.glob("*_depth.tiff")):
        raw = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        assert raw.dtype == np.uint16
        with pytest.raises(InputError, match="no person found"):
            segment_person(raw, cam, source=f)


def _room(cam: Camera, person: bool = True, noise: float = 0.0, seed: int = 0) -> np.ndarray:
    """Floor 1.2 m below the camera, a wall at 4 m, and a box 'person' (1.7 x 0.45 x 0.3 m) at 2.5 m."""
    w, h = cam.size
    xs, ys = np.meshgrid(np.arange(w), np.arange(h))
    rx, ry = (xs - cam.cx) / cam.fx, (ys - cam.cy) / cam.fy
    z = np.full((h, w), 4.0)
    floor_z = np.where(ry > 1e-6, 1.2 / np.maximum(ry, 1e-6), np.inf)
    z = np.minimum(z, floor_z)
    if person:
        zp = 2.5
        x, y = rx * zp, ry * zp
        inside = (np.abs(x - 0.2) < 0.225) & (y > 1.2 - 1.7) & (y < 1.2)
        z = np.where(inside & (zp < z), zp, z)
    z = z + np.random.default_rng(seed).normal(0, noise, z.shape) * z ** 2
    return np.round(z * 1000).astype(np.uint16)


def test_synthetic_room_known_truth():
    cam = Camera.from_focal(262.5, (320, 240))
    seg = segment_person(_room(cam, noise=0.002), cam)
    assert _angle_deg(seg.floor.normal, [0, -1, 0]) < 1.0
    assert abs(seg.floor.offset - 1.2) < 0.03     # noise 2 mm x z^2: 3 cm at the far end
    assert abs(np.median(seg.points[:, 2]) - 2.5) < 0.02
    assert abs(seg.width_m - 0.45) < 0.04
    # Soles lose floor_clearance with the floor; the top is exact.
    assert abs(seg.height_m - (1.7 - DepthConfig().floor_clearance_m)) < 0.04
    assert abs(seg.head_center[1] - (1.2 - 1.7 + 0.10)) < 0.03      # middle of the top 20 cm
    assert abs(seg.head_center[0] - 0.2) < 0.02
    # Normals of the box's front face point straight back at the camera.
    ok = np.isfinite(seg.normals[:, 0])
    assert np.median(np.abs(seg.normals[ok, 2])) > 0.99
    with pytest.raises(InputError, match="no person found"):
        segment_person(_room(cam, person=False, noise=0.002), cam)


def _split_person(cam: Camera, legs_z: float, round_m: float = 0.0) -> np.ndarray:
    """A wall at 4.5 m, a torso (0.9 m) at 3 m and legs (1.1 m, with feet joined below) at ``legs_z``,
    the wall seen between the legs.  At 2.75 m the legs are parted from the torso by a depth jump.
    ``round_m``: the body's front bulges that much towards the camera at its middle column (a
    parabola across it, as a body's front is round; without it the body is flat boxes)."""
    w, h = cam.size
    z = np.full((h, w), 4.5)
    u = (np.arange(w) - 79.5) / 10.0
    bulge = round_m * np.clip(1.0 - u ** 2, 0.0, None)[None, :]
    z[20:60, 70:90] = 3.0 - bulge[:, 70:90]
    z[60:110, 72:88] = legs_z - bulge[:, 72:88]
    z[70:105, 78:82] = 4.5
    return np.round(z * 1000).astype(np.uint16)


def test_previous_frame_rejoins_a_person_cut_by_a_depth_jump():
    cam = Camera.from_focal(130.0, (160, 120))
    cfg = DepthConfig(floor=False)
    whole = segment_person(_split_person(cam, 2.95), cam, cfg)          # legs and torso at one depth
    assert whole.mask[20:60, 70:90].all() and whole.mask[60:70, 72:88].all()
    split = _split_person(cam, 2.75)
    alone = segment_person(split, cam, cfg)
    # The nearer legs are tall enough for a person and are taken for it, without the torso.
    assert alone.mask[60:70, 72:88].all() and not alone.mask[20:60, 70:90].any()
    tracked = segment_person(split, cam, cfg, previous=whole)
    assert tracked.mask[20:60, 70:90].all() and tracked.mask[60:70, 72:88].all()
    # The wall between the legs lies where the person was, but 1.5 m behind it then: not joined.
    assert not tracked.mask[70:105, 78:82].any()
    assert abs(tracked.height_m - 90 * 3.0 / 130) < 0.35 and tracked.height_m > alone.height_m + 0.5
    # Where the person was not (another place in the image), nothing joins.
    moved = segment_person(split, cam, cfg, previous=segment_person(np.roll(_split_person(cam, 2.95), 60, axis=1), cam, cfg))
    assert not moved.mask[20:60, 70:90].any()
    with pytest.raises(InputError, match="previous frame"):
        segment_person(split[:, :100], Camera.from_focal(130.0, (100, 120)), cfg, previous=whole)


def test_a_resumed_take_goes_on_from_the_saved_silhouette(tmp_path):
    """A take cut off after a frame the previous frame re-joined goes on, from that frame's saved
    silhouette (previous_person), as the uninterrupted take did; segmenting that frame again from
    no previous one (what resumed runs did before) takes the legs alone and loses the torso after."""
    from hcap.body.depth import previous_person, segment_take

    cam = Camera.from_focal(130.0, (160, 120))
    cfg = DepthConfig(floor=False)
    files = []
    for k, legs_z in enumerate([2.95, 2.75, 2.75]):   # (round, so the segment is a body, not a board)
        files.append(tmp_path / f"{k}.png")
        cv2.imwrite(str(files[-1]), _split_person(cam, legs_z, round_m=0.12))
    whole = [f.segment for f in segment_take(files, cam, cfg)]
    assert all(s.mask[20:60, 70:90].all() for s in whole)          # the torso kept on every frame
    previous = previous_person(files[1], cam, cfg, whole[1].mask, 1)
    resumed = next(segment_take(files, cam, cfg, previous=previous, frames=[2])).segment
    assert np.array_equal(resumed.mask, whole[2].mask) and np.array_equal(resumed.points, whole[2].points)
    again = list(segment_take(files, cam, cfg, frames=[1, 2]))[1].segment
    assert not again.mask[20:60, 70:90].any()
    assert previous_person(files[1], cam, cfg, np.zeros((0, 0), bool)) is None   # the frame had no person
    with pytest.raises(InputError, match="1.png.*saved silhouette"):
        previous_person(files[1], cam, cfg, whole[1].mask[:60], 1)


def test_floor_ransac_recovers_tilted_plane_with_outliers():
    rng = np.random.default_rng(3)
    n_true = np.array([0.0, -np.cos(np.radians(20)), -np.sin(np.radians(20))])  # camera pitched 20 deg down
    d_true = 1.1
    a, b = np.cross(n_true, [1, 0, 0]), np.array([1.0, 0, 0])
    a /= np.linalg.norm(a)
    uv = rng.uniform(-2, 2, (3000, 2))
    floor = -d_true * n_true + uv[:, :1] * a + uv[:, 1:] * b + rng.normal(0, 0.005, (3000, 1)) * n_true
    floor = floor[floor[:, 2] > 0.5]
    clutter = rng.uniform([-2, -2, 1], [2, 1, 5], (1500, 3))
    clutter = clutter[clutter @ n_true + d_true > 0.05]
    plane = fit_floor_plane(np.vstack([floor, clutter]))
    assert _angle_deg(plane.normal, n_true) < 1.0
    assert abs(plane.offset - d_true) < 0.01


def test_normals_match_analytic_sphere():
    cam = Camera.from_focal(300.0, (200, 200))
    c, r = np.array([0.0, 0.0, 1.5]), 0.4
    xs, ys = np.meshgrid(np.arange(200), np.arange(200))
    ray = np.stack([(xs - cam.cx) / cam.fx, (ys - cam.cy) / cam.fy, np.ones_like(xs, float)], -1)
    ray /= np.linalg.norm(ray, axis=-1, keepdims=True)
    bq = ray @ c
    disc = bq ** 2 - (c @ c - r * r)
    t = bq - np.sqrt(np.maximum(disc, 0))
    hit = disc > 0
    depth = np.where(hit, t * ray[..., 2], 0).astype(np.float32)
    P = backproject_depth(depth, cam)
    N = depth_normals(P, hit, step=1, smooth=1)
    ok = np.isfinite(N[..., 0]) & hit
    truth = (P - c) / r
    assert ok.sum() > 0.8 * hit.sum()
    cos = np.einsum("ijk,ijk->ij", N, truth)[ok]
    assert np.percentile(np.degrees(np.arccos(np.clip(cos, -1, 1))), 90) < 3.0


def test_components_split_at_depth_jumps_and_bridge_holes():
    d = np.full((20, 40), 2.0, np.float32)
    d[:, 20:] = 2.5                  # a step of 25 cm: two surfaces
    d[8:11, 5:15] = 0                # a hole ring inside the first surface
    d[:, 9] = 0                      # and a 1-pixel gap splitting it
    mask = d > 0
    lab, n = depth_components(d, mask, 0.04, bridge_px=3)
    assert n == 2
    assert len(np.unique(lab[mask][:1])) == 1 and lab[0, 0] == lab[0, 15] != lab[0, 25]
    lab0, n0 = depth_components(d, mask, 0.04, bridge_px=0)
    assert n0 == 3                   # without bridging, the 1-pixel gap splits the first surface


def test_face_translation_prior_inverts_rig():
    R = cv2.Rodrigues(np.array([0.02, -0.05, 0.01]))[0]
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = R, [0.07, -0.02, 0.01]
    rig = Rig(Camera.from_focal(1800, (1280, 720)), KINECT, M)
    X_color = np.array([0.1, -0.3, 2.1])
    p_depth = R @ X_color + M[:3, 3]
    assert np.allclose(face_translation_prior(p_depth, rig), X_color, atol=1e-9)


@pytest.mark.parametrize("frame, match", [
    (np.zeros((240, 320), np.uint16), "all pixels are 0"),
    (np.full((240, 320), np.nan, np.float32), "NaN"),
    (np.full((240, 320), 2.5, np.float32), r"float32 \(metres\?\)"),
    (np.full((240, 320), 2, np.uint16), "look like metres"),
    (np.zeros((240, 320, 3), np.uint16), "single-channel"),
    (np.full((240, 320), 2500, np.int32), "expected uint16"),
    (np.full((480, 640), 2500, np.uint16), "640x480 but the intrinsics are for 320x240"),
])
def test_bad_frames_are_input_errors(frame, match):
    cam = Camera.from_focal(262.5, (320, 240))
    with pytest.raises(InputError, match=match) as exc:
        segment_person(frame, cam, source="d/0001.png")
    assert str(exc.value).startswith("d/0001.png: ")
