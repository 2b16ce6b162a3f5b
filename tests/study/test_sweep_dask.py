"""Step-size studies on a real Dask LocalCluster of 2 workers: same numbers as in-process,
persistence and resume, failure isolation, a worker that dies."""
from __future__ import annotations

import importlib.util

import math
import os
import sys
from functools import partial
from pathlib import Path

import cloudpickle
import pytest

from orchestrator.runs.scenario import Scenario
from orchestrator.study.grid import Study
from orchestrator.study.executors import DaskExecutor, InProcessExecutor, dask_client
from orchestrator.study.store import RunStore
from orchestrator.study.task import execute_run
from orchestrator.study.pipeline import run_study
from plant.params import PLANT_PARAMETERS

HAVE_PYARROW = importlib.util.find_spec("pyarrow") is not None

# the test's own task functions travel to the workers by value (tests/ is not importable there)
cloudpickle.register_pickle_by_value(sys.modules[__name__])

TIMING = ("wall_time", "analysis_time", "task_time")
# first contact at 0.35-0.46 s with the wall at 0.52 m: the runs see impact and contact
SMALL = Study(steps=(2e-3, 4e-3, 8e-3), cases=("pic_exact", "rpic"), phases=1, verify=0,
              base=Scenario(stop=0.55, plant={"wall_point[1]": 0.52}))


@pytest.fixture(scope="module")
def client():
    with dask_client(workers=2) as c:
        yield c


def _numbers(rows):
    return [{k: v for k, v in r.items() if k not in TIMING} for r in rows]


def _same(a, b) -> bool:
    """Equal, with NaN equal to NaN (a run's missing error is the same missing error)."""
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


def test_dask_gives_exactly_the_in_process_numbers_and_a_rerun_computes_nothing(client, fmu_dir, tmp_path):
    serial = run_study(SMALL, fmu_dir, tmp_path / "serial", InProcessExecutor(), progress=False, write_outputs=False)
    assert len(serial.rows) == 2 * 2 * (3 + 1) and serial.computed == 16 and serial.failed == 0
    # (the figures and tables are drawn once, by the resumed study below: only the rows matter before)
    dask = run_study(SMALL, fmu_dir, tmp_path / "dask", DaskExecutor(client), progress=False, write_outputs=False)
    assert dask.computed == 16
    a, b = _numbers(serial.rows), _numbers(dask.rows)
    assert [r["key"] for r in a] == [r["key"] for r in b]
    for ra, rb in zip(a, b):
        assert set(ra) == set(rb)
        diff = {k: (ra[k], rb[k]) for k in ra if not _same(ra[k], rb[k])}
        assert not diff, diff
    # errors were measured: zero for the reference, positive and growing with h for the others
    g = [r for r in dask.rows if r["case"] == "pic_exact" and r["algorithm"] == "gauss-seidel"]
    assert g[0]["role"] == "reference" and g[0]["x_err_max"] == 0.0
    assert 0.0 < g[1]["x_err_max"] < g[2]["x_err_max"] < g[3]["x_err_max"]
    assert all(r["peak_fe"] > 1.0 for r in dask.rows)  # every run hit the wall

    again = run_study(SMALL, fmu_dir, tmp_path / "dask", DaskExecutor(client), progress=False, write_outputs=False)
    assert again.computed == 0
    assert _numbers(again.rows) == _numbers(dask.rows) or all(
        _same(x[k], y[k]) for x, y in zip(_numbers(again.rows), _numbers(dask.rows)) for k in x)

    # a sweep killed halfway: only the missing run is computed
    lost = dask.rows[5]["key"]
    RunStore(tmp_path / "dask" / "runs").path(lost).unlink()
    resumed = run_study(SMALL, fmu_dir, tmp_path / "dask", DaskExecutor(client), progress=False)
    assert resumed.computed == 1
    assert resumed.rows[5]["max_R"] == dask.rows[5]["max_R"]
    for name in ("runs.csv", "convergence.csv", "summary.md", "errors.png", "passivity.png", "wall_time.png"):
        assert (tmp_path / "dask" / name).is_file(), name
    assert (tmp_path / "dask" / "runs.parquet").is_file() == HAVE_PYARROW  # Parquet when pyarrow is there


