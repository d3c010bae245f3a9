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
from hcap.outputs import face_morphs, write_capture_bvh, write_expressions_csv, write_glb, write_report
from hcap.outputs.render import shade_mesh
from hcap.outputs.report import OVERLAY_LABELS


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
    """``face_overlay.webm`` (the fitted face model shaded over the face video, landmarks green) and
    ``depth_overlay.webm`` (the body model shaded over the depth, the head centre red); VP8 WebM,
    which browsers play.  Returns (label -> file name, label -> middle-frame still)."""
    F = len(params["times_s"])
    stills = {}
    faces = FaceFrames(face_src)  # a reader from the start
    size_c = cam_c.size
    vid_f = AtomicVideoWriter(out / "face_overlay.webm", fps, size_c, 90)
    wid = torch.from_numpy(np.asarray(params["w_id"], np.float32))[None]
    R = Rotation.from_rotvec(params["face_R"]).as_matrix()
    with torch.no_grad():
        V = face_model(wid.expand(F, -1), torch.from_numpy(params["w_exp"]).float()).double().numpy()
    tris = face_model.triangles.numpy()
    for k in range(F):
        img = faces.get(int(params["face_frame"][k])) if params["face_frame"][k] >= 0 else None
        img = np.zeros((size_c[1], size_c[0], 3), np.uint8) if img is None else np.ascontiguousarray(img)
        if img.ndim == 2:
            img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        colour = (60, 60, 230) if not params["face_lost"][k] else (0, 165, 255)
        img = shade_mesh(img, V[k] @ R[k].T + params["face_T"][k], tris, cam_c, colour, alpha=0.45)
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
    vid_d = AtomicVideoWriter(out / "depth_overlay.webm", fps, size_d, 90)
    with torch.no_grad():
        Vb = body(torch.from_numpy(params["q_depth"]).float()).vertices.double().numpy()
    btris = body.faces.numpy()
    for k in range(F):
        raw = depth_src.read(k)
        g = np.where(raw > 0, 255 * (1 - np.clip(raw / max(float(raw.max()), 1e-6), 0, 1)), 0).astype(np.uint8)
        img = cv2.cvtColor(g, cv2.COLOR_GRAY2BGR)
        colour = (230, 150, 40) if not params["body_lost"][k] else (0, 165, 255)
        img = shade_mesh(img, Vb[k], btris, cam_d, colour, alpha=0.5)
        if np.all(np.isfinite(params["P_depth"][k])):
            x, y = cam_d.project(params["P_depth"][k][None])[0].astype(int)
            cv2.circle(img, (int(x), int(y)), 3, (0, 0, 255), -1)
        vid_d.write(img)
        if k == F // 2:
            stills["body model on depth (middle frame)"] = img.copy()
    vid_d.close()

    return {OVERLAY_LABELS[n]: n for n in ("face_overlay.webm", "depth_overlay.webm")}, stills


def write_take_report(out: Path, title: str, summary: dict, params: dict, face_ok: np.ndarray, body_ok: np.ndarray,
                      timer, videos: dict, stills: dict) -> None:
    """``report.html`` of a take, from the files just written into ``out`` (:func:`hcap.outputs.report.write_report`)."""
    del summary, params, face_ok, body_ok, timer, stills  # the report reads them back from the folder
    write_report(out, title=title, videos=videos)
