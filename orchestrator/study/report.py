"""A study's tables: one row per run, i.e. per (step, phase) (CSV, and Parquet when pyarrow is
installed), per group the largest passive step with how it was verified and the orders fitted
to the worst and to the median error over phases, and a text summary that judges each step by
its worst phase."""
from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

from orchestrator.runs.analysis import R_TOLERANCE_FRACTION
from orchestrator.study import convergence as cv
from orchestrator.study.convergence import ERROR_METRICS, ERROR_SPAN, VERIFY_MARGIN
from orchestrator.runs.scenario import CASE_LABELS
from orchestrator.study.grid import axis_text

if TYPE_CHECKING:
    from orchestrator.study.outcome import GroupResult, StudyOutcome

FIRST = ["key", "role", "case", "algorithm", "step", "phase", "stop", "start", "status", "completed", "error", "passive",
         "steps", "wall_time", "analysis_time", "task_time", "stopped_at", "first_contact", "peak_fe", "final_fe", "E0_plus_S0",
         "max_E", "max_R", "min_S", "max_wall_work", "coupling_energy", "max_abs_coupling_energy",
         "reference_step", *ERROR_METRICS, ERROR_SPAN]



def _cell(text: str) -> str:
    """A markdown table cell: a | inside it would end the cell."""
    return text.replace("|", "\\|")

def columns(rows: Sequence[dict]) -> list[str]:
    """Identity and metrics first, then grid axes and every parameter, in a stable order."""
    seen = dict.fromkeys(c for c in FIRST if any(c in r for r in rows))
    rest = sorted({k for r in rows for k in r} - set(seen))
    return list(seen) + rest


def write_csv(rows: Sequence[dict], path: Path) -> Path:
    cols = columns(rows)
    with Path(path).open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols, restval="")
        w.writeheader()
        for r in rows:
            w.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in r.items()})
    return Path(path)


def write_parquet(rows: Sequence[dict], path: Path) -> Path | None:
    """The same table as Parquet; None when pyarrow is not installed (it is optional)."""
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return None
    cols = columns(rows)
    table = pa.Table.from_pylist([{c: r.get(c) for c in cols} for r in rows])
    pq.write_table(table, path)
    return Path(path)


def _label(g: "GroupResult") -> str:
    axes = ", ".join(axis_text(n, v) for n, v in g.axes)
    return CASE_LABELS.get(g.case, g.case) + (f" [{axes}]" if axes else "")


def convergence_rows(groups: Sequence["GroupResult"]) -> list[dict]:
    """Per group: the largest passive step (every step tried up to it passive at every phase
    tried), the first step that is not, how the answer was found and verified, and the orders
    (``order_worst_*`` from the worst error over phases at each grid step, ``order_median_*``
    from the median)."""
    out = []
    for g in groups:
        p = g.passive
        row = {"case": g.case, "algorithm": g.algorithm, **dict(g.axes),
               "largest_passive_step": p.largest, "first_non_passive_step": p.first_failing,
               "first_failure": p.failure, "grid_resolution": p.resolution, "refined": p.refined, "verified": p.verified,
               "lowered_by_verification": p.lowered, "verification_passes": len(p.passes),
               "verification_steps": sum(v.steps for v in p.passes), "verification": p.verification()}
        for m, est in g.reference_errors.items():
            row.update({f"reference_error_{m}": est.error, f"reference_order_{m}": est.order})
        for kind, fits in (("worst", g.fits), ("median", g.median_fits)):
            for m, fit in fits.items():
                row.update({f"order_{kind}_{m}": fit.order, f"order_{kind}_{m}_h_min": fit.h_min,
                            f"order_{kind}_{m}_h_max": fit.h_max, f"order_{kind}_{m}_points": fit.points,
                            f"order_{kind}_{m}_asymptotic": fit.asymptotic})
        out.append(row)
    return out


def _fmt(v: float, spec: str = ".3g") -> str:
    return format(v, spec) if math.isfinite(v) else "-"


def _order(g: "GroupResult", metric: str) -> str:
    worst, median = g.fits[metric], g.median_fits.get(metric)
    text = worst.describe()
    if median is not None and math.isfinite(median.order):
        text += f"; median {median.order:.2f}"
    return text


def _three(st, metric: str) -> str:
    return " / ".join(_fmt(f(metric)) for f in (st.worst, st.median, st.best))


def step_table(g: "GroupResult") -> list[str]:
    """One line per step of a group: the verdict over phases, max R, max E and the four error
    measures as worst / median / best over phases (``(to t s)``: some run or the reference stopped
    early, and the errors are those up to t, the earliest such end)."""
    head = ["h (s)", "role", "passive phases", "worst phase", "max R (J) worst / median / best",
            "max E (J) worst / median / best", "max |x - x_ref| (m) worst / median / best",
            "rms |x - x_ref| (m) worst / median / best", "max |f_e - f_e_ref| (N) worst / median / best",
            "rms |f_e - f_e_ref| (N) worst / median / best"]
    lines = ["| " + " | ".join(_cell(h) for h in head) + " |", "|" + "---|" * len(head)]
    for st in g.steps:
        verdict = f"{st.passive_phases}/{st.phases}" + ("" if st.passive else " **not passive**")
        role = st.role + (" + verify" if st.checked and st.role != "verify" else "")
        short = f" (to {st.errors_until:.4g} s)" if math.isfinite(st.errors_until) else ""
        cells = [f"{st.step:.4g}", role, verdict, _fmt(st.worst_phase, ".4g"), _three(st, "max_R"),
                 _three(st, "max_E"), *(_three(st, m) + short for m in ERROR_METRICS)]
        lines.append("| " + " | ".join(_cell(c) for c in cells) + " |")
    return lines


