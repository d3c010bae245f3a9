"""Synthetic depth: the rasteriser against analytic geometry, the sensor model's statistics, whole clips."""

from __future__ import annotations


import cv2
import numpy as np
import pytest
import torch
import trimesh

from hcap.body.model import SkinnedBody
from hcap.body.lbs import pose_in_camera
from hcap.synthetic.depth import (Room, SensorModel, apply_sensor_model, look_at, pixel_rays,
                             rasterize_depth, render_depth)
from hcap.camera import Camera
from hcap.cli import main


@pytest.fixture(scope="module")
def body():
    return SkinnedBody.load("default")


def test_rasterizer_matches_ray_sphere_intersection():
    cam = Camera.from_focal(200.0, (160, 120))
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.5)
    centre = np.array([0.1, -0.05, 2.0])
    r = rasterize_depth(sphere.vertices + centre, sphere.faces, cam)
    rays = pixel_rays(cam)
    d = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    b = (d * centre).sum(-1)
    disc = b**2 - (centre @ centre - 0.25)
    hit = disc > 0
    t = b - np.sqrt(np.where(hit, disc, 0))
    z_true = np.where(hit, t * d[..., 2], 0)
    inner = hit & (disc > 0.02)  # away from the silhouette, where the facets cut the circle
    err = np.abs(r.depth[inner] - z_true[inner])
    assert err.max() < 0.004  # the polyhedron lies inside the sphere by at most its facet sag
    # Coverage: the rendered disc and the true disc agree but for a rim one pixel wide.
    assert np.logical_xor(r.depth > 0, hit).sum() < 0.05 * hit.sum()
    assert set(np.unique(r.face_id[r.depth > 0])) <= set(range(len(sphere.faces)))


def test_rasterizer_keeps_the_nearest_surface():
    cam = Camera.from_focal(100.0, (64, 48))
    quad = np.array([[-1, -1, 0.0], [1, -1, 0.0], [1, 1, 0.0], [-1, 1, 0.0]])
    f = np.array([[0, 1, 2], [0, 2, 3]])
    near, far = quad + [0, 0, 2.0], quad + [0, 0, 3.0]
    r = rasterize_depth(np.concatenate([far, near]), np.concatenate([f, f + 4]), cam)
    assert np.allclose(r.depth[r.depth > 0], 2.0) and set(np.unique(r.face_id[r.face_id >= 0])) == {2, 3}


def test_sensor_noise_grows_with_depth_squared():
    sensor = SensorModel(edge_drop=0.0)
    cam = Camera.from_focal(262.5, (200, 200))
    rays = pixel_rays(cam)
    normals = np.broadcast_to([0.0, 0.0, -1.0], rays.shape)
    rng = np.random.default_rng(0)
    stds = {}
    for z in (1.0, 3.0, 5.0):
        out = apply_sensor_model(np.full((200, 200), z), normals, rays, sensor, rng)
        v = out[out > 0]
        assert np.allclose(v * 1000, np.round(v * 1000), atol=1e-6)  # whole millimetres
        assert abs(v.mean() - z) < 3 * sensor.sigma(z) / np.sqrt(v.size) + 0.0006
        stds[z] = v.std()
    for z, s in stds.items():  # within 10 % of the model (quantisation adds 0.29 mm rms)
        expect = np.hypot(sensor.sigma(z), 0.001 / np.sqrt(12))
        assert abs(s - expect) < 0.1 * expect, (z, s, expect)
    assert stds[5.0] > 8 * stds[1.0]


