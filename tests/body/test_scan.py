"""hcap body scan / rig: TSDF fusion, raycast, ICP tracking, hole closing, rigging; synthetic truth and real frames."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial import cKDTree

from hcap.body import SkinnedBody
from hcap.synthetic.depth import render_turnaround
from hcap.body.fusion import (PointToPlaneEnergy, ScanConfig, TrackingLostError, TSDFVolume, body_frame,
                              gauss_newton_step, integrate_tsdf, partial_paths, raycast_tsdf,
                              scan_depth, scan_frames, se3_exp, track_frame)
from hcap.body.scan_rig import RigConfig, reshaped_body, rig_scan, shape_body
from hcap.camera import Camera
from hcap.cli import main
from hcap.errors import InputError

# The known shape change of the synthetic performer: longer shins and thighs, shorter arms, a wider torso.
LENGTH = {"LeftUpLeg": 1.06, "RightUpLeg": 1.06, "LeftLeg": 1.06, "RightLeg": 1.06,
          "LeftArm": 0.95, "RightArm": 0.95, "LeftForeArm": 0.95, "RightForeArm": 0.95}
GIRTH = {"Spine": 1.12, "Spine1": 1.12, "LowerBack": 1.12, "LeftUpLeg": 1.08, "RightUpLeg": 1.08}
SMALL = dict(voxel_m=0.02, truncation_m=0.06)  # 2 cm voxels keep the default-run tests quick
KINECT = Camera(np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]]), size=(640, 480))


def _truth_body():
    return reshaped_body(SkinnedBody.load("default"), LENGTH, GIRTH)


def _write_frames(folder, frames):
    folder.mkdir(parents=True, exist_ok=True)
    for i, f in enumerate(frames):
        assert cv2.imwrite(str(folder / f"{i:04d}.png"), f)
    return folder


def _surface_points(vertices, faces, n=200_000):
    return trimesh.sample.sample_surface_even(trimesh.Trimesh(vertices, faces, process=False), n, seed=0)[0]


def _model_from_scan(info_or_pose0, M):
    """body frame of the scan -> model frame of the truth: through camera 0 and the known camera_from_model."""
    return np.linalg.inv(M) @ np.linalg.inv(np.asarray(info_or_pose0))


def _apply(T, P):
    return np.asarray(P) @ T[:3, :3].T + T[:3, 3]


@pytest.fixture(scope="module")
def turnaround(tmp_path_factory):
    """30 frames (12 degrees apart) of the reshaped default body turning once, 160x120 Kinect-like depth."""
    truth = _truth_body()
    cam = Camera.from_focal(131.25, (160, 120))
    frames, M = render_turnaround(truth, cam, frames=30, seed=1)
    d = tmp_path_factory.mktemp("turn")
    _write_frames(d / "depth", frames)
    cam.save(d / "intrinsics.json")
    return {"dir": d, "frames": frames, "M": M, "truth": truth, "camera": cam}


# -- pieces against closed-form truth -----------------------------------------------------------
def test_integrate_and_raycast_tilted_plane():
    """A tilted plane seen by one camera: the raycast surface and normals match the plane's equation."""
    cam = Camera.from_focal(120.0, (128, 96))
    n = np.array([0.0, -math.sin(0.4), -math.cos(0.4)])  # faces the camera, tilted 23 degrees
    c = np.array([0.0, 0.0, 1.5])
    W, H = cam.size
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    rays = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u, dtype=float)], -1)
    depth = (c @ n) / (rays @ n)  # z of the ray-plane intersection (rays have z = 1)
    vol = TSDFVolume.empty([-0.6, -0.5, 1.0], (121, 101, 101), 0.01, 0.03)
    d = torch.from_numpy(depth.astype(np.float32))
    integrate_tsdf(vol, d, d > 0, cam, np.eye(4))
    maps = raycast_tsdf(vol, cam, np.eye(4))
    hit = ~torch.isnan(maps.vertices[..., 0])
    # Every pixel whose plane point lies well inside the box is hit.
    X = rays * depth[..., None]
    lo, hi = np.array([-0.6, -0.5, 1.0]) + 0.08, np.array([0.6, 0.5, 2.0]) - 0.08
    inside = ((X > lo) & (X < hi)).all(-1)
    assert inside.sum() > 500 and hit.numpy()[inside].mean() > 0.98
    sel = hit.numpy() & inside
    P = maps.vertices.numpy()[sel].astype(np.float64)
    dist = np.abs((P - c) @ n)
    assert np.median(dist) < 0.001 and dist.max() < 0.006
    ang = np.degrees(np.arccos(np.clip(maps.normals.numpy()[sel].astype(np.float64) @ n, -1, 1)))
    # A projective TSDF (distance along the ray, nearest pixel) is not quite Euclidean off a tilted
    # surface: its gradient leans a couple of degrees (measured 2.3 median, 4.8 at the 95th percentile).
    assert np.median(ang) < 3.0 and np.percentile(ang, 95) < 6.0


