"""Convergence and passivity of a group of runs that differ only in the communication step.

- Errors against the reference run are taken at the coarser run's own communication points;
  the reference (a finer step) is interpolated linearly there, which is exact where the points
  coincide and otherwise O(h_ref^2), far below the O(h) coupling error being measured.
- The observed order is the least-squares slope of log error against log h over the widest run
  of consecutive grid steps (at least half of them) whose local slopes all agree with it (the
  asymptotic range); the range is reported, and a fit with no such range is flagged as not
  asymptotic.
- The reference's own error is estimated from the runs (Richardson): it is what the smallest
  steps' errors against it lack, and what makes the fit of those errors overstate the order.
- A step is passive when its run is passive at every phase tried (the worst case over where the
  impact falls within a step). The largest passive step is the largest step tried such that
  every step tried up to it is passive; bisection (in log h) between it and the first step that
  is not narrows the bracket, and a verification pass (pipeline) tries further steps below it,
  at more phases, and lowers the answer when one of them fails.
"""
from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

from orchestrator.study.grid import ROLE_GRID, round_sig
from orchestrator.study.task import STATUS_OK, STATUS_STOPPED

ERROR_METRICS = ("x_err_max", "x_err_rms", "fe_err_max", "fe_err_rms")
#: Local slopes may differ from the fitted order by this much inside the asymptotic range.
SLOPE_TOLERANCE = 0.3
MIN_FIT_POINTS = 3
#: A verification step fails when a phase is not passive or its max R exceeds this fraction of
#: the tolerance: the margin covers the places of the impact within a step that no phase
#: sampled (at one step, the worst of 64 phases was up to 10 % above the worst of 8).
VERIFY_MARGIN = 0.9


#: The row field that says up to when the errors were taken (s): the end of the shorter of the
#: run and its reference.
ERROR_SPAN = "errors_until"


def no_errors() -> dict[str, float]:
    """The error fields of a run with nothing to compare (it failed, or its reference did): NaN."""
    return {m: float("nan") for m in (*ERROR_METRICS, ERROR_SPAN)}


def trajectory_errors(run: Mapping[str, np.ndarray], ref: Mapping[str, np.ndarray]) -> dict[str, float]:
    """Max and RMS of |x - x_ref| and |f_e - f_e_ref| at the run's communication points, over the
    span both cover: a run or a reference that stopped early (IC at the singular pose) is compared
    up to the shorter one's end, never extrapolated. Also ERROR_SPAN, that end (NaN: nothing to
    compare)."""
    t, tr = np.asarray(run["t"]), np.asarray(ref["t"])
    if len(t) == 0 or len(tr) < 2:
        return no_errors()
    n = int(np.searchsorted(t, tr[-1] * (1 + 1e-12) + 1e-12, side="right"))  # the points within the reference
    if n == 0:
        return no_errors()
    t = t[:n]

    def dist(prefix: str) -> np.ndarray:
        d = [np.asarray(run[f"{prefix}[{i}]"])[:n] - np.interp(t, tr, np.asarray(ref[f"{prefix}[{i}]"]))
             for i in (1, 2)]
        return np.hypot(d[0], d[1])

    out = {ERROR_SPAN: float(t[-1])}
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


#: The error measures whose reference error is estimated: x's, which converge with the coupling's
#: order; f_e's do not follow a power of h (its jump at impact: max |f_e - f_e_ref| does not shrink).
REFERENCE_ERROR_METRICS = ("x_err_max", "x_err_rms")
#: Fixed-point iterations of reference_estimate (it settles in about 20 on the default scenario).
_ESTIMATE_ITERATIONS = 200


@dataclass(frozen=True)
class ReferenceEstimate:
    """The reference run's own error in one measure, and the order of the errors with it added."""

    error: float
    order: float


NO_ESTIMATE = ReferenceEstimate(float("nan"), float("nan"))


