"""The main job: the paper's Section 5 (three cases) and the IC baseline, as CSVs, figures and a
table. Cases run in parallel worker processes (one per core) since each is independent."""
from __future__ import annotations

import os
import sys
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Sequence

from orchestrator.errors import warnings_in_one_line
from orchestrator.runs import analysis, figures, report
from orchestrator.runs.runner import RunResult, run_scenario
from orchestrator.runs.scenario import CASES, Scenario


@dataclass
class CaseOutcome:
    result: RunResult
    series: analysis.Series
    summary: analysis.Summary
    csv: Path
    figure: Path


def run_case(scenario: Scenario, fmu_dir: Path, out_dir: Path, progress: bool = False) -> CaseOutcome:
    """Run one case, analyse it, write its CSV and its figure."""
    result = run_scenario(scenario, fmu_dir, progress=progress)
    s = analysis.series(result)
    summary = analysis.summarize(result, s)
    csv_path = result.write_csv(out_dir / f"{scenario.case}.csv", extra=s.columns())
    fig = figures.case_figure(result, s, summary, out_dir / f"{scenario.case}.png")
    return CaseOutcome(result, s, summary, csv_path, fig)


def reproduce(out_dir: Path, fmu_dir: Path, base: Scenario = Scenario(),
              cases: Sequence[str] = tuple(CASES), workers: int | None = None) -> list[CaseOutcome]:
    """Run ``cases`` of ``base`` (default: all four) and write everything under out_dir."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    scenarios = [replace(base, case=c) for c in cases]
    workers = workers or min(len(scenarios), os.cpu_count() or 1)
    outcomes: list[CaseOutcome] = []

    def done(o: CaseOutcome) -> None:
        outcomes.append(o)
        end = "completed" if o.result.completed else f"stopped at {o.result.stopped_at:.3f} s"
        print(f"[{len(outcomes)}/{len(scenarios)}] {o.summary.case}: {end} "
              f"({o.result.steps} steps, {o.result.wall_time:.2f} s)", file=sys.stderr, flush=True)

    if workers > 1:
        with ProcessPoolExecutor(max_workers=workers, initializer=warnings_in_one_line) as pool:
            for f in as_completed([pool.submit(run_case, s, fmu_dir, out_dir) for s in scenarios]):
                done(f.result())
    else:
        for s in scenarios:
            done(run_case(s, fmu_dir, out_dir, progress=True))
    outcomes.sort(key=lambda o: list(cases).index(o.summary.case))
    figures.overlay_figure([(o.result, o.series, o.summary) for o in outcomes], out_dir / "overlay.png")
    summaries = [o.summary for o in outcomes]
    report.write_summary_csv(summaries, out_dir / "summary.csv")
    (out_dir / "summary.md").write_text(report.markdown_table(summaries) + "\n")
    return outcomes
