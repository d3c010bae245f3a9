"""Flash events: which frames a flash lit, and when (to a fraction of a frame) it began.

Detection works on the bright-pixel fraction of :mod:`hcap.sync.brightness`: its running median
(about a second) is the baseline, so slow changes (auto exposure, a lamp switched on long ago,
someone in a white shirt walking in) cancel, and a flash is a short run of frames whose fraction
rises above the baseline by at least ``min_rise_fraction`` of the frame and by many times the
stream's robust noise level.  Drops (a black frame) are negative and never events; runs longer
than a flash (a light switched on) are rejected with a warning.

Sub-frame timing uses the physics of exposure: a frame exposed over ``[t_i, t_i + E]`` integrates
the flash over its overlap with ``[t_0, t_0 + D]``, so the first partially lit frame holds the
fraction ``o = (t_i + E - t_0) / E`` of the light a fully lit frame gets, and ``t_0 = t_i + E (1 - o)``.
``o`` is measured per pixel as (frame - reference) / (fully lit frame - reference) over pixels the
flash lit but did not saturate (saturated pixels would hide how much light arrived), after
dividing out the camera's gain change (auto exposure reacts to the flash) measured on unlit
pixels, or, when the flash lit nearly the whole view, from line fits over its fall-off
(:func:`_lit_by_line_fits`); the median over those pixels ignores what moved.  When every lit pixel saturates (an
injected white card), the ratio of clipped excesses, or of bright counts, stands in.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import asdict, dataclass, field
from typing import NamedTuple

import numpy as np
from scipy.ndimage import median_filter

from hcap.sync.brightness import BrightnessTrace, brightness_image

log = logging.getLogger(__name__)


@dataclass
class EventConfig:
    """Flash detection and sub-frame timing."""

    # Running-median window (seconds) of the baseline.  Over twice the longest flash
    # (max_duration_s) so no flash lifts its own baseline and longer bright runs are seen (and
    # rejected) rather than absorbed; short enough to follow auto exposure and room light.
    baseline_s: float = 2.0
    # A flash brightens at least this fraction of the frame.  0.05 rejects thin streaks and
    # glints (the one-line injections in Megamind_bugy.avi light 1.5 to 2.9 %) while any flash that
    # lights a face or a room passes by far.
    min_rise_fraction: float = 0.05
    # A flash seen only by its rise (pixels lifted well above the frames around them but short of
    # white, see hcap.sync.brightness) must lift at least this fraction of the frame: three times
    # the near-white threshold, because motion also lifts pixels more than it lowers them (a
    # turning face in Megamind_bugy.avi: up to 6 % of the frame) while a flash that does not
    # saturate still lights a face or a room (a 110-level lift of a grey scene: 50 % and more).
    min_risen_fraction: float = 0.15
    # ... and rises this many robust standard deviations (1.4826 MAD) above the baseline noise.
    noise_sigmas: float = 8.0
    # A bright run longer than this is a light switched on, not a flash.
    max_duration_s: float = 0.5
    # A pixel is lit by the flash when the fully lit frame exceeds the reference by this fraction
    # of white (well above 8-bit sensor noise of a few levels).
    lit_delta_fraction: float = 0.08
    # Pixels at or above this fraction of white are treated as saturated (their value no longer
    # says how much light arrived).
    saturation_fraction: float = 0.97
    # Fewest pixels for a per-pixel estimate (unsaturated lit pixels, or unlit pixels for the gain).
    min_pixels: int = 50
    # The per-pixel ("unsaturated") estimate needs at least this share of the lit pixels unsaturated.
    min_unsaturated_share: float = 0.1
    # With no unlit pixels, auto exposure's gain is told from the flash only where the flash's
    # strength varies over the view: (p90 - p10) / p50 of its light ratio at least this.  An even
    # flash over the whole view leaves gain and flash inseparable; then gains are taken as 1.
    min_flash_spread: float = 0.25
    # A frame whose lit fraction is below this is unlit (noise floor of the estimate).
    lit_min: float = 0.03
    # Unlit frames before the flash whose median is the reference image.
    reference_frames: int = 3
    # Exposure time as a fraction of the frame period.  0: measured from the flashes by
    # hcap.sync.exposure (each camera its own; needs 3 flashes matched in both streams, else 1.0,
    # the shutter open all frame long as usual for video under indoor light).  Set it when the
    # camera's shutter time is known (it then applies to both streams).
    exposure_fraction: float = 0.0

    def __post_init__(self):
        if not 0.0 <= self.exposure_fraction <= 1.0:
            raise ValueError(f"exposure_fraction must be in [0, 1] (0: measured), got {self.exposure_fraction}")
        if not 0.0 < self.min_rise_fraction < 1.0:
            raise ValueError(f"min_rise_fraction must be in (0, 1), got {self.min_rise_fraction}")
        if not 0.0 < self.min_risen_fraction < 1.0:
            raise ValueError(f"min_risen_fraction must be in (0, 1), got {self.min_risen_fraction}")


@dataclass
class FlashEvent:
    """One flash seen by one camera (times in that camera's clock).

    Attributes:
        onset_s: estimated start of the flash.
        end_s: estimated end of the flash.
        first_frame, last_frame: the frames it lit (partially lit ones included).
        peak_frame: the frame with the most bright pixels.
        rise_fraction: bright fraction of the peak frame above the baseline.
        snr: that rise over the stream's robust noise level.
        timing: how the sub-frame onset was measured: "unsaturated" (per-pixel ratios of
            unsaturated lit pixels), "clipped" (ratios of clipped excess) or "count" (bright counts).
        lit_fractions: {frame index: fraction of a full frame's flash light} around the event.
    """

    onset_s: float
    end_s: float
    first_frame: int
    last_frame: int
    peak_frame: int
    rise_fraction: float
    snr: float
    timing: str
    lit_fractions: dict[int, float] = field(default_factory=dict)
    edges: FlashEdges | None = field(default=None, repr=False, compare=False)  # onset/end as functions of E
    exposure_s: float = 0.0   # the exposure time the onset and end were computed with

    def retimed(self, exposure_s: float) -> "FlashEvent":
        """The same event timed with another exposure time."""
        e = self.edges
        return dataclasses.replace(self, onset_s=e.onset_a + e.onset_b * exposure_s, end_s=e.end_a + e.end_b * exposure_s,
                                   exposure_s=float(exposure_s))

    @property
    def duration_s(self) -> float:
        return self.end_s - self.onset_s

    def to_dict(self) -> dict:
        d = asdict(self)
        d.pop("edges")
        d["lit_fractions"] = {str(k): round(v, 4) for k, v in self.lit_fractions.items()}
        d["duration_s"] = self.duration_s
        d["snr"] = float(min(self.snr, 1e6))
        return d


@dataclass
class EventDetection:
    """Detected events of one stream plus the signals behind the decision (for plots and errors)."""

    events: list[FlashEvent]
    baseline: np.ndarray
    excess: np.ndarray
    threshold: float
    noise: float
    rejected_long: list[tuple[int, int]]
    risen_excess: np.ndarray | None = None   # the part of ``excess`` from risen (not bright) pixels


def detect_flash_runs(fraction: np.ndarray, fps: float, config: EventConfig | None = None,
                      risen: np.ndarray | None = None):
    """Runs of frames lit by flashes, from the bright (and risen) fraction per frame.

    Args:
        fraction: (N,) bright-pixel fraction per frame.
        fps: frame rate (sets the baseline window and the longest flash in frames).
        risen: (N,) risen fraction per frame (optional): a frame is hot when either signal rises
            above its baseline by its threshold (``min_rise_fraction``, ``min_risen_fraction``).
            The returned excess, threshold and noise are then of their sum, scaled so that
            either threshold maps to the returned one.

    Returns:
        (runs, baseline, excess, threshold, noise, rejected, risen_part): ``runs`` a list of
        inclusive (first, last) frame indices, ``rejected`` the runs too long for a flash,
        ``risen_part`` the share of ``excess`` from the risen signal (zeros without it).


    >>> f = np.full(60, 0.01); f[20:23] = 0.4; f[40] = 0.0   # a 3-frame flash and a black frame
    >>> detect_flash_runs(f, 30.0)[0]
    [(20, 22)]
    """
    cfg = config or EventConfig()
    fraction = np.asarray(fraction, dtype=np.float64)
    if fraction.ndim != 1:
        raise ValueError(f"fraction must be (N,), got {fraction.shape}")
    window = max(5, int(round(cfg.baseline_s * fps)))
    window += 1 - window % 2

    def signal(x, floor):
        base = median_filter(x, size=window, mode="nearest")
        ex = x - base
        nz = 1.4826 * float(np.median(np.abs(ex - np.median(ex))))
        return base, ex, nz, max(floor, cfg.noise_sigmas * nz)

    baseline, excess, noise, threshold = signal(fraction, cfg.min_rise_fraction)
    hot = excess > threshold
    risen_part = np.zeros_like(excess)
    if risen is not None and np.any(risen > 0):
        base_r, ex_r, _, thr_r = signal(np.asarray(risen, dtype=np.float64), cfg.min_risen_fraction)
        hot |= ex_r > thr_r
        # One excess for peaks, plots and messages: the risen part scaled to the bright threshold.
        scale = threshold / thr_r
        risen_part = np.clip(ex_r, 0.0, None) * scale
        excess = excess + risen_part
        baseline = baseline + base_r * scale
    runs, rejected = [], []
    max_len = max(1, int(np.ceil(cfg.max_duration_s * fps)) + 1)
    i, n = 0, len(hot)
    while i < n:
        if not hot[i]:
            i += 1
            continue
        j = i
        while j + 1 < n and hot[j + 1]:
            j += 1
        (runs if j - i + 1 <= max_len else rejected).append((i, j))
        i = j + 1
    for a, b in rejected:
        log.warning("frames %d-%d stay bright for %d frames: longer than a flash (%.2f s), not used", a, b, b - a + 1, cfg.max_duration_s)
    return runs, baseline, excess, threshold, noise, rejected, risen_part


class FlashEdges(NamedTuple):
    """A flash's onset and end as linear functions of the exposure time ``E``:
    ``onset = onset_a + onset_b * E``, ``end = end_a + end_b * E``.  ``onset_kind``, ``end_kind``:
    "partial" (a partly lit frame pins the edge exactly), "gap" (the edge fell in the shutter
    gap between two exposures: its middle, uncertain by +-(T - E) / 2) or "single" (the flash lit
    one frame only: where within it is unknown)."""

    onset_a: float
    onset_b: float
    onset_kind: str
    end_a: float
    end_b: float
    end_kind: str


def flash_edges(times_s: np.ndarray, lit: np.ndarray, lit_min: float = 0.03, period_s: float | None = None) -> FlashEdges:
    """The edges of one flash from the lit fraction of consecutive frames (see :class:`FlashEdges`).

    Frame ``i`` exposed over ``[t_i, t_i + E]`` sees the part of the flash inside that window,
    so a partly lit first frame gives the onset ``t_f + E (1 - o_f)`` and a partly lit last one
    the end ``t_g + E o_g``.  A fully lit first frame after an unlit one means the flash began in
    the shutter gap ``[t_{f-1} + E, t_f]``: its middle ``t_f - (T - E) / 2`` is returned (T the
    interval to the previous frame, or ``period_s``; no gap when neither is known).  A flash inside
    a single frame cannot be placed within it: the middle of the possible placements is returned.
    """
    times_s = np.asarray(times_s, dtype=np.float64)
    lit = np.clip(np.asarray(lit, dtype=np.float64), 0.0, 1.0)
    on = np.flatnonzero(lit > lit_min)
    if on.size == 0:
        raise ValueError("no lit frame")
    f, g = int(on[0]), int(on[-1])
    full = 1.0 - lit_min

    def interval(i, j):
        if 0 <= j < len(times_s):
            return abs(float(times_s[j] - times_s[i]))
        return period_s

    t_prev, t_next = interval(f, f - 1), interval(g, g + 1)
    if f == g:
        if lit[f] >= full:
            # Lit all the exposure long: from the previous gap's middle to the next one's.
            oa, ob = (times_s[f] - t_prev / 2, 0.5) if t_prev else (times_s[f], 0.0)
            ea, eb = (times_s[f] + t_next / 2, 0.5) if t_next else (times_s[f], 1.0)
            return FlashEdges(float(oa), ob, "single", float(ea), eb, "single")
        return FlashEdges(float(times_s[f]), (1.0 - lit[f]) / 2.0, "single", float(times_s[f]), (1.0 + lit[f]) / 2.0, "single")
    if lit[f] < full or not t_prev:
        oa, ob, ok = times_s[f], 1.0 - lit[f], "partial"
    else:
        oa, ob, ok = times_s[f] - t_prev / 2, 0.5, "gap"
    if lit[g] < full or not t_next:
        ea, eb, ek = times_s[g], lit[g], "partial"
    else:
        ea, eb, ek = times_s[g] + t_next / 2, 0.5, "gap"
    return FlashEdges(float(oa), float(ob), ok, float(ea), float(eb), ek)


def onset_from_lit_fractions(times_s: np.ndarray, lit: np.ndarray, exposure_s, lit_min: float = 0.03,
                             period_s: float | None = None) -> tuple[float, float]:
    """Flash start and end from the lit fraction of consecutive frames (:func:`flash_edges` at
    the exposure time ``exposure_s``, a scalar or (K,) per frame).

    >>> t = np.arange(5) / 30.0
    >>> on, end = onset_from_lit_fractions(t, np.array([0, 0.4, 1, 1, 0.3]), 1 / 30.0)
    >>> round(on * 30, 3), round(end * 30, 3)
    (1.6, 4.3)
    >>> on, end = onset_from_lit_fractions(t, np.array([0, 1, 1, 0.5, 0]), 0.5 / 30.0)  # half-frame shutter
    >>> round(on * 30, 3), round(end * 30, 3)                                          # onset in the gap
    (0.75, 3.25)
    """
    times_s = np.asarray(times_s, dtype=np.float64)
    e = np.broadcast_to(np.asarray(exposure_s, dtype=np.float64), times_s.shape)
    lit_arr = np.asarray(lit, dtype=np.float64)
    on = np.flatnonzero(np.clip(lit_arr, 0, 1) > lit_min)
    edges = flash_edges(times_s, lit_arr, lit_min, period_s)
    ef, eg = (float(e[on[0]]), float(e[on[-1]])) if on.size else (float(e[0]), float(e[0]))
    return edges.onset_a + edges.onset_b * ef, edges.end_a + edges.end_b * eg


def lit_fractions(window: list[np.ndarray], reference: list[np.ndarray], peak: int, white: float,
                  config: EventConfig | None = None, after: list[np.ndarray] | None = None) -> tuple[np.ndarray, str]:
    """Fraction of a fully lit frame's flash light in each frame of ``window``.

    Args:
        window: K raw frames (H, W) or (H, W, C) around the flash, in time order.
        reference: unlit frames just before the flash; their per-pixel median is the scene.
        peak: position in ``window`` of a fully lit frame.
        white: the frames' white value.
        after: unlit frames just after the flash (optional): pixels that differ between the
            scenes before and after (something moved, the shot changed) are left out.

    Returns:
        ((K,) lit fractions, method) with method "unsaturated" or "clipped" (see module doc), or
        "none" when the flash lit fewer than ``min_pixels`` pixels by ``lit_delta_fraction``.
    """
    cfg = config or EventConfig()
    step = max(1, window[0].shape[1] // 320)  # a 320-px-wide grid has thousands of lit pixels; keeps this cheap
    pre = np.stack([brightness_image(r[::step, ::step]) for r in reference])
    ref = np.median(pre, axis=0)
    frames = [brightness_image(w[::step, ::step]) for w in window]
    sat, delta = cfg.saturation_fraction * white, cfg.lit_delta_fraction * white
    # Pixels that change within the unlit frames before (or after) the flash are moving (a head
    # turning in a long-focus view changes 15-20 % of the pixels a frame); they would change during
    # the flash too and read as light (or as gain), so only pixels steady over those frames count.
    post_frames = np.stack([brightness_image(r[::step, ::step]) for r in after]) if after else None
    steady = _steady(pre, ref, white, delta / 2)
    if post_frames is not None:
        steady &= _steady(post_frames, ref, white, delta / 2)
    # Auto exposure: the camera's gain in each frame relative to the reference, from pixels the
    # flash did not reach (well exposed in the reference, not brightened in the peak frame).
    usable = (ref > 0.05 * white) & (ref < 0.85 * white) & steady
    unlit = usable & (frames[peak] - ref < delta / 2)
    gains = np.ones(len(frames))
    # Only where a real part of the view is unlit: if the flash lit nearly everything, the few
    # "unlit" pixels are lit ones whose gain dropped, and a gain from them would be wrong.
    have_unlit = np.count_nonzero(unlit) >= max(cfg.min_pixels, 0.05 * np.count_nonzero(usable))
    if have_unlit:
        r = ref[unlit]
        gains = np.array([np.median(v[unlit] / r) for v in frames])
    gains = np.clip(gains, 0.2, 5.0)
    excess = [v / g - ref for v, g in zip(frames, gains)]
    lit = (excess[peak] >= delta) & (ref < sat) & steady
    if post_frames is not None:
        post = np.median(post_frames, axis=0)
        # The frames after the flash are unlit, so their gain change shows on every usable pixel.
        g_post = float(np.median(post[usable] / ref[usable])) if np.count_nonzero(usable) >= cfg.min_pixels else 1.0
        static = np.abs(post / np.clip(g_post, 0.2, 5.0) - ref) < delta / 2
        if np.count_nonzero(static & usable) < 0.5 * np.count_nonzero(usable):
            # The view before and after the flash differ (a cut, a camera move): no pixel-wise
            # reference exists, and the caller falls back to the bright counts.
            return np.zeros(len(frames)), "none"
        lit &= static
    unsat = lit & (frames[peak] < sat)
    # Unsaturated lit pixels must be a real share of the lit ones: a flash's fall-off gives many,
    # while a hard-edged saturated card leaves only a few codec-ringing or moving pixels.
    if np.count_nonzero(unsat) >= max(cfg.min_pixels, cfg.min_unsaturated_share * np.count_nonzero(lit)):
        m = unsat & (ref >= 0.1 * white)  # ratios need a reference well above the noise
        if np.count_nonzero(m) < cfg.min_pixels:
            m = unsat
        ratios = [v[m] / ref[m] for v in frames]
        q10, q50, q90 = np.percentile(ratios[peak] - 1.0, [10, 50, 90])
        if not have_unlit and q50 > 0 and (q90 - q10) / q50 >= cfg.min_flash_spread:
            return _lit_by_line_fits(frames, ratios, m, peak, sat, cfg), "unsaturated"
        # Gains known from unlit pixels (or, with no unlit pixels and an even flash, taken as 1):
        # the lit fraction is the median over pixels of excess / excess of the peak frame.
        out = np.empty(len(frames))
        for k, (v, x) in enumerate(zip(frames, excess)):
            mk = unsat & (v < sat)
            out[k] = np.median(x[mk] / excess[peak][mk]) if np.count_nonzero(mk) >= cfg.min_pixels else 1.0
        return out, "unsaturated"
    if np.count_nonzero(lit) >= cfg.min_pixels:
        total = float(excess[peak][lit].sum())
        return np.array([float(x[lit].sum()) / total for x in excess]), "clipped"
    return np.zeros(len(frames)), "none"


def _steady(frames: np.ndarray, ref: np.ndarray, white: float, tol: float) -> np.ndarray:
    """(H, W) pixels of unlit ``frames`` (K, H, W) that vary by less than ``tol`` over them once each
    frame's overall gain against ``ref`` is taken out (auto exposure changes every pixel alike;
    motion changes some).

    >>> ref = np.full((4, 4), 100.0); f = np.stack([ref, 1.2 * ref, ref]); f[1, 0, 0] = 40.0
    >>> int(_steady(f, ref, 255.0, 10.0).sum())
    15
    """
    mid = (ref > 0.05 * white) & (ref < 0.85 * white)
    if np.count_nonzero(mid) == 0:
        return np.ptp(frames, axis=0) < tol
    g = np.array([np.median(f[mid] / ref[mid]) for f in frames])
    g = np.clip(g, 0.2, 5.0)
    return np.ptp(frames / g[:, None, None], axis=0) < tol


def _lit_by_line_fits(frames, ratios, m, peak, sat, cfg) -> np.ndarray:
    """Lit fractions when no pixel is unlit, so auto exposure's gains must come from the flash.

    Per pixel p, frame k sees r_k = V_k / ref = g_k (1 + o_k phi_p): gain g_k, lit fraction o_k,
    and phi_p the flash-to-room light ratio there.  With phi_p from the fully lit frame, each
    frame's (g_k, g_k o_k) is a straight-line fit over the pixels; the peak frame's own gain comes
    from :func:`_causal_gain`.  Needs phi to vary over the view (a flash's fall-off).
    """
    g_peak = _causal_gain(ratios, peak)
    phi = ratios[peak] / g_peak - 1.0
    out = np.empty(len(frames))
    for k, (v, r) in enumerate(zip(frames, ratios)):
        ok = v[m] < sat
        if np.count_nonzero(ok) < cfg.min_pixels:
            out[k] = 1.0  # saturated where the peak frame is not: at least as lit
            continue
        c, d = _robust_line(phi[ok], r[ok])
        out[k] = d / c if c > 0 else 0.0
    return out


def _robust_line(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """Intercept and slope of ``y ~ c + d x``: least squares, then again without 3-sigma outliers
    (pixels something moved across).

    >>> x = np.linspace(0, 2, 200); y = 0.8 + 0.4 * x; y[::25] += 5.0
    >>> [round(v, 6) for v in _robust_line(x, y)]
    [0.8, 0.4]
    """
    a = np.c_[np.ones_like(x), x]
    coef = np.linalg.lstsq(a, y, rcond=None)[0]
    for _ in range(2):
        res = y - a @ coef
        keep = np.abs(res - np.median(res)) <= 3.0 * 1.4826 * np.median(np.abs(res - np.median(res))) + 1e-9
        if keep.sum() < 3:
            break
        coef = np.linalg.lstsq(a[keep], y[keep], rcond=None)[0]
    return float(coef[0]), float(coef[1])


def _causal_gain(ratios: list[np.ndarray], peak: int) -> float:
    """Gain of the peak frame relative to the reference when no pixel is unlit.

    Auto exposure reacts to frames it has measured, so the first clearly lit frame f was still
    exposed at the reference gain: r_f - 1 = o_f phi.  The peak frame, r_P = g_P (1 + phi), is then
    the line r_P = g_P + (g_P / o_f) (r_f - 1) over the pixels, whose intercept is g_P.
    """
    rise = [float(np.median(r)) - 1.0 for r in ratios]
    first = next((k for k in range(peak) if rise[k] > 0.15 * rise[peak]), peak)
    if first == peak:
        return 1.0
    g, _ = _robust_line(ratios[first] - 1.0, ratios[peak])
    return float(np.clip(g, 0.2, 5.0))


def find_events(trace: BrightnessTrace, config: EventConfig | None = None) -> EventDetection:
    """Detect the flashes of one stream and time each to a fraction of a frame."""
    cfg = config or EventConfig()
    runs, baseline, excess, threshold, noise, rejected, risen_part = detect_flash_runs(trace.fraction, trace.fps, cfg,
                                                                                        trace.risen)
    bright_excess = excess - risen_part
    n = len(trace)
    t = trace.time_s
    # The exposure time is a camera setting, the same for every frame even when frame starts
    # jitter (timestamps): the nominal (median) period, not each frame's interval.
    exposure = (cfg.exposure_fraction or 1.0) * trace.frame_period_s
    events = []
    for first, last in runs:
        peak = count_peak = first + int(np.argmax(excess[first:last + 1]))
        # One frame before the bright run (a partly lit frame may not reach the count threshold)
        # and two after (auto exposure may pull lit frames below it once the flash is seen).
        lo, hi = max(0, first - 1), min(n - 1, last + 2)
        idx = list(range(lo, hi + 1))
        ref_idx = [j for j in range(lo - cfg.reference_frames, lo) if j >= 0 and j in trace.kept]
        post_idx = [j for j in range(hi + 1, hi + 1 + cfg.reference_frames) if j < n and j in trace.kept]
        lit, method = None, "count"
        if ref_idx and all(j in trace.kept for j in idx):
            args = ([trace.kept[j] for j in idx], [trace.kept[j] for j in ref_idx])
            after = [trace.kept[j] for j in post_idx]
            lit, method = lit_fractions(*args, idx.index(peak), trace.white, cfg, after=after)
            if method != "none" and np.max(lit) > 1.0 + cfg.lit_min:
                # The frame with the most bright pixels need not be the most lit one: auto exposure
                # may already have lowered the gain of the fully lit frame after a partial one.
                peak = idx[int(np.argmax(lit))]
                lit, method = lit_fractions(*args, idx.index(peak), trace.white, cfg, after=after)
            # Auto exposure is causal, so a frame before the bright run was exposed like the
            # reference: if the pixels call it fully lit, its count would have been bright too.
            # They saw something else (motion, a cut); the estimate is dropped.
            before = np.array(idx) < first
            if method != "none" and np.any(before & (lit > 0.9) & (excess[idx] < threshold)):
                log.debug("%s: frames %s: pixel-wise lit fractions disagree with the counts", trace.path, idx)
                method = "none"
            if method == "none":
                lit = None
        if lit is None:
            method, peak = "count", count_peak
            # The counts of the signal that found the flash: near-white ones when they did (the
            # risen fraction is the noisier of the two).
            ex = bright_excess if bright_excess[peak] > threshold else excess
            lit = np.clip(ex[idx] / max(ex[peak], 1e-12), 0.0, 1.0)
            lit[ex[idx] < 3.0 * noise] = 0.0  # count changes within the noise are no light
        lit = np.clip(lit, 0.0, 1.0)
        lit[idx.index(peak)] = max(lit[idx.index(peak)], 1.0 - cfg.lit_min)  # the peak is lit by definition
        edges = flash_edges(t[idx], lit, cfg.lit_min, trace.frame_period_s)
        onset, end = edges.onset_a + edges.onset_b * exposure, edges.end_a + edges.end_b * exposure
        on = [j for j, o in zip(idx, lit) if o > cfg.lit_min]
        events.append(FlashEvent(
            onset_s=onset, end_s=end, first_frame=on[0], last_frame=on[-1], peak_frame=peak,
            rise_fraction=float(excess[peak]), snr=float(excess[peak] / max(noise, 1.0 / trace.n_pixels)),
            timing=method, lit_fractions={j: float(o) for j, o in zip(idx, lit)}, edges=edges,
            exposure_s=float(exposure)))
        log.debug("%s: flash frames %d-%d onset %.4f s (%s)", trace.path, on[0], on[-1], onset, method)
    return EventDetection(events, baseline, excess, threshold, noise, rejected, risen_part)
