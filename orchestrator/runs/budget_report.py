"""``rpic budget``: the energy budget (orchestrator/runs/budget.py) of cases x algorithms x
couplings x steps, as budget.csv, budget.png (the parts at max R against h) and trace.png (the
parts summed over time, at one step)."""
from __future__ import annotations

import csv
import itertools
import os
import sys
from dataclasses import replace
from pathlib import Path
from typing import Sequence

import numpy as np

from orchestrator.interrupt import interrupted, signals_deferred
from orchestrator.runs.budget import PART_NAMES, PARTS, budget, budget_row
from orchestrator.runs.pool import as_they_end, ended_unheard, process_pool
from orchestrator.runs.runner import run_scenario
from orchestrator.runs.scenario import CASE_LABELS, Scenario

DEFAULT_STEPS = (1e-3, 2e-3, 5e-3, 1e-2, 2e-2)
DEFAULT_CASES = ("pic_exact", "pic_mass1.8", "rpic")
COLOURS = {"G": "tab:red", "L": "tab:purple", "C": "tab:blue", "H": "tab:orange", "P": "tab:grey"}


def _one(scenario: Scenario, fmu_dir: Path) -> tuple[dict, dict]:
    """The budget row of one run and, for the trace figure, its time and summed parts."""
    result = run_scenario(scenario, fmu_dir)
    b = budget(result)
    trace = {"t": result.time, "R": b.R, **{p: b.cumulative(p) for p in PARTS}}
    return budget_row(result, b), trace


def run_budget(out_dir: Path, fmu_dir: Path, base: Scenario = Scenario(), cases: Sequence[str] = DEFAULT_CASES,
               algorithms: Sequence[str] = ("gauss-seidel", "jacobi"), couplings: Sequence[str] = ("zoh",),
               steps: Sequence[float] = DEFAULT_STEPS, trace_step: float = 5e-3,
               workers: int | None = None) -> list[dict]:
    """Run every combination, write budget.csv, budget.png and trace.png under ``out_dir``; the rows."""
    steps = sorted(set(steps) | {trace_step})
    # every name and value checked by Scenario before anything is written or run
    # an element's parameters go to the runs whose coupling uses them
    scenarios = [replace(base, case=c, algorithm=a, coupling=k, step=h).only_used()
                 for c, a, k, h in itertools.product(cases, algorithms, couplings, steps)]
    for sc in scenarios:  # and what only the whole run's values show (a step longer than the run, the work)
        sc.effective_parameters()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    workers = workers or min(len(scenarios), os.cpu_count() or 1)
    ended: dict[int, dict] = {}  # the rows by the scenario's index, as the runs end
    traces = {}
    index: dict = {}
    heard: set = set()

    def done(f) -> None:
        sc, (row, trace) = scenarios[index[f]], f.result()
        ended[index[f]] = row
        if sc.step == trace_step:
            traces[(sc.case, sc.algorithm, sc.coupling)] = trace
        print(f"[{len(ended)}/{len(scenarios)}] {sc.case} {sc.algorithm} {sc.coupling} h = {sc.step:g} s: "
              f"max R = {row['max_R']:.3g} J\n", end="", file=sys.stderr, flush=True)  # one write, as reproduce's
        heard.add(f)  # last: a run cut short here is heard again below

    try:
        with process_pool(workers) as pool:
            index.update({pool.submit(_one, sc, fmu_dir): i for i, sc in enumerate(scenarios)})
            for f in as_they_end(index):
                done(f)
    except KeyboardInterrupt:
        for f in ended_unheard(index, heard):
            done(f)
        if len(ended) == len(scenarios):  # every run had ended (the signal came as the pool closed)
            _write_all(ended, traces, trace_step, out_dir)
            raise interrupted(_all_written(ended, out_dir)) from None
        rows = [ended[i] for i in sorted(ended)]
        if rows:  # this budget's rows, and no figure of an earlier one beside them
            with signals_deferred():
                for name in ("budget.png", "trace.png"):
                    (out_dir / name).unlink(missing_ok=True)
                write_rows(rows, out_dir / "budget.csv")
        rest = [f"{sc.case} {sc.algorithm} {sc.coupling} h = {sc.step:g} s" for i, sc in enumerate(scenarios)
                if i not in ended]
        earlier = [n for n in ("budget.csv", "budget.png", "trace.png") if (out_dir / n).exists()]
        raise interrupted((f"budget.csv holds the {len(rows)} of {len(scenarios)} runs that ended, the figures are "
                           f"not drawn" if rows else "no run had ended, nothing written"
                           + (f" ({', '.join(earlier)} there as {'they were' if len(earlier) > 1 else 'it was'})"
                              if earlier else ""))
                          + (f"; not run to the end: {', '.join(rest)}" if rest else "")) from None
    try:
        return _write_all(ended, traces, trace_step, out_dir)
    except KeyboardInterrupt:
        raise interrupted(_all_written(ended, out_dir)) from None