def test_integrating_a_voxel_subset_matches_the_full_update(turnaround):
    """The near-surface pass (flat voxel indices) updates those voxels exactly as the full pass does."""
    cam = turnaround["camera"]
    res = scan_frames([("f0", turnaround["frames"][0])], cam, ScanConfig(min_frames=1, **SMALL), progress=False,
                      extract=False)
    depth = torch.from_numpy(turnaround["frames"][1].astype(np.float32) / 1000)
    subject = depth > 0
    full = TSDFVolume(res.volume.tsdf.clone(), res.volume.weight.clone(), res.volume.behind.clone(),
                      res.volume.origin, res.volume.voxel_m, res.volume.truncation_m)
    part = TSDFVolume(res.volume.tsdf.clone(), res.volume.weight.clone(), res.volume.behind.clone(),
                      res.volume.origin, res.volume.voxel_m, res.volume.truncation_m)
    integrate_tsdf(full, depth, subject, cam, res.poses[0])
    sel = torch.nonzero((res.volume.tsdf.abs() < 1).view(-1)).squeeze(-1)
    integrate_tsdf(part, depth, subject, cam, res.poses[0], voxels=sel)
    assert len(sel) > 1000
    for a, b, ref in ((part.tsdf, full.tsdf, res.volume.tsdf), (part.behind, full.behind, res.volume.behind)):
        assert torch.allclose(a.view(-1)[sel].float(), b.view(-1)[sel].float(), atol=1e-6)
        rest = torch.ones(a.numel(), dtype=torch.bool)
        rest[sel] = False
        assert torch.equal(a.view(-1)[rest], ref.view(-1)[rest])  # the others untouched


def test_gauss_newton_step_recovers_small_rigid_motion():
    """Points on three orthogonal planes moved by a known small twist: one autograd GN step undoes it."""
    rng = np.random.default_rng(0)
    pts, nrm = [], []
    for a in range(3):
        p = rng.uniform(-0.5, 0.5, (200, 3))
        p[:, a] = 0.0
        pts.append(p)
        nrm.append(np.tile(np.eye(3)[a], (200, 1)))
    Q = torch.tensor(np.concatenate(pts)) + 1.0
    N = torch.tensor(np.concatenate(nrm))
    xi_true = torch.tensor([0.01, -0.02, 0.015, 0.01, 0.005, -0.01], dtype=torch.float64)
    Minv = se3_exp(xi_true)
    P = (Q - Minv[:, 3]) @ Minv[:, :3]  # P = R^T (Q - t): moving P by (R, t) gives Q
    step = gauss_newton_step(PointToPlaneEnergy(P, Q, N, torch.ones(len(P), dtype=torch.float64)))
    assert torch.allclose(step, xi_true, atol=5e-4)


