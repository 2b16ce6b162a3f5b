"""A study from start to end: check it, run what is missing, refine the largest passive step,
verify it, measure errors against each group's reference, fit orders, and write the table and
plots."""
from __future__ import annotations

import math
from pathlib import Path
from typing import Protocol, Sequence

from orchestrator.runs.analysis import R_TOLERANCE_FRACTION
from orchestrator.runs.scenario import DEFAULTS_OF, Scenario, uses
from orchestrator.study import convergence as cv
from orchestrator.study import plots, report
from orchestrator.study.grid import COUPLING_AXIS, ROLE_GRID, ROLE_REFERENCE, ROLE_REFINE, ROLE_VERIFY, RunSpec, \
    Study, axes_of, check_parameters
from orchestrator.study.outcome import GroupResult, StudyOutcome
from orchestrator.study.executors import OnDone, Progress
from orchestrator.study.store import RunStore
from orchestrator.errors import EnvironmentProblem
from orchestrator.interrupt import interrupted, signals_deferred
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


#: Verification passes per group at most: each lowers the answer or confirms it.
MAX_VERIFY_PASSES = 8
VERIFY_MARGIN = cv.VERIFY_MARGIN
#: The verification's steps below h/2 are drawn over [h / BELOW_FLOOR, h/2) (and not below the
#: smallest grid step): R falls like h, and further down the grid's steps have said enough.
BELOW_FLOOR = 8.0


def _passive(rec: dict | None) -> bool:
    return bool(rec and rec.get("status") == STATUS_OK and rec.get("passive"))


def _step_verdicts(entries: Sequence[tuple[str, RunSpec]], store: RunStore) -> tuple[list[float], list[bool]]:
    """Steps and per-run passive flags of a group's runs (a missing record is not passive)."""
    return [spec.step for _, spec in entries], [_passive(store.record(key)) for key, _ in entries]


def _within_margin(rec: dict | None) -> bool:
    """Passive, and max R at most VERIFY_MARGIN of the tolerance."""
    if not _passive(rec):
        return False
    limit = VERIFY_MARGIN * R_TOLERANCE_FRACTION * float(rec.get("E0_plus_S0", float("nan")))
    return float(rec.get("max_R", float("nan"))) <= limit


