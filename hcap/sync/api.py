"""``synchronize(a, b)``: the whole flash synchronisation of two recordings, and its result."""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hcap.errors import InputError
from hcap.io import open_frames, write_text_atomic
from hcap.sync.brightness import BrightnessConfig, BrightnessTrace, measure_stream
from hcap.sync.events import EventConfig, EventDetection, FlashEvent, find_events
from hcap.sync.exposure import estimate_exposures
from hcap.sync.matching import MatchConfig, MatchError, match_events

log = logging.getLogger(__name__)

FORMAT = "hcap.sync"
VERSION = 1


@dataclass
class SyncConfig:
    """All settings of flash synchronisation; ``configs/sync.toml`` mirrors these defaults."""

    brightness: BrightnessConfig = field(default_factory=BrightnessConfig)
    events: EventConfig = field(default_factory=EventConfig)
    matching: MatchConfig = field(default_factory=MatchConfig)


@dataclass
class SyncResult:
    """The clock map between two recordings, ``t_b = rate * t_a + offset_s``, and its evidence.

    Times are each stream's own clock (frame index / fps, or its timestamps), in seconds.
    ``matched`` holds index pairs into ``events_a`` / ``events_b``.
    """

    path_a: str
    path_b: str
    offset_s: float
    rate: float
    rate_fitted: bool
    fps_a: float
    fps_b: float
    frames_a: int
    frames_b: int
    events_a: list[FlashEvent]
    events_b: list[FlashEvent]
    matched: list[tuple[int, int]]
    residual_s: float
    max_residual_s: float
    runner_up_pairs: int
    event_time: str = "onset"  # the event time the clock was fitted on ("midpoint" or "onset")
    exposure_a_s: float = 0.0  # exposure times the events were timed with
    exposure_b_s: float = 0.0
    exposure_source: str = "given"  # "given" (config), "measured" (from the flashes) or "assumed" (frame period)
    traces: tuple = field(default=(), repr=False, compare=False)  # ((trace, detection) of A, of B) for plots

    @property
    def events_a_s(self) -> list[float]:
        return [e.onset_s for e in self.events_a]

    @property
    def events_b_s(self) -> list[float]:
        return [e.onset_s for e in self.events_b]

    @property
    def fit_times_a(self) -> list[float]:
        """A's event times the clock was fitted on (onsets or midpoints, see ``event_time``)."""
        return event_times(self.events_a, MatchConfig(event_time=self.event_time)).tolist()

    @property
    def fit_times_b(self) -> list[float]:
        return event_times(self.events_b, MatchConfig(event_time=self.event_time)).tolist()

    @property
    def events_centre_a_s(self) -> float:
        """Mean onset (A's clock) of the matched flashes."""
        return float(np.mean([self.events_a[i].onset_s for i, _ in self.matched])) if self.matched else 0.0

    @property
    def confidence(self) -> float:
        """Matched flashes over the flashes either stream saw (1.0: every flash matched in both)."""
        return len(self.matched) / max(len(self.events_a), len(self.events_b))

    def a_to_b(self, t_a):
        """Map times of A's clock to B's clock.

        >>> r = SyncResult("a", "b", 2.0, 1.0, False, 30, 25, 0, 0, [], [], [], 0, 0, 0)
        >>> r.a_to_b(1.5), r.b_to_a(3.5)
        (3.5, 1.5)
        """
        return self.rate * np.asarray(t_a, dtype=np.float64) + self.offset_s if np.ndim(t_a) else self.rate * float(t_a) + self.offset_s

    def b_to_a(self, t_b):
        """Map times of B's clock to A's clock."""
        return (np.asarray(t_b, dtype=np.float64) - self.offset_s) / self.rate if np.ndim(t_b) else (float(t_b) - self.offset_s) / self.rate

    def to_dict(self) -> dict:
        return {
            "format": FORMAT,
            "version": VERSION,
            "a": self.path_a,
            "b": self.path_b,
            "model": "t_b = rate * t_a + offset_s",
            "offset_s": self.offset_s,
            "rate": self.rate,
            "rate_fitted": self.rate_fitted,
            "fps_a": self.fps_a,
            "fps_b": self.fps_b,
            "frames_a": self.frames_a,
            "frames_b": self.frames_b,
            "offset_frames_b": self.offset_s * self.fps_b,
            # Where the map is pinned down: with a fitted rate, offset_s (the value at t_a = 0) is an
            # extrapolation from the flashes; t_b - t_a at their centre is what they measured.
            "events_centre_a_s": self.events_centre_a_s,
            "offset_at_events_s": self.a_to_b(self.events_centre_a_s) - self.events_centre_a_s,
            "events_a_s": self.events_a_s,
            "events_b_s": self.events_b_s,
            "events_a_frames": [e.first_frame for e in self.events_a],
            "events_b_frames": [e.first_frame for e in self.events_b],
            "matched": [list(p) for p in self.matched],
            "event_time": self.event_time,
            "exposure_a_s": self.exposure_a_s,
            "exposure_b_s": self.exposure_b_s,
            "exposure_source": self.exposure_source,
            "matched_s": [[self.fit_times_a[i], self.fit_times_b[j]] for i, j in self.matched],
            "unmatched_a": [i for i in range(len(self.events_a)) if i not in {p[0] for p in self.matched}],
            "unmatched_b": [j for j in range(len(self.events_b)) if j not in {p[1] for p in self.matched}],
            "residual_s": self.residual_s,
            "max_residual_s": self.max_residual_s,
            "residual_frames_b": self.residual_s * self.fps_b,
            "confidence": self.confidence,
            "runner_up_pairs": self.runner_up_pairs,
            "events_a": [e.to_dict() for e in self.events_a],
            "events_b": [e.to_dict() for e in self.events_b],
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)

    def save(self, path: str | os.PathLike) -> None:
        write_text_atomic(path, self.to_json() + "\n")