def test_track_frame_recovers_known_body_turn():
    """ICP against the raycast of frame 0 (320x240, one noisy frame) recovers a 6 degree turn with a
    2 cm step of the body to a few mm (it starts ~2 cm off)."""
    body = SkinnedBody.load("default")
    cam = Camera.from_focal(262.5, (320, 240))
    frames, M = render_turnaround(body, cam, frames=1, seed=3)
    cfg = ScanConfig(min_frames=1)
    res0 = scan_frames([("f0", frames[0])], cam, cfg, progress=False)
    pose0 = res0.poses[0]
    # Frame 1 = the body turned by 6 degrees about its hips; move it 2 cm sideways as well.
    from hcap.synthetic.depth import render_depth

    q = body.zero_pose()[0].numpy().astype(np.float64)
    q[4] = math.radians(6.0)
    q[0] = 0.02
    r = render_depth(body, q, cam, M, rng=4)
    raw1 = np.round(r.depth_m * 1000).astype(np.uint16)
    from hcap.body.depth import backproject_depth
    from hcap.body.lbs import axis_angle_to_matrix

    pts = backproject_depth(r.depth_m, cam)[r.person_mask & (r.depth_m > 0)]
    # Truth: body_from_camera1 = pose0 . M . B^-1 . M^-1 with B the body's motion in the model frame.
    hips = body.rest_joints[0].double().numpy()
    B = np.eye(4)
    B[:3, :3] = axis_angle_to_matrix(torch.tensor(q[3:6]))[None].numpy()[0]
    B[:3, 3] = hips + q[:3] - B[:3, :3] @ hips
    truth = pose0 @ M @ np.linalg.inv(B) @ np.linalg.inv(M)
    maps = raycast_tsdf(res0.volume, cam.scaled((160, 120)), pose0)
    idx = torch.nonzero(torch.from_numpy((r.person_mask & (r.depth_m > 0)).reshape(-1))).squeeze(-1)
    res = track_frame(torch.from_numpy(pts.astype(np.float32)), idx, cam.size, maps, pose0, pose0, cfg)
    err = np.linalg.norm(_apply(res.body_from_camera, pts) - _apply(truth, pts), axis=1)
    start = np.linalg.norm(_apply(pose0, pts) - _apply(truth, pts), axis=1)
    assert start.mean() > 0.015  # the motion is real
    assert err.mean() < 0.004, f"ICP leaves {err.mean() * 1000:.1f} mm"
    assert raw1.max() > 0


def test_shape_body_scales_bones_as_stated():
    """Length scales move child joints along the bone; girth scales a vertex's offset across it."""
    body = SkinnedBody.load("default")
    J = body.num_joints
    ln = torch.ones(J, dtype=torch.float64)
    shin = body.joint_index("LeftLeg")
    ln[shin] = 1.2
    V, Jr = shape_body(body.rest_vertices.double(), body.rest_joints.double(), body.parents, body.skin_weights.double(),
                       ln, torch.ones(J, dtype=torch.float64))
    foot = body.joint_index("LeftFoot")
    old = body.rest_joints[foot].double() - body.rest_joints[shin].double()
    assert torch.allclose(Jr[foot] - Jr[shin], 1.2 * old, atol=1e-6)
    untouched = body.joint_index("RightFoot")
    assert torch.allclose(Jr[untouched], body.rest_joints[untouched].double(), atol=1e-6)
    assert torch.allclose(V[body.skin_weights[:, shin] < 1e-6][:5], body.rest_vertices.double()[body.skin_weights[:, shin] < 1e-6][:5])


