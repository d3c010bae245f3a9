"""``report.html``: one page a person reads after a capture, built from the capture's own files.

:func:`write_report` reads ``params.npz``, ``summary.json``, ``rig.json``, ``sync.png`` and
``capture.glb`` from the output folder (so it can be rebuilt, e.g. with the truth of a simulated
session, without capturing again) and writes one self-contained page: the key figures with their
units, the calibration, the sync plot, curves of what the take exports (the largest blendshapes, the
head's yaw/pitch/roll, the hands' and feet's heights; the truth dashed where given), the fits'
residuals, the feet's floor contact, the time per stage, the overlay videos (VP8 WebM, which
Chromium plays) and a turning 3D view of ``capture.glb`` (three.js embedded: no network).
"""

from __future__ import annotations

import base64
import html
import io
import json
import os
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from hcap.body.model import SkinnedBody
from hcap.io.arrays import read_npz
from hcap.io.atomic import write_text_atomic
from hcap.outputs.viewer import import_map, viewer_block

#: summary.json key -> (label, unit, scale, format)
FIGURES = {
    "frames": ("frames", "", 1, "{:.0f}"),
    "fps_kinect": ("depth camera frame rate", "frames/s", 1, "{:.3f}"),
    "face_lost_frames": ("frames without a face fit (interpolated)", "frames", 1, "{:.0f}"),
    "body_lost_frames": ("frames without a person (interpolated)", "frames", 1, "{:.0f}"),
    "landmark_lost_frames": ("frames without landmarks", "frames", 1, "{:.0f}"),
    "sync_offset_s": ("clock offset, t_kinect = rate · t_face + offset", "ms", 1000, "{:.2f}"),
    "sync_rate": ("clock rate − 1", "ppm", None, "{:.1f}"),
    "face_rmse_px_median": ("face fit reprojection RMSE, median", "px", 1, "{:.2f}"),
    "seconds_total": ("capture wall time", "s", 1, "{:.1f}"),
    "fps_total": ("capture speed, whole run", "frames/s", 1, "{:.2f}"),
    "fps_per_frame_stages": ("capture speed, per-frame stages", "frames/s", 1, "{:.2f}"),
}
JOINT_CURVES = ("LeftHand", "RightHand", "LeftToeBase", "RightToeBase", "Head")
OVERLAY_LABELS = {"face_overlay.webm": "face: the fitted model (red, shaded) and the landmarks (green)",
                  "depth_overlay.webm": "depth: the body model (blue, shaded) and the head centre (red)"}


def _figure():
    import matplotlib  # pyplot after choosing Agg, here: importing hcap never sets the backend

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    _figure().close(fig)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _img(b64: str, alt: str) -> str:
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{b64}" style="max-width:100%">'


def _table(rows: list[tuple[str, str, str]]) -> str:
    body = "".join(f"<tr><td>{html.escape(a)}</td><td style='text-align:right'>{html.escape(b)}</td>"
                   f"<td>{html.escape(c)}</td></tr>" for a, b, c in rows)
    return f"<table><tr><th>figure</th><th>value</th><th>unit</th></tr>{body}</table>"


def summary_rows(summary: dict) -> list[tuple[str, str, str]]:
    """(label, value, unit) of summary.json's figures.

    Example:
        >>> summary_rows({"sync_rate": 0.999986715751, "sync_offset_s": -0.3999})
        [('clock offset, t_kinect = rate · t_face + offset', '-399.90', 'ms'), ('clock rate − 1', '-13.3', 'ppm')]
    """
    rows = []
    for key, (label, unit, scale, fmt) in FIGURES.items():
        if key not in summary or summary[key] is None:
            continue
        v = float(summary[key])
        v = (v - 1.0) * 1e6 if scale is None else v * scale
        rows.append((label, fmt.format(v), unit))
    return rows


