"""A study's plots: errors against h (log-log, worst over phases, fitted orders), max R and max E
against h (the band from the best to the worst phase, the worst as a line, the largest passive
step marked), max R against the grid phase at a few steps, and wall time against h. One line
per case and algorithm: colour = case (and axes), solid = Gauss-Seidel, dashed = Jacobi."""
from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from orchestrator.runs.analysis import R_TOLERANCE_FRACTION  # noqa: E402
from orchestrator.runs.figures import COLOURS  # noqa: E402
from orchestrator.runs.scenario import CASE_LABELS  # noqa: E402
from orchestrator.study.grid import axis_text  # noqa: E402

if TYPE_CHECKING:
    from orchestrator.study.outcome import GroupResult, StudyOutcome

STYLE = {"gauss-seidel": "-", "jacobi": "--"}
SHORT = {"gauss-seidel": "GS", "jacobi": "Jacobi"}
R_FLOOR = 1e-6
ERROR_PANELS = [("x_err_max", "max |x - x_ref| (m)"), ("x_err_rms", "RMS |x - x_ref| (m)"),
                ("fe_err_max", "max |f_e - f_e_ref| (N)"), ("fe_err_rms", "RMS |f_e - f_e_ref| (N)")]



#: Above this many groups a figure draws a row of panels per case, its legend beside the row: a
#: study over couplings or a parameter axis has dozens, which one legend in the axes buries.
LINES_PER_PANEL = 8


def _save(fig, path: Path) -> Path:
    """Lay the figure out, write it to ``path`` (legends beside the axes included) and release it."""
    fig.tight_layout()
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return Path(path)


def _rows(outcome: "StudyOutcome") -> list[list["GroupResult"]]:
    """The groups of each row of a figure: all in one, or one row per case when there are more
    than LINES_PER_PANEL."""
    groups = list(outcome.groups)
    if len(groups) <= LINES_PER_PANEL:
        return [groups]
    by_case: dict[str, list] = {}
    for g in groups:
        by_case.setdefault(g.case, []).append(g)
    return list(by_case.values())


def _legend_beside(ax) -> None:
    """The legend to the right of the axes, for a row with many lines."""
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=6, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)

class Palette:
    """A colour per case and axis combination; for a figure with a row per case (``by_axes``) a
    colour per axis combination, the same in every row."""

    def __init__(self, by_axes: bool = False):
        self.by_axes = by_axes
        self.colours: dict = {}

    def colour(self, g: "GroupResult") -> str:
        key = g.axes if self.by_axes else (g.case, g.axes)
        if key not in self.colours:
            base = COLOURS.get(g.case) if not g.axes else None
            self.colours[key] = base or f"C{len(self.colours) % 10}"
        return self.colours[key]


def _label(g: "GroupResult") -> str:
    axes = ", ".join(axis_text(n, v, short=True) for n, v in g.axes)
    return f"{CASE_LABELS.get(g.case, g.case)}{' [' + axes + ']' if axes else ''}, {SHORT.get(g.algorithm, g.algorithm)}"


def _legend(ax) -> None:
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=6)


def _xy(g: "GroupResult", metric: str, grid_only: bool = True, how: str = "worst") -> tuple[np.ndarray, np.ndarray]:
    """Steps and the metric over their phases (``how``: worst, median or best); grid steps only,
    or grid and refinement steps (the verification's steps are drawn apart)."""
    steps = [st for st in g.steps if st.role == "grid" or (not grid_only and st.role == "refine")]
    h = np.array([st.step for st in steps], dtype=float)
    v = np.array([getattr(st, how)(metric) for st in steps], dtype=float)
    return h, v


def _has_errors(g: "GroupResult") -> bool:
    return any(np.any(np.isfinite(e) & (e > 0)) for e in (_xy(g, m)[1] for m, _ in ERROR_PANELS))