def test_body_frame_puts_floor_at_zero_and_faces_camera():
    cam_pts = np.array([[0.1, 1.2, 2.5], [0.1, -0.5, 2.5], [0.3, 0.3, 2.4]])
    from hcap.body.depth import FloorPlane

    tilt = 0.3  # camera looking down by 17 degrees
    up = np.array([0.0, -math.cos(tilt), math.sin(tilt)])
    floor = FloorPlane(up, 1.1)
    M = body_frame(floor, cam_pts)
    assert np.allclose(M[:3, :3] @ up, [0, 1, 0])
    fwd = M[:3, :3] @ np.array([0.0, 0.0, -1.0])  # towards the camera
    assert fwd[2] > 0.9 and abs(fwd[0]) < 1e-9
    p = _apply(M, cam_pts)
    assert np.allclose(p[:, 1], cam_pts @ up + 1.1)


# -- end to end on synthetic truth -------------------------------------------------------------
def test_scan_and_rig_synthetic_turnaround_cli(turnaround, tmp_path):
    """CLI: scan the 30-frame turnaround (2 cm voxels) and rig it; surface vs truth, poses, joints, reload."""
    d = turnaround["dir"]
    cfg = tmp_path / "small.toml"
    cfg.write_text("[scan]\nvoxel_m = 0.02\ntruncation_m = 0.06\n")
    out = tmp_path / "scan.ply"
    assert main(["-q", "body", "scan", str(d / "depth"), "--intrinsics", str(d / "intrinsics.json"),
                 "--out", str(out), "--config", str(cfg)]) == 0
    info = json.loads(out.with_suffix(".json").read_text())
    mesh = trimesh.load(out, process=False)
    assert info["frames"] == 30 and mesh.is_watertight
    truth = turnaround["truth"]
    T = _model_from_scan(info["body_from_camera"][0], turnaround["M"])
    v = _apply(T, mesh.vertices)
    d_scan = cKDTree(_surface_points(truth.rest_vertices.numpy(), truth.faces.numpy())).query(v)[0]
    assert d_scan.mean() < 0.010, f"scan surface {d_scan.mean() * 1000:.1f} mm from the truth"
    # The camera orbits the body by 12 degrees a frame (the body turns by -12 degrees).
    poses = np.array(info["body_from_camera"])
    yaw = [math.degrees(math.atan2(p[0, 2], p[2, 2])) for p in np.linalg.inv(poses[0]) @ poses]
    steps = np.diff(np.unwrap(np.radians(yaw)))
    assert np.allclose(np.degrees(np.abs(steps)), 12.0, atol=1.5), np.degrees(steps)
    # Rig it.
    body_path = tmp_path / "body.npz"
    assert main(["-q", "body", "rig", str(out), "--out", str(body_path)]) == 0
    body = SkinnedBody.load(body_path)
    with np.load(body_path, allow_pickle=False) as z:
        scan_pose, scan_joints = z["scan_pose"], z["scan_joints"]
    err = np.linalg.norm(_apply(T, scan_joints) - truth.rest_joints.numpy(), axis=1)
    assert err.mean() < 0.020, f"joints {err.mean() * 1000:.1f} mm from the truth"
    # The rigged scan drives like the default: its pose gives back the scan, q = 0 stands on the floor.
    with torch.no_grad():
        posed = body(torch.from_numpy(scan_pose)[None]).vertices[0].numpy()
        rest = body(body.zero_pose()).vertices[0].numpy()
    assert np.abs(posed - mesh.vertices).max() < 1e-3
    assert abs(rest[:, 1].min()) < 1e-3 and body.joint_names == SkinnedBody.load("default").joint_names


# -- bad input -------------------------------------------------------------------------------
def test_too_few_frames_is_a_clear_error(turnaround, tmp_path, capsys):
    d = _write_frames(tmp_path / "few", turnaround["frames"][:3])
    rc = main(["body", "scan", str(d), "--intrinsics", str(turnaround["dir"] / "intrinsics.json"),
               "--out", str(tmp_path / "s.ply")])
    assert rc == 1
    assert "too few frames: 3 (a scan needs at least 10" in capsys.readouterr().err
    assert not (tmp_path / "s.ply").exists()