def detect(source, config: SyncConfig | None = None, progress: bool = False) -> tuple[BrightnessTrace, EventDetection]:
    """Bright-pixel trace and flash events of one recording (a path or a FrameSource)."""
    cfg = config or SyncConfig()
    src = _open(source)
    trace = measure_stream(src, cfg.brightness, keep_rise_fraction=cfg.events.min_rise_fraction / 2, progress=progress,
                           keep_risen_fraction=cfg.events.min_risen_fraction / 2)
    return trace, find_events(trace, cfg.events)


def synchronize(source_a, source_b, config: SyncConfig | None = None, progress: bool = False) -> SyncResult:
    """Synchronise two recordings by the light flashes both saw.

    Args:
        source_a, source_b: video files / image folders (paths, opened with
            :func:`hcap.io.open_frames` and their declared rate) or :class:`hcap.io.FrameSource`
            objects (to give a frame rate or timestamps).
        config: settings (defaults: :class:`SyncConfig`).

    Returns:
        The clock map ``t_b = rate * t_a + offset_s`` with the events behind it.

    Raises:
        InputError: a recording without a flash (naming it), or flashes that do not match.
    """
    cfg = config or SyncConfig()
    detections = []
    for src in (source_a, source_b):
        trace, det = detect(src, cfg, progress)
        trace.kept = {}  # the raw frames were only needed for the onsets; do not hold them in the result
        if not det.events:
            raise InputError(trace.path, _no_flash_message(trace, det, cfg))
        log.info("%s: %d flash(es) at %s s", trace.path, len(det.events), ", ".join(f"{e.onset_s:.3f}" for e in det.events))
        detections.append((trace, det))
    (ta, da), (tb, db) = detections
    events_a, events_b = da.events, db.events
    fit = _match(events_a, events_b, cfg, ta, tb)
    source = "given"
    if cfg.events.exposure_fraction == 0:
        source = "assumed"
        for _ in range(2):  # the exposures from the matched flashes, then the match with them
            ex = estimate_exposures(events_a, events_b, fit.pairs, fit.rate, ta.frame_period_s, tb.frame_period_s)
            if not ex.determined:
                break
            source = "measured"
            events_a = [e.retimed(ex.exposure_a_s) for e in da.events]
            events_b = [e.retimed(ex.exposure_b_s) for e in db.events]
            fit = _match(events_a, events_b, cfg, ta, tb)
        if source == "assumed":
            log.info("exposure not measurable from %d matched flash(es): taken as the frame period "
                     "(set [events] exposure_fraction if the shutter is shorter)", len(fit.pairs))
        else:
            log.info("exposure measured: A %.1f%%, B %.1f%% of the frame", 100 * ex.exposure_a_s / ta.frame_period_s,
                     100 * ex.exposure_b_s / tb.frame_period_s)
    return SyncResult(ta.path, tb.path, fit.offset_s, fit.rate, fit.rate_fitted, ta.fps, tb.fps, len(ta), len(tb),
                      events_a, events_b, fit.pairs, fit.residual_s, fit.max_residual_s, fit.runner_up_pairs,
                      event_time=cfg.matching.event_time, exposure_a_s=events_a[0].exposure_s,
                      exposure_b_s=events_b[0].exposure_s, exposure_source=source, traces=((ta, da), (tb, db)))


def _match(events_a, events_b, cfg: SyncConfig, ta: BrightnessTrace, tb: BrightnessTrace):
    try:
        return match_events(event_times(events_a, cfg.matching), event_times(events_b, cfg.matching), cfg.matching)
    except MatchError as exc:
        raise InputError(f"{ta.path} + {tb.path}", f"flashes cannot be matched: {exc}") from None


def event_times(events: list[FlashEvent], config: MatchConfig | None = None) -> np.ndarray:
    """The time of each event the clock is fitted on (``config.event_time``: midpoint or onset)."""
    cfg = config or MatchConfig()
    if cfg.event_time == "onset":
        return np.array([e.onset_s for e in events])
    return np.array([0.5 * (e.onset_s + e.end_s) for e in events])


def _open(source):
    if isinstance(source, (str, os.PathLike)):
        return open_frames(Path(source))
    return source


def _no_flash_message(trace: BrightnessTrace, det: EventDetection, cfg: SyncConfig) -> str:
    largest = float(np.max(det.excess)) if len(det.excess) else 0.0
    msg = (f"no flash found: the fraction of bright pixels (a channel >= {trace.level:g}) never rises "
           f"{det.threshold:.1%} of the frame above its running median (largest rise {largest:.2%} "
           f"in {len(trace)} frames)")
    if trace.risen is not None and np.any(trace.risen > 0):
        msg += (f", nor do {cfg.events.min_risen_fraction:.0%} of the pixels rise "
                f"{cfg.brightness.rise_fraction * trace.white:g} above the frames around them")
    if det.rejected_long:
        a, b = det.rejected_long[0]
        msg += f"; frames {a}-{b} were bright for longer than a flash ({cfg.events.max_duration_s:g} s)"
    return msg
