"""A study from start to end: check it, run what is missing, refine the largest passive step,
measure errors against each group's reference, fit orders, and write the table and plots."""
from __future__ import annotations

import math
from pathlib import Path
from typing import Protocol, Sequence

from orchestrator.runs.scenario import PARAMETERS_OF, Scenario
from orchestrator.study import convergence as cv
from orchestrator.study import plots, report
from orchestrator.study.grid import ROLE_GRID, ROLE_REFERENCE, ROLE_REFINE, RunSpec, Study, check_parameters
from orchestrator.study.outcome import GroupResult, StudyOutcome
from orchestrator.study.executors import OnDone, Progress
from orchestrator.study.store import RunStore
from orchestrator.errors import EnvironmentProblem
from orchestrator.study.task import STATUS_ENVIRONMENT, STATUS_OK, FmuBundle, run_key


class Executor(Protocol):
    def map(self, jobs: Sequence[tuple[str, Scenario]], bundle: FmuBundle, on_done: OnDone) -> None: ...


class _Runner:
    """Runs the jobs that the store does not hold yet and persists each as it finishes."""

    def __init__(self, executor: Executor, store: RunStore, bundle: FmuBundle, progress: bool):
        self.executor, self.store, self.bundle, self.progress = executor, store, bundle, progress
        self.computed = self.failed = 0
        self.environment: list[str] = []  # why each run the machine could not run failed

    def __call__(self, jobs: Sequence[tuple[str, RunSpec]], label: str) -> None:
        missing, seen = [], set()
        for key, spec in jobs:
            if key not in seen and not self.store.done(key):
                missing.append((key, spec.scenario))
            seen.add(key)
        bar = Progress(len(missing), self.progress, label)

        def on_done(key: str, outcome) -> None:
            self.store.save(key, outcome)  # persisted before anything else can go wrong
            self._note_environment(outcome)
            ok = outcome.record.get("status") == STATUS_OK
            self.computed += 1
            self.failed += not ok
            bar.update(ok)

        try:
            self.executor.map(missing, self.bundle, on_done)
        finally:
            bar.close()
        self._raise_for_environment()

    def _note_environment(self, outcome) -> None:
        if outcome.record.get("status") == STATUS_ENVIRONMENT:
            self.environment.append(outcome.record.get("error") or "the environment failed")

    def _raise_for_environment(self) -> None:
        """Runs the machine could not run are not results: none was stored, so say what to fix."""
        if self.environment:
            raise EnvironmentProblem(f"{len(self.environment)} runs could not run: {self.environment[0]}; fix it "
                                     f"and rerun (nothing stored for them)")


def run_study(study: Study, fmu_dir: Path, out_dir: Path, executor: Executor, progress: bool = True,
              write_outputs: bool = True) -> StudyOutcome:
    """Run ``study`` (only what ``out_dir/runs`` lacks), analyse it and write its outputs."""
    fmu_dir, out_dir = Path(fmu_dir), Path(out_dir)
    check_parameters(study)  # before any run
    bundle = FmuBundle.from_dir(fmu_dir)
    store = RunStore(out_dir / "runs")
    runner = _Runner(executor, store, bundle, progress)
    keyed = [(run_key(s.scenario, bundle.digest), s) for s in study.runs()]
    runner(keyed, "sweep")

    refine: dict[tuple, list[tuple[str, RunSpec]]] = {g: [] for g in study.groups()}
    for rnd in range(study.refine):
        new = []
        for group in study.groups():
            rows = [(s.scenario.step, store.record(k)) for k, s in keyed + refine[group]
                    if s.group == group and s.role != ROLE_REFERENCE]
            bracket = cv.passive_bracket([h for h, _ in rows], [bool(r and r.get("passive")) for _, r in rows])
            if not (math.isfinite(bracket.largest) and math.isfinite(bracket.first_failing)):
                continue
            mid = cv.bisection_step(bracket.largest, bracket.first_failing)
            if mid is None:
                continue
            case, algorithm, axes = group
            spec = RunSpec(study.scenario(case, algorithm, mid, axes), ROLE_REFINE, axes)
            item = (run_key(spec.scenario, bundle.digest), spec)
            refine[group].append(item)
            new.append(item)
        if not new:
            break
        runner(new, f"refine {rnd + 1}/{study.refine}")

    all_jobs = keyed + [j for g in study.groups() for j in refine[g]]
    rows_by_key = {k: _row(k, s, store.record(k) or {}) for k, s in all_jobs}
    groups = []
    for group in study.groups():
        ref_key = next(k for k, s in keyed if s.group == group and s.role == ROLE_REFERENCE)
        ref_row = rows_by_key[ref_key]
        ref_traj = store.trajectory(ref_key) if ref_row["status"] == STATUS_OK else None
        members = sorted((rows_by_key[k] for k, s in all_jobs if s.group == group and s.role != ROLE_REFERENCE),
                         key=lambda r: r["step"])
        for row in members + [ref_row]:
            row["reference_step"] = ref_row["step"]
            ok = ref_traj is not None and row["status"] == STATUS_OK
            errs = cv.trajectory_errors(store.trajectory(row["key"]), ref_traj) if ok else \
                {m: float("nan") for m in cv.ERROR_METRICS}
            row.update(errs)
        grid_rows = [r for r in members if r["role"] == ROLE_GRID]
        fits = {m: cv.fit_order([r["step"] for r in grid_rows], [r[m] for r in grid_rows]) for m in cv.ERROR_METRICS}
        passive = cv.passive_bracket([r["step"] for r in members], [bool(r.get("passive")) for r in members])
        refined = any(r["role"] == ROLE_REFINE for r in members)
        passive = cv.PassiveStep(passive.largest, passive.first_failing, refined)
        groups.append(GroupResult(group, members, ref_row, fits, passive))
    rows = [r for g in groups for r in [g.reference] + g.rows]
    outcome = StudyOutcome(study, rows, groups, runner.computed, runner.failed)
    if write_outputs:
        outcome.outputs.update(report.write_tables(outcome, out_dir))
        outcome.outputs.update(plots.write_plots(outcome, out_dir))
    return outcome


IDENTITY = ("key", "role", "case", "algorithm", "step", "stop", "start")


def _row(key: str, spec: RunSpec, record: dict) -> dict:
    """The table row of a run: who it is, its grid axes, its record, then every parameter."""
    sc = spec.scenario
    row = {"key": key, "role": spec.role, "case": sc.case, "algorithm": sc.algorithm, "step": sc.step,
           "stop": sc.stop, "start": sc.start}
    row.update({name: value for name, value in spec.axes})
    row.update({"status": "missing", "completed": False, "error": "", "passive": False})
    row.update(record)
    for who, values in sc.parameters().items():  # as given: a value the FMU refused is that run's error
        defaults = {n: p.default for n, p in PARAMETERS_OF[who].items()}
        row.update({f"{who}.{k}": float(v) for k, v in {**defaults, **values}.items()})
    return row