def test_nothing_in_range_is_a_clear_error(turnaround):
    cam = turnaround["camera"]
    from hcap.body.depth import DepthConfig

    dc = DepthConfig()
    far = np.full((120, 160), int(1000 * (dc.max_depth_m + 1.0)), np.uint16)  # a wall 1 m beyond the range
    with pytest.raises(InputError, match=rf"far0.png: no person found: nothing in the depth range "
                                         rf"{dc.min_depth_m}-{dc.max_depth_m} m"):
        scan_frames([("far0.png", far)] * 2, cam, ScanConfig(min_frames=1, **SMALL), progress=False)
    with pytest.raises(InputError, match=r"zero.png: depth has no readings"):
        scan_frames([("zero.png", np.zeros((120, 160), np.uint16))], cam, ScanConfig(min_frames=1), progress=False)
    with pytest.raises(InputError, match=r"depth image is 160x120 but the intrinsics are for 640x480"):
        scan_frames([("k.png", turnaround["frames"][0])], KINECT, ScanConfig(min_frames=1), progress=False)


def test_tracking_lost_names_the_frame_and_keeps_the_partial_volume(turnaround, tmp_path):
    """Frame 6 jumps (the person stepped 0.6 m aside): the error names it, frames 0-5 are kept."""
    frames = list(turnaround["frames"][:10])
    shifted = np.zeros_like(frames[6])
    shifted[:, 40:] = frames[6][:, :-40]  # 40 px at 160 wide and ~2.8 m: ~0.7 m sideways
    frames[6] = shifted
    d = _write_frames(tmp_path / "jump", frames)
    out = tmp_path / "scan.ply"
    with pytest.raises(TrackingLostError, match=r"0006.png: frame 6: tracking lost") as exc:
        scan_depth(d, turnaround["camera"], out, ScanConfig(min_frames=5, **SMALL), progress=False)
    assert exc.value.frame == 6 and "the 6 frames before it are kept" in str(exc.value)
    mesh_path, vol_path = partial_paths(out)
    assert not out.exists() and mesh_path.exists()
    vol = TSDFVolume.load(vol_path)
    with np.load(vol_path, allow_pickle=False) as z:
        assert z["body_from_camera"].shape == (6, 4, 4)
    assert float(vol.weight.max()) == 6.0
    assert len(trimesh.load(mesh_path).faces) > 100


def test_rig_refuses_a_mesh_that_is_not_a_person(tmp_path):
    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.15)
    ball.apply_translation([0, 0.15, 0])
    path = tmp_path / "ball.ply"
    ball.export(path)
    with pytest.raises(InputError, match=r"ball.ply: the scan is 0.30 m tall"):
        _rig_file(path)


def _rig_file(path):
    from hcap.body.scan_rig import read_scan_mesh

    v, f = read_scan_mesh(path)
    return rig_scan(v, f, config=RigConfig(), source=path)


def test_config_file_matches_defaults():
    from pathlib import Path

    from hcap.config import load_config

    toml = Path(__file__).resolve().parents[2] / "configs" / "body_scan.toml"
    assert load_config(ScanConfig, toml, section="scan") == ScanConfig()
    assert load_config(RigConfig, toml, section="rig") == RigConfig()


# -- real frames -------------------------------------------------------------------------------
def _intrinsics(tmp_path, cam, name="K.json"):
    cam.save(tmp_path / name)
    return str(tmp_path / name)


def test_real_kinect_five_people(shared_data, tmp_path):
    """One real Kinect v1 frame: the nearest person is cut and fused (a front shell closed behind)."""
    d = shared_data("depth/kinect_v1_five_people")
    out = tmp_path / "five.ply"
    assert main(["-q", "body", "scan", str(d), "--pattern", "*depth*", "--min-frames", "1",
                 "--intrinsics", _intrinsics(tmp_path, KINECT), "--out", str(out), "--voxel", "0.02"]) == 0
    mesh = trimesh.load(out)
    height = mesh.bounds[1, 1] - mesh.bounds[0, 1]
    assert mesh.is_watertight and 1.2 < height < 2.1, height
    assert 0.2 < mesh.bounds[1, 0] - mesh.bounds[0, 0] < 1.2