def calibration_rows(rig: dict | None, info: dict | None) -> list[tuple[str, str, str]]:
    """(label, value, unit) of the rig: intrinsics, stereo residual, baseline, the views used."""
    rows = []
    if rig:
        for cam in ("color", "depth"):
            c = rig.get(cam)
            if not c:
                continue
            K = np.asarray(c["K"], dtype=float)
            rows += [(f"{cam} camera image size", f"{c['size'][0]} × {c['size'][1]}", "px"),
                     (f"{cam} focal length fx, fy", f"{K[0, 0]:.1f}, {K[1, 1]:.1f}", "px"),
                     (f"{cam} principal point cx, cy", f"{K[0, 2]:.1f}, {K[1, 2]:.1f}", "px")]
            if c.get("rms_px") is not None:
                rows.append((f"{cam} calibration RMS", f"{float(c['rms_px']):.3f}", "px"))
        M = np.asarray(rig.get("depth_from_color", np.eye(4)), dtype=float)
        ang = np.degrees(np.arccos(np.clip((np.trace(M[:3, :3]) - 1) / 2, -1, 1)))
        rows += [("colour → depth translation |t|", f"{np.linalg.norm(M[:3, 3]) * 1000:.1f}", "mm"),
                 ("colour → depth rotation", f"{ang:.2f}", "degrees")]
        if rig.get("stereo_rms_px") is not None:
            rows.append(("stereo reprojection RMS", f"{float(rig['stereo_rms_px']):.3f}", "px"))
    if info:
        if "views" in info:
            rows.append(("chessboard views used", str(info["views"]), "pairs"))
        if info.get("dropped"):
            rows.append(("views dropped as outliers", ", ".join(map(str, info["dropped"])), ""))
        if "source" in info:
            rows.append(("rig from", str(info["source"]), ""))
    return rows


def _lost_spans(ax, t, lost) -> None:
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
    for x in t[np.asarray(lost, bool)]:
        ax.axvspan(x - dt / 2, x + dt / 2, color="red", alpha=0.12, lw=0)


def blendshape_plot(t, weights, names, lost, truth=None, top: int = 8) -> str:
    """Small multiples of the ``top`` blendshapes that move most over the take (the truth's when
    given), the estimate solid and the truth dashed."""
    plt = _figure()
    ref = truth if truth is not None else weights
    order = np.argsort(-np.nanstd(ref, axis=0))[:top]
    fig, axes = plt.subplots(2, (top + 1) // 2, figsize=(11, 3.8), sharex=True, sharey=True)
    for ax, e in zip(axes.ravel(), order):
        ax.plot(t, weights[:, e], lw=1.2, label="capture")
        if truth is not None:
            ax.plot(t, truth[:, e], lw=1.0, ls="--", color="k", label="truth")
        _lost_spans(ax, t, lost)
        ax.set_title(names[e], fontsize=8)
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("weight (0-1)")
    axes[1, 0].set_xlabel("time (s)")
    if truth is not None:
        axes[0, 0].legend(fontsize=7)
    return _png(fig)


def head_angles_deg(head_global: np.ndarray) -> np.ndarray:
    """(F, 3) yaw, pitch, roll in degrees of head rotations (F, 3, 3) in the depth camera (Y-X-Z, 0 for
    a head facing the camera upright; continuous over time).

    Example:
        >>> head_angles_deg(np.diag([1.0, -1.0, -1.0])[None]).round(6).tolist()
        [[0.0, 0.0, 0.0]]
    """
    C = np.diag([1.0, -1.0, -1.0])  # depth camera (y down, z forward) -> y up, z towards the viewer
    return np.degrees(np.unwrap(Rotation.from_matrix(C @ head_global).as_euler("YXZ"), axis=0)) + 0.0


def head_plot(t, merged, body_only, lost, truth=None) -> str:
    """Head yaw, pitch, roll (degrees) merged with the face, the body fit's own, and the truth."""
    plt = _figure()
    fig, axes = plt.subplots(1, 3, figsize=(10, 2.8), sharex=True)
    series = [(head_angles_deg(merged), "merged (face)", "-"), (head_angles_deg(body_only), "body fit only", ":")]
    if truth is not None:
        series.append((head_angles_deg(truth), "truth", "--"))
    for i, (ax, name) in enumerate(zip(axes, ("yaw", "pitch", "roll"))):
        for a, label, ls in series:
            ax.plot(t, a[:, i], ls=ls, lw=1.3, label=label)
        _lost_spans(ax, t, lost)
        ax.set_title(f"head {name} (degrees)", fontsize=9)
        ax.set_xlabel("time (s)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    return _png(fig)


def joint_plot(t, joints_world, names, lost, truth=None) -> str:
    """Heights above the floor (cm) of a few joints, and their horizontal paths (cm), truth dashed."""
    plt = _figure()
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.2))
    for k, n in enumerate(JOINT_CURVES):
        if n not in names:
            continue
        j = names.index(n)
        c = f"C{k}"
        ax[0].plot(t, joints_world[:, j, 1] * 100, color=c, lw=1.3, label=n)
        ax[1].plot(joints_world[:, j, 0] * 100, joints_world[:, j, 2] * 100, color=c, lw=1.3, label=n)
        if truth is not None:
            ax[0].plot(t, truth[:, j, 1] * 100, color=c, lw=1.0, ls="--")
            ax[1].plot(truth[:, j, 0] * 100, truth[:, j, 2] * 100, color=c, lw=1.0, ls="--")
    _lost_spans(ax[0], t, lost)
    ax[0].axhline(0, color="k", lw=0.8)
    ax[0].set(xlabel="time (s)", ylabel="height above the floor (cm)")
    ax[1].set(xlabel="x (cm)", ylabel="z (cm, towards the camera)")
    ax[1].set_aspect("equal", adjustable="datalim")
    for a in ax:
        a.grid(alpha=0.3)
    ax[0].legend(fontsize=7, ncol=2)
    ax[0].set_title("joints in the world frame (floor at 0; dashed: truth)" if truth is not None
                    else "joints in the world frame (floor at 0)", fontsize=9)
    return _png(fig)


