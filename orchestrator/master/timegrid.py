"""The communication points of a run, from an integer step counter (NOTES 4: never t += h).

t_0 = t0; with phase theta = 0, t_k = t0 + k h; with theta in (0, 1) the first step is theta h
long and the rest are h: t_k = t0 + (k - 1 + theta) h. The last point is the stop time itself
(a last, shorter step lands on it), so a sweep over h and theta ends on the stop time exactly.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

#: Slack, in steps, below which a remainder of the span does not make one more step.
_SLACK = 1e-9


@dataclass(frozen=True)
class TimeGrid:
    """Points t_0 < t_1 < ... < t_n = stop of a fixed-step run with grid phase ``phase``."""

    start: float
    step: float
    phase: float = 0.0
    stop: float = math.inf

    def __post_init__(self) -> None:
        if not (math.isfinite(self.step) and self.step > 0.0):
            raise ValueError(f"step size must be a finite positive number, got {self.step!r}")
        if not math.isfinite(self.start):
            raise ValueError(f"start time must be finite, got {self.start!r}")
        if not 0.0 <= self.phase < 1.0:
            raise ValueError(f"grid phase must be in [0, 1), got {self.phase!r}")
        if not self.stop > self.start:
            raise ValueError(f"stop time must be after the start time {self.start!r}, got {self.stop!r}")
        object.__setattr__(self, "steps", self._count())  # asked at every step: computed once

    #: How many communication steps reach the stop time (0: no stop time).
    steps: int = field(init=False, repr=False, compare=False)

    def _count(self) -> int:
        if math.isinf(self.stop):
            return 0
        span = (self.stop - self.start) / self.step
        if self.phase == 0.0:
            return max(1, math.ceil(span - _SLACK))
        return 1 + max(0, math.ceil(span - self.phase - _SLACK))

    def point(self, k: int) -> float:
        """t_k: the stop time for the last step, t0 + (k - 1 + phase) h (phase 0: t0 + k h) before."""
        if k == 0:
            return self.start
        if 0 < self.steps <= k:
            return self.stop
        if self.phase == 0.0:
            return self.start + k * self.step
        return self.start + (k - 1 + self.phase) * self.step