def _realsense(shared_data):
    devices = json.loads((shared_data("depth/realsense_d415_person") / "device_repository.json").read_text())
    dev = next(d for d in devices if d["Device"] == "M11")
    k = next(v for e in dev["Depth Intrinsics"] for key, v in e.items() if key == "1280x720")
    return Camera(np.array(k).reshape(3, 3), size=(1280, 720)).scaled((640, 360))


def test_real_realsense_person(shared_data, tmp_path):
    """The first D415 frame scans; the second is another take (0.9 m apart on average), so tracking
    across the two is lost at frame 1 with frame 0's volume kept."""
    d = shared_data("depth/realsense_d415_person")
    K = _intrinsics(tmp_path, _realsense(shared_data))
    out = tmp_path / "rs.ply"
    assert main(["-q", "body", "scan", str(d), "--pattern", "*_depth_0.png", "--min-frames", "1", "--intrinsics", K,
                 "--out", str(out), "--voxel", "0.02"]) == 0
    assert trimesh.load(out).is_watertight
    with pytest.raises(TrackingLostError, match=r"0_M11_depth_1.png: frame 1: tracking lost"):
        scan_depth(d, Camera.load(K), tmp_path / "both.ply", ScanConfig(min_frames=1, **SMALL), progress=False)
    assert partial_paths(tmp_path / "both.ply")[1].exists()


def test_real_kinect_objects_scene(shared_data, tmp_path):
    """Three Kinect v1 frames of a laptop and a box: no person (a clear error), but they scan as a scene."""
    d = shared_data("depth/kinect_v1_objects")
    K = _intrinsics(tmp_path, Camera(np.array([[525.0, 0, 320], [0, 525.0, 240], [0, 0, 1]]), size=(640, 480)))
    with pytest.raises(InputError, match=r"_depth.tiff: no person found"):
        scan_depth(d, Camera.load(K), tmp_path / "x.ply", ScanConfig(min_frames=1), pattern="*_depth.tiff", progress=False)
    out = tmp_path / "objects.ply"
    assert main(["-q", "body", "scan", str(d), "--pattern", "*_depth.tiff", "--subject", "scene", "--min-frames", "1",
                 "--intrinsics", K, "--out", str(out), "--voxel", "0.03"]) == 0
    info = json.loads(out.with_suffix(".json").read_text())
    assert info["frames"] == 3 and min(info["track_inlier_fraction"]) > 0.5
    assert len(trimesh.load(out).faces) > 1000


# -- the full accuracy run ---------------------------------------------------------------------
@pytest.mark.slow
def test_full_accuracy_turnaround_320x240():
    """60 frames at 320x240, default voxels: surface within 10 mm (mean) and joints within 20 mm of the truth."""
    truth = _truth_body()
    cam = Camera.from_focal(262.5, (320, 240))
    frames, M = render_turnaround(truth, cam, frames=60, seed=2)
    res = scan_frames([(f"{i}", f) for i, f in enumerate(frames)], cam, ScanConfig(), progress=False)
    T = _model_from_scan(res.poses[0], M)
    v = _apply(T, res.mesh.vertices)
    gt_pts = _surface_points(truth.rest_vertices.numpy(), truth.faces.numpy(), 400_000)
    d_scan = cKDTree(gt_pts).query(v)[0]
    assert d_scan.mean() < 0.010, f"scan -> truth {d_scan.mean() * 1000:.1f} mm"
    rig = rig_scan(res.mesh.vertices, res.mesh.faces)
    err = np.linalg.norm(_apply(T, rig.fit.joints) - truth.rest_joints.numpy(), axis=1)
    assert err.mean() < 0.020, f"joints {err.mean() * 1000:.1f} mm"