def _row_figure(rows: list, ncols: int, single: tuple[float, float], width: float, per_row: float,
                extra: float) -> tuple:
    """(figure, axes[row][col], palette) with a row of ``ncols`` panels per row of groups: the
    ``single`` size for one row, else ``width`` wide and ``per_row`` high a row (plus ``extra``)."""
    one = len(rows) == 1
    fig, axes = plt.subplots(len(rows), ncols, figsize=single if one else (width, per_row * len(rows) + extra),
                             sharex=True, squeeze=False)
    return fig, axes, Palette(by_axes=not one)


def errors_figure(outcome: "StudyOutcome", path: Path) -> Path:
    rows = _rows(outcome)
    split = len(rows) > 1
    if split:  # a case none of whose runs has errors (every run failed, or its reference did) gets no row
        rows = [r for r in rows if any(_has_errors(g) for g in r)] or rows[:1]
    if not split:
        fig, axes = plt.subplots(2, 2, figsize=(11, 8), sharex=True)
        panels = [(ax, metric, ylabel, rows[0]) for ax, (metric, ylabel) in zip(axes.flat, ERROR_PANELS)]
        bottom = list(axes[-1])
    else:
        fig, axes = plt.subplots(len(rows), 4, figsize=(19, 3.3 * len(rows) + 0.6), sharex=True, squeeze=False)
        panels = [(ax, metric, ylabel, groups) for row, groups in zip(axes, rows)
                  for ax, (metric, ylabel) in zip(row, ERROR_PANELS)]
        bottom = list(axes[-1])
    palette = Palette(by_axes=split)
    for ax, metric, ylabel, groups in panels:
        for g in groups:
            h, e = _xy(g, metric)
            ok = np.isfinite(e) & (e > 0)
            if not ok.any():
                continue
            c, fit = palette.colour(g), g.fits[metric]
            order = "p = n/a" if not math.isfinite(fit.order) else \
                f"p = {fit.order:.2f}" if fit.asymptotic else f"p ~ {fit.order:.2f}, not asymptotic"
            ax.loglog(h[ok], e[ok], STYLE.get(g.algorithm, "-"), color=c, marker="o", ms=3, lw=1.0,
                      label=f"{_label(g)}: {order}")
            if fit.asymptotic:
                # the fitted line over its range, through the range's geometric centre
                sel = ok & (h >= fit.h_min) & (h <= fit.h_max)
                hc, ec = np.exp(np.mean(np.log(h[sel]))), np.exp(np.mean(np.log(e[sel])))
                hs = np.array([fit.h_min, fit.h_max])
                ax.loglog(hs, ec * (hs / hc) ** fit.order, color=c, lw=3.0, alpha=0.25)
        ax.set_ylabel(ylabel, fontsize=8 if split else None)
        ax.grid(True, which="both", lw=0.3)
        if not split:
            _legend(ax)
        elif metric == ERROR_PANELS[-1][0]:  # the orders differ by metric: the last panel's legend says the RMS force's
            _legend_beside(ax)
    for ax in bottom:
        ax.set_xlabel("communication step h (s)")
    fig.suptitle(f"Errors against the reference (h_ref = {outcome.study.ref_step:g} s, phase 0), at each run's own "
                 "communication points, worst over phases; shaded: the fitted asymptotic range"
                 + ("; a row per case, the orders in the legend are the last panel's" if split else ""),
                 fontsize=9)
    return _save(fig, path)


def passivity_figure(outcome: "StudyOutcome", path: Path) -> Path:
    rows = _rows(outcome)
    fig, axes, palette = _row_figure(rows, 2, single=(12, 4.8), width=14, per_row=3.6, extra=0.8)
    for (ax_r, ax_e), groups in zip(axes, rows):
        _passivity_row(ax_r, ax_e, groups, palette, beside=len(rows) > 1)
    for ax in axes[-1]:
        ax.set_xlabel("communication step h (s)")
    k = outcome.study.phases
    fig.suptitle(f"Passivity against h over {k} grid phase(s): line = worst phase, band = best to worst, "
                 "dots = the verification's steps (worst phase),\nx = a phase stopped or blew up; "
                 "star: the largest passive step" + ("; a row per case" if len(rows) > 1 else ""), fontsize=9)
    return _save(fig, path)


