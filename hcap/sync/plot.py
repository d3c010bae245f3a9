"""The sync report figure: both bright-pixel curves with their flash events, and the two aligned."""

from __future__ import annotations

import os

import numpy as np

from hcap.io import atomic_path


def plot_sync(result, path: str | os.PathLike) -> None:
    """Write a PNG of ``result`` (a :class:`hcap.sync.SyncResult` from :func:`hcap.sync.synchronize`).

    Panels: A's and B's bright-pixel fraction over their own clocks with the running baseline,
    the detection threshold and each flash onset (matched ones solid, unmatched dashed); then
    both curves around the flashes on A's clock, B mapped by the fitted clock map, which is
    where a good sync shows the flashes on top of each other.
    """
    import matplotlib  # pyplot after choosing Agg, here: importing hcap never sets the backend

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if len(result.traces) != 2:
        raise ValueError("result has no traces (was it made by synchronize()?)")
    (ta, da), (tb, db) = result.traces
    fig, axes = plt.subplots(3, 1, figsize=(11, 8.5), constrained_layout=True)
    matched_a = {i for i, _ in result.matched}
    matched_b = {j for _, j in result.matched}
    for ax, trace, det, matched, name, color in ((axes[0], ta, da, matched_a, "A", "tab:blue"),
                                                 (axes[1], tb, db, matched_b, "B", "tab:orange")):
        ax.plot(trace.time_s, trace.fraction, color=color, lw=0.8, label="bright fraction")
        ax.plot(trace.time_s, det.baseline, color="0.5", lw=0.6, label="running median")
        ax.plot(trace.time_s, det.baseline + det.threshold, color="0.5", lw=0.6, ls=":", label="threshold")
        for k, e in enumerate(det.events):
            ax.axvline(e.onset_s, color="k" if k in matched else "r", lw=0.8, ls="-" if k in matched else "--")
        ax.set_title(f"{name}: {trace.path}  ({trace.fps:.3f} fps, {len(trace)} frames, {len(det.events)} flashes; "
                     "onsets: solid matched, dashed unmatched)", fontsize=9)
        ax.set_xlabel(f"{name} clock (s)")
        ax.set_ylabel("bright pixels (fraction)")
        ax.legend(loc="upper right", fontsize=7)
    ax = axes[2]
    onsets = np.array([result.events_a[i].onset_s for i, _ in result.matched])
    lo, hi = onsets.min() - 1.0, onsets.max() + 1.0
    sel = (ta.time_s >= lo) & (ta.time_s <= hi)
    ax.step(ta.time_s[sel], ta.fraction[sel] / max(ta.fraction[sel].max(), 1e-12), where="post",
            color="tab:blue", lw=2.5, alpha=0.6, label="A")
    tb_in_a = result.b_to_a(tb.time_s)
    selb = (tb_in_a >= lo) & (tb_in_a <= hi)
    ax.step(tb_in_a[selb], tb.fraction[selb] / max(tb.fraction[selb].max(), 1e-12), where="post",
            color="tab:orange", lw=1.0, label="B mapped to A's clock")
    for i, j in result.matched:
        ax.axvline(result.events_a[i].onset_s, color="tab:blue", lw=0.6, ls=":")
        ax.axvline(result.b_to_a(result.events_b[j].onset_s), color="tab:orange", lw=0.6, ls="--")
    ax.set_title(f"aligned: t_b = {result.rate:.7f} t_a + {result.offset_s:.5f} s; {len(result.matched)} matched, "
                 f"residual {result.residual_s * 1e3:.2f} ms RMS", fontsize=9)
    ax.set_xlabel("A clock (s)")
    ax.set_ylabel("bright fraction / max")
    ax.legend(loc="upper right", fontsize=7)
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=100)
    plt.close(fig)
