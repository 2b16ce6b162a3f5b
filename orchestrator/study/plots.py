"""A study's plots: errors against h (log-log, fitted orders), max R and max E against h with the
largest passive step marked, and wall time against h. One line per case and algorithm:
colour = case (and axes), solid = Gauss-Seidel, dashed = Jacobi."""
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

if TYPE_CHECKING:
    from orchestrator.study.outcome import GroupResult, StudyOutcome

STYLE = {"gauss-seidel": "-", "jacobi": "--"}
SHORT = {"gauss-seidel": "GS", "jacobi": "Jacobi"}
R_FLOOR = 1e-6
ERROR_PANELS = [("x_err_max", "max |x - x_ref| (m)"), ("x_err_rms", "RMS |x - x_ref| (m)"),
                ("fe_err_max", "max |f_e - f_e_ref| (N)"), ("fe_err_rms", "RMS |f_e - f_e_ref| (N)")]


def _colour(g: "GroupResult", palette: dict) -> str:
    key = (g.case, g.axes)
    if key not in palette:
        base = COLOURS.get(g.case) if not g.axes else None
        palette[key] = base or f"C{len(palette) % 10}"
    return palette[key]


def _label(g: "GroupResult") -> str:
    axes = ", ".join(f"{n.split('.', 1)[1]}={v:g}" for n, v in g.axes)
    return f"{CASE_LABELS.get(g.case, g.case)}{' [' + axes + ']' if axes else ''}, {SHORT.get(g.algorithm, g.algorithm)}"


def _legend(ax) -> None:
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=6)


def _xy(g: "GroupResult", metric: str, grid_only: bool = True) -> tuple[np.ndarray, np.ndarray]:
    rows = [r for r in g.rows if (r["role"] == "grid" or not grid_only)]
    h = np.array([r["step"] for r in rows], dtype=float)
    v = np.array([r.get(metric, np.nan) for r in rows], dtype=float)
    return h, v


def errors_figure(outcome: "StudyOutcome", path: Path) -> Path:
    fig, axes = plt.subplots(2, 2, figsize=(11, 8), sharex=True)
    palette: dict = {}
    for ax, (metric, ylabel) in zip(axes.flat, ERROR_PANELS):
        for g in outcome.groups:
            h, e = _xy(g, metric)
            ok = np.isfinite(e) & (e > 0)
            if not ok.any():
                continue
            c, fit = _colour(g, palette), g.fits[metric]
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
        ax.set_ylabel(ylabel)
        ax.grid(True, which="both", lw=0.3)
        _legend(ax)
    for ax in axes[-1]:
        ax.set_xlabel("communication step h (s)")
    fig.suptitle(f"Errors against the reference (h_ref = {outcome.study.ref_step:g} s), at each run's own "
                 "communication points; shaded: the fitted asymptotic range", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def passivity_figure(outcome: "StudyOutcome", path: Path) -> Path:
    fig, (ax_r, ax_e) = plt.subplots(1, 2, figsize=(12, 4.8), sharex=True)
    palette: dict = {}
    bounds = []
    for g in outcome.groups:
        c, ls = _colour(g, palette), STYLE.get(g.algorithm, "-")
        h, r = _xy(g, "max_R", grid_only=False)
        r = np.maximum(r, R_FLOOR)  # max R >= R(0) = 0; on log axes 0 is drawn at the floor
        _, e = _xy(g, "max_E", grid_only=False)
        _, b = _xy(g, "E0_plus_S0", grid_only=False)
        bounds += [v for v in b if math.isfinite(v)]
        ax_r.semilogx(h, r, ls, color=c, marker="o", ms=3, lw=1.0, label=_label(g))
        ax_e.semilogx(h, e, ls, color=c, marker="o", ms=3, lw=1.0, label=_label(g))
        hp = g.passive.largest
        if math.isfinite(hp):
            i = int(np.argmin(np.abs(h - hp)))
            for ax, y in ((ax_r, r[i]), (ax_e, e[i])):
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
    ax_r.set_ylabel(f"max R (J): energy the loop generated (<= {R_FLOOR:g} drawn at {R_FLOOR:g})")
    ax_e.set_ylabel("max E (J), the mode's energy")
    for ax in (ax_r, ax_e):
        ax.set_xlabel("communication step h (s)")
        ax.grid(True, which="both", lw=0.3)
        _legend(ax)
    fig.suptitle("Passivity against h; star: the largest passive step of each case and algorithm", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def wall_time_figure(outcome: "StudyOutcome", path: Path) -> Path:
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    palette: dict = {}
    for g in outcome.groups:
        h, w = _xy(g, "wall_time")
        ok = np.isfinite(w) & (w > 0)
        if ok.any():
            ax.loglog(h[ok], w[ok], STYLE.get(g.algorithm, "-"), color=_colour(g, palette), marker="o", ms=3,
                      lw=1.0, label=_label(g))
    ax.set_xlabel("communication step h (s)")
    ax.set_ylabel("wall time of the run (s)")
    ax.grid(True, which="both", lw=0.3)
    _legend(ax)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def write_plots(outcome: "StudyOutcome", out_dir: Path) -> dict[str, Path]:
    out_dir = Path(out_dir)
    return {"errors.png": errors_figure(outcome, out_dir / "errors.png"),
            "passivity.png": passivity_figure(outcome, out_dir / "passivity.png"),
            "wall_time.png": wall_time_figure(outcome, out_dir / "wall_time.png")}