def _passivity_row(ax_r, ax_e, groups: list, palette: Palette, beside: bool) -> None:
    """max R and max E against h of ``groups`` on one pair of axes."""
    bounds = []
    for g in groups:
        c, ls = palette.colour(g), STYLE.get(g.algorithm, "-")
        h, r = _xy(g, "max_R", grid_only=False)
        _, r_best = _xy(g, "max_R", grid_only=False, how="best")
        # max R >= R(0) = 0; on log axes 0 is drawn at the floor. A step where some phase has no
        # finite value (the run stopped or blew up) has no worst: it is marked x at the top
        ok = np.isfinite(r)
        r = np.maximum(r, R_FLOOR)
        r_best = np.maximum(r_best, R_FLOOR)
        _, e = _xy(g, "max_E", grid_only=False)
        _, e_best = _xy(g, "max_E", grid_only=False, how="best")
        b = [r0.get("E0_plus_S0", np.nan) for r0 in g.rows]
        bounds += [v for v in b if math.isfinite(v)]
        ax_r.fill_between(h, r_best, r, where=ok, color=c, alpha=0.15, lw=0)
        ax_e.fill_between(h, e_best, e, where=np.isfinite(e), color=c, alpha=0.15, lw=0)
        ax_r.semilogx(h, r, ls, color=c, marker="o", ms=3, lw=1.0, label=_label(g))
        ax_e.semilogx(h, e, ls, color=c, marker="o", ms=3, lw=1.0, label=_label(g))
        for ax in (ax_r, ax_e):
            if (~ok).any():
                ax.plot(h[~ok], np.full((~ok).sum(), 1.0), "x", color=c, ms=5,
                        transform=ax.get_xaxis_transform())
        ver = [st for st in g.steps if st.role == "verify"]
        if ver:
            hv = np.array([st.step for st in ver])
            rv = np.array([st.worst("max_R") for st in ver])
            ax_r.semilogx(hv, np.where(np.isfinite(rv), np.maximum(rv, R_FLOOR), 1e6), ".", color=c, ms=3)
        hp = g.passive.largest
        if math.isfinite(hp):
            at = [st for st in g.steps if st.step == hp]
            if at:
                for ax, y in ((ax_r, max(at[0].worst("max_R"), R_FLOOR)), (ax_e, at[0].worst("max_E"))):
                    ax.plot([hp], [y], marker="*", ms=13, color=c, mec="k", mew=0.6, zorder=5)
    if bounds:
        bound = float(np.median(bounds))
        ax_r.axhline(R_TOLERANCE_FRACTION * bound, color="k", ls=":", lw=0.9,
                     label=f"tolerance {R_TOLERANCE_FRACTION:g} (E0 + S0)")
        ax_e.axhline(bound, color="k", ls=":", lw=0.9, label="E0 + S0")
    ax_r.set_yscale("log")
    ax_e.set_yscale("log")
    if bounds:
        # the passivity question lives near the bound; runs that blow up leave the chart
        ax_r.set_ylim(R_FLOOR / 2, 1e3 * bound)
        ax_e.set_ylim(0.8 * bound, 1e3 * bound)
    else:  # no run gave a value (every one failed): log axes need limits of their own; x marks the steps
        ax_r.set_ylim(R_FLOOR / 2, 1.0)
        ax_e.set_ylim(1e-3, 1.0)
    ax_r.set_ylabel(f"max R (J): energy the loop generated (<= {R_FLOOR:g} drawn at {R_FLOOR:g})",
                    fontsize=7 if beside else None)
    ax_e.set_ylabel("max E (J), the mode's energy", fontsize=8 if beside else None)
    for ax in (ax_r, ax_e):
        ax.grid(True, which="both", lw=0.3)
    if beside:  # one legend for the row: both panels draw the same lines
        _legend_beside(ax_e)
    else:
        _legend(ax_r)
        _legend(ax_e)


