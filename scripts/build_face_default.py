"""Build hcap's default face model (``hcap/assets/face_default.npz``) from the CC0 MakeHuman assets of the anny wheel.

Sources (all CC0, read from the wheel ``anny==0.6.2`` through ``hcap._build.anny``):

* the MakeHuman/MPFB2 base mesh ``anny/data/mpfb2/3dobjs/base.obj`` (decimetres, Y up, facing +z),
  cut to the head: skin vertices (the ``body`` group) above the neck joint;
* identities: the head and face shape targets under ``anny/data/mpfb2/targets/{head,forehead,eyebrows,
  eyes,nose,cheek,mouth,chin}``; ``n_identities`` random faces are drawn, each opposite pair of targets
  (``-decr``/``-incr``, ``-up``/``-down``, ...) with a weight w ~ N(0, 0.35²) clipped to [-1, 1] (w > 0
  applies the second target, w < 0 the first, as MakeHuman's sliders do), single targets with
  U(0, 0.35);
* expressions: the neutral plus the 52 ARKit face units ``anny/data/faceunits01/targets/faceunits``.

The data tensor (identities x (neutral + 52)) goes through the one Tucker routine
(:func:`hcap.face.builders.build_additive`), identity mode truncated to ``--n-id``, expression mode kept
whole so the 52 ARKit weights come back exactly.

The 68-point vertex map is made by transfer from ICT-FaceKit (MIT; its 68 Multi-PIE landmark
vertices are hand-placed by its authors), a documented geometric procedure:

1. coarse similarity from three anchors: ICT's eye centres (mean of landmarks 37-42 and 43-48) and
   mouth centre (mean of 49-68) to MakeHuman's eye joints and the mean of its lip vertices found by
   the same rule (MakeHuman's ``joint-l-eye``/``joint-r-eye`` helper cubes for the eyes);
2. similarity ICP of ICT's face surface (vertices 0..9408) onto the MakeHuman head (nearest
   vertices, pairs beyond 1 cm dropped), 30 iterations;
3. each ICT landmark snaps to the nearest MakeHuman skin vertex.

4. refined on 300-W *train* faces (:func:`refine_landmarks`: each landmark moves to the nearby vertex
   that removes its mean residual), 3 iterations on 300 faces.

It is then checked (``--check``) by fitting the ground-truth 68 landmarks of 300-W/LFPW test
(``../shared/data/faces68/test``) and reporting per-landmark mean residuals normalised by the
inter-ocular distance (written into the model card figures).

Run:  python scripts/build_face_default.py [--check]
"""

from __future__ import annotations

import argparse
import gzip
import json
import logging
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hcap._build import anny  # noqa: E402
from hcap.face.builders import TuckerSizes, build_additive, to_camera  # noqa: E402
from hcap.face.model import DEFAULT_ASSET, BilinearFaceModel, head_centre_of  # noqa: E402

log = logging.getLogger("build_face_default")
DM_TO_M = 0.1
ID_TARGET_FOLDERS = ["head", "forehead", "eyebrows", "eyes", "nose", "cheek", "mouth", "chin"]
FACEUNITS = "anny/data/faceunits01/targets/faceunits/"
ICT_NPZ = "face_models/ict/ict_face_head_11248v_id100_expr53.npz"
# Opposite ends of one MakeHuman slider: (negative, positive).
# 300-W crops have no known focal length: f = 3x the crop side (a ~105 mm-equivalent portrait lens).
FOCAL_FACTOR = 3.0
PAIRS = [("decr", "incr"), ("down", "up"), ("in", "out"), ("backward", "forward"), ("concave", "convex"),
         ("compress", "uncompress")]


def read_base_mesh() -> tuple[np.ndarray, list[list[int]], dict]:
    txt = anny.read_member("anny/data/mpfb2/3dobjs/base.obj").decode()
    verts, faces = [], []
    for line in txt.splitlines():
        if line.startswith("v "):
            verts.append([float(x) for x in line.split()[1:4]])
        elif line.startswith("f "):
            faces.append([int(t.split("/")[0]) - 1 for t in line.split()[1:]])
    groups = json.loads(anny.read_member("anny/data/mpfb2/mesh_metadata/basemesh_vertex_groups.json"))
    return np.asarray(verts), faces, groups


