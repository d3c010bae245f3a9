"""``report.html``: one self-contained page with the capture's plots (embedded PNGs) and links to
its overlay videos (MJPG AVI: H.264 writing is unavailable, so browsers may offer them as downloads;
a still of each is embedded)."""

from __future__ import annotations

import base64
import html
import io
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass
class ReportData:
    """What the report shows."""

    title: str
    summary: dict                       # key figures (name -> value), shown as a table
    times_s: np.ndarray                 # (F,) frame times
    face_rmse_px: np.ndarray            # (F,) face fit reprojection RMSE (NaN where lost)
    body_icp_mm: np.ndarray             # (F,) body fit point-to-plane RMS (NaN where lost)
    face_lost: np.ndarray               # (F,) bool
    body_lost: np.ndarray               # (F,) bool
    stage_seconds: dict                 # stage -> seconds
    sync_png: Path | None = None        # the sync plot (hcap.sync.plot) if made
    videos: dict = field(default_factory=dict)   # label -> path of an overlay video (relative to the report)
    stills: dict = field(default_factory=dict)   # label -> BGR image


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _img_tag(b64: str, alt: str) -> str:
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{b64}" style="max-width:100%">'


def _residual_plot(d: ReportData) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 1, figsize=(9, 4.5), sharex=True)
    for a, y, lost, label in ((ax[0], d.face_rmse_px, d.face_lost, "face reprojection RMSE (px)"),
                              (ax[1], d.body_icp_mm, d.body_lost, "body point-to-plane RMS (mm)")):
        a.plot(d.times_s, y, lw=1.2)
        for t in d.times_s[lost]:
            a.axvspan(t - 0.5 / max(len(d.times_s), 1), t + 0.5 / max(len(d.times_s), 1), color="red", alpha=0.15, lw=0)
        a.set_ylabel(label, fontsize=8)
        a.grid(alpha=0.3)
    ax[1].set_xlabel("time (s, Kinect clock); red: lost frames (interpolated)")
    s = _png(fig)
    plt.close(fig)
    return s


def _timing_plot(d: ReportData) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(d.stage_seconds)
    vals = [d.stage_seconds[n] for n in names]
    fig, ax = plt.subplots(figsize=(7, 0.35 * len(names) + 1))
    ax.barh(names, vals)
    ax.set_xlabel("seconds")
    ax.invert_yaxis()
    ax.grid(alpha=0.3, axis="x")
    s = _png(fig)
    plt.close(fig)
    return s


def _still(img: np.ndarray) -> str:
    import cv2

    ok, enc = cv2.imencode(".png", img)
    return base64.b64encode(enc.tobytes()).decode("ascii") if ok else ""


def write_report(path: str | os.PathLike, d: ReportData) -> None:
    """Write the report page atomically."""
    from hcap.io.atomic import write_text_atomic

    rows = "".join(f"<tr><td>{html.escape(str(k))}</td><td>{html.escape(_fmt(v))}</td></tr>" for k, v in d.summary.items())
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(d.title)}</title>",
             "<style>body{font-family:sans-serif;max-width:1000px;margin:auto}td{padding:2px 10px}"
             "table{border-collapse:collapse}tr:nth-child(even){background:#f4f4f4}</style></head><body>",
             f"<h1>{html.escape(d.title)}</h1><h2>Summary</h2><table>{rows}</table>"]
    if d.sync_png is not None and Path(d.sync_png).is_file():
        b64 = base64.b64encode(Path(d.sync_png).read_bytes()).decode("ascii")
        parts.append("<h2>Synchronisation</h2><p>Bright-pixel fraction of both colour streams with the flash events.</p>"
                     + _img_tag(b64, "sync curves"))
    try:
        parts.append("<h2>Per-frame residuals</h2>" + _img_tag(_residual_plot(d), "residuals"))
        parts.append("<h2>Time per stage</h2>" + _img_tag(_timing_plot(d), "timing"))
    except ImportError:  # matplotlib is an optional extra (hcap[plot])
        parts.append("<p>Plots need matplotlib: <code>pip install hcap[plot]</code>.</p>")
        parts.append("<h2>Time per stage</h2><table>" + "".join(
            f"<tr><td>{html.escape(k)}</td><td>{v:.3f} s</td></tr>" for k, v in d.stage_seconds.items()) + "</table>")
    if d.videos or d.stills:
        parts.append("<h2>Overlays</h2><ul>")
        for label, p in d.videos.items():
            parts.append(f"<li><a href='{html.escape(str(p))}'>{html.escape(label)}</a> (MJPG AVI)</li>")
        parts.append("</ul>")
        for label, img in d.stills.items():
            parts.append(f"<h3>{html.escape(label)}</h3>" + _img_tag(_still(img), label))
    parts.append("</body></html>\n")
    write_text_atomic(path, "\n".join(parts))


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)
