"""``hcap demo``: simulate a session, capture it, and compare every stage with the truth.

The figures (``summary.json``):

* ``sync_error_frames``: mean |estimated − true| face-camera time of the Kinect frames, in Kinect frames;
* ``calib_baseline_error_mm``: distance between the estimated and true colour->depth translation;
* ``landmark_nme``: mean landmark error over frames with landmarks, over the inter-ocular distance
  (outer eye corners, 300-W's convention; a fraction, not percent);
* ``face_vertex_error_mm``: mean distance of the fitted face mesh's vertices to the true ones
  (colour-camera space, frames with a face fit);
* ``head_rot_error_deg_merged`` / ``head_rot_error_deg_body_only``: mean angle between the true head
  joint rotation and the merged one / the body fit's own;
* ``face_z_error_mm_depth_prior`` / ``face_z_error_mm_color_only``: mean |z| error of the face's head
  centre in the colour camera with the depth translation prior / from colour alone (the method's claim:
  the depth prior fixes the depth a long-focus view cannot see);
* ``expression_mae``: mean |estimated − true| blendshape weight over all channels and frames of
  ``expressions.csv`` (the truth of the face frame each Kinect frame took its face from);
* ``expression_active_r``: mean Pearson r over the channels that move in the truth (a channel the
  capture holds constant counts r = 0);
* ``expression_inactive_mean``: mean weight on the channels that are 0 in the truth for the whole take;
* ``expression_jitter_ratio``: mean frame-to-frame change of the weights over the truth's;
* ``body_mpjpe_mm``: mean per-joint position error of the merged body (the body mode capture runs
  by default, the offline tracker); ``body_mpjpe_mm_live``: the same of a second capture of the session
  with ``--realtime`` (the live tracker), in ``capture_live``;
* ``fps_total``: Kinect frames over the wall time of the whole capture (sync, calibration, exports included).
"""

from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from hcap.body.model import SkinnedBody
from hcap.capture import CaptureConfig, capture
from hcap.capture.landmark_file import write_landmark_track
from hcap.face.model import BilinearFaceModel
from hcap.io.arrays import read_npz
from hcap.io.atomic import write_text_atomic
from hcap.merge import rotation_error_deg
from hcap.outputs.report import truth_from_simulation, write_report
from hcap.synthetic.session import SimConfig, simulate

log = logging.getLogger(__name__)

SUMMARY_KEYS = ("sync_error_frames", "calib_baseline_error_mm", "landmark_nme", "face_vertex_error_mm",
                "head_rot_error_deg_merged", "head_rot_error_deg_merged_median", "head_rot_error_deg_body_only",
                "face_z_error_mm_depth_prior", "face_z_error_mm_color_only", "expression_mae",
                "expression_active_r", "expression_inactive_mean", "expression_jitter_ratio", "body_mpjpe_mm",
                "body_mpjpe_mm_live", "fps_total")
#: A truth channel whose weight never exceeds this is "inactive" (0 for the whole take).
ACTIVE_THRESHOLD = 1e-3


def expression_figures(estimate: np.ndarray, truth: np.ndarray) -> dict:
    """The expression figures of blendshape weights ``estimate`` against ``truth`` (frames, channels).

    Example:
        >>> t = np.zeros((4, 3)); t[:, 0] = [0, 0.5, 1, 0.5]
        >>> f = expression_figures(t * 0.5, t)
        >>> round(f["expression_active_r"], 6), f["expression_inactive_mean"], round(f["expression_jitter_ratio"], 6)
        (1.0, 0.0, 0.5)
    """
    est, tru = np.asarray(estimate, np.float64), np.asarray(truth, np.float64)
    if est.shape != tru.shape or est.ndim != 2 or len(est) < 2:
        raise ValueError(f"need two (frames >= 2, channels) arrays of one shape, got {est.shape} and {tru.shape}")
    active = tru.max(0) > ACTIVE_THRESHOLD
    rs = []
    for j in np.flatnonzero(active):
        e, g = est[:, j] - est[:, j].mean(), tru[:, j] - tru[:, j].mean()
        den = float(np.sqrt((e @ e) * (g @ g)))
        rs.append(float(e @ g) / den if den > 0 else 0.0)
    jit_t = float(np.abs(np.diff(tru, axis=0)).mean())
    return {
        "expression_mae": float(np.abs(est - tru).mean()),
        "expression_active_r": float(np.mean(rs)) if rs else float("nan"),
        "expression_inactive_mean": float(est[:, ~active].mean()) if (~active).any() else 0.0,
        "expression_jitter_ratio": float(np.abs(np.diff(est, axis=0)).mean()) / jit_t if jit_t > 0 else float("nan"),
        "expression_active_channels": int(active.sum()),
        "expression_channel_r": {str(j): r for j, r in zip(np.flatnonzero(active).tolist(), rs)},
    }


