"""The bilinear face model: Tucker/HOSVD, builders (additive, FaceWarehouse layout, ICT), npz io, the default asset."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from hcap.errors import InputError
from hcap.face.builders import (TuckerSizes, build_additive, build_facewarehouse, read_ict,
                                read_shape_bs, remove_rigid_part)
from hcap.face.model import DEFAULT_ASSET, BilinearFaceModel
from hcap.face.sources import load_face_model
from hcap.face.tucker import hosvd, unfold

ICT_NPZ = "face_models/ict/ict_face_head_11248v_id100_expr53.npz"
ARKIT_52 = [
    "browDownLeft", "browDownRight", "browInnerUp", "browOuterUpLeft", "browOuterUpRight", "cheekPuff",
    "cheekSquintLeft", "cheekSquintRight", "eyeBlinkLeft", "eyeBlinkRight", "eyeLookDownLeft", "eyeLookDownRight",
    "eyeLookInLeft", "eyeLookInRight", "eyeLookOutLeft", "eyeLookOutRight", "eyeLookUpLeft", "eyeLookUpRight",
    "eyeSquintLeft", "eyeSquintRight", "eyeWideLeft", "eyeWideRight", "jawForward", "jawLeft", "jawOpen", "jawRight",
    "mouthClose", "mouthDimpleLeft", "mouthDimpleRight", "mouthFrownLeft", "mouthFrownRight", "mouthFunnel",
    "mouthLeft", "mouthLowerDownLeft", "mouthLowerDownRight", "mouthPressLeft", "mouthPressRight", "mouthPucker",
    "mouthRight", "mouthRollLower", "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper", "mouthSmileLeft",
    "mouthSmileRight", "mouthStretchLeft", "mouthStretchRight", "mouthUpperUpLeft", "mouthUpperUpRight",
    "noseSneerLeft", "noseSneerRight", "tongueOut",
]


# -- Tucker ------------------------------------------------------------------------------------
def test_hosvd_factors_are_the_leading_singular_vectors_of_each_unfolding():
    g = torch.Generator().manual_seed(0)
    X = torch.randn(30, 12, 9, generator=g, dtype=torch.float64)
    t = hosvd(X, (None, 5, 4))
    for mode, r in ((1, 5), (2, 4)):
        U, S, _ = np.linalg.svd(unfold(X, mode).numpy(), full_matrices=False)   # numpy as the reference
        # Same subspace: the projector onto the leading r singular vectors.
        assert np.allclose(t.factors[mode] @ t.factors[mode].T, U[:, :r] @ U[:, :r].T, atol=1e-8)
        assert np.allclose(t.singular_values[mode], S[:r], rtol=1e-8)
    # Truncated reconstruction equals projecting X onto the kept subspaces.
    P1, P2 = t.factors[1] @ t.factors[1].T, t.factors[2] @ t.factors[2].T
    assert torch.allclose(t.reconstruct(), torch.einsum("ijk,jb,kc->ibc", X, P1, P2), atol=1e-10)
    full = hosvd(X, (None, 12, 9))
    assert torch.allclose(full.reconstruct(), X, atol=1e-10)


def _random_linear_model(V=40, K=6, E=5, seed=0):
    rng = np.random.default_rng(seed)
    neutral = rng.normal(size=(V, 3)) * 0.05 + np.array([0.0, 0.0, -0.1])
    return neutral, rng.normal(size=(K, V, 3)) * 0.005, rng.normal(size=(E, V, 3)) * 0.005


def test_build_additive_reproduces_every_training_face_and_its_blendshape_weights():
    neutral, idd, exd = _random_linear_model()
    coeffs = np.random.default_rng(1).normal(size=(20, idd.shape[0]))
    lm = np.arange(68) % neutral.shape[0]
    names = [f"e{i}" for i in range(exd.shape[0])]
    m = build_additive(neutral, idd, exd, coeffs, np.array([[0, 1, 2]]), lm, TuckerSizes(n_id=None, n_exp=None), names)
    # The training identities as the builder stores them: rigid part removed on the landmark vertices.
    idd_free = remove_rigid_part(idd, neutral, lm)
    # Recover each identity's w_id by least squares on the neutral expression, then check every expression.
    w0 = m.expression_factor[0]
    for i in range(3):
        target = neutral + np.einsum("k,kvc->vc", coeffs[i], idd_free)
        A = torch.einsum("rjk,k->rj", m.core, w0)
        A = A if m.vertex_basis is None else m.vertex_basis @ A
        w_id = torch.tensor(np.linalg.lstsq(A.double().numpy(), target.reshape(-1), rcond=None)[0], dtype=torch.float32)
        for e in range(exd.shape[0] + 1):
            face = m(w_id, m.expression_factor[e])[0].double().numpy()
            expect = target + (exd[e - 1] if e else 0)
            assert np.abs(face - expect).max() < 1e-5
            bs = m.blendshape_weights(m.expression_factor[e])[0]
            assert torch.allclose(bs, torch.eye(len(names))[e - 1] if e else torch.zeros(len(names)), atol=1e-4)


def test_landmark_fast_path_equals_the_full_model_rows_and_save_load_round_trips(tmp_path):
    m = BilinearFaceModel.load("default")
    g = torch.Generator().manual_seed(0)
    w_id = m.id_mean + 0.1 * torch.randn(3, m.n_id, generator=g)
    w_exp = m.exp_mean + 0.1 * torch.randn(3, m.n_exp, generator=g)
    full = m(w_id, w_exp)
    assert full.shape == (3, m.n_vertices, 3)
    assert torch.allclose(full[:, m.landmark_ids], m.landmarks(w_id, w_exp), atol=1e-6)
    assert torch.allclose((m.landmark_exp_basis(w_id[0]) @ w_exp[0]).view(68, 3), m.landmarks(w_id[0], w_exp[0])[0], atol=1e-6)
    assert torch.allclose((m.landmark_id_basis(w_exp[1]) @ w_id[1]).view(68, 3), m.landmarks(w_id[1], w_exp[1])[0], atol=1e-6)
    p = tmp_path / "m.npz"
    m.save(p)
    with np.load(p, allow_pickle=False) as d:     # loads without pickle
        assert str(d["format"]) == "hcap.face.bilinear"
    m2 = BilinearFaceModel.load(str(p))
    assert m2.expression_names == m.expression_names
    assert torch.equal(m2(w_id, w_exp), full)
    with pytest.raises(ValueError, match="w_id must be"):
        m(torch.zeros(2, m.n_id + 1), w_exp[:2])


def test_bad_model_files_are_input_errors(tmp_path):
    with pytest.raises(InputError, match="not found"):
        BilinearFaceModel.load(str(tmp_path / "missing.npz"))
    bad = tmp_path / "bad.npz"
    np.savez(bad, core=np.zeros((3, 2, 2)))
    with pytest.raises(InputError, match="not an hcap face model"):
        BilinearFaceModel.load(str(bad))
    obj = tmp_path / "obj.npz"
    np.savez(obj, format=np.array(["hcap.face.bilinear", None], dtype=object))
    with pytest.raises(InputError, match="not a readable .npz"):   # object arrays need pickle: refused
        BilinearFaceModel.load(str(obj))
    with pytest.raises(InputError, match="Tester_"):
        load_face_model(f"facewarehouse:{tmp_path}")


def test_truncated_or_incomplete_model_and_ict_npz_are_input_errors_naming_the_file(tmp_path):
    model = {"format": np.array("hcap.face.bilinear"), "version": np.array(1), "core": np.zeros((3, 2, 2))}
    ict = {"neutral": np.zeros((4, 3)), "id_deltas": np.zeros((1, 4, 3)), "expr_deltas": np.zeros((1, 4, 3)),
           "expr_names": np.array(["a"]), "triangles": np.zeros((1, 3), int)}     # no landmarks_multipie68
    for load, arrays, missing in ((BilinearFaceModel.load_npz, model, "missing id_mean"),
                                  (read_ict, ict, "missing landmarks_multipie68")):
        incomplete = tmp_path / "incomplete.npz"
        np.savez(incomplete, **arrays)
        truncated = tmp_path / "truncated.npz"
        truncated.write_bytes(incomplete.read_bytes()[:60])
        for path, problem in ((truncated, "not a readable .npz"), (incomplete, missing)):
            with pytest.raises(InputError, match=problem) as err:
                load(path)
            assert err.value.source == str(path)


# -- FaceWarehouse layout ------------------------------------------------------------------------
def _write_facewarehouse(root, n_testers=6, n_shapes=4, V=80, seed=0):
    """A generated set in the FaceWarehouse layout: a bilinear ground truth, per tester shape.bs + shape_0.obj."""
    rng = np.random.default_rng(seed)
    base = rng.normal(size=(V, 3)) + np.array([0.0, 0.0, 1.0])
    id_dirs = rng.normal(size=(3, V, 3)) * 0.1
    ex_dirs = rng.normal(size=(n_shapes, V, 3)) * 0.1
    shapes = []
    for k in range(n_testers):
        ident = base + np.einsum("a,avc->vc", rng.normal(size=3), id_dirs)
        s = np.concatenate([ident[None], ident[None] + ex_dirs * (1 + 0.1 * k)])    # expressions depend on identity
        shapes.append(s.astype(np.float32))
        d = root / f"Tester_{k + 1}" / "Blendshape"
        d.mkdir(parents=True)
        with open(d / "shape.bs", "wb") as f:
            np.array([n_shapes, V, 2], dtype="<i4").tofile(f)
            s.astype("<f4").tofile(f)
        (d / "shape_0.obj").write_text("".join(f"v {x} {y} {z}\n" for x, y, z in s[0]) + "f 1 2 3 4\nf 2 3 5\n")
    (root / "landmarks68.txt").write_text(" ".join(str(i % V) for i in range(68)))
    return np.stack(shapes)      # (testers, n_shapes+1, V, 3)


def test_facewarehouse_layout_is_read_and_the_full_rank_model_reproduces_it(tmp_path):
    truth = _write_facewarehouse(tmp_path)
    assert np.array_equal(read_shape_bs(tmp_path / "Tester_2" / "Blendshape" / "shape.bs"), truth[1].astype(np.float64))
    m = build_facewarehouse(tmp_path, TuckerSizes(n_id=None, n_exp=None))
    assert m.triangles.tolist() == [[0, 1, 2], [0, 2, 3], [1, 2, 4]]       # the quad fan-triangulated, 0-based
    # Every tester x expression comes back through the Tucker core.  The truth in camera metres
    # (FaceWarehouse units x 0.1, y and z flipped), each tester shifted so its neutral's landmark
    # centroid sits at the mean one (the builder's rule).
    cam = truth.astype(np.float64) * 0.1 * np.array([1, -1, -1])
    lm = np.arange(68) % truth.shape[2]
    cen = cam[:, 0, lm].mean(1)                                         # (testers, 3)
    cam = cam - (cen - cen.mean(0))[:, None, None, :]
    assert m.expression_names == [f"shape_{k}" for k in range(1, 5)]
    # w_id of each tester by least squares over all its expressions (the expressions depend on the
    # identity, so the neutral alone would leave w_id ambiguous), then every face compared.
    A_all = torch.cat([torch.einsum("rjk,k->rj", m.core.double(), u.double()) for u in m.expression_factor]).numpy()
    for k in range(truth.shape[0]):
        w_id = torch.tensor(np.linalg.lstsq(A_all, cam[k].reshape(-1), rcond=None)[0], dtype=torch.float32)
        for e in range(truth.shape[1]):
            face = m(w_id, m.expression_factor[e])[0].double().numpy()
            assert np.abs(face - cam[k, e]).max() < 1e-5
    with pytest.raises(InputError, match="header says"):
        bad = tmp_path / "Tester_1" / "Blendshape" / "shape.bs"
        bad.write_bytes(bad.read_bytes()[:100])
        read_shape_bs(bad)


# -- ICT-FaceKit -----------------------------------------------------------------------------------

def test_ict_model_is_in_camera_convention_and_metres(ict_model):
    m = ict_model
    lm = m.landmarks(m.id_mean, m.exp_mean)[0].double().numpy()
    iod = np.linalg.norm(lm[36] - lm[45])                     # outer eye corners 37 and 46
    assert 0.08 < iod < 0.11                                   # an adult face, metres
    assert lm[36, 0] < lm[45, 0]                               # point 37 (subject's right) on the image left
    assert lm[30, 2] < lm[36, 2] - 0.02                        # nose tip nearer the camera (z forward)
    assert lm[8, 1] > lm[33, 1] > lm[27, 1]                    # chin below nose below nasion (y down)
    assert m.expression_names[:2] == ["browDown_L", "browDown_R"] and len(m.expression_names) == 53


def test_ict_original_folder_reader_matches_the_compact_npz(shared_data, tmp_path):
    npz = shared_data(ICT_NPZ)
    d = np.load(npz, allow_pickle=False)
    folder = tmp_path / "FaceXModel"
    folder.mkdir()
    names = [str(x) for x in d["expr_names"]]
    (folder / "vertex_indices.json").write_text(json.dumps({"expressions": names,
                                                            "idx_to_landmark_verts": d["landmarks_multipie68"].tolist()}))
    neutral = d["neutral"].astype(np.float64)
    faces = "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in d["triangles"][:50])

    def write(name, v):
        (folder / name).write_text("".join(f"v {x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in v) + faces)

    write("generic_neutral_mesh.obj", neutral)
    for k in range(2):
        write(f"identity{k:03d}.obj", neutral + d["id_deltas"][k])
    for i, n in enumerate(names):
        write(f"{n}.obj", neutral + d["expr_deltas"][i])
    lin = read_ict(tmp_path)
    assert lin.id_deltas.shape == (2, 11248, 3) and lin.expr_names == names
    assert np.abs(lin.expr_deltas - d["expr_deltas"]).max() < 2e-5
    assert np.array_equal(lin.landmark_ids, d["landmarks_multipie68"])
    assert np.array_equal(lin.triangles, d["triangles"][:50])


# -- the shipped default ---------------------------------------------------------------------------
def test_default_asset_is_small_has_arkit_names_and_faces_the_camera():
    assert DEFAULT_ASSET.stat().st_size < 10e6
    m = BilinearFaceModel.load("default")
    assert m.expression_names == ARKIT_52
    assert torch.allclose(m.blendshape_weights(m.exp_mean), torch.zeros(1, 52), atol=1e-5)
    lm = m.landmarks(m.id_mean, m.exp_mean)[0].double().numpy()
    iod = np.linalg.norm(lm[36] - lm[45])
    assert 0.08 < iod < 0.11
    assert lm[36, 0] < lm[45, 0] and lm[30, 2] < lm[36, 2] - 0.01 and lm[8, 1] > lm[33, 1] > lm[27, 1]
    assert len(set(m.landmark_ids.tolist())) == 68
    # jawOpen moves the chin down (y grows) and leaves the eye corners.
    w_jaw = m.expression_factor[1 + ARKIT_52.index("jawOpen")]
    moved = m.landmarks(m.id_mean, w_jaw)[0].double().numpy() - lm
    assert moved[8, 1] > 0.005 and np.abs(moved[[36, 45]]).max() < 1e-3