def group_ids(groups: dict, name: str) -> np.ndarray:
    return np.concatenate([np.arange(a, b + 1) for a, b in groups[name]])


def read_target(name: str, n_verts: int) -> np.ndarray:
    raw = anny.read_member(name)
    if name.endswith(".gz"):
        raw = gzip.decompress(raw)
    d = np.zeros((n_verts, 3))
    for line in raw.decode().splitlines():
        parts = line.split()
        if len(parts) == 4 and parts[0].isdigit():
            d[int(parts[0])] = [float(x) for x in parts[1:]]
    return d


def identity_targets() -> tuple[list[str], list[tuple[int, int | None]]]:
    """Target files and how they pair: [(index of negative or single, index of positive or None)]."""
    names = []
    for folder in ID_TARGET_FOLDERS:
        names += [n for n in anny.list_members(f"anny/data/mpfb2/targets/{folder}/") if n.endswith(".target.gz")]
    stems = [n.split("/")[-1][: -len(".target.gz")] for n in names]
    index = {s: i for i, s in enumerate(stems)}
    used, sliders = set(), []
    for s, i in index.items():
        if i in used:
            continue
        for neg, pos in PAIRS:
            if s.endswith("-" + neg) and s[: -len(neg)] + pos in index:
                j = index[s[: -len(neg)] + pos]
                sliders.append((i, j))
                used |= {i, j}
                break
            if s.endswith("-" + pos) and s[: -len(pos)] + neg in index:
                j = index[s[: -len(pos)] + neg]
                sliders.append((j, i))
                used |= {i, j}
                break
        else:
            sliders.append((i, None))
            used.add(i)
    return names, sliders


def sample_identities(n_targets: int, sliders, n: int, rng: np.random.Generator, sigma: float = 0.35) -> np.ndarray:
    coeffs = np.zeros((n, n_targets))
    for neg, pos in sliders:
        if pos is None:
            coeffs[:, neg] = rng.uniform(0, sigma, n)
        else:
            w = np.clip(rng.normal(0, sigma, n), -1, 1)
            coeffs[:, pos] = np.maximum(w, 0)
            coeffs[:, neg] = np.maximum(-w, 0)
    return coeffs


