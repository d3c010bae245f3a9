"""Matching the flash sequences of two cameras and fitting their clock map ``t_b = rate * t_a + offset``.

The two recordings may start minutes apart and either may have missed a flash (someone walked
in front of it, the camera was still starting).  Matching is hypothesise-and-verify, like RANSAC
but exhaustive because flash sequences are short: every pair of events (one in A, one in B)
proposes an offset with rate 1, every pair of pairs proposes a rate and an offset; each
hypothesis maps A's events into B's clock and pairs each with the nearest B event within
``tolerance_s``, one to one.  The hypothesis pairing the most events wins, ties broken by the
smaller residual; a different pairing that is as large and fits about as well makes the match
ambiguous (evenly spaced flashes with one missing can do that), which is an error rather than a
guess.  The winner's pairs are then fitted by least squares (rate fixed to 1 for a single pair)
and re-paired with the fitted map until nothing changes.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy.special import fdtri   # (the F quantile scipy.stats.f.ppf computes, without importing scipy.stats: 32 MB)


class MatchError(ValueError):
    """The two event sequences cannot be matched (none in common, or more than one way)."""


@dataclass
class MatchConfig:
    """Event matching and clock fitting."""

    # Two events are the same flash when the map puts them this close.  Sub-frame onsets agree to
    # a few milliseconds; 0.1 s also absorbs a clock drift of 1e-3 over 100 s between re-fits,
    # and is still shorter than the gaps between flashes fired by hand (about a second or more).
    tolerance_s: float = 0.1
    # Largest |rate - 1| a hypothesis may have.  Camera clocks differ by parts per million and
    # nominal frame rates by 0.1 % (30 vs 29.97); 2 % means a wrong --fps, which must not be
    # "fitted" away silently.
    max_rate_deviation: float = 0.02
    # Fit the rate when two or more flashes match (else rate 1).
    fit_rate: bool = True
    # With three or more pairs, keep the fitted rate only where the data need it: an F-test of the
    # fitted line against rate 1 at this significance level.  Flashes a few seconds apart pin the
    # rate only to ~1e-5..1e-4 (sub-millisecond timing noise), and offset_s extrapolates that noise
    # to t_a = 0, minutes away when the cameras were started apart (measured: 0.17 frame at 150 s);
    # a real drift (100 ppm over a minute) is thousands of times significant.  0 always keeps the fit.
    rate_significance: float = 0.01
    # A second pairing whose residual is within this factor of the best one's (and at least as
    # many pairs) makes the match ambiguous.
    ambiguity_ratio: float = 3.0
    # Which time of each flash the clock is fitted on: "midpoint" (of onset and end) or "onset".
    # Both cameras see the same flash, so either gives the same map; the onset and end estimates
    # err in opposite directions (measured on rendered streams: -0.013 and +0.015 frame mean),
    # so the midpoint cancels the bias and halves the scatter (0.008 vs 0.015 frame std).
    event_time: str = "midpoint"

    def __post_init__(self):
        if self.event_time not in ("midpoint", "onset"):
            raise ValueError(f"event_time must be 'midpoint' or 'onset', got {self.event_time!r}")


class ClockFit(NamedTuple):
    """The clock map and the event pairs behind it."""

    rate: float
    offset_s: float
    pairs: list[tuple[int, int]]
    residual_s: float          # RMS of t_b - (rate t_a + offset) over the pairs
    max_residual_s: float
    rate_fitted: bool
    runner_up_pairs: int       # pairs of the best competing (different) pairing, 0 if none


def fit_clock(ta: np.ndarray, tb: np.ndarray, fit_rate: bool = True) -> tuple[float, float]:
    """Least-squares ``t_b = rate * t_a + offset``; rate fixed to 1 for fewer than two pairs.

    >>> fit_clock(np.array([1.0, 3.0, 7.0]), np.array([61.0, 63.002, 67.006]))
    (1.001, 59.999)
    >>> fit_clock(np.array([5.0]), np.array([2.5]))
    (1.0, -2.5)
    """
    ta, tb = np.asarray(ta, np.float64), np.asarray(tb, np.float64)
    if ta.shape != tb.shape or ta.ndim != 1 or ta.size == 0:
        raise ValueError(f"need matching (N,) arrays with N >= 1, got {ta.shape} and {tb.shape}")
    if ta.size < 2 or not fit_rate:
        return 1.0, float(np.mean(tb - ta))
    # Centre t_a: minutes-long clocks make the normal equations badly conditioned otherwise.
    ca = ta.mean()
    da = ta - ca
    rate = float(np.dot(da, tb - tb.mean()) / np.dot(da, da))
    offset = float(tb.mean() - rate * ca)
    return round(rate, 12), round(offset, 9)


def pair_events(ta: np.ndarray, tb: np.ndarray, rate: float, offset: float, tolerance_s: float) -> list[tuple[int, int]]:
    """One-to-one pairs (i, j) with ``|tb[j] - (rate ta[i] + offset)| <= tolerance_s``, closest first.

    >>> pair_events(np.array([0.0, 1.0, 2.0]), np.array([10.01, 12.0]), 1.0, 10.0, 0.1)
    [(0, 0), (2, 1)]
    """
    mapped = rate * np.asarray(ta) + offset
    d = np.abs(np.asarray(tb)[None, :] - mapped[:, None])
    cand = np.argwhere(d <= tolerance_s)
    cand = cand[np.argsort(d[cand[:, 0], cand[:, 1]], kind="stable")]
    used_a, used_b, pairs = set(), set(), []
    for i, j in cand:
        if i not in used_a and j not in used_b:
            used_a.add(int(i))
            used_b.add(int(j))
            pairs.append((int(i), int(j)))
    return sorted(pairs)


def _residual(ta, tb, pairs, rate, offset) -> np.ndarray:
    i, j = np.array(pairs).T
    return tb[j] - (rate * ta[i] + offset)


def _index_pairs(n: int, span: int = 4) -> list[tuple[int, int]]:
    # Pairs of events at most ``span`` apart in the sequence: enough to bridge missed flashes and
    # keeps long sequences from costing O(n^4) hypotheses.
    return [(i, j) for i in range(n) for j in range(i + 1, min(n, i + span + 1))]


def match_events(ta, tb, config: MatchConfig | None = None) -> ClockFit:
    """Match event times ``ta`` (A's clock) to ``tb`` (B's clock) and fit the clock map.

    Raises:
        MatchError: when either sequence is empty, or the match is ambiguous.

    >>> ta = np.array([10.0, 12.5, 17.0, 18.0])            # A saw four flashes
    >>> tb = np.array([131.2, 133.7, 139.2])               # B missed the third, started 2 min later
    >>> fit = match_events(ta, tb)
    >>> fit.pairs, round(fit.offset_s, 6), fit.rate
    ([(0, 0), (1, 1), (3, 2)], 121.2, 1.0)
    """
    cfg = config or MatchConfig()
    ta, tb = np.asarray(ta, np.float64), np.asarray(tb, np.float64)
    if ta.size == 0 or tb.size == 0:
        raise MatchError("no events to match")
    hypotheses = [(1.0, float(b - a)) for a in ta for b in tb]
    if ta.size >= 2 and tb.size >= 2:
        for (i1, i2), (j1, j2) in itertools.product(_index_pairs(ta.size), _index_pairs(tb.size)):
            a1, a2, b1, b2 = ta[i1], ta[i2], tb[j1], tb[j2]
            rate = (b2 - b1) / (a2 - a1)
            if abs(rate - 1.0) <= cfg.max_rate_deviation:
                hypotheses.append((float(rate), float(b1 - rate * a1)))
    scored = {}
    for rate, offset in hypotheses:
        pairs = tuple(pair_events(ta, tb, rate, offset, cfg.tolerance_s))
        if not pairs or pairs in scored:
            continue
        r, o = fit_clock(ta[[p[0] for p in pairs]], tb[[p[1] for p in pairs]], cfg.fit_rate)
        if abs(r - 1.0) > cfg.max_rate_deviation:
            continue
        res = _residual(ta, tb, pairs, r, o)
        if np.max(np.abs(res)) > cfg.tolerance_s:
            continue
        scored[pairs] = float(np.sqrt(np.mean(res ** 2)))
    if not scored:
        raise MatchError("no consistent pairing of the flashes")
    ranked = sorted(scored.items(), key=lambda kv: (-len(kv[0]), kv[1]))
    best, best_rms = ranked[0]
    runner = 0
    for pairs, rms in ranked[1:]:
        # A pairing contained in the best one is the same answer with fewer events.
        if set(pairs) <= set(best):
            continue
        runner = max(runner, len(pairs))
        if len(pairs) == len(best) and rms <= cfg.ambiguity_ratio * best_rms + 1e-6:
            raise MatchError(f"ambiguous: {len(best)} flash(es) pair up in more than one way "
                             f"({len(ta)} events in A, {len(tb)} in B); fire flashes at irregular intervals")
    pairs = list(best)
    for _ in range(5):  # re-pair with the fitted map: a pair-of-pairs hypothesis is only roughly right
        rate, offset = fit_clock(ta[[p[0] for p in pairs]], tb[[p[1] for p in pairs]], cfg.fit_rate)
        new = pair_events(ta, tb, rate, offset, cfg.tolerance_s)
        if new == pairs or len(new) < len(pairs):
            break
        pairs = new
    else:
        rate, offset = fit_clock(ta[[p[0] for p in pairs]], tb[[p[1] for p in pairs]], cfg.fit_rate)
    fitted = bool(cfg.fit_rate and len(pairs) >= 2)
    if fitted and len(pairs) >= 3 and cfg.rate_significance > 0:
        ia, ib = [p[0] for p in pairs], [p[1] for p in pairs]
        one_offset = fit_clock(ta[ia], tb[ib], fit_rate=False)[1]
        if not rate_is_significant(_residual(ta, tb, pairs, rate, offset), _residual(ta, tb, pairs, 1.0, one_offset),
                                   cfg.rate_significance):
            rate, offset, fitted = 1.0, one_offset, False
    res = _residual(ta, tb, pairs, rate, offset)
    return ClockFit(rate, offset, pairs, float(np.sqrt(np.mean(res ** 2))), float(np.max(np.abs(res))),
                    fitted, runner)


def rate_is_significant(res_fitted: np.ndarray, res_rate1: np.ndarray, alpha: float) -> bool:
    """F-test of the fitted line (2 parameters) against rate 1 (1 parameter) on the same n >= 3 pairs.

    >>> rate_is_significant(np.array([1e-4, -2e-4, 1e-4]), np.array([2e-4, -1e-4, 0.0]), 0.01)
    False
    >>> rate_is_significant(np.zeros(4), np.array([-3e-3, -1e-3, 1e-3, 3e-3]), 0.01)
    True
    """
    n = len(res_fitted)
    ss2, ss1 = float(res_fitted @ res_fitted), float(res_rate1 @ res_rate1)
    if n < 3 or ss1 <= ss2:
        return n < 3
    if ss2 <= 1e-18 * max(ss1, 1e-30):   # an exact line: any departure from rate 1 is real
        return True
    F = (ss1 - ss2) / (ss2 / (n - 2))
    return bool(F > fdtri(1, n - 2, 1.0 - alpha))
