"""Figures that correspond to the paper's Figs. 3-11: contact force with the 1 N bound, energy
with the E0 + S0 line, and f_m; one figure per case and one with the cases overlaid."""
from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from orchestrator.runs.analysis import Series, Summary  # noqa: E402
from orchestrator.runs.runner import RunResult  # noqa: E402

#: The paper's figure numbers (force, energy, f_m) per case.
PAPER_FIGURES = {"pic_exact": (3, 4, 5), "pic_mass1.8": (6, 7, 8), "rpic": (9, 10, 11)}
COLOURS = {"pic_exact": "tab:blue", "pic_mass1.8": "tab:red", "rpic": "tab:green", "ic": "tab:grey"}


def force_bound(kd: float, energy_bound: float) -> float:
    """NOTES 2.5: at rest in contact |f_e| <= sqrt(2 kd (E0 + S0)) (1 N in the paper)."""
    return math.sqrt(2.0 * kd * energy_bound)


def _energy_label(case: str) -> str:
    return "E, Eq. (17)" if case == "rpic" else "E, Eq. (4)"


def _panels(axes, result: RunResult, s: Series, summary: Summary, colour: str, label: str) -> None:
    t = result.time
    bound = summary.E0_plus_S0
    axes[0].plot(t, s.fe_norm, color=colour, lw=1.0, label=label)
    axes[0].axhline(force_bound(result.parameters["controller"]["kd"], bound), color="k", ls="--", lw=0.8)
    axes[1].plot(t, s.E, color=colour, lw=1.0, label=label)
    axes[1].axhline(bound, color="k", ls="--", lw=0.8)
    axes[2].plot(t, s.f_m[:, 0], color=colour, lw=1.0, label=f"{label}: f_m[1]")
    axes[2].plot(t, s.f_m[:, 1], color=colour, lw=1.0, ls=":", label=f"{label}: f_m[2]")
    if not result.completed:
        for ax in axes:
            ax.axvline(summary.stopped_at, color=colour, ls="-.", lw=0.8)


def _style(axes, stop: float, bound: float) -> None:
    axes[0].set_ylabel("|f_e| (N)")
    # linear up to 1 N, logarithmic above: the bound and the impact peaks both stay readable
    axes[0].set_yscale("symlog", linthresh=1.0, linscale=1.5)
    axes[0].set_ylim(0.0, 200.0)
    axes[1].set_ylabel("E (J)")
    axes[1].set_ylim(0.0, 1.6 * bound)
    axes[2].set_ylabel("f_m (N)")
    axes[2].set_xlabel("t (s)")
    for ax in axes:
        ax.set_xlim(0.0, stop)
        ax.grid(True, lw=0.3)


def case_figure(result: RunResult, s: Series, summary: Summary, out: Path) -> Path:
    """Force, energy and f_m of one case (Figs. 3-5, 6-8 or 9-11 for the paper's cases)."""
    case = result.scenario.case
    fig, axes = plt.subplots(3, 1, figsize=(7, 8), sharex=True)
    _panels(axes, result, s, summary, COLOURS.get(case, "tab:blue"), result.scenario.label)
    _style(axes, result.scenario.stop, summary.E0_plus_S0)
    nums = PAPER_FIGURES.get(case)
    titles = ["contact force; dashed: the bound sqrt(2 kd (E0 + S0))",
              f"{_energy_label(case)}; dashed: E0 + S0", "f_m, Eq. (16)"]
    for i, ax in enumerate(axes):
        prefix = f"Fig. {nums[i]}: " if nums else ""
        ax.set_title(prefix + titles[i], fontsize=9)
    verdict = "passive" if summary.passive else "NOT passive"
    end = "" if result.completed else f", stopped at {summary.stopped_at:.3f} s"
    fig.suptitle(f"{result.scenario.label} (h = {result.scenario.step:g} s, {result.scenario.algorithm}): "
                 f"{verdict}{end}", fontsize=10)
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out


def overlay_figure(items: Sequence[tuple[RunResult, Series, Summary]], out: Path) -> Path:
    """All cases overlaid: force, energy (the mode's), f_m."""
    fig, axes = plt.subplots(3, 1, figsize=(7, 8), sharex=True)
    stop, bound = 0.0, 0.0
    for result, s, summary in items:
        case = result.scenario.case
        _panels(axes, result, s, summary, COLOURS.get(case, "tab:blue"), result.scenario.label)
        stop, bound = max(stop, result.scenario.stop), max(bound, summary.E0_plus_S0)
    _style(axes, stop, bound)
    axes[0].set_title("contact force; dashed: the 1 N bound", fontsize=9)
    axes[1].set_title("E (Eq. 4 for IC and PIC, Eq. 17 for RPIC); dashed: E0 + S0", fontsize=9)
    axes[2].set_title("f_m, Eq. (16)", fontsize=9)
    axes[0].legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out