def _write_all(ended: dict[int, dict], traces: dict, trace_step: float, out_dir: Path) -> list[dict]:
    """budget.csv and both figures, written whole: an interruption meanwhile is heard once they are."""
    rows = [ended[i] for i in sorted(ended)]  # in the order of the scenarios, as before
    with signals_deferred():
        write_rows(rows, out_dir / "budget.csv")
        budget_figure(rows, out_dir / "budget.png")
        trace_figure(traces, trace_step, out_dir / "trace.png")
    return rows


def _all_written(ended: dict, out_dir: Path) -> str:
    return f"all {len(ended)} runs in budget.csv, and budget.png and trace.png, written to {str(out_dir)!r}"


def write_rows(rows: Sequence[dict], path: Path) -> Path:
    with Path(path).open("w", newline="") as fh:
        # every row's columns, in order: runs of another coupling have other overrides (blank here)
        w = csv.DictWriter(fh, fieldnames=list(dict.fromkeys(k for r in rows for k in r)), restval="")
        w.writeheader()
        w.writerows(rows)
    return path


def _panels(keys: Sequence[tuple]) -> tuple:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = min(2, len(keys)) or 1
    n_rows = max(1, -(-len(keys) // cols))
    fig, axes = plt.subplots(n_rows, cols, figsize=(6.0 * cols, 3.6 * n_rows), squeeze=False)
    for ax in list(axes.flat)[len(keys):]:
        ax.set_visible(False)
    return plt, fig, list(axes.flat)


def _title(key: tuple) -> str:
    case, algorithm, coupling = key
    return f"{CASE_LABELS.get(case, case)}, {algorithm}" + ("" if coupling == "zoh" else f", {coupling}")


def budget_figure(rows: Sequence[dict], path: Path) -> Path:
    """Per case, algorithm and coupling: each part summed up to max R (bars, mJ) and max R (line)
    against the step: what makes the peak at each h."""
    keys = list(dict.fromkeys((r["case"], r["algorithm"], r["coupling"]) for r in rows))
    plt, fig, axes = _panels(keys)
    for ax, key in zip(axes, keys):
        rs = sorted((r for r in rows if (r["case"], r["algorithm"], r["coupling"]) == key), key=lambda r: r["step"])
        x = np.arange(len(rs))
        width = 0.8 / len(PARTS)
        for i, p in enumerate(PARTS):
            ax.bar(x + (i - 2) * width, [1e3 * r[f"{p}_at_max_R"] for r in rs], width, color=COLOURS[p],
                   label=f"{p}: {PART_NAMES[p]}")
        ax.plot(x, [1e3 * r["max_R"] for r in rs], "k.-", label="max R")
        ax.set_xticks(x, [f"{1e3 * r['step']:g}" for r in rs])
        ax.set_yscale("symlog", linthresh=0.1)
        ax.axhline(0.0, color="k", lw=0.5)
        ax.set_title(_title(key), fontsize=9)
        ax.set_xlabel("h (ms)")
        ax.set_ylabel("mJ, summed up to max R")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def trace_figure(traces: dict, step: float, path: Path) -> Path:
    """Per case, algorithm and coupling at one step: R and each part summed over time (mJ)."""
    keys = list(traces)
    plt, fig, axes = _panels(keys)
    for ax, key in zip(axes, keys):
        tr = traces[key]
        for p in PARTS:
            ax.plot(tr["t"], 1e3 * tr[p], color=COLOURS[p], lw=1.0, label=p)
        ax.plot(tr["t"], 1e3 * tr["R"], "k", lw=1.4, label="R")
        ax.set_title(f"{_title(key)}, h = {1e3 * step:g} ms", fontsize=9)
        ax.set_xlabel("t (s)")
        ax.set_ylabel("mJ")
    axes[0].legend(fontsize=7, ncol=3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)
