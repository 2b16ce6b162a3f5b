"""Studies over grid phases (issue 10): one row per (h, theta), a step judged by its worst phase,
a largest passive step that the study's own verification pass lowers when a step below it fails,
orders from the worst and the median error, and the phase options' bad input."""
from __future__ import annotations

import csv
import math
from dataclasses import replace

import pytest

from orchestrator.cli.main import main
from orchestrator.runs.scenario import Scenario
from orchestrator.study import convergence as cv
from orchestrator.study.executors import DaskExecutor, InProcessExecutor, dask_client
from orchestrator.study.grid import Study, StudyError, load_study
from orchestrator.study.pipeline import VERIFY_MARGIN, run_study

# first contact at 0.35-0.46 s with the wall at 0.52 m: the runs see impact and contact
CONTACT = Scenario(stop=0.55, plant={"wall_point[1]": 0.52})


def find_group(outcome, case, algorithm):
    return next(g for g in outcome.groups if g.case == case and g.algorithm == algorithm)


@pytest.fixture(scope="module")
def phased(fmu_dir, tmp_path_factory):
    study = Study(steps=(2e-3, 4e-3, 8e-3), cases=("pic_exact",), algorithms=("gauss-seidel",), phases=4, verify=0,
                  base=CONTACT)
    out = tmp_path_factory.mktemp("phased")
    return run_study(study, fmu_dir, out, InProcessExecutor(), progress=False), out