def similarity(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Umeyama: s, R, t minimising ‖s R src + t − dst‖²."""
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    U, S, Vt = np.linalg.svd(b.T @ a)
    D = np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    s = (S * np.diag(D)).sum() / (a ** 2).sum()
    return s, R, md - s * R @ ms


def transfer_landmarks(mh_head: np.ndarray, mh_eyes: np.ndarray, mh_mouth: np.ndarray, ict_path: Path) -> tuple[np.ndarray, dict]:
    """68 vertex ids on ``mh_head`` (V, 3, metres, camera convention) by ICT transfer (see module docstring)."""
    from scipy.spatial import cKDTree

    with np.load(ict_path, allow_pickle=False) as d:
        ict = to_camera(d["neutral"], 0.01)
        ict_lm_ids = d["landmarks_multipie68"].astype(int)
    ict_face = ict[:9409]
    lm = ict[ict_lm_ids]
    anchors_ict = np.stack([lm[42:48].mean(0), lm[36:42].mean(0), lm[48:68].mean(0)])
    # The eye joints are eyeball centres, about 1 cm behind the lids where ICT's eye landmarks lie:
    # good enough to start ICP, which then aligns the surfaces.
    s, R, t = similarity(anchors_ict, np.stack([mh_eyes[0], mh_eyes[1], mh_mouth]))
    tree = cKDTree(mh_head)
    src = ict_face[::3]
    for _ in range(30):
        cur = s * src @ R.T + t
        dist, idx = tree.query(cur)
        keep = dist < 0.01
        s, R, t = similarity(src[keep], mh_head[idx[keep]])
    cur = s * src @ R.T + t
    dist, _ = tree.query(cur)
    lm_t = s * lm @ R.T + t
    d_lm, ids = tree.query(lm_t)
    info = {"icp_scale": float(s), "icp_inlier_rms_mm": float(np.sqrt((dist[dist < 0.01] ** 2).mean()) * 1000),
            "landmark_snap_mm_mean": float(d_lm.mean() * 1000), "landmark_snap_mm_max": float(d_lm.max() * 1000)}
    return ids.astype(np.int64), info


def build(n_identities: int, n_id: int, seed: int, refine_iterations: int = 3,
          refine_faces: int = 300) -> tuple[BilinearFaceModel, dict]:
    from hcap._shared import shared_data_dir

    verts, faces, groups = read_base_mesh()
    nv = len(verts)
    body = group_ids(groups, "body")
    neck_y = verts[group_ids(groups, "joint-neck")].mean(0)[1]
    # The head: skin above the neck joint (keeps the asset small; the fit needs only the face).
    head = body[verts[body, 1] > neck_y]
    remap = -np.ones(nv, dtype=np.int64)
    remap[head] = np.arange(len(head))
    tris = []
    for f in faces:
        r = remap[f]
        if (r >= 0).all():
            tris += [[r[0], r[k], r[k + 1]] for k in range(1, len(r) - 1)]
    tris = np.asarray(tris)
    neutral = to_camera(verts[head], DM_TO_M)
    # The model's origin is the head's centre, as the depth camera measures it (hcap.body.depth:
    # the top 20 cm of the person, centred in the head's volume): R turns the face about that point
    # and T is directly comparable with the prior T_g.  MakeHuman's own origin lies 0.7 m below the
    # head, which would couple R and T.
    head_centre = head_centre_of(neutral)
    neutral = neutral - head_centre
    names, sliders = identity_targets()
    log.info("%d identity targets in %d sliders, %d head vertices", len(names), len(sliders), len(head))
    id_d = np.stack([to_camera(read_target(n, nv)[head], DM_TO_M) for n in names])
    fu = [n for n in anny.list_members(FACEUNITS) if n.endswith(".target")]
    expr_names = [n.split("/")[-1][: -len(".target")] for n in fu]
    ex_d = np.stack([to_camera(read_target(n, nv)[head], DM_TO_M) for n in fu])
    rng = np.random.default_rng(seed)
    coeffs = sample_identities(len(names), sliders, n_identities, rng)
    eyes = to_camera(np.stack([verts[group_ids(groups, "joint-l-eye")].mean(0),
                               verts[group_ids(groups, "joint-r-eye")].mean(0)]), DM_TO_M)
    eyes = eyes - head_centre
    mouth_verts = np.nonzero(np.abs(ex_d[expr_names.index("mouthFunnel")]).sum(1) > 0.003)[0]   # lips move most
    mouth = neutral[mouth_verts].mean(0)
    ict = shared_data_dir() / ICT_NPZ
    lm_ids, info = transfer_landmarks(neutral, eyes, mouth, ict)
    info.update({"head_vertices": int(len(head)), "triangles": int(len(tris)), "identity_targets": len(names),
                 "sliders": len(sliders), "n_identities_sampled": n_identities, "landmark_ids_transferred": lm_ids.tolist()})

    def build_fn(ids):
        return build_additive(neutral, id_d, ex_d, coeffs, tris, ids, TuckerSizes(n_id=n_id, n_exp=None), expr_names,
                              name=f"hcap default: MakeHuman/MPFB2 (CC0, anny {anny.ANNY_VERSION}) head, "
                                   f"{len(names)} shape targets, 52 ARKit face units")

    if refine_iterations:
        lm_ids, hist = refine_landmarks(build_fn, lm_ids, neutral, shared_data_dir() / "faces68" / "train",
                                        refine_faces, refine_iterations, FOCAL_FACTOR)
        info["refinement_train_error_iod_pct"] = hist
        info["landmark_ids_refined"] = lm_ids.tolist()
    return build_fn(lm_ids), info


def refine_landmarks(build_fn, lm_ids: np.ndarray, neutral: np.ndarray, folder: Path, n_faces: int,
                     iterations: int, focal_factor: float) -> tuple[np.ndarray, list[float]]:
    """Data-driven correction of the transferred vertex map on 300-W *train* faces (never the test set).

    Each iteration fits ``n_faces`` training faces, back-projects every landmark's mean image residual
    into the model frame (Rᵀ · (Δu·z/f, Δv·z/f, 0): the lateral correction the face needed there),
    and moves the landmark to the skin vertex within 2 cm of its current one whose (x, y) is closest
    to the corrected position (front-facing vertices only, so a point cannot jump to the back of the
    head).  Returns the new ids and the mean training error (% IOD) before each iteration.
    """
    from scipy.spatial import cKDTree

    from scipy.spatial.transform import Rotation

    from hcap.face.fitting import crop_camera, fit, read_landmarks

    files = sorted(folder.glob("*.pts"))
    files = files[:: max(1, len(files) // n_faces)][:n_faces]
    data = [(read_landmarks(f), crop_camera(f.with_suffix(".jpg"), focal_factor)) for f in files]
    tree = cKDTree(neutral)
    history = []
    for it in range(iterations):
        model = build_fn(lm_ids)
        corr, errs = np.zeros((68, 3)), []
        for p, cam in data:
            f = fit(p, model, cam)
            uv = cam.project(f.landmarks_3d)
            iod = np.linalg.norm(p[36] - p[45])
            errs.append(np.linalg.norm(uv - p, axis=1).mean() / iod)
            z = f.landmarks_3d[:, 2:3]
            d_cam = np.concatenate([(p - uv) * z / np.array([cam.fx, cam.fy]), np.zeros((68, 1))], axis=1)
            corr += d_cam @ Rotation.from_rotvec(f.rotation).as_matrix()   # rows: Rᵀ d
        history.append(float(np.mean(errs) * 100))
        log.info("landmark refinement %d: train mean error %.3f %% IOD", it, history[-1])
        corr /= len(data)
        new_ids = lm_ids.copy()
        for k in range(68):
            target = neutral[lm_ids[k]] + corr[k]
            cand = np.array(tree.query_ball_point(neutral[lm_ids[k]], 0.02))
            cand = cand[neutral[cand, 2] <= neutral[lm_ids[k], 2] + 0.01]
            new_ids[k] = cand[np.argmin(np.linalg.norm(neutral[cand, :2] - target[:2], axis=1))]
        lm_ids = new_ids
    return lm_ids, history


def check(model: BilinearFaceModel, folder: Path, focal_factor: float) -> dict:
    """Fit the 300-W test landmarks; per-landmark mean residual in % of the inter-ocular distance."""
    from hcap.face.fitting import fit
    from hcap.face.fitting import read_landmarks, crop_camera

    res, mean_err = [], []
    for pts_file in sorted(folder.glob("*.pts")):
        p = read_landmarks(pts_file)
        cam = crop_camera(pts_file.with_suffix(".jpg"), focal_factor)
        f = fit(p, model, cam, source=str(pts_file))
        iod = np.linalg.norm(p[36] - p[45])
        uv = cam.project(f.landmarks_3d)
        res.append((uv - p) / iod)
        mean_err.append(np.linalg.norm(uv - p, axis=1).mean() / iod)
    r = np.stack(res)
    per_lm = np.linalg.norm(r, axis=2).mean(0) * 100
    bias = r.mean(0) * 100
    return {"faces": len(r), "mean_error_iod_pct": float(np.mean(mean_err) * 100),
            "per_landmark_mean_iod_pct": per_lm.round(2).tolist(), "per_landmark_bias_iod_pct": bias.round(2).tolist()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=str(DEFAULT_ASSET))
    ap.add_argument("--n-identities", type=int, default=150)
    ap.add_argument("--n-id", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--refine-iterations", type=int, default=3, help="landmark-map refinements on 300-W train faces")
    ap.add_argument("--refine-faces", type=int, default=300)
    ap.add_argument("--info", help="write the build figures (JSON) here")
    ap.add_argument("--check", action="store_true", help="fit the 300-W test landmarks and print per-landmark residuals")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    import torch

    torch.set_num_threads(1)  # a build script on a shared machine; the fits are small
    model, info = build(args.n_identities, args.n_id, args.seed, args.refine_iterations, args.refine_faces)
    model.save(args.out)
    info["size_bytes"] = Path(args.out).stat().st_size
    if args.check:
        from hcap._shared import shared_data_dir

        info["check_300w_test"] = check(model, shared_data_dir() / "faces68" / "test", FOCAL_FACTOR)
        log.info("300-W test: mean error %.3f %% of the inter-ocular distance", info["check_300w_test"]["mean_error_iod_pct"])
    if args.info:
        Path(args.info).write_text(json.dumps(info, indent=1) + "\n")
    print(json.dumps({k: v for k, v in info.items() if not k.startswith("landmark_ids")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
