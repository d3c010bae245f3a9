"""Exports: Live Link Face CSV, BVH, glb (read back and posed by glTF's rules), report."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import torch

from hcap.body.model import SkinnedBody
from hcap.outputs import (HEADER, LIVE_LINK_BLENDSHAPES, build_avatar, face_morphs, live_link_timecode,
                          posed_vertices_from_glb, read_expressions_csv, timecode_seconds, write_capture_bvh,
                          write_expressions_csv, write_glb)
from hcap.outputs.gltf import top_influences
from hcap.outputs.livelink import head_yaw_pitch_roll

# The header of a take exported by the Live Link Face app (as read by the open importers).
LIVE_LINK_FACE_HEADER = (
    "Timecode,BlendShapeCount,EyeBlinkLeft,EyeLookDownLeft,EyeLookInLeft,EyeLookOutLeft,EyeLookUpLeft,EyeSquintLeft,"
    "EyeWideLeft,EyeBlinkRight,EyeLookDownRight,EyeLookInRight,EyeLookOutRight,EyeLookUpRight,EyeSquintRight,"
    "EyeWideRight,JawForward,JawRight,JawLeft,JawOpen,MouthClose,MouthFunnel,MouthPucker,MouthRight,MouthLeft,"
    "MouthSmileLeft,MouthSmileRight,MouthFrownLeft,MouthFrownRight,MouthDimpleLeft,MouthDimpleRight,"
    "MouthStretchLeft,MouthStretchRight,MouthRollLower,MouthRollUpper,MouthShrugLower,MouthShrugUpper,"
    "MouthPressLeft,MouthPressRight,MouthLowerDownLeft,MouthLowerDownRight,MouthUpperUpLeft,MouthUpperUpRight,"
    "BrowDownLeft,BrowDownRight,BrowInnerUp,BrowOuterUpLeft,BrowOuterUpRight,CheekPuff,CheekSquintLeft,"
    "CheekSquintRight,NoseSneerLeft,NoseSneerRight,TongueOut,HeadYaw,HeadPitch,HeadRoll,LeftEyeYaw,LeftEyePitch,"
    "LeftEyeRoll,RightEyeYaw,RightEyePitch,RightEyeRoll")


@pytest.fixture(scope="module")
def body():
    return SkinnedBody.load("default")


def _poses(body, F, seed=0):
    rng = np.random.default_rng(seed)
    q = np.zeros((F, body.pose_dim))
    q[:, :3] = rng.normal(0, 0.2, (F, 3))
    q[:, 3:] = rng.normal(0, 0.3, (F, 3 * body.num_joints))
    return q


def test_expressions_csv_is_live_link_face_layout(tmp_path):
    from scipy.spatial.transform import Rotation

    assert ",".join(HEADER) == LIVE_LINK_FACE_HEADER
    names = ["jawOpen", "eyeBlinkLeft", "mouthSmileRight", "notAnArkitName"]
    F, fps = 40, 30.0
    rng = np.random.default_rng(0)
    w = rng.random((F, len(names)))
    w[0, 0] = 1.7  # out of range: clamped
    yaw = np.linspace(-0.4, 0.4, F)
    # A head turning about its vertical axis: in hcap's camera convention that is the camera's y axis.
    R = Rotation.from_rotvec(np.stack([np.zeros(F), yaw, np.zeros(F)], 1)).as_matrix()
    path = tmp_path / "expressions.csv"
    write_expressions_csv(path, np.arange(F) / fps, w, names, R, fps)
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == LIVE_LINK_FACE_HEADER.split(",")
    assert len(rows) == F + 1 and all(len(r) == len(rows[0]) for r in rows)
    # The app's timecode: frames counted at 60 a second whatever the take's rate.
    assert rows[1][0] == "00:00:00:00.000" and rows[31][0] == "00:00:01:00.000" and rows[16][0] == "00:00:00:30.000"
    assert {r[1] for r in rows[1:]} == {"61"}
    tc, vals, cols = read_expressions_csv(path)
    jaw = cols.index("JawOpen")
    assert vals[0, jaw - 0] == 1.0 and np.allclose(vals[1:, cols.index("JawOpen")], w[1:, 0], atol=1e-7)
    assert np.allclose(vals[:, cols.index("EyeBlinkLeft")], w[:, 1], atol=1e-7)
    assert np.allclose(vals[:, cols.index("MouthSmileRight")], w[:, 2], atol=1e-7)
    assert np.all(vals[:, cols.index("TongueOut")] == 0)
    # Yaw recovered (up to ARKit's sign convention), pitch and roll zero.
    assert np.allclose(np.abs(vals[:, cols.index("HeadYaw")]), np.abs(yaw), atol=1e-6)
    assert np.allclose(vals[:, cols.index("HeadPitch")], 0, atol=1e-6)
    assert np.allclose(vals[:, cols.index("HeadRoll")], 0, atol=1e-6)
    assert len(LIVE_LINK_BLENDSHAPES) == 52


def test_timecode_counts_sixtieths_and_subframes():
    assert live_link_timecode(2 * 3600 + 3 * 60 + 4 + 59 / 60) == "02:03:04:59.000"
    assert live_link_timecode(10.0 + 0.25 / 60) == "00:00:10:00.250"
    assert live_link_timecode(59.9999999) == "00:01:00:00.000"   # rounding carries into the seconds
    assert head_yaw_pitch_roll(np.eye(3)[None]).tolist() == [[0.0, 0.0, 0.0]]


@pytest.mark.parametrize("fps", [30.0, 29.97, 60.0, 24.0])
def test_a_live_link_reader_plays_the_take_at_its_real_speed(tmp_path, fps):
    """A reader that assumes the app's convention (Epic's importer: t = s + FF.fff / 60) gets every
    frame's time back, so the take lasts as long as it did."""
    import json

    F = 95
    times = 12.0 + np.arange(F) / fps
    write_expressions_csv(tmp_path / "e.csv", times, np.zeros((F, 1)), ["jawOpen"], None, fps)
    tc, _, _ = read_expressions_csv(tmp_path / "e.csv")
    t = np.array([timecode_seconds(c) for c in tc])
    assert np.abs(t - times).max() < 0.5e-3 / 60 + 1e-9
    assert abs((t[-1] - t[0]) - (F - 1) / fps) < 1e-4
    # Epic's newer importer takes 60 only when some frame number exceeds 30: any take over 0.5 s.
    assert max(float(c.split(":")[3]) for c in tc) > 30
    meta = json.loads((tmp_path / "e.json").read_text())
    assert meta["frame_rate_hz"] == fps and meta["timecode_frames_per_second"] == 60 and meta["frames"] == F