def reference_text(g: "GroupResult", smallest: float) -> str:
    """One line on the reference run's own error in max |x - x_ref|: the estimate, the order with
    it added back, and the share of the smallest step's true error it is, (h_ref / h)^p."""
    est = g.reference_errors.get("x_err_max", cv.NO_ESTIMATE)
    if not math.isfinite(est.error):
        return "no estimate (no asymptotic order, or no group of the reference's coupling)"
    head = f"reference step {g.reference['step']:.3g} s: max |x - x_ref| off by about {est.error:.2g} m"
    if not math.isfinite(est.order):  # another coupling: its errors are not the reference's kind
        return f"{head} (estimated from the group of the reference's coupling)"
    share = (g.reference["step"] / smallest) ** est.order
    return (f"{head}, {share:.0%} of the true error at {smallest:.3g} s, which the table understates by that much; "
            f"with it added back the order is {est.order:.2f} (the table's {g.fits['x_err_max'].order:.2f} is "
            f"fitted to errors that lack it)")


def summary_text(outcome: "StudyOutcome") -> str:
    """Markdown: per case, Gauss-Seidel and Jacobi side by side; then every group's steps."""
    st = outcome.study
    lines = [f"Step-size study: {len(st.steps)} steps {st.steps[0]:g}-{st.steps[-1]:g} s at {st.phases} grid "
             f"phase(s) theta = j/{st.phases} each, stop {st.base.stop:g} s, reference step {st.ref_step:g} s "
             f"(phase 0), {len(outcome.rows)} runs.",
             f"Passive: run completed, max R <= {R_TOLERANCE_FRACTION:g} (E0 + S0) and min S > 0. A step is passive "
             f"when it is passive at every phase tried (its worst phase). The largest passive step is the largest "
             f"step tried such that every step tried up to it is passive; "
             + (f"each answer h was then checked by verification passes: h itself at {2 * st.phases} phases "
                f"(theta = j/{2 * st.phases}), {st.verify} steps drawn over [h/2, h) and, on the first pass, "
                f"{st.verify // 4} over [h/8, h/2), at the {st.phases} grid phases; a step fails when a phase is not passive or "
                f"has max R above {VERIFY_MARGIN:g} of the tolerance, and a failure lowers the answer below "
                f"it and the pass repeats." if st.verify else
                "no verification pass was run (verify = 0): the answer is the grid's alone."),
             "Orders: from the worst error over phases at each grid step (the median's order after it).", ""]
    algs = list(st.algorithms)
    head = ["case"] + [f"{a}: {what}" for what in ("largest passive step", "order of max |x - x_ref|",
                                                   "order of rms |f_e - f_e_ref|") for a in algs]
    lines += ["| " + " | ".join(_cell(h) for h in head) + " |", "|" + "---|" * len(head)]
    by = {(g.case, g.axes): {} for g in outcome.groups}
    for g in outcome.groups:
        by[(g.case, g.axes)][g.algorithm] = g
    for (case, axes), per in by.items():
        label = _label(next(iter(per.values())))
        cells = [label]
        cells += [per[a].passive.describe() if a in per else "-" for a in algs]
        cells += [_order(per[a], "x_err_max") if a in per else "-" for a in algs]
        cells += [_order(per[a], "fe_err_rms") if a in per else "-" for a in algs]
        lines.append("| " + " | ".join(_cell(c) for c in cells) + " |")
    lines += ["", "How each answer was verified:", ""]
    for g in outcome.groups:
        res = g.passive.resolution
        grid = f"grid resolution {res:.3g}x between steps; " if math.isfinite(res) else ""
        lines.append(f"- {_label(g)}, {g.algorithm}: {grid}{g.passive.verification()}")
    lines += ["", "The reference's own error, estimated from the phase-0 runs' errors against it over the asymptotic "
                  "range (Richardson, with the order refitted to the errors plus the estimate); a finer "
                  "`--reference-step` lowers it:", ""]
    lines += [f"- {_label(g)}, {g.algorithm}: {reference_text(g, st.steps[0])}" for g in outcome.groups]
    for g in outcome.groups:
        lines += ["", f"### {_label(g)}, {g.algorithm}", ""] + step_table(g)
    failed = [r for r in outcome.rows if r.get("status") != "ok"]
    if failed:
        lines += ["", f"{len(failed)} run(s) did not end well (status stopped / error / nan / lost): see runs.csv."]
    return "\n".join(lines)


def write_tables(outcome: "StudyOutcome", out_dir: Path) -> dict[str, Path]:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = {"runs.csv": write_csv(outcome.rows, out_dir / "runs.csv"),
               "convergence.csv": write_csv(convergence_rows(outcome.groups), out_dir / "convergence.csv")}
    pq = write_parquet(outcome.rows, out_dir / "runs.parquet")
    if pq is not None:
        written["runs.parquet"] = pq
    (out_dir / "summary.md").write_text(summary_text(outcome) + "\n")
    written["summary.md"] = out_dir / "summary.md"
    return written