def test_a_run_that_raises_is_recorded_and_the_others_are_intact(client, fmu_dir, tmp_path):
    # q0[2] = 0 is the stretched arm, where J(q) is singular: a valid parameter, but the
    # controller FMU refuses the pose when the run initializes (values out of range are refused
    # before any run: tests/study/test_sweep_inputs.py)
    upright = PLANT_PARAMETERS["q0[2]"].default
    study = Study(steps=(4e-3, 8e-3), cases=("pic_exact",), algorithms=("jacobi",), phases=1, verify=0,
                  grid=(("plant.q0[2]", (upright, 0.0)),), base=Scenario(stop=0.2, plant={"wall_point[1]": 0.52}))
    out = run_study(study, fmu_dir, tmp_path, DaskExecutor(client), progress=False)
    bad = [r for r in out.rows if r["plant.q0[2]"] == 0.0]
    good = [r for r in out.rows if r["plant.q0[2]"] == upright]
    assert len(bad) == len(good) == 3
    assert all(r["status"] == "error" and "near-singular" in r["error"] for r in bad)
    assert all(r["status"] == "ok" and r["completed"] and math.isfinite(r["max_R"]) for r in good)
    # every output is written, the figures with the failed group's steps marked
    for name in ("runs.csv", "convergence.csv", "summary.md", "errors.png", "passivity.png", "phase.png"):
        assert (tmp_path / name).is_file(), name
    # the good runs are the very runs a study without the bad axis value gives
    alone = run_study(Study(steps=study.steps, cases=study.cases, algorithms=study.algorithms, phases=1, verify=0,
                            grid=(("plant.q0[2]", (upright,)),), base=study.base),
                      fmu_dir, tmp_path / "alone", InProcessExecutor(), progress=False, write_outputs=False)
    assert [r["max_R"] for r in alone.rows] == [r["max_R"] for r in good]
    assert [r["x_err_max"] for r in alone.rows] == [r["x_err_max"] for r in good]
    assert out.failed == 3


DEADLY_STEP = 8e-3


def _task_that_kills_its_worker(scenario: Scenario, bundle, marks: str):
    """Dies like a segfaulting FMU would (no exception, no cleanup) on one step; counts tries."""
    if scenario.step == DEADLY_STEP and scenario.algorithm == "gauss-seidel":
        with (Path(marks) / f"try-{os.getpid()}").open("w") as fh:
            fh.write("x")
        os._exit(17)
    return execute_run(scenario, bundle)


def test_a_worker_that_dies_is_retried_once_then_the_run_is_lost(client, fmu_dir, tmp_path):
    marks = tmp_path / "marks"
    marks.mkdir()
    study = Study(steps=(4e-3, DEADLY_STEP), cases=("pic_exact",), base=Scenario(stop=0.2), phases=1, verify=0)
    out = run_study(study, fmu_dir, tmp_path / "out", DaskExecutor(client, task=partial(_task_that_kills_its_worker, marks=str(marks))),
                    progress=False, write_outputs=False)
    lost = [r for r in out.rows if r["status"] == "lost"]
    assert [(r["algorithm"], r["step"]) for r in lost] == [("gauss-seidel", DEADLY_STEP)]
    assert "KilledWorker" in lost[0]["error"]
    assert len(list(marks.iterdir())) == 2  # tried on two worker processes: one retry
    assert all(r["status"] == "ok" for r in out.rows if r is not lost[0]), [(r["step"], r["status"], r["error"]) for r in out.rows]
    client.wait_for_workers(2, timeout=30)
    # a lost run is not a result: the rerun tries it again (and, with a healthy task, gets it)
    again = run_study(study, fmu_dir, tmp_path / "out", DaskExecutor(client), progress=False, write_outputs=False)
    assert again.computed == 1 and all(r["status"] == "ok" for r in again.rows)


def test_a_phased_and_verified_study_gives_the_same_numbers_on_dask(client, fmu_dir, tmp_path):
    study = Study(steps=(2e-3, 4e-3), cases=("rpic",), algorithms=("jacobi",), phases=2, verify=2,
                  base=Scenario(stop=0.55, plant={"wall_point[1]": 0.52}))
    serial = run_study(study, fmu_dir, tmp_path / "serial", InProcessExecutor(), progress=False, write_outputs=False)
    dask = run_study(study, fmu_dir, tmp_path / "dask", DaskExecutor(client), progress=False, write_outputs=False)
    assert any(r["role"] == "verify" for r in dask.rows)  # the verification ran
    a, b = _numbers(serial.rows), _numbers(dask.rows)
    assert [(r["key"], r["role"], r["phase"]) for r in a] == [(r["key"], r["role"], r["phase"]) for r in b]
    assert all(_same(ra[k], rb[k]) for ra, rb in zip(a, b) for k in ra)
    p, q = serial.groups[0].passive, dask.groups[0].passive  # (NaN fields: compare what they say)
    assert (p.describe(), p.verification(), p.passes) == (q.describe(), q.verification(), q.passes)