def reference_error(error: float, step: float, ref_step: float, order: float) -> float:
    """Richardson's estimate of the reference run's own error, from a run's error against it.

    If the run (at ``step``) and the reference (at ``ref_step``) both err by C h^p in the same
    direction, as runs of one coupling, algorithm and phase do in the asymptotic range, the run's
    error against the reference is C (step^p - ref_step^p), and the reference's own is
    C ref_step^p = error / ((step / ref_step)^p - 1). NaN when any input is not finite and
    positive or the reference is not the finer run."""
    if not all(math.isfinite(v) and v > 0.0 for v in (error, step, ref_step, order)) or not step > ref_step:
        return float("nan")
    gain = (step / ref_step) ** order - 1.0
    return error / gain if gain > 0.0 else float("nan")  # 0 for an order that rounds (h / h_ref)^p to 1


def reference_estimate(steps: Sequence[float], errors: Sequence[float], ref_step: float) -> ReferenceEstimate:
    """The reference's own error E and the order p that explain ``errors`` (against the reference,
    at ``steps``, ascending) as C h^p - E: the fixed point of p = the least-squares slope of
    log(e + E) against log h, E = reference_error(e at the smallest step, p). Fitting the
    measured errors alone overstates p (the smallest steps' errors lack the most) and so
    understates E. NO_ESTIMATE with fewer than two usable points or without a fixed point."""
    pts = sorted((h, e) for h, e in zip(steps, errors) if math.isfinite(e) and e > 0.0 and h > ref_step)
    if len(pts) < 2:
        return NO_ESTIMATE
    lh, e = np.log([h for h, _ in pts]), np.array([v for _, v in pts])
    E = 0.0
    for _ in range(_ESTIMATE_ITERATIONS):
        p = _slope(lh, np.log(e + E))
        new = reference_error(float(e[0]), pts[0][0], ref_step, p)
        if not math.isfinite(new):
            return NO_ESTIMATE
        if abs(new - E) <= 1e-9 * new:
            return ReferenceEstimate(new, _slope(lh, np.log(e + new)))
        E = new
    return NO_ESTIMATE


def reference_estimates(rows: Sequence[Mapping], ref_step: float,
                        fits: Mapping[str, "OrderFit"]) -> dict[str, ReferenceEstimate]:
    """Per x error measure, the reference's own error (reference_estimate) from the group's grid
    runs at phase 0, the reference's own phase, over the asymptotic range of the order fitted to
    the worst phase; NO_ESTIMATE where that fit is not asymptotic. Only meaningful for a group of
    the reference's own coupling (zoh)."""
    out = {}
    for m in REFERENCE_ERROR_METRICS:
        fit = fits.get(m, NO_FIT)
        if not fit.asymptotic:
            out[m] = NO_ESTIMATE
            continue
        at = {float(r["step"]): float(r.get(m, float("nan"))) for r in rows
              if r.get("role") == ROLE_GRID and float(r.get("phase", 0.0)) == 0.0 and r.get("status") in COMPARED
              and fit.h_min <= float(r["step"]) <= fit.h_max}
        out[m] = reference_estimate(list(at), list(at.values()), ref_step)
    return out


@dataclass(frozen=True)
class VerificationPass:
    """One verification pass on an answer h: further steps below it, each at every phase given."""

    answer: float  # the answer this pass tried to break
    steps: int  # how many steps it checked (the answer, steps over [h/2, h) and below h/2)
    phases: int  # at how many phases the steps (the answer itself at twice as many)
    failing: tuple[float, ...] = ()  # the steps of this pass that failed at some phase
    upper: int = 0  # of ``steps``, how many lie in [h/2, h) (the answer not counted)

    def describe(self) -> str:
        what = (f"{self.upper} steps in [h/2, h) and {self.steps - self.upper - 1} below, x {self.phases} phases; "
                f"the answer x {2 * self.phases}")
        if not self.failing:
            return f"{self.answer:.4g} s held ({what})"
        return (f"{self.answer:.4g} s broken at {', '.join(f'{h:.4g}' for h in self.failing)} s "
                f"({len(self.failing)} of the answer and {what})")