def test_one_row_per_step_and_phase_in_the_table_and_runs_csv(phased):
    outcome, out = phased
    g = find_group(outcome, "pic_exact", "gauss-seidel")
    assert [(r["step"], r["phase"]) for r in g.rows] == [(h, j / 4) for h in (2e-3, 4e-3, 8e-3) for j in range(4)]
    assert g.reference["phase"] == 0.0 and g.reference["role"] == "reference"
    with (out / "runs.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 1 + 3 * 4 and "phase" in rows[0]
    assert sorted((float(r["step"]), float(r["phase"])) for r in rows if r["role"] == "grid") == \
        sorted((h, j / 4) for h in (2e-3, 4e-3, 8e-3) for j in range(4))
    assert len({r["key"] for r in rows}) == len(rows)  # every (h, theta) is its own run
    for name in ("passivity.png", "phase.png", "errors.png", "wall_time.png", "summary.md", "convergence.csv"):
        assert (out / name).is_file(), name


def test_the_verdict_at_a_step_is_the_minimum_over_its_phases(phased):
    outcome, _ = phased
    g = find_group(outcome, "pic_exact", "gauss-seidel")
    for st in g.steps:
        rows = [r for r in g.rows if r["step"] == st.step]
        assert st.phases == 4 and st.passive == all(r["passive"] for r in rows)
        assert st.worst("max_R") == max(r["max_R"] for r in rows)
        assert st.best("max_R") == min(r["max_R"] for r in rows)
    # the phases disagree here: at 2 ms some phase is passive and some is not, so the step is not
    first = g.steps[0]
    assert 0 < first.passive_phases < first.phases and not first.passive
    assert not math.isfinite(g.passive.largest) and g.passive.first_failing == 2e-3
    # the bracket itself: a step given several times is passive only if every entry is
    b = cv.passive_bracket([1.0, 1.0, 2.0, 2.0, 3.0], [True, True, True, False, True])
    assert (b.largest, b.first_failing) == (1.0, 2.0)


def test_orders_come_from_the_worst_and_the_median_error_over_phases(phased):
    outcome, out = phased
    g = find_group(outcome, "pic_exact", "gauss-seidel")
    worst = [st.worst("x_err_max") for st in g.steps]
    median = [st.median("x_err_max") for st in g.steps]
    assert all(w >= m > 0 for w, m in zip(worst, median))
    assert g.fits["x_err_max"] == cv.fit_order([st.step for st in g.steps], worst)
    assert g.median_fits["x_err_max"] == cv.fit_order([st.step for st in g.steps], median)
    header = (out / "convergence.csv").read_text().splitlines()[0].split(",")
    assert {"order_worst_x_err_max", "order_median_x_err_max", "largest_passive_step", "first_non_passive_step",
            "verification", "verified", "grid_resolution"} <= set(header)
    summary = (out / "summary.md").read_text()
    assert "worst / median / best" in summary and "4 grid phase(s)" in summary


def test_verification_steps_are_spread_reproducible_and_off_the_grid():
    grid = (1e-4, 1e-3, 1.4e-3)
    new, kept = cv.verification_steps(1.4e-3, 16, 1e-4, seed="g|0.0014", avoid=grid)
    assert kept == [] and len(new) == 16 + 4
    upper = [h for h in new if h >= 0.7e-3]
    assert len(upper) == 16 and all(0.7e-3 <= h < 1.4e-3 for h in upper)
    width = 0.7e-3 / 16  # one step in each sixteenth of [h/2, h)
    assert sorted(int((h - 0.7e-3) / width) for h in upper) == list(range(16))
    assert all(1e-4 <= h < 0.7e-3 for h in new if h not in upper) and not set(new) & set(grid)
    assert cv.verification_steps(1.4e-3, 16, 1e-4, seed="g|0.0014", avoid=grid) == (new, kept)
    # a repeat on a lowered answer reuses the steps already checked in its slices
    again, reused = cv.verification_steps(1.2e-3, 16, 1e-4, seed="g|0.0012", avoid=grid + tuple(new),
                                          reuse=upper, below=False)
    assert reused and all(0.6e-3 <= h < 1.2e-3 for h in reused + again)
    assert len(again) + len(reused) == 16


def test_the_verification_pass_lowers_an_answer_in_the_default_scenario(fmu_dir, tmp_path):
    """PIC with the exact model under Gauss-Seidel, the default scenario (8 s): at the grid's 8
    phases 1.45 ms is passive (the default study's bisection stopped there), but the verification
    runs it at 16 phases and at theta = 11/16 it is not. The answer is lowered below it, and the
    next pass confirms the lower one. On a local Dask cluster, as `rpic sweep` runs it (runs of
    8 s: the suite's longest test, so on both cores)."""
    study = Study(steps=(1e-3, 1.45e-3), cases=("pic_exact",), algorithms=("gauss-seidel",), verify=2,
                  reference_step=5e-4)
    assert study.base == Scenario() and study.phases == 8
    with dask_client(workers=2) as client:
        grid_only = run_study(replace(study, verify=0), fmu_dir, tmp_path, DaskExecutor(client), progress=False,
                              write_outputs=False)
        assert find_group(grid_only, "pic_exact", "gauss-seidel").passive.largest == 1.45e-3
        outcome = run_study(study, fmu_dir, tmp_path, DaskExecutor(client), progress=False)
    g = find_group(outcome, "pic_exact", "gauss-seidel")
    p = g.passive
    assert p.passes[0].answer == 1.45e-3 and 1.45e-3 in p.passes[0].failing  # the grid's answer was broken
    at = [r for r in g.rows if r["step"] == 1.45e-3]
    assert len(at) == 16 and [r["phase"] for r in at if not r["passive"]] == [11 / 16]  # plainly not passive
    assert p.lowered and p.largest < min(p.passes[0].failing)
    assert p.first_failing == min(f for v in p.passes for f in v.failing)
    assert p.verified and not p.passes[-1].failing and p.passes[-1].answer == p.largest
    for st in g.steps:  # every step tried up to the answer holds at every phase tried
        if st.step <= p.largest:
            assert st.passive, st.step
    summary = (tmp_path / "summary.md").read_text()
    assert "lowered by verification" in summary and "broken at" in summary
    conv = next(csv.DictReader((tmp_path / "convergence.csv").open()))
    assert float(conv["largest_passive_step"]) == p.largest and conv["lowered_by_verification"] == "True"
    assert conv["verification"].startswith("verified")
    assert 0 < VERIFY_MARGIN <= 1


def test_phases_and_verify_in_the_study_file(tmp_path):
    f = tmp_path / "study.toml"
    f.write_text("steps = [1e-3, 2e-3]\nphases = 3\nverify = 0\n")
    study = Study(**load_study(f))
    assert study.phases == 3 and study.phase_values() == (0.0, 1 / 3, 2 / 3) and study.verify == 0
    assert len(study.runs()) == 4 * 2 * (1 + 2 * 3)
    assert Study().phases == 8 and Study().verify == 16
    for text in ("phases = 0\n", "phases = 1.5\n", "phases = true\n"):
        f.write_text(text)
        with pytest.raises(StudyError, match="phases"):
            Study(**load_study(f))


@pytest.mark.parametrize("value", ["0", "-1", "2.5", "x", ""])
def test_bad_phases_get_one_line_and_exit_2_and_nothing_runs(tmp_path, fmu_dir, capsys, value):
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as e:
        main(["sweep", "--in-process", "--out", str(out), "--fmu-dir", str(fmu_dir), "--stop", "0.1",
              "--cases", "pic_exact", "--phases", value])
    err = capsys.readouterr().err
    assert e.value.code == 2 and len(err.strip().splitlines()) == 1 and "--phases" in err, err
    assert not out.exists()


def test_a_phased_sweep_from_the_command_line(tmp_path, fmu_dir, capsys):
    code = main(["sweep", "--in-process", "--out", str(tmp_path / "out"), "--fmu-dir", str(fmu_dir), "--stop", "0.1",
                 "--cases", "pic_exact", "--algorithms", "jacobi", "--steps", "1e-2,2e-2", "--phases", "2",
                 "--verify", "0"])
    assert code == 0, capsys.readouterr().err
    assert "5 runs (5 computed now" in capsys.readouterr().out
    rows = list(csv.DictReader((tmp_path / "out" / "runs.csv").open()))
    assert sorted(float(r["phase"]) for r in rows if r["role"] == "grid") == [0.0, 0.0, 0.5, 0.5]
