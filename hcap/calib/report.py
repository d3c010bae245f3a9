"""The calibration report figure: per-view errors, pose spread, and the corners found."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from hcap.calib.rig import CalibrationResult
from hcap.errors import InputError
from hcap.io.atomic import atomic_path


def save_report(result: CalibrationResult, path: str | os.PathLike, color_image: np.ndarray | None = None,
                depth_image: np.ndarray | None = None) -> None:
    """Write a PNG with per-view reprojection RMS (colour, depth, stereo), the per-view offsets of
    M_depth · M_color⁻¹ from the stereo transform, and (if images are given) the first view's corners.

    Outlier views are marked in red.
    """
    try:
        import matplotlib  # pyplot after choosing Agg, here: importing hcap never sets the backend

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # pragma: no cover - matplotlib is in the test and plot extras
        raise InputError(path, "writing the report needs matplotlib (pip install 'hcap[plot]')") from None

    views = [v for v in result.views if v.used]
    n = len(views)
    labels = [Path(v.color).stem for v in views]
    x = np.arange(n)
    out = np.array([v.outlier for v in views])
    rows = 2 if color_image is None and depth_image is None else 3
    fig = plt.figure(figsize=(11, 3.4 * rows))
    ax = fig.add_subplot(rows, 1, 1)
    wdt = 0.27
    ax.bar(x - wdt, [v.color_rms_px for v in views], wdt, label=f"colour alone (RMS {result.color.camera.rms_px:.3f})")
    ax.bar(x, [v.depth_rms_px for v in views], wdt,
           label=f"depth {'alone' if result.depth.calibrated else 'given K'} (RMS {result.depth.camera.rms_px:.3f})")
    ax.bar(x + wdt, [max(v.stereo_rms_px) for v in views], wdt, label=f"stereo, worse camera (RMS {result.stereo.rms_px:.3f})")
    ax.set_ylabel("reprojection RMS (px)")
    ax.set_xticks(x, labels, rotation=45, ha="right", fontsize=8)
    for i in np.flatnonzero(out):
        ax.get_xticklabels()[i].set_color("red")
    ax.legend(fontsize=8)
    ax.set_title(
        f"{result.board}: {n} views ({len(result.dropped)} dropped, {int(out.sum())} outliers in red); "
        f"baseline {result.stereo.baseline_m * 1000:.2f} mm, rotation {result.stereo.rotation_deg:.3f} deg"
    )
    ax2 = fig.add_subplot(rows, 1, 2)
    t = [v.translation_delta_mm for v in views]
    r = [v.rotation_delta_deg for v in views]
    ax2.bar(x - 0.2, t, 0.4, color="tab:purple", label="translation offset (mm)")
    ax2.set_ylabel("mm")
    ax2b = ax2.twinx()
    ax2b.bar(x + 0.2, r, 0.4, color="tab:olive", label="rotation offset (deg)")
    ax2b.set_ylabel("deg")
    ax2.set_xticks(x, labels, rotation=45, ha="right", fontsize=8)
    s = result.spread.summary()
    ax2.set_title(
        f"per-view M_depth·M_color⁻¹ vs stereo: RMS {s['translation_rms_mm']:.2f} mm, {s['rotation_rms_deg']:.3f} deg"
    )
    h1, l1 = ax2.get_legend_handles_labels()
    h2, l2 = ax2b.get_legend_handles_labels()
    ax2.legend(h1 + h2, l1 + l2, fontsize=8)
    for k, (img, corners, name) in enumerate(((color_image, result.color_corners, "colour"), (depth_image, result.depth_corners, "depth"))):
        if img is None:
            continue
        a = fig.add_subplot(rows, 2, 5 + k)
        a.imshow(img, cmap="gray")
        c = corners[0]
        a.plot(c[:, 0], c[:, 1], "-", color="lime", lw=0.6)
        a.plot(c[0, 0], c[0, 1], "o", color="red", ms=4)
        a.set_title(f"{name}: {Path(views[0].color if k == 0 else views[0].depth).name} (red: corner 0)", fontsize=9)
        a.axis("off")
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=90, format="png")
    plt.close(fig)