@dataclass(frozen=True)
class PassiveStep:
    """The largest step that keeps the loop passive, as a bracket [passive, not passive]."""

    largest: float  # nan: not passive even at the smallest step
    first_failing: float  # nan: passive at every step tried
    refined: bool = False
    resolution: float = float("nan")  # ratio of consecutive grid steps around the answer
    passes: tuple[VerificationPass, ...] = field(default_factory=tuple)
    verified: bool = False  # the last pass ran on this very answer and broke nothing
    failure: str = ""  # why first_failing failed: "not passive", or "within the margin" (verification)

    @property
    def lowered(self) -> bool:
        """A verification pass found a failing step below an earlier answer."""
        return any(p.failing for p in self.passes)

    def verification(self) -> str:
        """How the answer was verified, in one line (for the table and convergence.csv)."""
        if not math.isfinite(self.largest):
            return "nothing to verify"
        if not self.passes:
            return "not verified (no verification pass)"
        parts = [p.describe() for p in self.passes]
        head = "verified" if self.verified else "NOT verified (passes exhausted)"
        return f"{head}: " + "; ".join(parts)

    def describe(self) -> str:
        if not math.isfinite(self.largest):
            return f"none (not passive at {self.first_failing:.3g} s, the smallest step)"
        how = "bisection" if self.refined else "grid"
        if self.lowered:
            how += ", lowered by verification"
        if not math.isfinite(self.first_failing):
            return f">= {self.largest:.4g} s (passive at every step; {how})"
        why = "within the margin" if self.failure == "within the margin" else "not passive"
        return f"{self.largest:.4g} s ({why} at {self.first_failing:.4g} s; {how})"


def passive_bracket(steps: Sequence[float], passive: Sequence[bool]) -> PassiveStep:
    """The last step of the passive prefix (steps ascending) and the first step that is not.

    A step given more than once (several phases) is passive only if every entry is: the
    worst case over its phases."""
    verdict: dict[float, bool] = {}
    for h, ok in zip(steps, passive):
        verdict[h] = verdict.get(h, True) and bool(ok)
    largest = float("nan")
    for h in sorted(verdict):
        if not verdict[h]:
            return PassiveStep(largest, h)
        largest = h
    return PassiveStep(largest, float("nan"))


def bisection_step(lo: float, hi: float) -> float | None:
    """The geometric midpoint of a bracket, rounded to 3 significant digits; None when the
    bracket cannot be split further at that precision."""
    mid = round_sig(math.sqrt(lo * hi))
    return mid if lo < mid < hi else None


def verification_steps(answer: float, count: int, smallest: float, seed: str, avoid: Sequence[float] = (),
                       reuse: Sequence[float] = (), below: bool = True) -> tuple[list[float], list[float]]:
    """The steps of a verification pass on ``answer``: (new steps, reused steps).

    [answer/2, answer) is cut into ``count`` equal slices and every slice gets one step: a step
    of an earlier pass that lies in it (``reuse``: checked already, at every phase), else one
    drawn uniformly in it. With ``below``, ``count // 4`` more are drawn log-uniformly, one per
    slice, over [smallest, answer/2) when that range is not empty. New steps are rounded to 4
    significant digits; steps in ``avoid`` (the grid and every step tried) are left out.

    Random but reproducible: the draw is seeded by ``seed`` (the group and the answer), so a
    rerun of the same study tries the same steps and finds them in its store."""
    rng = np.random.default_rng(int.from_bytes(hashlib.sha256(seed.encode()).digest()[:8], "little"))
    lo = answer / 2.0
    width = (answer - lo) / count
    old = sorted(h for h in set(reuse) if lo <= h < answer)
    fresh, kept = [], []
    for i in range(count):
        a = lo + i * width
        inside = [h for h in old if a <= h < a + width]
        u = rng.random()  # drawn for every slice, so a slice's draw does not depend on the others
        if inside:
            kept.append(inside[0])
        else:
            fresh.append(a + u * width)
    if below and smallest < lo and count // 4:
        n = count // 4
        x, y = math.log(smallest), math.log(lo)
        fresh += [math.exp(x + (i + rng.random()) * (y - x) / n) for i in range(n)]
    seen = set(avoid) | set(kept)
    steps = []
    for h in fresh:
        h = round_sig(h, 4)
        if 0.0 < h < answer and h not in seen:
            steps.append(h)
            seen.add(h)
    return sorted(steps), kept


