"""A batch's summary: each take's figures and confidence flags, read from the files its stage wrote,
and the batch's ``batch.json`` and ``batch.html``.

The figures come from what ``hcap capture`` writes (``summary.json``, ``frames.csv``, ``sync.json``)
or from what ``hcap body track`` writes (``pose.npz``, and the batch's ``track_summary.json``), so a
take captured without the batch reads the same.
"""

from __future__ import annotations

import csv
import html
import json
import os
import time
from pathlib import Path

import numpy as np

from hcap.io.atomic import write_text_atomic

# Confidence flags: a take is flagged, not failed, when one of these is passed.
#: Frames interpolated over (face or body lost) above this fraction of the take: a tenth of a take
#: guessed is more than a quick look at the report would reveal.
LOST_FRACTION = 0.10
#: The longest run of interpolated frames above this: over half a second a limb or the head moves
#: further than a straight or slerped line between its ends follows.
LONGEST_GAP_S = 0.5
#: The median face-fit reprojection RMSE above this (pixels): on simulated sessions correct fits
#: score 2-3 px, and fits are rejected as lost at the capture's face_max_rmse_iod (0.11 of the inter-ocular distance by default).
FACE_RMSE_PX = 4.0
#: The stereo calibration's RMS reprojection error above this (pixels): a good Zhang calibration is
#: under half a pixel; over one the boards were blurred, moved or mis-detected.
STEREO_RMS_PX = 1.0
#: The flash sync's confidence (hcap.sync: how far the best flash matching beats the runner-up)
#: below this, or a clock rate that could not be fitted (fewer than two flashes matched).
SYNC_MIN_CONFIDENCE = 0.5


def _longest_run(flags: np.ndarray) -> int:
    best = run = 0
    for f in np.asarray(flags, bool):
        run = run + 1 if f else 0
        best = max(best, run)
    return best


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def _frames_csv(path: Path) -> dict:
    """Lost-frame counts from a capture's ``frames.csv``."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    interp = np.array([r["interpolated"] == "1" for r in rows], bool)
    return {"interpolated_frames": int(interp.sum()), "longest_interpolated_run": _longest_run(interp)}


def _lost_flags(what: str, lost: int, frames: int) -> list[str]:
    if frames and lost / frames > LOST_FRACTION:
        return [f"{what} lost on {100.0 * lost / frames:.0f} % of frames ({lost} of {frames}, interpolated)"]
    return []


def _gap_flag(longest: int, fps: float) -> list[str]:
    if fps > 0 and longest / fps > LONGEST_GAP_S:
        return [f"longest interpolated gap {longest / fps:.2f} s ({longest} frames)"]
    return []


def capture_figures(out: str | os.PathLike) -> tuple[dict, list[str]]:
    """The summary figures and confidence flags of a capture in ``out``."""
    out = Path(out)
    s = _read_json(out / "summary.json")
    frames = int(s.get("frames", 0))
    fig = {k: s.get(k) for k in ("frames", "face_lost_frames", "body_lost_frames", "landmark_lost_frames",
                                 "face_rmse_px_median", "fps_total", "seconds_total", "sync_offset_s", "sync_rate",
                                 "resumed_from")}
    fig.update(_frames_csv(out / "frames.csv"))
    calib = s.get("calibration") or {}
    fig["stereo_rms_px"] = calib.get("stereo_rms_px")
    fig["baseline_mm"] = calib.get("baseline_mm")
    sync = _read_json(out / "sync.json")
    if sync:
        fig["sync_flashes"] = len(sync.get("matched", []))
        fig["sync_confidence"] = sync.get("confidence")
    flags = _lost_flags("face", int(fig["face_lost_frames"] or 0), frames)
    flags += _lost_flags("body", int(fig["body_lost_frames"] or 0), frames)
    flags += _gap_flag(fig["longest_interpolated_run"], float(s.get("fps_kinect") or 30.0))
    rmse = fig["face_rmse_px_median"]
    if rmse is not None and np.isfinite(rmse) and rmse > FACE_RMSE_PX:
        flags.append(f"face fit RMSE median {rmse:.1f} px (over {FACE_RMSE_PX:g})")
    if fig["stereo_rms_px"] is not None and fig["stereo_rms_px"] > STEREO_RMS_PX:
        flags.append(f"stereo calibration RMS {fig['stereo_rms_px']:.2f} px (over {STEREO_RMS_PX:g})")
    if sync:
        if not sync.get("rate_fitted", True):
            flags.append(f"clock rate not fitted ({fig['sync_flashes']} flash matched): rate 1 assumed")
        if fig["sync_confidence"] is not None and fig["sync_confidence"] < SYNC_MIN_CONFIDENCE:
            flags.append(f"flash sync confidence {fig['sync_confidence']:.2f} (under {SYNC_MIN_CONFIDENCE:g})")
    return fig, flags


def track_figures(out: str | os.PathLike) -> tuple[dict, list[str]]:
    """The summary figures and confidence flags of a tracked depth folder in ``out``."""
    out = Path(out)
    s = _read_json(out / "track_summary.json")
    with np.load(out / "pose.npz", allow_pickle=False) as z:
        tracked = z["tracked"].astype(bool)
        fps = float(z["fps"])
    frames = len(tracked)
    fig = {"frames": frames, "tracked": int(tracked.sum()), "lost_frames": int((~tracked).sum()),
           "longest_lost_run": _longest_run(~tracked), "reseeded": s.get("reseeded"), "relocated": s.get("relocated"),
           "seconds_total": s.get("seconds_total")}
    secs = fig["seconds_total"]
    fig["fps_total"] = frames / secs if secs else None
    flags = _lost_flags("body", fig["lost_frames"], frames) + _gap_flag(fig["longest_lost_run"], fps)
    return fig, flags


def take_figures(kind: str, out: str | os.PathLike) -> tuple[dict, list[str], str | None]:
    """(figures, flags, report) of a finished take; ``report``: its report.html relative to the
    batch folder (the take folder's parent), None for a tracked folder (it has none)."""
    if kind == "capture":
        fig, flags = capture_figures(out)
        return fig, flags, f"{Path(out).name}/report.html" if (Path(out) / "report.html").is_file() else None
    fig, flags = track_figures(out)
    return fig, flags, None


# -- the batch's files ---------------------------------------------------------------------------
def _json_safe(v):
    """``v`` with NaN and infinities as None (strict JSON) and numpy scalars as Python's."""
    if isinstance(v, dict):
        return {k: _json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_safe(x) for x in v]
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and not np.isfinite(v):
        return None
    return v


def batch_summary(results, meta: dict) -> dict:
    """The content of ``batch.json``: ``meta`` (how the batch ran), counts, and every take."""
    counts = {s: sum(1 for r in results if r.status == s) for s in ("done", "skipped", "failed")}
    return _json_safe({"format": "hcap.batch", "version": 1,
                       "written": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), **meta,
                       "counts": {"takes": len(results), **counts}, "takes": [r.to_dict() for r in results]})