def _face_vertices(model, w_id, w_exp, R, T) -> np.ndarray:
    """(N, V, 3) face meshes in camera space of weights (N, ...) and poses R (N, 3, 3), T (N, 3)."""
    n = len(w_exp)
    wid = torch.as_tensor(np.asarray(w_id, np.float32)).reshape(-1, model.n_id).expand(n, -1)
    with torch.no_grad():
        V = model(wid, torch.as_tensor(np.asarray(w_exp, np.float32))).double().numpy()
    return np.einsum("nij,nvj->nvi", R, V) + T[:, None, :]


def evaluate(session_dir: str | os.PathLike, capture_dir: str | os.PathLike, face_model=None) -> dict:
    """Compare a capture of a simulated session with its ``truth.npz``; returns the figures."""
    sdir, cdir = Path(session_dir), Path(capture_dir)
    t = read_npz(sdir / "truth.npz", "a simulated session's ground truth")
    p = read_npz(cdir / "params.npz", "a capture's parameters")
    summary_cap = json.loads((cdir / "summary.json").read_text())
    model = face_model if face_model is not None else BilinearFaceModel.load("default")
    F = len(p["times_s"])
    fps_k = float(t["fps_kinect"])
    fps_f = float(t["fps_face"])
    out: dict = {}

    # Sync: where the estimated map puts the Kinect frames in face time, against the truth.
    rate_t, off_t = float(t["sync_rate"]), float(t["sync_offset_s"])
    t_k = p["times_s"]
    true_face_t = (t_k - off_t) / rate_t
    rate_e, off_e = float(summary_cap["sync_rate"]), float(summary_cap["sync_offset_s"])
    est_face_t = (t_k - off_e) / rate_e
    out["sync_error_frames"] = float(np.mean(np.abs(est_face_t - true_face_t)) * fps_k)

    M_e, M_t = p["depth_from_color"], t["depth_from_color"]
    out["calib_baseline_error_mm"] = float(np.linalg.norm(M_e[:3, 3] - M_t[:3, 3]) * 1000)
    out["calib_rotation_error_deg"] = float(rotation_error_deg(M_e[None, :3, :3], M_t[None, :3, :3])[0])

    # Landmarks against the truth of the face frame they were detected in.
    fidx = p["face_frame"]
    have = (~p["landmarks_lost"]) & (fidx >= 0) & (fidx < len(t["landmarks_2d"]))
    gt = t["landmarks_2d"][fidx[have]]
    det = p["landmarks"][have]
    iod = np.linalg.norm(gt[:, 36] - gt[:, 45], axis=1)
    nme = np.linalg.norm(det - gt, axis=2).mean(1) / iod
    out["landmark_nme"] = float(np.mean(nme)) if have.any() else float("nan")
    out["landmark_nme_median"] = float(np.median(nme)) if have.any() else float("nan")
    out["landmark_frames"] = int(have.sum())

    # Face fit: mesh and head-centre depth against the truth at the same face frame.
    fit_ok = (~p["face_lost"]) & (fidx >= 0) & (fidx < len(t["face_R"]))
    fi = fidx[fit_ok]
    R_e = Rotation.from_rotvec(p["face_R"][fit_ok]).as_matrix()
    T_e = p["face_T"][fit_ok]
    R_t, T_t = t["face_R"][fi], t["face_T"][fi]
    if fit_ok.any():
        V_e = _face_vertices(model, p["w_id"], p["w_exp"][fit_ok], R_e, T_e)
        V_t = _face_vertices(model, t["w_id"], t["w_exp"][fi], R_t, T_t)
        out["face_vertex_error_mm"] = float(np.linalg.norm(V_e - V_t, axis=2).mean() * 1000)
        c = model.head_centre()
        z_t = (R_t @ c + T_t)[:, 2]
        out["face_z_error_mm_depth_prior"] = float(np.mean(np.abs((R_e @ c + T_e)[:, 2] - z_t)) * 1000)
        if "face_T_color_only" in p:
            ok_c = p["face_ok_color_only"][fit_ok]
            Rc = Rotation.from_rotvec(p["face_R_color_only"][fit_ok][ok_c]).as_matrix()
            Tc = p["face_T_color_only"][fit_ok][ok_c]
            out["face_z_error_mm_color_only"] = float(np.mean(np.abs((Rc @ c + Tc)[:, 2] - z_t[ok_c])) * 1000) \
                if ok_c.any() else float("nan")
        else:
            out["face_z_error_mm_color_only"] = float("nan")
    else:
        out.update(face_vertex_error_mm=float("nan"), face_z_error_mm_depth_prior=float("nan"),
                   face_z_error_mm_color_only=float("nan"))
    out["face_fit_frames"] = int(fit_ok.sum())

    # Head rotation and body joints against the truth of the Kinect frame.
    G_t = t["head_global_depth"][:F]
    err_merged = rotation_error_deg(p["head_global_depth"], G_t)
    out["head_rot_error_deg_merged"] = float(err_merged.mean())
    out["head_rot_error_deg_merged_median"] = float(np.median(err_merged))
    out["head_rot_error_deg_body_only"] = float(rotation_error_deg(p["head_global_depth_body"], G_t).mean())

    body = SkinnedBody.load("default")
    with torch.no_grad():
        J = body(torch.from_numpy(p["q_depth"]).float()).joints.double().numpy()
    out["body_mpjpe_mm"] = float(np.linalg.norm(J - t["joints_depth"][:F], axis=2).mean() * 1000)

    # Expressions as the user receives them (expressions.csv = params' blendshapes, lost frames
    # interpolated), against the truth of the face frame each Kinect frame used.
    use = (fidx >= 0) & (fidx < len(t["blendshapes"]))
    if use.sum() >= 2:
        ex = expression_figures(p["blendshapes"][use], t["blendshapes"][fidx[use]])
        names = [str(n) for n in t["expression_names"]]
        ex["expression_channel_r"] = {names[int(j)]: r for j, r in ex["expression_channel_r"].items()}
        out.update(ex)
    else:
        out.update(expression_mae=float("nan"), expression_active_r=float("nan"),
                   expression_inactive_mean=float("nan"), expression_jitter_ratio=float("nan"))
    out["fps_total"] = float(summary_cap["fps_total"])
    out["frames"] = F
    out["face_lost_frames"] = int(p["face_lost"].sum())
    out["body_lost_frames"] = int(p["body_lost"].sum())
    del fps_f
    return out