def residual_plot(t, face_rmse_px, body_icp_mm, face_lost, body_lost) -> str:
    plt = _figure()
    fig, ax = plt.subplots(2, 1, figsize=(9, 4.2), sharex=True)
    for a, y, lost, label in ((ax[0], face_rmse_px, face_lost, "face reprojection RMSE (px)"),
                              (ax[1], body_icp_mm, body_lost, "body point-to-plane RMS (mm)")):
        a.plot(t, y, lw=1.2)
        _lost_spans(a, t, lost)
        a.set_ylabel(label, fontsize=8)
        a.grid(alpha=0.3)
    ax[1].set_xlabel("time (s); red: lost frames (interpolated)")
    return _png(fig)


def floor_plot(t, lowest_before_m, lift_m, turns_deg) -> str:
    plt = _figure()
    fig, ax = plt.subplots(figsize=(9, 2.6))
    ax.plot(t, lowest_before_m * 100, lw=1.2, label="lowest vertex of the fit (cm)")
    ax.plot(t, turns_deg[:, 0], lw=1.0, label="left foot turned up (degrees)")
    ax.plot(t, turns_deg[:, 1], lw=1.0, label="right foot turned up (degrees)")
    if np.any(lift_m > 1e-4):
        ax.plot(t, lift_m * 100, lw=1.0, label="body lifted (cm)")
    ax.axhline(0, color="k", lw=0.8)
    ax.set_xlabel("time (s)")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    return _png(fig)


def timing_plot(stage_seconds: dict) -> str:
    plt = _figure()
    names = list(stage_seconds)
    fig, ax = plt.subplots(figsize=(7, 0.35 * len(names) + 1))
    ax.barh(names, [stage_seconds[n] for n in names])
    ax.set_xlabel("seconds")
    ax.invert_yaxis()
    ax.grid(alpha=0.3, axis="x")
    return _png(fig)


def truth_from_simulation(truth_npz: str | os.PathLike, body, world_from_camera: np.ndarray) -> dict:
    """The truth of a simulated session (``truth.npz`` of :mod:`hcap.synthetic`) as the report plots it:
    ``blendshapes`` (F, E), ``head_global_depth`` (F, 3, 3), ``joints_world`` (F, J, 3)."""
    t = read_npz(truth_npz, "a simulated session's ground truth")
    J = t["joints_depth"]
    Jw = J @ world_from_camera[:3, :3].T + world_from_camera[:3, 3]
    del body
    return {"blendshapes": t["blendshapes_at_kinect"], "head_global_depth": t["head_global_depth"], "joints_world": Jw}


def _joints_world(body, q_world) -> np.ndarray:
    with torch.no_grad():
        return body.joints(torch.from_numpy(np.asarray(q_world)).float()).double().numpy()


def _curves(p: dict, truth: dict | None, parts: list) -> None:
    t = p["times_s"] - p["times_s"][0]
    F = len(t)
    tr = truth or {}
    names = [str(n) for n in p["expression_names"]]
    if len(names) and p["blendshapes"].size:
        bt = tr.get("blendshapes")
        parts.append("<h2>Blendshapes</h2><p>The eight ARKit blendshapes that move most over the take, as written to "
                     "<code>expressions.csv</code> and animated in <code>capture.glb</code>.</p>"
                     + _img(blendshape_plot(t, p["blendshapes"], names, p["face_lost"],
                                            None if bt is None else bt[:F]), "blendshapes"))
    ht = tr.get("head_global_depth")
    parts.append("<h2>Head rotation</h2><p>The head joint's rotation in the depth camera: with the face camera's "
                 "rotation merged (what the outputs carry) and the body fit's own.</p>"
                 + _img(head_plot(t, p["head_global_depth"], p["head_global_depth_body"], p["face_lost"],
                                  None if ht is None else ht[:F]), "head angles"))
    body = SkinnedBody.load("default")
    if body.pose_dim == p["q_world"].shape[1]:
        jt = tr.get("joints_world")
        parts.append("<h2>Joints</h2><p>From <code>capture.bvh</code>'s poses (the world frame: floor at y = 0, the "
                     "character's first position at the origin).</p>"
                     + _img(joint_plot(t, _joints_world(body, p["q_world"]), body.joint_names, p["body_lost"],
                                       None if jt is None else jt[:F]), "joints"))