def _cell(v) -> str:
    if v is None:
        return "–"
    if isinstance(v, float):
        return "–" if not np.isfinite(v) else f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"
    return html.escape(str(v))


_CAPTURE_COLUMNS = [("frames", "frames"), ("face lost", "face_lost_frames"), ("body lost", "body_lost_frames"),
                    ("landmarks lost", "landmark_lost_frames"), ("interpolated", "interpolated_frames"),
                    ("longest gap", "longest_interpolated_run"), ("face RMSE px", "face_rmse_px_median"),
                    ("stereo RMS px", "stereo_rms_px"), ("flashes", "sync_flashes"), ("frames/s", "fps_total")]
_TRACK_COLUMNS = [("frames", "frames"), ("tracked", "tracked"), ("lost", "lost_frames"),
                  ("longest gap", "longest_lost_run"), ("re-seeded", "reseeded"), ("relocated", "relocated"),
                  ("frames/s", "fps_total")]


def batch_html(summary: dict) -> str:
    """``batch.html``: failed takes first (their one-line errors), then every take's row."""
    takes = summary["takes"]
    kind = takes[0]["kind"] if takes else "capture"
    cols = _CAPTURE_COLUMNS if kind == "capture" else _TRACK_COLUMNS
    c = summary["counts"]
    title = f"hcap batch: {c['takes']} takes ({c['done']} done, {c['skipped']} skipped, {c['failed']} failed)"
    parts = ["<!doctype html><html><head><meta charset='utf-8'>", f"<title>{html.escape(title)}</title>",
             "<style>body{font-family:sans-serif;margin:1em 2em}td,th{padding:2px 8px;text-align:right}"
             "td:first-child,th:first-child,td.l,th.l{text-align:left}table{border-collapse:collapse}"
             "tr:nth-child(even){background:#f4f4f4}.failed{color:#b00}.flag{color:#a60}</style></head><body>",
             f"<h1>{html.escape(title)}</h1>",
             f"<p>Written {html.escape(summary['written'])}; {_cell(summary.get('seconds'))} s on "
             f"{html.escape(str(summary.get('cluster', '')))}.</p>"]
    failed = [t for t in takes if t["status"] == "failed"]
    if failed:
        parts.append("<h2>Failed takes</h2><ul>")
        parts += [f"<li class='failed'><b>{html.escape(t['name'])}</b>: {html.escape(t['error'] or '')}</li>" for t in failed]
        parts.append("</ul>")
    head = "".join(f"<th>{html.escape(label)}</th>" for label, _ in cols)
    parts.append(f"<h2>Takes</h2><table><tr><th>take</th><th>status</th>{head}<th>seconds</th><th>attempts</th>"
                 "<th class='l'>flags</th></tr>")
    for t in takes:
        name = html.escape(t["name"])
        link = f"<a href='{html.escape(t['report'])}'>{name}</a>" if t.get("report") else name
        cells = "".join(f"<td>{_cell(t['figures'].get(key))}</td>" for _, key in cols)
        note = html.escape(t["error"] or "") if t["status"] == "failed" else html.escape("; ".join(t["flags"]))
        cls = "failed" if t["status"] == "failed" else "flag"
        parts.append(f"<tr><td>{link}</td><td class='l'>{t['status']}</td>{cells}<td>{_cell(t['seconds'])}</td>"
                     f"<td>{t['attempts']}</td><td class='l {cls}'>{note}</td></tr>")
    parts.append("</table></body></html>\n")
    return "\n".join(parts)


def write_batch(out: str | os.PathLike, results, meta: dict) -> dict:
    """Write ``OUT/batch.json`` and ``OUT/batch.html`` atomically; returns the summary."""
    summary = batch_summary(results, meta)
    write_text_atomic(Path(out) / "batch.json", json.dumps(summary, indent=2, allow_nan=False) + "\n")
    write_text_atomic(Path(out) / "batch.html", batch_html(summary))
    return summary