def test_holes_at_grazing_angles_and_range():
    sensor = SensorModel(edge_drop=0.0)
    cam = Camera.from_focal(262.5, (100, 100))
    rays = pixel_rays(cam)
    rng = np.random.default_rng(1)
    d = rays / np.linalg.norm(rays, axis=-1, keepdims=True)

    def valid_fraction(deg):
        # normals at a fixed angle to each pixel's ray
        perp = np.cross(d, [0.0, 1.0, 0.0])
        perp /= np.linalg.norm(perp, axis=-1, keepdims=True)
        n = -np.cos(np.radians(deg)) * d + np.sin(np.radians(deg)) * perp
        return (apply_sensor_model(np.full((100, 100), 2.0), n, rays, sensor, rng) > 0).mean()

    assert valid_fraction(30) == 1.0
    assert abs(valid_fraction(77.5) - 0.5) < 0.05  # halfway along the 70-85 degree ramp
    assert valid_fraction(88) == 0.0
    n = np.broadcast_to([0.0, 0.0, -1.0], rays.shape)
    assert (apply_sensor_model(np.full((100, 100), 0.3), n, rays, sensor, rng) == 0).all()  # too near
    assert (apply_sensor_model(np.full((100, 100), 7.0), n, rays, sensor, rng) == 0).all()  # too far


def test_render_depth_person_room_and_camera_space(body):
    cam = Camera.from_focal(262.5, (320, 240))
    M = look_at(np.array([0.0, 1.0, 3.0]), np.array([0.0, 0.9, 0.0]))
    q = body.zero_pose(1)
    r = render_depth(body, q, cam, M, Room(wall_z=-1.5), SensorModel(), rng=0)
    # The person: depth around 3 m (the body is 3 m from the camera), a body-sized silhouette.
    zp = r.clean_m[r.person_mask]
    assert 2.7 < np.median(zp) < 3.1
    ys, xs = np.nonzero(r.person_mask)
    height_px = ys.max() - ys.min()
    assert abs(height_px - 262.5 * 1.666 / 3.0) < 15
    # The wall 4.5 m away fills the top corners; the floor the bottom rows.
    assert abs(r.clean_m[5, 5] - 4.5 / np.cos(np.arctan2(0.1, 3))) < 0.3 and not r.person_mask[5, 5]
    n_floor = r.clean_m[-1, 160]
    assert 0.5 < n_floor < 3.0 and not r.person_mask[-1, 160]
    # Noise and holes: most person pixels valid, none far from the clean depth.
    valid = r.depth_m > 0
    assert (valid & r.person_mask).sum() > 0.8 * r.person_mask.sum()
    diff = np.abs(r.depth_m - r.clean_m)[valid & r.person_mask]
    assert diff.max() < 0.06 and 0.002 < diff.mean() < 0.02
    # The same image from q re-expressed in camera space with an identity extrinsic.
    qc = torch.from_numpy(pose_in_camera(q, body.rest_joints[0].double().numpy(), M)).float()
    r2 = render_depth(body, qc, cam, np.eye(4), None, None)
    assert (r2.person_mask == r.person_mask).mean() > 0.999
    # Joints projected into the image fall on the person's silhouette (torso and head joints).
    J = body(qc).joints[0].detach().numpy()
    uv = np.round(cam.project(J)).astype(int)
    for name in ("Hips", "Spine", "Spine1", "Neck", "Head", "LeftUpLeg", "LeftLeg"):
        u, v = uv[body.joint_index(name)]
        assert r.person_mask[v - 1:v + 2, u - 1:u + 2].any(), name


def test_synth_cli_writes_a_consistent_clip(body, shared_data, tmp_path):
    bvh = shared_data("mocap/cmu_mb/fairmotion_01_01.bvh")
    out = tmp_path / "clip"
    assert main(["body", "synth", "--motion", str(bvh), "--out", str(out), "--frames", "4", "--size", "160x120"]) == 0
    cam = Camera.load(out / "intrinsics.json")
    assert cam.size == (160, 120) and abs(cam.fx - 131.25) < 1e-9
    files = sorted((out / "depth").glob("*.png"))
    assert [f.name for f in files] == [f"{i:06d}.png" for i in range(4)]
    d = cv2.imread(str(files[0]), cv2.IMREAD_UNCHANGED)
    assert d.dtype == np.uint16 and d.shape == (120, 160) and 0 < d.max() < 6001
    gt = np.load(out / "gt_joints.npy")
    assert gt.shape == (4, body.num_joints, 3)
    pose = np.load(out / "gt_pose.npz", allow_pickle=False)
    # gt_joints are the body's joints posed by q_camera, and the model-frame q through the extrinsic.
    Jc = body(torch.from_numpy(pose["q_camera"]).float()).joints.detach().numpy()
    np.testing.assert_allclose(Jc, gt, atol=1e-4)
    M = pose["camera_from_model"]
    Jm = body(torch.from_numpy(pose["q"]).float()).joints.detach().numpy()
    np.testing.assert_allclose(Jm @ M[:3, :3].T + M[:3, 3], gt, atol=1e-4)
    # The person's pixels in the PNG agree with the ground-truth depth of the hips (within 15 cm).
    mask = cv2.imread(str(out / "mask" / "000000.png"), cv2.IMREAD_UNCHANGED) > 0
    zp = d[mask & (d > 0)] / 1000.0
    assert abs(np.median(zp) - gt[0, 0, 2]) < 0.15
    # 30 fps from the 120 fps clip.
    assert abs(float(pose["fps"]) - 30) < 0.01 and pose["source_frames"].tolist() == [0, 4, 8, 12]


