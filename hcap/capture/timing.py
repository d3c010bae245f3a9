"""Wall-clock seconds per capture stage (summed over the take, and the last frame's)."""

from __future__ import annotations

import time
from contextlib import contextmanager


class StageTimer:
    """Seconds spent in each named stage: ``seconds`` summed, ``last`` the latest interval."""

    def __init__(self):
        self.seconds: dict[str, float] = {}
        self.last: dict[str, float] = {}

    def add(self, stage: str, dt: float) -> None:
        self.seconds[stage] = self.seconds.get(stage, 0.0) + dt
        self.last[stage] = dt

    @contextmanager
    def __call__(self, stage: str):
        t = time.perf_counter()
        try:
            yield
        finally:
            self.add(stage, time.perf_counter() - t)