def _phase_steps(g: "GroupResult", count: int = 4) -> list:
    """A few grid steps of a group to show against the phase: the largest passive grid step, the
    first grid step that is not, and the grid steps just below."""
    grid = [st for st in g.steps if st.role == "grid"]
    if not grid:
        return []
    bad = [i for i, st in enumerate(grid) if not st.passive]
    top = bad[0] if bad else len(grid) - 1
    return grid[max(0, top - count + 1): top + 1]


def phase_figure(outcome: "StudyOutcome", path: Path) -> Path:
    """max R against the grid phase at a few steps, one panel per group."""
    groups = [g for g in outcome.groups
              if any(st.role == "grid" and math.isfinite(st.worst("max_R")) for st in g.steps)]
    n = max(1, len(groups))
    cols = min(4, n)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(max(4.2 * cols, 7.0), 3.4 * rows + 0.4), squeeze=False)
    for ax, g in zip(axes.flat, groups):
        tol = [R_TOLERANCE_FRACTION * r["E0_plus_S0"] for r in g.rows if math.isfinite(r.get("E0_plus_S0", np.nan))]
        for i, st in enumerate(_phase_steps(g)):
            rs = sorted((r for r in g.rows if r["step"] == st.step), key=lambda r: r["phase"])
            th = np.array([r["phase"] for r in rs])
            R = np.array([r.get("max_R", np.nan) if r.get("status") == "ok" else np.nan for r in rs], dtype=float)
            ax.semilogy(th, np.maximum(R, R_FLOOR), marker="o", ms=3, lw=1.0, color=f"C{i}",
                        label=f"h = {st.step * 1e3:.3g} ms" + ("" if st.passive else " (not passive)"))
        if tol:
            ax.axhline(float(np.median(tol)), color="k", ls=":", lw=0.9, label="tolerance")
        ax.set_title(_label(g), fontsize=8)
        ax.set_xlabel("grid phase theta (first step theta h)")
        ax.set_ylabel("max R (J)")
        ax.set_xlim(0, 1)
        ax.grid(True, which="both", lw=0.3)
        _legend(ax)
    for ax in list(axes.flat)[len(groups):]:
        ax.set_visible(False)
    fig.suptitle("max R against the grid phase theta at a few grid steps: the same h, the impact at another place "
                 "within a step", fontsize=9)
    return _save(fig, path)


def wall_time_figure(outcome: "StudyOutcome", path: Path) -> Path:
    rows = _rows(outcome)
    fig, axes, palette = _row_figure(rows, 1, single=(6.5, 4.5), width=9.5, per_row=3.0, extra=0.4)
    for (ax,), groups in zip(axes, rows):
        for g in groups:
            h, w = _xy(g, "wall_time", how="median")
            ok = np.isfinite(w) & (w > 0)
            if ok.any():
                ax.loglog(h[ok], w[ok], STYLE.get(g.algorithm, "-"), color=palette.colour(g), marker="o", ms=3,
                          lw=1.0, label=_label(g))
        ax.set_ylabel("wall time of the run (s),\nmedian over phases" if len(rows) > 1 else
                      "wall time of the run (s), median over phases", fontsize=8 if len(rows) > 1 else None)
        ax.grid(True, which="both", lw=0.3)
        (_legend_beside if len(rows) > 1 else _legend)(ax)
    axes[-1][0].set_xlabel("communication step h (s)")
    return _save(fig, path)


def write_plots(outcome: "StudyOutcome", out_dir: Path) -> dict[str, Path]:
    out_dir = Path(out_dir)
    return {"errors.png": errors_figure(outcome, out_dir / "errors.png"),
            "passivity.png": passivity_figure(outcome, out_dir / "passivity.png"),
            "phase.png": phase_figure(outcome, out_dir / "phase.png"),
            "wall_time.png": wall_time_figure(outcome, out_dir / "wall_time.png")}
