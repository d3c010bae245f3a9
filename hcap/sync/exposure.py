"""Each camera's exposure time, measured from the flashes both cameras saw.

A flash edge that falls inside an exposure gives a partly lit frame and pins the edge at
``t_f + E (1 - o_f)`` (onset) or ``t_g + E o_g`` (end); one that falls in the shutter gap between two
exposures is only known to lie in that gap, at ``t_f - (T - E) / 2 +- (T - E) / 2``
(:func:`hcap.sync.events.flash_edges`).  Either way the edge is a straight line in the exposure
time ``E``, with a slope that differs from edge to edge (it depends on where in a frame the flash
began).  The same flash's edges are one instant in both cameras, so for every matched flash

    onset_b(E_b) = rate * onset_a(E_a) + offset,    end_b(E_b) = rate * end_a(E_a) + offset

and over three or more matched flashes the differing slopes pin down ``E_a``, ``E_b`` and the
offset by weighted least squares (weights: partial edges to a few percent of a frame, gap edges
to their uniform spread ``(T - E) / sqrt(12)``; the weights are re-derived from the estimate a
few times).  Assuming the shutter open all frame long (``E = T``) when it is not costs a quarter
frame on average at a half-frame exposure, which is why the default measures it.
"""

from __future__ import annotations

import logging
from typing import NamedTuple

import numpy as np

log = logging.getLogger(__name__)


class ExposureFit(NamedTuple):
    """Measured exposure times (seconds) and their standard errors; ``determined`` is False when
    the flashes do not pin them down (the callers then keep the frame period)."""

    exposure_a_s: float
    exposure_b_s: float
    std_a_s: float
    std_b_s: float
    determined: bool


def _edge_rows(ev, which: str):
    e = ev.edges
    if e is None or e.onset_kind == "single":
        return None
    return (e.onset_a, e.onset_b, e.onset_kind) if which == "onset" else (e.end_a, e.end_b, e.end_kind)


def estimate_exposures(events_a, events_b, pairs, rate: float, period_a_s: float, period_b_s: float,
                       min_pairs: int = 3, max_std_fraction: float = 0.1, iterations: int = 4) -> ExposureFit:
    """Exposure times of cameras A and B from matched flashes (:class:`hcap.sync.FlashEvent` s
    with ``edges``; ``pairs`` index pairs into the two lists; ``rate`` the clock rate).

    The result is ``determined`` when at least ``min_pairs`` flashes matched and both standard
    errors are below ``max_std_fraction`` of their frame periods.
    """
    rows = []
    for i, j in pairs:
        for which in ("onset", "end"):
            ra, rb = _edge_rows(events_a[i], which), _edge_rows(events_b[j], which)
            if ra is not None and rb is not None:
                rows.append((ra, rb))
    fallback = ExposureFit(period_a_s, period_b_s, np.inf, np.inf, False)
    if len(pairs) < min_pairs or len(rows) < 4:
        return fallback
    ea, eb = 0.5 * period_a_s, 0.5 * period_b_s   # weights start from a mid-range guess
    floor_a, floor_b = 0.02 * period_a_s, 0.02 * period_b_s   # lit fractions are measured to ~2 %
    for _ in range(iterations):
        a_mat, y, w = [], [], []
        for (aa, ba, ka), (ab, bb, kb) in rows:
            sa = max((period_a_s - ea) / np.sqrt(12.0), floor_a) if ka == "gap" else floor_a
            sb = max((period_b_s - eb) / np.sqrt(12.0), floor_b) if kb == "gap" else floor_b
            # ab + bb E_b - rate (aa + ba E_a) - offset = 0
            a_mat.append([-rate * ba, bb, -1.0])
            y.append(rate * aa - ab)
            w.append(1.0 / np.hypot(rate * sa, sb))
        a_mat, y, w = np.asarray(a_mat), np.asarray(y), np.asarray(w)
        aw = a_mat * w[:, None]
        x, *_ = np.linalg.lstsq(aw, y * w, rcond=None)
        ea = float(np.clip(x[0], 0.02 * period_a_s, period_a_s))
        eb = float(np.clip(x[1], 0.02 * period_b_s, period_b_s))
    res = (a_mat @ x - y) * w
    dof = max(1, len(y) - 3)
    scale = max(1.0, float(res @ res) / dof)   # inflate by the misfit (moving scenes, wrong matches)
    try:
        cov = np.linalg.inv(aw.T @ aw) * scale
    except np.linalg.LinAlgError:
        return fallback
    std_a, std_b = float(np.sqrt(max(cov[0, 0], 0.0))), float(np.sqrt(max(cov[1, 1], 0.0)))
    ok = std_a <= max_std_fraction * period_a_s and std_b <= max_std_fraction * period_b_s
    return ExposureFit(ea, eb, std_a, std_b, bool(ok))