def write_report(out: str | os.PathLike, title: str | None = None, videos: dict | None = None,
                 truth: dict | None = None) -> Path:
    """Write ``out/report.html`` from the capture files in ``out``, atomically; returns its path.

    Args:
        videos: label -> overlay video file name in ``out`` (default: the ``*_overlay.webm`` found).
        truth: optional truth arrays (:func:`truth_from_simulation`) drawn dashed beside the estimates.
    """
    out = Path(out)
    p = read_npz(out / "params.npz", "a capture's parameters")
    summary = json.loads((out / "summary.json").read_text()) if (out / "summary.json").is_file() else {}
    rig = json.loads((out / "rig.json").read_text()) if (out / "rig.json").is_file() else None
    title = title or f"hcap capture: {out.name}"
    t = p["times_s"] - p["times_s"][0]
    parts = [f"<h1>{html.escape(title)}</h1>",
             "<p>Units: metres in the files (centimetres in <code>capture.bvh</code>), seconds from the take's first "
             "depth frame, angles in degrees here (radians in <code>expressions.csv</code>). Red bands: frames "
             "interpolated (no fit).</p><h2>Summary</h2>", _table(summary_rows(summary))]
    parts += ["<h2>Calibration</h2>", _table(calibration_rows(rig, summary.get("calibration")))]
    if (out / "sync.png").is_file():
        b64 = base64.b64encode((out / "sync.png").read_bytes()).decode("ascii")
        parts.append("<h2>Synchronisation</h2><p>Bright-pixel fraction of both colour streams and the matched "
                     "flashes.</p>" + _img(b64, "sync curves"))
    if (out / "capture.glb").is_file():
        parts.append("<h2>The avatar</h2><p><code>capture.glb</code> playing at the take's rate (drag to turn it; "
                     "three.js r160, embedded).</p>" + viewer_block((out / "capture.glb").read_bytes()))
    _curves(p, truth, parts)
    parts.append("<h2>Fit residuals</h2>" + _img(residual_plot(
        t, np.where(p["face_lost"], np.nan, p["face_rmse_px"]), np.where(p["body_lost"], np.nan, p["body_icp_rms_m"] * 1000),
        p["face_lost"], p["body_lost"]), "residuals"))
    if "floor_lowest_before_m" in p:
        parts.append("<h2>Floor contact</h2><p>Where the fit put a foot under the floor, the exported pose turns the "
                     "foot up about its ankle and raises the ankle (leg IK), so no vertex of the exported "
                     "avatar is under it.</p>"
                     + _img(floor_plot(t, p["floor_lowest_before_m"], p["floor_lift_m"], p["floor_foot_turn_deg"]),
                            "floor contact"))
    if summary.get("stage_seconds"):
        parts.append("<h2>Time per stage</h2>" + _img(timing_plot(summary["stage_seconds"]), "timing"))
    vids = videos if videos is not None else {OVERLAY_LABELS.get(f.name, f.stem.replace("_", " ")): f.name
                                              for f in sorted(out.glob("*_overlay.webm"))}
    if vids:
        parts.append("<h2>Overlays</h2>")
        for label, name in vids.items():
            parts.append(f"<h3>{html.escape(label)}</h3><video src='{html.escape(str(name))}' controls loop muted "
                         "autoplay playsinline style='max-width:100%'></video>")
    page = (f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>{import_map()}"
            "<style>body{font-family:sans-serif;max-width:1040px;margin:auto;padding:0 12px}td,th{padding:2px 10px}"
            "th{text-align:left}table{border-collapse:collapse}tr:nth-child(even){background:#f4f4f4}</style>"
            "</head><body>" + "\n".join(parts) + "</body></html>\n")
    write_text_atomic(out / "report.html", page)
    return out / "report.html"
