"""Exports: Live Link Face CSV, BVH, glb (read back and posed by glTF's rules), report."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import torch

from hcap.body.model import SkinnedBody
from hcap.outputs import (HEADER, LIVE_LINK_BLENDSHAPES, ReportData, live_link_timecode, posed_vertices_from_glb,
                          read_expressions_csv, write_capture_bvh, write_expressions_csv, write_glb, write_report)
from hcap.outputs.gltf import FaceMorphs, top_influences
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
    assert rows[1][0] == "00:00:00:00.000" and rows[31][0] == "00:00:01:00.000" and rows[16][0] == "00:00:00:15.000"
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


def test_timecode_counts_frames_and_subframes():
    assert live_link_timecode(2 * 3600 + 3 * 60 + 4 + 29 / 30, 30) == "02:03:04:29.000"
    assert live_link_timecode(10.0 + 0.25 / 60, 60) == "00:00:10:00.250"
    assert head_yaw_pitch_roll(np.eye(3)[None]).tolist() == [[0.0, 0.0, 0.0]]


def test_bvh_round_trip_gives_the_joint_positions(tmp_path, body):
    from hcap.body.bvh import read_bvh

    q = _poses(body, 5)
    write_capture_bvh(tmp_path / "capture.bvh", body, q, 30.0)
    bvh = read_bvh(tmp_path / "capture.bvh")
    assert bvh.num_frames == 5 and abs(bvh.fps - 30.0) < 1e-6 and bvh.names == body.joint_names
    P = bvh.global_positions() / 100.0  # centimetres
    with torch.no_grad():
        J = body(torch.from_numpy(q).float()).joints.double().numpy()
    assert np.abs(P - J).max() < 1e-4


def test_glb_reads_back_with_skin_animation_and_poses_like_the_body(tmp_path, body):
    import pygltflib
    import trimesh

    F = 4
    q = _poses(body, F, seed=2)
    rng = np.random.default_rng(1)
    V, E = 50, 3
    face = FaceMorphs(vertices=rng.normal(0, 0.05, (V, 3)), triangles=np.array([[0, 1, 2], [2, 3, 4]]),
                      deltas=rng.normal(0, 0.01, (E, V, 3)), names=["jawOpen", "eyeBlinkLeft", "mouthPucker"],
                      weights=rng.random((F, E)), face_in_head=np.eye(4))
    path = tmp_path / "capture.glb"
    write_glb(path, body, q, 30.0, face)
    g = pygltflib.GLTF2().load(str(path))
    J = body.num_joints
    assert len(g.nodes) == 1 + J + 1 and len(g.skins) == 1 and len(g.skins[0].joints) == J
    assert len(g.animations) == 1
    paths = [c.target.path for c in g.animations[0].channels]
    assert paths.count("rotation") == J and paths.count("translation") == 1 and paths.count("weights") == 1
    assert [n.name for n in g.nodes[1:1 + J]] == body.joint_names
    assert len(g.meshes[1].primitives[0].targets) == E
    # Posed by glTF's rules from the file alone, against the body's own LBS.
    with torch.no_grad():
        ref = body(torch.from_numpy(q).float()).vertices.double().numpy()
    n_inf = (body.skin_weights.numpy() > 0).sum(1)
    for f in (0, F - 1):
        v = posed_vertices_from_glb(path, f)
        err = np.linalg.norm(v - ref[f], axis=1)
        assert err[n_inf <= 4].max() < 1e-4          # exact where glTF's 4 influences suffice
        assert np.median(err) < 1e-4 and err.max() < 0.02  # the rest: the 5th+ weights dropped
    scene = trimesh.load(path)
    assert len(scene.geometry) == 2


def test_top_influences_keeps_the_strongest_and_renormalises():
    W = np.array([[0.05, 0.4, 0.05, 0.3, 0.2], [1.0, 0, 0, 0, 0]])
    j, w = top_influences(W)
    assert j[0].tolist() == [1, 3, 4, 0] or j[0].tolist() == [1, 3, 4, 2]
    assert np.allclose(w.sum(1), 1.0) and np.isclose(w[0, 0], 0.4 / 0.95, atol=1e-6)
    assert w[1].tolist() == [1.0, 0.0, 0.0, 0.0]


def test_report_embeds_plots(tmp_path):
    F = 20
    d = ReportData(title="t", summary={"frames": F, "fps_total": 12.5}, times_s=np.arange(F) / 30,
                   face_rmse_px=np.linspace(1, 2, F), body_icp_mm=np.linspace(5, 6, F),
                   face_lost=np.arange(F) % 7 == 0, body_lost=np.zeros(F, bool), stage_seconds={"a": 1.0, "b": 2.0},
                   videos={"face": "face_overlay.avi"}, stills={"still": np.zeros((10, 12, 3), np.uint8)})
    write_report(tmp_path / "report.html", d)
    html = (tmp_path / "report.html").read_text()
    assert html.count("data:image/png;base64,") == 3 and "face_overlay.avi" in html and "fps_total" in html