def test_synth_bad_input(tmp_path, capsys):
    assert main(["body", "synth", "--motion", str(tmp_path / "none.bvh"), "--out", str(tmp_path / "o")]) == 1
    assert "none.bvh: BVH file not found" in capsys.readouterr().err
    bad = tmp_path / "bad.bvh"
    bad.write_text("HIERARCHY\nROOT a\n{\nOFFSET 0 0\n}\n")
    assert main(["body", "synth", "--motion", str(bad), "--out", str(tmp_path / "o")]) == 1
    assert "bad.bvh:4: OFFSET needs 3 numbers" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["body", "synth", "--motion", str(bad), "--out", str(tmp_path / "o"), "--size", "320"])
    assert e.value.code == 2
    with pytest.raises(SystemExit):
        main(["body", "synth", "--motion", str(bad), "--out", str(tmp_path / "o"), "--frames", "0"])


def test_synth_config_file(shared_data, tmp_path, capsys):
    from pathlib import Path

    from hcap.synthetic.depth import SynthConfig
    from hcap.config import load_config

    shipped = Path(__file__).resolve().parents[2] / "configs" / "synth.toml"
    assert load_config(SynthConfig, shipped, section="synth") == SynthConfig()  # the file states the defaults
    cfg = tmp_path / "s.toml"
    cfg.write_text("[synth]\nsize = [96, 72]\n[synth.sensor]\nsigma2_m = 0.0\nsigma0_m = 0.0\n")
    bvh = shared_data("mocap/cmu_3dsmax/bvh11_131_03.bvh")
    assert main(["body", "synth", "--motion", str(bvh), "--out", str(tmp_path / "o"), "--frames", "1", "--config", str(cfg)]) == 0
    assert Camera.load(tmp_path / "o" / "intrinsics.json").size == (96, 72)
    capsys.readouterr()
    cfg.write_text("[synth]\nsizee = [96, 72]\n")
    assert main(["body", "synth", "--motion", str(bvh), "--out", str(tmp_path / "o"), "--config", str(cfg)]) == 1
    assert "unknown option 'sizee'" in capsys.readouterr().err


def test_projector_shadow_band_beside_the_person(body):
    cam = Camera.from_focal(262.5, (320, 240))
    M = look_at(np.array([0.0, 1.0, 3.0]), np.array([0.0, 0.9, 0.0]))
    sensor = SensorModel(edge_drop=0.0, sigma0_m=0.0, sigma2_m=0.0, grazing_start_deg=89.0, grazing_end_deg=90.0)
    r = render_depth(body, body.zero_pose(), cam, M, Room(wall_z=-1.5), sensor, rng=0)
    row = int(np.nonzero(r.person_mask[:, 160])[0].mean())  # a row through the torso
    cols = np.nonzero(r.person_mask[row])[0]
    left, right = cols.min(), cols.max()
    wall_lost = (r.depth_m[row] == 0) & ~r.person_mask[row]
    # Band width on the wall = f * b * (1/z_body - 1/z_wall): about 2 pixels for a body at 2.9 m and
    # the wall at 4.5 m; left of the person (the projector is at +x), none on the right.
    z_body, z_wall = float(np.median(r.clean_m[row, cols])), float(r.clean_m[row, left - 8])
    width = 262.5 * 0.075 * (1 / z_body - 1 / z_wall)
    lost_left = wall_lost[left - 6:left].sum()
    assert abs(lost_left - width) <= 1.0, (lost_left, width)
    assert wall_lost[right + 1:right + 7].sum() == 0
    no_proj = render_depth(body, body.zero_pose(), cam, M, Room(wall_z=-1.5),
                           SensorModel(**{**sensor.__dict__, "projector_baseline_m": 0.0}), rng=0)
    assert ((no_proj.depth_m[row] == 0) & ~r.person_mask[row]).sum() == 0


