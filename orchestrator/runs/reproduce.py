"""The main job: the paper's Section 5 (three cases) and the IC baseline, as CSVs, figures and a
table. Cases run in parallel worker processes (one per core) since each is independent."""
from __future__ import annotations

import os
import sys
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Sequence

from orchestrator.interrupt import interrupted, signals_deferred
from orchestrator.runs import analysis, figures, report
from orchestrator.runs.pool import as_they_end, ended_unheard, process_pool
from orchestrator.runs.runner import RunResult, run_scenario
from orchestrator.runs.scenario import CASES, Scenario

#: what reproduce writes besides each case's CSV and figure
SET_FILES = ("overlay.png", "summary.csv", "summary.md")


@dataclass
class CaseOutcome:
    result: RunResult
    series: analysis.Series
    summary: analysis.Summary
    csv: Path
    figure: Path


def run_case(scenario: Scenario, fmu_dir: Path, out_dir: Path, progress: bool = False) -> CaseOutcome:
    """Run one case, analyse it, write its CSV and its figure under names of their own
    (``PART``): ``reproduce`` renames them into place once it has heard of the case, so that a
    worker stopped on the way leaves no half file under a case's name, and an earlier set stays
    whole until a case of this one has ended (``remove_parts`` clears what is left)."""
    result = run_scenario(scenario, fmu_dir, progress=progress)
    s = analysis.series(result)
    summary = analysis.summarize(result, s)
    csv_part, fig_part = out_dir / f"{PART}{scenario.case}.csv", out_dir / f"{PART}{scenario.case}.png"
    result.write_csv(csv_part, extra=s.columns())
    figures.case_figure(result, s, summary, fig_part)
    return CaseOutcome(result, s, summary, csv_part, fig_part)


def _into_place(o: CaseOutcome) -> None:
    """A case's files under their names."""
    case = o.result.scenario.case
    csv_path, fig = o.csv.with_name(f"{case}.csv"), o.figure.with_name(f"{case}.png")
    os.replace(o.csv, csv_path)
    os.replace(o.figure, fig)
    o.csv, o.figure = csv_path, fig


#: the prefix of a case's files while they are written
PART = ".part-"


def remove_parts(out_dir: Path) -> None:
    for p in Path(out_dir).glob(f"{PART}*"):
        p.unlink(missing_ok=True)


def reproduce(out_dir: Path, fmu_dir: Path, base: Scenario = Scenario(),
              cases: Sequence[str] = tuple(CASES), workers: int | None = None) -> list[CaseOutcome]:
    """Run ``cases`` of ``base`` (default: all four) and write everything under out_dir."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    scenarios = [replace(base, case=c) for c in cases]
    workers = workers or min(len(scenarios), os.cpu_count() or 1)
    outcomes: list[CaseOutcome] = []

    def done(o: CaseOutcome) -> None:
        with signals_deferred():  # a case is in place and counted, or neither (its two renames were cut)
            if not outcomes:  # the set of an earlier reproduce here goes: what the folder holds is of one run
                for name in [f"{c}.{ext}" for c in CASES for ext in ("csv", "png")] + list(SET_FILES):
                    (out_dir / name).unlink(missing_ok=True)
            _into_place(o)
            outcomes.append(o)
        end = "completed" if o.result.completed else f"stopped at {o.result.stopped_at:.3f} s"
        # one write, its newline in it: a signal between two writes glued the command's last line to this one
        print(f"[{len(outcomes)}/{len(scenarios)}] {o.summary.case}: {end} "
              f"({o.result.steps} steps, {o.result.wall_time:.2f} s)\n", end="", file=sys.stderr, flush=True)

    futures, heard = [], set()
    try:
        if workers > 1:
            with process_pool(workers) as pool:
                futures = [pool.submit(run_case, s, fmu_dir, out_dir) for s in scenarios]
                for f in as_they_end(futures):
                    heard.add(f)
                    done(f.result())
        else:
            for s in scenarios:
                done(run_case(s, fmu_dir, out_dir, progress=True))
    except KeyboardInterrupt:
        for f in ended_unheard(futures, heard):
            done(f.result())
        remove_parts(out_dir)
        finished = [o.summary.case for o in outcomes]
        if outcomes:
            with signals_deferred():
                write_summary(outcomes, cases, out_dir)
        rest = [c for c in cases if c not in finished]
        if not rest:  # every case had ended (the signal came as the pool closed): the set is whole
            raise interrupted(_all_written(outcomes, out_dir)) from None
        raise interrupted(f"{len(outcomes)} of {len(cases)} cases written to {str(out_dir)!r}"
                          + (f" ({', '.join(finished)}) with their summary" if finished else "")
                          + f"; not run to the end: {', '.join(rest)}") from None
    except BaseException:  # a failed case, a full disk: no half file left under a name of ours
        remove_parts(out_dir)
        raise
    try:
        with signals_deferred():  # drawn whole: an interruption now is heard once the set is written
            write_summary(outcomes, cases, out_dir)
    except KeyboardInterrupt:
        raise interrupted(_all_written(outcomes, out_dir)) from None
    return outcomes


def _all_written(outcomes: list[CaseOutcome], out_dir: Path) -> str:
    return f"all {len(outcomes)} cases and their summary written to {str(out_dir)!r}"


def write_summary(outcomes: list[CaseOutcome], cases: Sequence[str], out_dir: Path) -> None:
    """The overlay figure and the summary table of the cases that ran, in the order of ``cases``."""
    outcomes.sort(key=lambda o: list(cases).index(o.summary.case))
    figures.overlay_figure([(o.result, o.series, o.summary) for o in outcomes], out_dir / "overlay.png")
    summaries = [o.summary for o in outcomes]
    report.write_summary_csv(summaries, out_dir / "summary.csv")
    (out_dir / "summary.md").write_text(report.markdown_table(summaries) + "\n")