#: Standard deviation (px) of the noise added to the true landmarks of ``--landmarks truth``.
TRUTH_LANDMARK_NOISE_PX = 1.0


def write_truth_landmarks(session_dir: str | os.PathLike, path: str | os.PathLike, noise_px: float = TRUTH_LANDMARK_NOISE_PX,
                          seed: int = 0) -> Path:
    """The session's true 2D landmarks plus Gaussian noise of ``noise_px`` as a points JSON that
    ``hcap capture --landmarks`` reads (frames where the face is not wholly in view have none)."""
    t = read_npz(Path(session_dir) / "truth.npz", "a simulated session's ground truth")
    lm = t["landmarks_2d"] + np.random.default_rng(seed).normal(0.0, noise_px, t["landmarks_2d"].shape)
    lm[~t["face_visible"]] = np.nan
    write_landmark_track(path, lm, source=f"truth.npz landmarks_2d + N(0, {noise_px} px)")
    return Path(path)


def run_demo(out: str | os.PathLike = "hcap_demo", seconds: float = 3.0, motion: str | None = None,
             progress: bool = True, face_model: str = "default", landmarks: str = "detector") -> dict:
    """Simulate ``out/session``, capture it into ``out/capture``, evaluate; writes ``out/summary.json``.

    ``landmarks``: "detector" (capture's own) or "truth" (the true 2D landmarks with 1 px noise, through
    ``--landmarks``: the same figures without the detector's error, so the solver's share is told apart).
    """
    if landmarks not in ("detector", "truth"):
        raise ValueError(f"landmarks must be 'detector' or 'truth', got {landmarks!r}")
    t0 = time.perf_counter()
    out = Path(out)
    model = BilinearFaceModel.load(face_model)
    simulate(out / "session", SimConfig(seconds=seconds), motion=motion, face=model, progress=progress)
    t_sim = time.perf_counter() - t0
    lm_file = str(write_truth_landmarks(out / "session", out / "landmarks_truth.json")) if landmarks == "truth" else ""
    capture(out / "session", out / "capture",
            CaptureConfig(face_model=face_model, compare_color_only=True, landmarks_file=lm_file),
            resume=False, progress=progress)
    figures = evaluate(out / "session", out / "capture", model)
    figures["landmarks"] = landmarks
    # The report again, with the truth drawn beside the estimates.

    world = read_npz(out / "capture" / "params.npz", "a capture's parameters")["world_from_camera"]
    write_report(out / "capture", truth=truth_from_simulation(out / "session" / "truth.npz", SkinnedBody.load("default"), world))
    # The live body tracker (capture --realtime) on the same session, for its body error.
    capture(out / "session", out / "capture_live",
            CaptureConfig(face_model=face_model, landmarks_file=lm_file, realtime=True, overlays=False),
            resume=False, progress=progress)
    figures["body_mpjpe_mm_live"] = evaluate(out / "session", out / "capture_live", model)["body_mpjpe_mm"]
    figures["seconds_simulate"] = t_sim
    figures["seconds_demo"] = time.perf_counter() - t0
    summary = {k: figures[k] for k in SUMMARY_KEYS}
    summary["details"] = {k: v for k, v in figures.items() if k not in SUMMARY_KEYS}
    write_text_atomic(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    return summary