@pytest.mark.parametrize("clip", ["mocap/cmu_daz/indian_14.bvh", "mocap/cmu_mb/fairmotion_01_01.bvh"])
def test_synth_stands_the_clip_on_the_floor(body, shared_data, tmp_path, clip):
    from hcap.synthetic.depth import SynthConfig, synthesize

    def lowest_skin_cm(out):
        q = np.load(out / "gt_pose.npz", allow_pickle=False)["q"]
        with torch.no_grad():
            return 100 * body(torch.from_numpy(q).float()).vertices[..., 1].amin(1).numpy()

    def feet_pixels(out):  # person pixels below the ankles' image rows: the visible feet
        gt = np.load(out / "gt_joints.npy")
        cam = Camera.load(out / "intrinsics.json")
        n = 0
        for f in range(len(gt)):
            mask = cv2.imread(str(out / "mask" / f"{f:06d}.png"), cv2.IMREAD_UNCHANGED) > 0
            ankles = gt[f, [body.joint_index("LeftFoot"), body.joint_index("RightFoot")]]
            row = int(np.ceil((cam.fy * ankles[:, 1] / ankles[:, 2] + cam.cy).min()))
            n += int(mask[max(row, 0):].sum())
        return n

    for name, ground in (("on", True), ("raw", False)):
        synthesize(shared_data(clip), tmp_path / name, frames=30, config=SynthConfig(size=(80, 60), start=300, ground=ground))
    low_on, low_raw = lowest_skin_cm(tmp_path / "on"), lowest_skin_cm(tmp_path / "raw")
    # Retargeted as it is, the default body's soles miss the floor (DAZ clips: sunk into it, MB: above it) ...
    assert abs(np.median(low_raw)) > 5
    # ... stood on the floor, a sole touches it (retargeted feet slide and dip by a few cm).
    assert -1 < np.median(low_on) < 4 and low_on.min() > -3
    if np.median(low_raw) < 0:  # feet sunk into the floor are hidden by it; on it they are seen
        assert feet_pixels(tmp_path / "on") > 1.2 * feet_pixels(tmp_path / "raw")  # measured 1004 vs 793 px


def test_synth_says_which_frames_leave_the_sensors_range(shared_data, tmp_path, caplog):
    """The camera frames the whole clip's extent: bvh11_131_03 from source frame 120 walks ~4 m along
    the view, and its first frames put the person beyond the sensor's 6 m.  The synth says how many
    frames do (summary and a warning) rather than hand over frames without their person unsaid."""
    import logging

    from hcap.synthetic.depth import SynthConfig, synthesize

    with caplog.at_level(logging.WARNING, logger="hcap.synthetic.depth"):
        info = synthesize(shared_data("mocap/cmu_3dsmax/bvh11_131_03.bvh"), tmp_path / "far",
                          config=SynthConfig(size=(80, 60), fps=5.0, start=120))
    gt = np.load(tmp_path / "far" / "gt_joints.npy")
    beyond = (gt[..., 2] > SensorModel().max_range_m).any(axis=1)
    assert info["frames_beyond_range"] == beyond.sum() > 0 and beyond[0]
    assert any("beyond the sensor's 6.0 m range" in r.getMessage() for r in caplog.records)
    near = synthesize(shared_data("mocap/cmu_3dsmax/bvh11_131_03.bvh"), tmp_path / "near", frames=10,
                      config=SynthConfig(size=(80, 60), start=120))
    assert near["frames_beyond_range"] == 0