def test_bvh_round_trip_gives_the_joint_positions(tmp_path, body):
    from hcap.body.bvh import read_bvh

    q = _poses(body, 5)
    write_capture_bvh(tmp_path / "capture.bvh", body, q, 30.0)
    bvh = read_bvh(tmp_path / "capture.bvh")
    assert bvh.num_frames == 5 and abs(bvh.fps - 30.0) < 1e-6 and bvh.names == body.joint_names
    # A zero root OFFSET: readers that add it to the position channels (three.js) and readers that
    # do not (Blender, this one) put the root at the same place.
    assert bvh.offsets[0].tolist() == [0.0, 0.0, 0.0]
    P = bvh.global_positions() / 100.0  # centimetres
    with torch.no_grad():
        J = body(torch.from_numpy(q).float()).joints.double().numpy()
    assert np.abs(P - J).max() < 1e-4


def test_body_glb_poses_like_the_body_by_gltf_rules(tmp_path, body):
    import pygltflib

    F = 4
    q = _poses(body, F, seed=2)
    path = tmp_path / "capture.glb"
    write_glb(path, body, q, 30.0)
    g = pygltflib.GLTF2().load(str(path))
    J = body.num_joints
    assert len(g.nodes) == 1 + J and len(g.skins) == 1 and len(g.skins[0].joints) == J and len(g.meshes) == 1
    paths = [c.target.path for c in g.animations[0].channels]
    assert paths.count("rotation") == J and paths.count("translation") == 1
    assert [n.name for n in g.nodes[1:1 + J]] == body.joint_names
    assert g.scenes[0].extras["fps"] == 30.0 and g.scenes[0].extras["frames"] == F
    with torch.no_grad():
        ref = body(torch.from_numpy(q).float()).vertices.double().numpy()
    n_inf = (body.skin_weights.numpy() > 0).sum(1)
    for f in (0, F - 1):
        v = posed_vertices_from_glb(path, f)
        err = np.linalg.norm(v - ref[f], axis=1)
        assert err[n_inf <= 4].max() < 1e-4          # exact where glTF's 4 influences suffice
        assert np.median(err) < 1e-4 and err.max() < 0.02  # the rest: the 5th+ weights dropped


@pytest.fixture(scope="module")
def face():
    from hcap.face.model import BilinearFaceModel

    model = BilinearFaceModel.load("default")
    fih = np.eye(4)
    fih[:3, :3] = np.diag([1.0, -1.0, -1.0])
    fih[:3, 3] = [-0.005, 0.015, 0.06]  # where the demo's capture put the fitted face on the head
    rng = np.random.default_rng(3)
    return face_morphs(model, model.id_mean.numpy(), rng.random((4, len(model.expression_names))), fih)