def run_study(study: Study, fmu_dir: Path, out_dir: Path, executor: Executor, progress: bool = True,
              write_outputs: bool = True) -> StudyOutcome:
    """Run ``study`` (only what ``out_dir/runs`` lacks), analyse it and write its outputs.

    Per group: every grid step at every grid phase; ``study.refine`` rounds of bisection of the
    largest passive step (all grid phases at each midpoint); then verification passes on the
    answer, each of which either confirms the answer or lowers it below the steps that failed: the
    answer itself at 2K phases, ``study.verify`` steps over [h/2, h) (steps of an earlier pass
    reused where they fall) and on the first pass ``study.verify // 4`` over [h/8, h/2), at the
    K grid phases; every run judged with VERIFY_MARGIN.
    """
    fmu_dir, out_dir = Path(fmu_dir), Path(out_dir)
    check_parameters(study)  # before any run
    bundle = FmuBundle.from_dir(fmu_dir)
    store = RunStore(out_dir / "runs")
    runner = _Runner(executor, store, bundle, progress)
    keyed = [(run_key(s.scenario, bundle.digest), s) for s in study.runs()]
    runner(keyed, "sweep")

    tried: dict[tuple, list[tuple[str, RunSpec]]] = {g: [] for g in study.groups()}
    for key, spec in keyed:
        if spec.role != ROLE_REFERENCE:
            tried[spec.group].append((key, spec))

    def keyed_specs(specs: Sequence[RunSpec]) -> list[tuple[str, RunSpec]]:
        return [(run_key(s.scenario, bundle.digest), s) for s in specs]

    #: per group, the steps a verification pass failed (not passive, or within the margin)
    failed_check: dict[tuple, dict[float, str]] = {g: {} for g in study.groups()}

    def bracket(group: tuple) -> cv.PassiveStep:
        steps, ok = _step_verdicts(tried[group], store)
        return cv.passive_bracket(steps, [good and h not in failed_check[group] for h, good in zip(steps, ok)])

    refined: set[tuple] = set()
    for rnd in range(study.refine):
        new = []
        for group in study.groups():
            b = bracket(group)
            if not (math.isfinite(b.largest) and math.isfinite(b.first_failing)):
                continue
            mid = cv.bisection_step(b.largest, b.first_failing)
            if mid is None:
                continue
            items = keyed_specs(study.at_step(group, mid, ROLE_REFINE))
            tried[group] += items
            new += items
            refined.add(group)
        if not new:
            break
        runner(new, f"refine {rnd + 1}/{study.refine}")

    # verification: try to break each group's answer; repeat on the lowered answer until a pass
    # confirms it (or the passes run out, which is reported)
    passes: dict[tuple, list[cv.VerificationPass]] = {g: [] for g in study.groups()}
    verified: set[tuple] = set()
    grid_steps = set(study.steps)
    for rnd in range(MAX_VERIFY_PASSES if study.verify else 0):
        new, this = [], {}
        for group in study.groups():
            if group in verified:
                continue
            answer = bracket(group).largest
            if not math.isfinite(answer) or len(passes[group]) >= MAX_VERIFY_PASSES:
                continue
            known = {s.step for _, s in tried[group]}
            earlier = {s.step for _, s in tried[group] if s.role == ROLE_VERIFY and s.step != answer}
            fresh, kept = cv.verification_steps(answer, study.verify, max(study.steps[0], answer / BELOW_FLOOR),
                                                seed=f"{group!r}|{answer!r}", avoid=sorted(grid_steps | known),
                                                reuse=sorted(earlier), below=not passes[group])
            # the answer itself at the phases it has not been run at yet (2K in all); the new
            # steps at the grid's K phases
            have = {s.phase for _, s in tried[group] if s.step == answer}
            items = keyed_specs(study.at_step(group, answer, ROLE_VERIFY,
                                              [t for t in study.verify_phase_values() if t not in have]))
            for h in fresh:
                items += keyed_specs(study.at_step(group, h, ROLE_VERIFY, study.phase_values()))
            tried[group] += items
            new += items
            this[group] = (answer, [answer] + kept + fresh)
        if not this:
            break
        runner(new, f"verify {rnd + 1}")
        for group, (answer, steps) in this.items():
            checked = set(steps)
            verdict: dict[float, bool] = {}
            for key, spec in tried[group]:
                if spec.step in checked:
                    verdict[spec.step] = verdict.get(spec.step, True) and _within_margin(store.record(key))
            bad = sorted(h for h, good in verdict.items() if not good)
            for h in bad:
                plain = all(_passive(store.record(k)) for k, sp in tried[group] if sp.step == h)
                failed_check[group][h] = "within the margin" if plain else "not passive"
            passes[group].append(cv.VerificationPass(answer, len(steps), study.phases, tuple(bad),
                                                     sum(answer / 2 <= h < answer for h in steps)))
            if not bad:
                verified.add(group)

    all_jobs = keyed + [j for g in study.groups() for j in tried[g] if j[1].role in (ROLE_REFINE, ROLE_VERIFY)]
    rows_by_key = {k: _row(k, s, store.record(k) or {}) for k, s in all_jobs}
    groups = []
    for group in study.groups():
        ref_key = next(k for k, s in keyed if s.group == group and s.role == ROLE_REFERENCE)
        ref_row = rows_by_key[ref_key]
        ref_traj = store.trajectory(ref_key) if ref_row["status"] in cv.COMPARED else None
        members = sorted((rows_by_key[k] for k, s in tried[group]), key=lambda r: (r["step"], r["phase"]))
        for row in members + [ref_row]:
            row["reference_step"] = ref_row["step"]
            ok = ref_traj is not None and row["status"] in cv.COMPARED
            errs = cv.trajectory_errors(store.trajectory(row["key"]), ref_traj) if ok else cv.no_errors()
            row.update(errs)
        per_step = cv.per_step(members)
        grid_stats = [p for p in per_step if p.role == ROLE_GRID]
        fits = {m: cv.fit_order([p.step for p in grid_stats], [p.worst(m) for p in grid_stats])
                for m in cv.ERROR_METRICS}
        median_fits = {m: cv.fit_order([p.step for p in grid_stats], [p.median(m) for p in grid_stats])
                       for m in cv.ERROR_METRICS}
        b = bracket(group)
        kind = failed_check[group].get(b.first_failing, "not passive") if math.isfinite(b.first_failing) else ""
        passive = cv.PassiveStep(b.largest, b.first_failing, group in refined,
                                 cv.grid_resolution(study.steps, b.largest), tuple(passes[group]), group in verified,
                                 kind)
        groups.append(GroupResult(group, members, ref_row, fits, passive, median_fits, per_step))
    # the reference's own error, from the group that runs its coupling, for every group sharing it
    # (the order with it added back is that group's own: the others get the error alone)
    ref_coupling = {g.group: study.reference(g.group).scenario.coupling for g in groups}
    estimating = {g.group for g in groups
                  if all(s.scenario.coupling == ref_coupling[g.group] for _, s in tried[g.group])}
    estimates = {g.reference["key"]: cv.reference_estimates(g.rows, g.reference["step"], g.fits)
                 for g in groups if g.group in estimating}
    for g in groups:
        est = estimates.get(g.reference["key"], dict.fromkeys(cv.REFERENCE_ERROR_METRICS, cv.NO_ESTIMATE))
        g.reference_errors = est if g.group in estimating else {
            m: cv.ReferenceEstimate(e.error, float("nan")) for m, e in est.items()}
    # one row per run: the groups of a coupling study share their reference run
    rows = list({r["key"]: r for g in groups for r in [g.reference] + g.rows}.values())
    outcome = StudyOutcome(study, rows, groups, runner.computed, runner.failed)
    if write_outputs:
        # written as one: an interruption here is heard once every table and figure is of this study
        try:
            with signals_deferred():
                outcome.outputs.update(report.write_tables(outcome, out_dir))
                outcome.outputs.update(plots.write_plots(outcome, out_dir))
        except KeyboardInterrupt:  # nothing is left to continue: the line says so
            raise interrupted(f"all {len(rows)} runs stored, and their {len(outcome.outputs)} tables and figures "
                              f"written to {str(out_dir)!r}") from None
    return outcome


IDENTITY = ("key", "role", "case", "algorithm", "step", "phase", "stop", "start")


def _row(key: str, spec: RunSpec, record: dict) -> dict:
    """The table row of a run: who it is, its grid axes, its record, then every parameter."""
    sc = spec.scenario
    row = {"key": key, "role": spec.role, "case": sc.case, "algorithm": sc.algorithm, "step": sc.step,
           "phase": sc.phase, "stop": sc.stop, "start": sc.start}
    row.update(axes_of(sc.coupling, spec.axes))  # a run without the layer has no layer values
    if COUPLING_AXIS in row:  # what the run ran: a group's reference is the zoh run, whatever its group's coupling
        row[COUPLING_AXIS] = sc.coupling
    row.update({"status": "missing", "completed": False, "error": "", "passive": False})
    row.update(record)
    for who, values in sc.parameters().items():  # as given: a value the FMU refused is that run's error
        row.update({f"{who}.{k}": float(v) for k, v in {**DEFAULTS_OF[who], **values}.items()
                    if uses(sc.coupling, who, k)})  # blank where it has no effect: the layer's without the layer
    return row
