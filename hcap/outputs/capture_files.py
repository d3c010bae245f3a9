"""What ``hcap capture`` writes besides the per-format files: ``frames.csv`` (the per-frame flags),
the overlay videos, and all the take's outputs assembled (:func:`write_capture_outputs`)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch
from scipy.spatial.transform import Rotation

from hcap.camera import Camera
from hcap.io.frames import FaceFrames
from hcap.io import save_npz_atomic
from hcap.io.atomic import write_text_atomic
from hcap.io.video import AtomicVideoWriter
from hcap.outputs import ReportData, face_morphs, write_capture_bvh, write_expressions_csv, write_glb, write_report


def write_frames_csv(path: Path, times, face_frame, face_lost, body_lost, lm_lost) -> None:
    """``frames.csv``: a row a depth frame, its time, face frame and what was lost (interpolated)."""
    rows = ["frame,time_s,face_frame,face_lost,body_lost,landmarks_lost,interpolated"]
    for k in range(len(times)):
        rows.append(f"{k},{times[k]:.6f},{int(face_frame[k])},{int(face_lost[k])},{int(body_lost[k])},{int(lm_lost[k])},"
                    f"{int(face_lost[k] or body_lost[k])}")
    write_text_atomic(path, "\n".join(rows) + "\n")


def write_capture_files(out: Path, body, face_model, params: dict, fps: float) -> None:
    """``params.npz``, ``capture.bvh``, ``expressions.csv``, ``frames.csv`` and ``capture.glb`` of a
    take from its parameters (:func:`hcap.capture.capture`'s ``params``)."""
    times = params["times_s"] - params["times_s"][0]
    save_npz_atomic(out / "params.npz", **params)
    write_capture_bvh(out / "capture.bvh", body, params["q_world"], fps)
    write_expressions_csv(out / "expressions.csv", times, params["blendshapes"], face_model.expression_names or [],
                          Rotation.from_rotvec(params["face_R"]).as_matrix(), fps)
    write_frames_csv(out / "frames.csv", times, params["face_frame"], params["face_lost"], params["body_lost"],
                     params["landmarks_lost"])
    morphs = (face_morphs(face_model, params["w_id"], params["blendshapes"], params["face_in_head"])
              if face_model.expression_names else None)
    write_glb(out / "capture.glb", body, params["q_world"], fps, morphs)


def write_overlays(out: Path, body, face_model, params: dict, face_src, depth_src, cam_c: Camera,
                    cam_d: Camera, fps: float):
    """face_overlay.avi (landmarks green, fitted model red) and depth_overlay.avi (body model on depth)."""
    F = len(params["times_s"])
    stills = {}
    faces = FaceFrames(face_src)  # a reader from the start
    size_c = cam_c.size
    vid_f = AtomicVideoWriter(out / "face_overlay.avi", fps, size_c, 90)
    wid = torch.from_numpy(np.asarray(params["w_id"], np.float32))[None]
    R = Rotation.from_rotvec(params["face_R"]).as_matrix()
    with torch.no_grad():
        V = face_model(wid.expand(F, -1), torch.from_numpy(params["w_exp"]).float()).double().numpy()
    sub = np.arange(0, V.shape[1], max(1, V.shape[1] // 600))
    for k in range(F):
        img = faces.get(int(params["face_frame"][k])) if params["face_frame"][k] >= 0 else None
        img = np.zeros((size_c[1], size_c[0], 3), np.uint8) if img is None else np.ascontiguousarray(img)
        if img.ndim == 2:
            img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        P = V[k, sub] @ R[k].T + params["face_T"][k]
        uv = cam_c.project(P[P[:, 2] > 0])
        colour = (0, 0, 255) if not params["face_lost"][k] else (0, 165, 255)
        for x, y in uv.astype(int):
            if 0 <= x < size_c[0] and 0 <= y < size_c[1]:
                img[y, x] = colour
        if not params["landmarks_lost"][k]:
            for x, y in params["landmarks"][k].astype(int):
                cv2.circle(img, (int(x), int(y)), 2, (0, 255, 0), -1)
        if params["face_lost"][k]:
            cv2.putText(img, "face lost (interpolated)", (10, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 165, 255), 1)
        vid_f.write(img)
        if k == F // 2:
            stills["face overlay (middle frame)"] = img.copy()
    vid_f.close()
    size_d = cam_d.size
    vid_d = AtomicVideoWriter(out / "depth_overlay.avi", fps, size_d, 90)
    with torch.no_grad():
        Vb = body(torch.from_numpy(params["q_depth"]).float()).vertices.double().numpy()
    for k in range(F):
        raw = depth_src.read(k)
        g = np.where(raw > 0, 255 * (1 - np.clip(raw / max(float(raw.max()), 1e-6), 0, 1)), 0).astype(np.uint8)
        img = cv2.cvtColor(g, cv2.COLOR_GRAY2BGR)
        uv = cam_d.project(Vb[k][Vb[k][:, 2] > 0])
        colour = (255, 160, 0) if not params["body_lost"][k] else (0, 165, 255)
        for x, y in uv.astype(int)[::2]:
            if 0 <= x < size_d[0] and 0 <= y < size_d[1]:
                img[y, x] = colour
        if np.all(np.isfinite(params["P_depth"][k])):
            x, y = cam_d.project(params["P_depth"][k][None])[0].astype(int)
            cv2.circle(img, (int(x), int(y)), 3, (0, 0, 255), -1)
        vid_d.write(img)
        if k == F // 2:
            stills["body model on depth (middle frame)"] = img.copy()
    vid_d.close()
    return {"face: landmarks (green) and fitted model (red)": "face_overlay.avi",
            "depth: body model (blue) and head centre (red)": "depth_overlay.avi"}, stills


def write_take_report(out: Path, title: str, summary: dict, params: dict, face_ok: np.ndarray, body_ok: np.ndarray,
                      timer, videos: dict, stills: dict) -> None:
    """``report.html`` of a take: its summary, the fits' residuals over time, the stages' seconds,
    the sync plot and the overlays."""
    times = params["times_s"] - params["times_s"][0]
    report = ReportData(
        title=title, summary={k: v for k, v in summary.items() if not isinstance(v, dict)},
        times_s=times, face_rmse_px=np.where(face_ok, params["face_rmse_px"], np.nan),
        body_icp_mm=np.where(body_ok, params["body_icp_rms_m"] * 1000, np.nan), face_lost=params["face_lost"],
        body_lost=params["body_lost"], stage_seconds=timer.seconds,
        sync_png=(out / "sync.png") if (out / "sync.png").is_file() else None, videos=videos, stills=stills)
    write_report(out / "report.html", report)