def test_avatar_has_one_head_and_a_watertight_seam(body, face):
    import trimesh

    av = build_avatar(body, face)
    mesh = trimesh.Trimesh(av.vertices, av.triangles, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0.03  # a closed, outward body
    head_y = body.rest_joints[body.joint_index("Head")][1].item()
    assert (av.vertices[:av.face_start, 1] > head_y).sum() == 0       # the body's own head is gone
    assert len(av.vertices) - av.face_start == len(face.vertices)     # the face's head is there whole
    assert np.allclose(np.linalg.norm(av.normals, axis=1), 1.0, atol=1e-6)
    # Normals point outwards: along the way from the body's axis at the top of the head.
    top = np.argmax(av.vertices[:, 1])
    assert av.normals[top, 1] > 0.5
    assert np.allclose(av.skin_weights.sum(1), 1.0, atol=1e-6)


def test_glb_avatar_structure(tmp_path, body, face):
    import pygltflib
    import trimesh

    q = _poses(body, 4, seed=1)
    path = tmp_path / "capture.glb"
    write_glb(path, body, q, 30.0, face)
    g = pygltflib.GLTF2().load(str(path))
    prim = g.meshes[0].primitives[0]
    assert len(g.meshes) == 1 and prim.attributes.NORMAL is not None and prim.material == 0
    assert g.materials[0].pbrMetallicRoughness.metallicFactor == 0.0
    assert len(prim.targets) == len(face.names) and g.meshes[0].extras["targetNames"] == face.names
    assert all(g.accessors[t["POSITION"]].sparse is not None for t in prim.targets)
    paths = [c.target.path for c in g.animations[0].channels]
    assert paths.count("weights") == 1
    scene = trimesh.load(path)
    assert len(scene.geometry) == 1


def test_top_influences_keeps_the_strongest_and_renormalises():
    W = np.array([[0.05, 0.4, 0.05, 0.3, 0.2], [1.0, 0, 0, 0, 0]])
    j, w = top_influences(W)
    assert j[0].tolist() == [1, 3, 4, 0] or j[0].tolist() == [1, 3, 4, 2]
    assert np.allclose(w.sum(1), 1.0) and np.isclose(w[0, 0], 0.4 / 0.95, atol=1e-6)
    assert w[1].tolist() == [1.0, 0.0, 0.0, 0.0]


def test_viewer_page_embeds_three_and_the_glb(tmp_path, body):
    import base64
    import json
    import re

    from hcap.outputs.viewer import ASSET_DIR, MODULES, viewer_page

    write_glb(tmp_path / "c.glb", body, _poses(body, 2), 30.0)
    glb = (tmp_path / "c.glb").read_bytes()
    page = viewer_page(glb)
    imports = json.loads(re.search(r'<script type="importmap">(.*?)</script>', page).group(1))["imports"]
    assert set(imports) == set(MODULES)
    for name, file in MODULES.items():
        assert base64.b64decode(imports[name].split(",", 1)[1]) == (ASSET_DIR / file).read_bytes()
    b64 = re.search(r'id="hcap-3d-glb">(.*?)</script>', page).group(1)
    assert base64.b64decode(b64) == glb
    assert "http" not in page.split("</script>")[-1]   # nothing fetched from a network
    assert (ASSET_DIR / "LICENSE").read_text().startswith("The MIT License")


def test_feet_are_kept_above_the_floor_by_the_legs_not_by_lifting(body):
    from hcap.outputs.placement import keep_feet_above_floor

    q = np.zeros((3, body.pose_dim))
    q[1, 1] = -0.04                      # a crouch too deep for the floor: the soles 4 cm under it
    q[2, 1] = 0.10                       # a jump: nothing to change
    with torch.no_grad():
        low = body(torch.from_numpy(q).float()).vertices[..., 1].amin(1).numpy()
    assert low[1] < -0.035
    q2, contact = keep_feet_above_floor(body, q)
    with torch.no_grad():
        out = body(torch.from_numpy(q2).float())
    assert out.vertices[..., 1].amin(1).min().item() > -1e-4            # no vertex under the floor
    assert np.allclose(q2[[0, 2]], q[[0, 2]])                           # frames above it untouched
    assert abs(q2[1, 1] - q[1, 1]) < 1e-6 and contact.lift_m[1] < 1e-4  # the root stays: the knees bend
    knee = body.joint_index("LeftLeg")
    assert np.linalg.norm(q2[1, 3 + 3 * knee:6 + 3 * knee]) > 0.1
    assert contact.summary()["frames_below_floor_before"] == 1
