"""Automatic skin weights (heat diffusion) against MakeHuman's artist weights; hcap body import."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import trimesh
from scipy.sparse.linalg import eigsh

from hcap.body.bvh import read_bvh
from hcap.body.model import SkinnedBody
from hcap.body.retarget import retarget_to_body
from hcap.body.skinning import cotangent_laplacian, heat_weights, point_segment_distance, read_skeleton, skeleton_json
from hcap.cli import main
from hcap.errors import InputError


@pytest.fixture(scope="module")
def body():
    return SkinnedBody.load("default")


@pytest.fixture()
def exported(body, tmp_path):
    mesh = tmp_path / "body.ply"
    trimesh.Trimesh(body.rest_vertices.numpy(), body.faces.numpy(), process=False).export(mesh)
    sk = tmp_path / "skeleton.json"
    sk.write_text(json.dumps(skeleton_json(body.joint_names, body.parents.numpy(), body.rest_joints.numpy(),
                                           body.limits_lo.numpy(), body.limits_hi.numpy())))
    return mesh, sk


def test_cotangent_laplacian_of_a_sphere():
    s = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    L, M = cotangent_laplacian(s.vertices, s.faces)
    assert abs(M.sum() - s.area) < 1e-9
    np.testing.assert_allclose(np.asarray(L.sum(1)).ravel(), 0, atol=1e-12)  # constants are harmonic
    # The first nonzero eigenvalue of the sphere's Laplace-Beltrami operator is l(l+1) = 2 (multiplicity 3).
    from scipy.sparse import diags

    vals = eigsh(L, k=4, M=diags(M), sigma=-1e-3, which="LM")[0]
    np.testing.assert_allclose(np.sort(vals)[1:], 2.0, rtol=0.02)


def test_point_segment_distance_matches_brute_force():
    rng = np.random.default_rng(0)
    P = rng.normal(size=(50, 3))
    S = rng.normal(size=(4, 2, 3))
    t = np.linspace(0, 1, 20001)
    brute = np.stack([np.linalg.norm(P[:, None] - (s[0] + t[:, None] * (s[1] - s[0]))[None], axis=-1).min(1) for s in S], 1)
    np.testing.assert_allclose(point_segment_distance(P, S), brute, atol=1e-4)


def test_heat_weights_on_a_bending_cylinder():
    # A tube along y with two bones: the lower half must follow joint 0, the upper joint 1, blended between.
    rings, sections = 101, 24
    a = np.linspace(0, 2 * np.pi, sections, endpoint=False)
    y = np.linspace(0, 1, rings)
    v = np.stack([np.tile(0.05 * np.cos(a), rings), np.repeat(y, sections), np.tile(0.05 * np.sin(a), rings)], 1)
    r, k = np.meshgrid(np.arange(rings - 1), np.arange(sections), indexing="ij")
    i0, i1 = r * sections + k, r * sections + (k + 1) % sections
    i2, i3 = i0 + sections, i1 + sections
    f = np.concatenate([np.stack([i0, i2, i1], -1).reshape(-1, 3), np.stack([i1, i2, i3], -1).reshape(-1, 3)])
    joints = np.array([[0, 0.0, 0], [0, 0.5, 0]])
    W = heat_weights(v, f, joints, np.array([-1, 0]))
    np.testing.assert_allclose(W.sum(1), 1, atol=1e-6)
    low, high = v[:, 1] < 0.3, v[:, 1] > 0.7
    assert W[low, 0].min() > 0.9 and W[high, 1].min() > 0.9
    mid = np.abs(v[:, 1] - 0.5) < 0.03
    assert 0.2 < W[mid, 1].mean() < 0.8  # a smooth blend at the joint, not a cut
    # Weights fall monotonically (within noise) along the tube.
    order = np.argsort(v[:, 1])
    smooth = np.convolve(W[order, 1], np.ones(25) / 25, mode="valid")
    assert np.all(np.diff(smooth) > -0.01)


def test_import_default_mesh_matches_artist_weights(body, exported, tmp_path, shared_data, capsys):
    mesh, sk = exported
    out = tmp_path / "imported.npz"
    assert main(["body", "import", str(mesh), "--skeleton", str(sk), "--out", str(out)]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["vertices"] == body.num_vertices and report["joints_outside_mesh"] == []
    auto = SkinnedBody.load(out)
    np.testing.assert_allclose(auto.rest_vertices.numpy(), body.rest_vertices.numpy(), atol=1e-6)
    assert auto.joint_names == body.joint_names
    A, W = body.skin_weights.numpy(), auto.skin_weights.numpy()
    # Agreement with MakeHuman's artist weights (measured: 72 % same dominant bone, total variation 0.34).
    assert (A.argmax(1) == W.argmax(1)).mean() > 0.65
    assert (0.5 * np.abs(A - W).sum(1)).mean() < 0.40
    # Posed by held-out CMU motion, the two skinnings put vertices within a centimetre of each other
    # on average (measured 8 mm), and the automatic one stretches edges no worse than 1.5x the artist's.
    bvh = read_bvh(shared_data("mocap/cmu_3dsmax/bvh11_131_03.bvh")).frames(0, None, 40)
    q = torch.from_numpy(retarget_to_body(bvh, body).q).float()
    with torch.no_grad():
        va, vb = body(q).vertices.numpy(), auto(q).vertices.numpy()
    assert np.linalg.norm(va - vb, axis=2).mean() < 0.015
    f = body.faces.numpy()
    E = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    rest = np.linalg.norm(body.rest_vertices.numpy()[E[:, 0]] - body.rest_vertices.numpy()[E[:, 1]], axis=1)

    def stretch(v):
        return np.percentile(np.linalg.norm(v[:, E[:, 0]] - v[:, E[:, 1]], axis=2) / rest, 99.9)

    assert stretch(vb) < 1.5 * stretch(va)


def test_import_scale_and_limits_defaults(body, tmp_path):
    mesh = tmp_path / "cm.obj"
    trimesh.Trimesh(body.rest_vertices.numpy() * 100, body.faces.numpy(), process=False).export(mesh)
    sk = skeleton_json(body.joint_names, body.parents.numpy(), body.rest_joints.numpy() * 100)
    (tmp_path / "sk.json").write_text(json.dumps(sk))
    out = tmp_path / "b.npz"
    assert main(["body", "import", str(mesh), "--skeleton", str(tmp_path / "sk.json"), "--out", str(out), "--scale", "0.01"]) == 0
    b = SkinnedBody.load(out)
    assert abs(b.rest_vertices[:, 1].max().item() - body.rest_vertices[:, 1].max().item()) < 1e-4
    assert torch.allclose(b.limits_hi[1], torch.full((3,), np.pi)) and b.limits_hi[0, 0] > 6


def test_skeleton_reordered_parents_first(tmp_path):
    sk = {"joints": [{"name": "hand", "parent": "arm", "position": [1, 0, 0]},
                     {"name": "arm", "parent": "root", "position": [0.5, 0, 0]},
                     {"name": "root", "parent": None, "position": [0, 0, 0]}]}
    (tmp_path / "s.json").write_text(json.dumps(sk))
    d = read_skeleton(tmp_path / "s.json")
    assert d["names"] == ["root", "arm", "hand"] and d["parents"].tolist() == [-1, 0, 1]


@pytest.mark.parametrize("joints,msg", [
    ([], "non-empty"),
    ([{"name": "a", "parent": None, "position": [0, 0, 0]}, {"name": "b", "parent": None, "position": [0, 1, 0]}], "exactly one root"),
    ([{"name": "a", "parent": None, "position": [0, 0, 0]}, {"name": "b", "parent": "zz", "position": [0, 1, 0]}], "unknown parent 'zz'"),
    ([{"name": "a", "parent": None, "position": [0, 0]}], "3 finite numbers"),
    ([{"name": "a", "parent": None}], "needs 'name' and 'position'"),
    ([{"name": "a", "parent": None, "position": [0, 0, 0]}, {"name": "a", "parent": "a", "position": [0, 1, 0]}], "used twice"),
    ([{"name": "a", "parent": None, "position": [0, 0, 0]}, {"name": "b", "parent": "c", "position": [0, 1, 0]},
      {"name": "c", "parent": "b", "position": [0, 2, 0]}], "not connected"),
    ([{"name": "a", "parent": None, "position": [0, 0, 0], "limits": [[1, 0], [0, 1], [0, 1]]}], "lo <= hi"),
])
def test_bad_skeletons(tmp_path, joints, msg):
    p = tmp_path / "s.json"
    p.write_text(json.dumps({"joints": joints}))
    with pytest.raises(InputError, match=msg):
        read_skeleton(p)


def test_import_bad_input(exported, tmp_path, capsys):
    mesh, sk = exported
    cloud = tmp_path / "cloud.ply"
    trimesh.PointCloud(np.random.default_rng(0).normal(size=(100, 3))).export(cloud)
    assert main(["body", "import", str(cloud), "--skeleton", str(sk), "--out", str(tmp_path / "o.npz")]) == 1
    assert "no faces" in capsys.readouterr().err
    assert main(["body", "import", str(tmp_path / "none.obj"), "--skeleton", str(sk), "--out", str(tmp_path / "o.npz")]) == 1
    assert "mesh file not found" in capsys.readouterr().err
    (tmp_path / "bad.json").write_text("{not json")
    assert main(["body", "import", str(mesh), "--skeleton", str(tmp_path / "bad.json"), "--out", str(tmp_path / "o.npz")]) == 1
    assert "bad.json: not valid JSON" in capsys.readouterr().err
    far = json.loads(sk.read_text())
    for j in far["joints"]:
        j["position"] = [x * 100 for x in j["position"]]  # centimetres against a mesh in metres
    (tmp_path / "far.json").write_text(json.dumps(far))
    assert main(["body", "import", str(mesh), "--skeleton", str(tmp_path / "far.json"), "--out", str(tmp_path / "o.npz")]) == 1
    assert "outside the mesh" in capsys.readouterr().err
