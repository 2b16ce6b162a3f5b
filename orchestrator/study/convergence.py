"""Convergence and passivity of a group of runs that differ only in the communication step.

- Errors against the reference run are taken at the coarser run's own communication points;
  the reference (a finer step) is interpolated linearly there, which is exact where the points
  coincide and otherwise O(h_ref^2), far below the O(h) coupling error being measured.
- The observed order is the least-squares slope of log error against log h over the widest run
  of consecutive grid steps (at least half of them) whose local slopes all agree with it (the
  asymptotic range); the range is reported, and a fit with no such range is flagged as not
  asymptotic.
- The largest passive step is the largest grid step below which every grid step is passive;
  bisection (in log h) between it and the first step that is not narrows the bracket.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from orchestrator.study.grid import round_sig

ERROR_METRICS = ("x_err_max", "x_err_rms", "fe_err_max", "fe_err_rms")
#: Local slopes may differ from the fitted order by this much inside the asymptotic range.
SLOPE_TOLERANCE = 0.3
MIN_FIT_POINTS = 3


def trajectory_errors(run: Mapping[str, np.ndarray], ref: Mapping[str, np.ndarray]) -> dict[str, float]:
    """Max and RMS of |x - x_ref| and |f_e - f_e_ref| at the run's communication points."""
    t, tr = np.asarray(run["t"]), np.asarray(ref["t"])
    nan = {m: float("nan") for m in ERROR_METRICS}
    if len(t) == 0 or len(tr) < 2 or t[-1] > tr[-1] * (1 + 1e-12) + 1e-12:
        return nan  # the reference must cover the run

    def dist(prefix: str) -> np.ndarray:
        d = [np.asarray(run[f"{prefix}[{i}]"]) - np.interp(t, tr, np.asarray(ref[f"{prefix}[{i}]"]))
             for i in (1, 2)]
        return np.hypot(d[0], d[1])

    out = {}
    for prefix, name in (("x", "x"), ("fe", "fe")):
        e = dist(prefix)
        if not np.isfinite(e).all():
            out[f"{name}_err_max"] = out[f"{name}_err_rms"] = float("nan")
            continue
        out[f"{name}_err_max"] = float(e.max())
        out[f"{name}_err_rms"] = float(np.sqrt(np.mean(e**2)))
    return out


@dataclass(frozen=True)
class OrderFit:
    """A fitted convergence order and the step range it holds over."""

    order: float
    h_min: float
    h_max: float
    points: int
    asymptotic: bool  # False: no range of >= 3 steps with consistent slopes; fitted over all

    def describe(self) -> str:
        if not math.isfinite(self.order):
            return "n/a"
        flag = "" if self.asymptotic else " (not asymptotic)"
        return f"{self.order:.2f} over {self.h_min:.3g}-{self.h_max:.3g} s ({self.points} steps){flag}"


NO_FIT = OrderFit(float("nan"), float("nan"), float("nan"), 0, False)


def _slope(lh: np.ndarray, le: np.ndarray) -> float:
    return float(np.polyfit(lh, le, 1)[0])


def fit_order(steps: Sequence[float], errors: Sequence[float], min_points: int = MIN_FIT_POINTS,
              tolerance: float = SLOPE_TOLERANCE) -> OrderFit:
    """Least-squares order over the widest window of consecutive steps (ties: the smallest
    steps) in which every local slope is within ``tolerance`` of the window's fitted slope.

    The window must hold at least ``min_points`` steps and half of the usable ones: three
    points out of thirteen that happen to line up are not a convergence regime.
    """
    pts = sorted((h, e) for h, e in zip(steps, errors) if math.isfinite(e) and e > 0.0 and h > 0.0)
    if len(pts) < 2:
        return NO_FIT
    lh = np.log([h for h, _ in pts])
    le = np.log([e for _, e in pts])
    n = len(pts)
    min_points = max(min_points, (n + 1) // 2)
    if n < min_points:
        return OrderFit(_slope(lh, le), pts[0][0], pts[-1][0], n, False)
    local = np.diff(le) / np.diff(lh)
    for width in range(n, min_points - 1, -1):
        for i in range(0, n - width + 1):
            j = i + width
            p = _slope(lh[i:j], le[i:j])
            if np.all(np.abs(local[i:j - 1] - p) <= tolerance):
                return OrderFit(p, pts[i][0], pts[j - 1][0], width, True)
    return OrderFit(_slope(lh, le), pts[0][0], pts[-1][0], n, False)


@dataclass(frozen=True)
class PassiveStep:
    """The largest step that keeps the loop passive, as a bracket [passive, not passive]."""

    largest: float  # nan: not passive even at the smallest step
    first_failing: float  # nan: passive at every step tried
    refined: bool = False

    def describe(self) -> str:
        if not math.isfinite(self.largest):
            return f"none (not passive at {self.first_failing:.3g} s, the smallest step)"
        if not math.isfinite(self.first_failing):
            return f">= {self.largest:.3g} s (passive at every step)"
        how = "bisection" if self.refined else "grid"
        return f"{self.largest:.3g} s (not passive at {self.first_failing:.3g} s; {how})"


def passive_bracket(steps: Sequence[float], passive: Sequence[bool]) -> PassiveStep:
    """The last step of the passive prefix (steps ascending) and the first step that is not."""
    pairs = sorted(zip(steps, passive))
    largest = float("nan")
    for h, ok in pairs:
        if not ok:
            return PassiveStep(largest, h)
        largest = h
    return PassiveStep(largest, float("nan"))


def bisection_step(lo: float, hi: float) -> float | None:
    """The geometric midpoint of a bracket, rounded to 3 significant digits; None when the
    bracket cannot be split further at that precision."""
    mid = round_sig(math.sqrt(lo * hi))
    return mid if lo < mid < hi else None