def grid_resolution(steps: Sequence[float], h: float) -> float:
    """The ratio of the grid steps that bracket h (or of the last two, beyond the grid)."""
    s = sorted(steps)
    if len(s) < 2 or not math.isfinite(h):
        return float("nan")
    for a, b in zip(s, s[1:]):
        if a <= h < b:
            return b / a
    return s[-1] / s[-2] if h >= s[-1] else s[1] / s[0]


# -- per step, over its phases ----------------------------------------------------------------------
#: The per-step statistics kept over phases (max over the run, so "worst" is the largest).
PHASE_METRICS = ("max_R", "max_E", "coupling_energy", *ERROR_METRICS, "wall_time")
#: The statuses whose trajectories are compared with the reference: a run that stopped (at the
#: singular pose, say) is compared up to where it stopped; its other metrics count only if it ended well.
COMPARED = (STATUS_OK, STATUS_STOPPED)


def _counted_statuses(metric: str) -> tuple[str, ...]:
    """The statuses of the runs whose ``metric`` a step's statistics take."""
    return COMPARED if metric in ERROR_METRICS else (STATUS_OK,)


@dataclass(frozen=True)
class StepStats:
    """The runs of one group at one step, over their phases: the verdict is the worst phase's."""

    step: float
    role: str  # grid, refine or verify (a grid or refine step that a pass checked too keeps its role)
    phases: int
    passive_phases: int
    values: Mapping[str, tuple[float, ...]]  # metric -> its value at each phase (NaN kept)
    worst_phase: float  # the phase of the largest max R (NaN: none finite)
    checked: bool = False  # a verification pass ran it too (at more phases)
    #: the earliest end of the errors' span over the phases that were compared short of their stop
    #: (a run or its reference stopped early); NaN when every phase was compared to its stop
    errors_until: float = float("nan")

    @property
    def passive(self) -> bool:
        """Passive at this step: passive at every phase (the minimum over phases)."""
        return self.phases > 0 and self.passive_phases == self.phases

    def _finite(self, metric: str) -> np.ndarray:
        a = np.asarray(self.values.get(metric, ()), dtype=float)
        return a[np.isfinite(a)]

    def worst(self, metric: str) -> float:
        """The largest value over phases; NaN if any phase has none (a failed run is the worst)."""
        a = np.asarray(self.values.get(metric, ()), dtype=float)
        return float(a.max()) if len(a) and np.isfinite(a).all() else float("nan")

    def median(self, metric: str) -> float:
        a = self._finite(metric)
        return float(np.median(a)) if len(a) else float("nan")

    def best(self, metric: str) -> float:
        a = self._finite(metric)
        return float(a.min()) if len(a) else float("nan")


def per_step(rows: Sequence[Mapping]) -> list[StepStats]:
    """Group a group's rows (grid, refine and verify runs) by step, ascending."""
    by: dict[float, list[Mapping]] = {}
    for r in rows:
        by.setdefault(float(r["step"]), []).append(r)
    out = []
    for h in sorted(by):
        rs = sorted(by[h], key=lambda r: r.get("phase", 0.0))
        values = {m: tuple(float(r.get(m, float("nan"))) if r.get("status") in _counted_statuses(m) else float("nan")
                           for r in rs) for m in PHASE_METRICS}
        spans = [float(r[ERROR_SPAN]) for r in rs if r.get("status") in COMPARED and ERROR_SPAN in r
                 and float(r.get("stop", 0.0)) - float(r[ERROR_SPAN]) > 0.5 * float(r["step"])]
        R = np.asarray(values["max_R"], dtype=float)
        worst_phase = float(rs[int(np.nanargmax(R))].get("phase", 0.0)) if np.isfinite(R).any() else float("nan")
        roles = sorted({str(r.get("role", "")) for r in rs}, key=lambda x: (x == "verify", x))
        out.append(StepStats(h, roles[0], len(rs),
                             sum(bool(r.get("status") == STATUS_OK and r.get("passive")) for r in rs), values,
                             worst_phase, "verify" in roles, min(spans) if spans else float("nan")))
    return out
