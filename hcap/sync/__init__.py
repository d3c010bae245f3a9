"""Temporal synchronisation of two cameras by light flashes.

Pipeline: count bright pixels per frame (:mod:`hcap.sync.brightness`), detect flashes and time
each onset to a fraction of a frame from the partially lit frames (:mod:`hcap.sync.events`),
match the two event sequences and fit ``t_b = rate * t_a + offset_s``
(:mod:`hcap.sync.matching`).  :func:`synchronize` runs it all; :mod:`hcap.synthetic.flashes` makes
synthetic flash recordings with known truth for tests and benchmarks.
"""

from hcap.sync.api import SyncConfig, SyncResult, detect, synchronize
from hcap.sync.brightness import BrightnessConfig, BrightnessTrace, count_bright, measure_stream
from hcap.sync.events import EventConfig, FlashEvent, find_events, onset_from_lit_fractions
from hcap.sync.matching import ClockFit, MatchConfig, MatchError, fit_clock, match_events
from hcap.sync.plot import plot_sync  # imports matplotlib only when called

__all__ = [
    "SyncConfig", "SyncResult", "detect", "synchronize",
    "BrightnessConfig", "BrightnessTrace", "count_bright", "measure_stream",
    "EventConfig", "FlashEvent", "find_events", "onset_from_lit_fractions",
    "ClockFit", "MatchConfig", "MatchError", "fit_clock", "match_events", "plot_sync",
]