def _task_that_kills_its_first_worker(scenario: Scenario, bundle, marks: str):
    """Dies on its first try of the 8 ms run only (no exception, no cleanup); notes every try's pid."""
    if scenario.step == DEADLY_STEP:
        first = not any(Path(marks).iterdir())
        (Path(marks) / f"try-{os.getpid()}").write_text("x")
        if first:
            os._exit(17)
    return execute_run(scenario, bundle)


def test_a_worker_restarted_after_a_death_gets_the_fmus_and_the_retry_runs_there(fmu_dir, tmp_path):
    # one worker: the retry can only run on the worker its nanny started in place of the dead one,
    # which never saw the FMUs' bytes in a task: the plugin installs them when it joins
    marks = tmp_path / "marks"
    marks.mkdir()
    study = Study(steps=(4e-3, DEADLY_STEP), cases=("pic_exact",), algorithms=("jacobi",), base=Scenario(stop=0.2),
                  phases=1, verify=0)
    with dask_client(workers=1) as one:
        task = partial(_task_that_kills_its_first_worker, marks=str(marks))
        out = run_study(study, fmu_dir, tmp_path / "out", DaskExecutor(one, task=task), progress=False,
                        write_outputs=False)
    assert len({p.name for p in marks.iterdir()}) == 2  # two tries, in two worker processes
    assert all(r["status"] == "ok" for r in out.rows), [(r["step"], r["status"], r["error"]) for r in out.rows]
    serial = run_study(study, fmu_dir, tmp_path / "serial", InProcessExecutor(), progress=False, write_outputs=False)
    assert [r["max_R"] for r in out.rows] == [r["max_R"] for r in serial.rows]


def test_the_fmus_are_on_the_workers_only_while_a_map_runs(client, fmu_dir):
    from orchestrator.study import worker_fmus
    from orchestrator.study.task import FmuBundle

    bundle = FmuBundle.from_dir(fmu_dir)
    installed = lambda: sorted(set(map(tuple, client.run(lambda: sorted(worker_fmus.INSTALLED)).values())))
    seen = []
    DaskExecutor(client).map([("k", Scenario(step=1e-3, stop=5e-3))], bundle, lambda k, o: seen.append(
        (o.record["status"], installed())))
    assert seen == [("ok", [(bundle.digest,)])]
    assert installed() == [()]


def test_a_worker_without_the_fmus_is_an_environment_failure_not_a_result():
    from orchestrator.study.worker_fmus import run_installed

    outcome = run_installed(execute_run, Scenario(), "no-such-bundle")
    assert outcome.record["status"] == "environment" and "not installed" in outcome.record["error"]


def test_many_runs_wait_in_the_schedulers_queue_and_a_worker_holds_one_at_a_time(client, fmu_dir):
    # more runs than twice the threads: submitted at once, queued by the scheduler, never more
    # than one on a worker (a dead worker counts against every run it holds)
    from orchestrator.study.task import FmuBundle

    def seen_by_scheduler(dask_scheduler):
        return max(len(ws.processing) for ws in dask_scheduler.workers.values()), len(dask_scheduler.queued)

    bundle = FmuBundle.from_dir(fmu_dir)
    jobs = [(f"k{i}", Scenario(step=1e-3, stop=0.05 + 0.01 * i)) for i in range(10)]
    seen, statuses = [], []

    def on_done(key, outcome):
        statuses.append(outcome.record["status"])
        seen.append(client.run_on_scheduler(seen_by_scheduler))

    DaskExecutor(client).map(jobs, bundle, on_done)
    assert statuses == ["ok"] * 10
    assert max(p for p, _ in seen) <= 1
    assert seen[0][1] > 0  # the others were waiting in the scheduler's queue, not on the workers
