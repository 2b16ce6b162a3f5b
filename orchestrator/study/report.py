"""A study's tables: one row per run (CSV, and Parquet when pyarrow is installed), the fitted
orders per group, and a short text summary of orders and largest passive steps."""
from __future__ import annotations

import csv
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

from orchestrator.runs.analysis import R_TOLERANCE_FRACTION
from orchestrator.study.convergence import ERROR_METRICS
from orchestrator.runs.scenario import CASE_LABELS

if TYPE_CHECKING:
    from orchestrator.study.outcome import GroupResult, StudyOutcome

FIRST = ["key", "role", "case", "algorithm", "step", "stop", "start", "status", "completed", "error", "passive",
         "steps", "wall_time", "analysis_time", "task_time", "stopped_at", "first_contact", "peak_fe", "final_fe", "E0_plus_S0",
         "max_E", "max_R", "min_S", "max_wall_work", "coupling_energy", "max_abs_coupling_energy",
         "reference_step", *ERROR_METRICS]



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
    axes = ", ".join(f"{n}={v:g}" for n, v in g.axes)
    return CASE_LABELS.get(g.case, g.case) + (f" [{axes}]" if axes else "")


def convergence_rows(groups: Sequence["GroupResult"]) -> list[dict]:
    out = []
    for g in groups:
        row = {"case": g.case, "algorithm": g.algorithm, **dict(g.axes),
               "largest_passive_step": g.passive.largest, "first_non_passive_step": g.passive.first_failing,
               "refined": g.passive.refined}
        for m, fit in g.fits.items():
            row.update({f"order_{m}": fit.order, f"order_{m}_h_min": fit.h_min, f"order_{m}_h_max": fit.h_max,
                        f"order_{m}_points": fit.points, f"order_{m}_asymptotic": fit.asymptotic})
        out.append(row)
    return out


def summary_text(outcome: "StudyOutcome") -> str:
    """Markdown: per case, Gauss-Seidel and Jacobi side by side."""
    st = outcome.study
    lines = [f"Step-size study: {len(st.steps)} steps {st.steps[0]:g}-{st.steps[-1]:g} s, stop {st.base.stop:g} s, "
             f"reference step {st.ref_step:g} s, {len(outcome.rows)} runs.",
             f"Passive: run completed, max R <= {R_TOLERANCE_FRACTION:g} (E0 + S0) and min S > 0.", ""]
    algs = list(st.algorithms)
    head = ["case"] + [f"{a}: {what}" for what in ("largest passive step", "order of max |x - x_ref|", "order of rms |f_e - f_e_ref|")
                       for a in algs]
    lines += ["| " + " | ".join(_cell(h) for h in head) + " |", "|" + "---|" * len(head)]
    by = {(g.case, g.axes): {} for g in outcome.groups}
    for g in outcome.groups:
        by[(g.case, g.axes)][g.algorithm] = g
    for (case, axes), per in by.items():
        label = _label(next(iter(per.values())))
        cells = [label]
        cells += [per[a].passive.describe() if a in per else "-" for a in algs]
        cells += [per[a].fits["x_err_max"].describe() if a in per else "-" for a in algs]
        cells += [per[a].fits["fe_err_rms"].describe() if a in per else "-" for a in algs]
        lines.append("| " + " | ".join(_cell(c) for c in cells) + " |")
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
