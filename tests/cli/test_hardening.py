"""rpic run under abuse: early failures leave nothing in the temp folder, absurd runs are
refused up front with the estimate, a --set that contradicts the case is refused, labels come
from the parameters, a long run streams its CSV, and an unresolved plant is not reported fine."""
from __future__ import annotations

import csv
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

from orchestrator.cli.main import main
from orchestrator.errors import EXIT_BAD_INPUT, EXIT_RUN_FAILED
from orchestrator.master.observers import Observer
from orchestrator.runs import analysis
from orchestrator.runs.scenario import Scenario, ScenarioError
from orchestrator.runs.stream import run_to_csv

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(autouse=True)
def fmus_here(fmu_dir, monkeypatch):
    monkeypatch.setenv("RPIC_FMU_DIR", str(fmu_dir))


def one_line(capsys, code, expected, *words):
    err = capsys.readouterr().err.strip().splitlines()
    assert code == expected, err
    assert len(err) == 1, err
    for w in words:
        assert w in err[0], err[0]
    return err[0]


@pytest.mark.parametrize("argv", [
    ["--set", "controller.gama=1"],                 # unknown name
    ["--set", "plant.m1=-1"],                       # bad value
    ["--set", "plant.q0[2]=0"],                     # the FMU refuses to initialize (singular pose)
    ["--step", "1e-320"],                           # absurd number of steps
    ["--case", "rpic", "--set", "controller.mode=1"],
])
def test_a_failing_run_leaves_no_new_entry_in_the_temp_folder(tmp_path, fmu_dir, argv):
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith("RPIC_")}
    env.update(PYTHONPATH=str(ROOT), TMPDIR=str(tmp))
    proc = subprocess.run([sys.executable, "-m", "orchestrator.cli", "run", "--fmu-dir", str(fmu_dir),
                           "--stop", "0.05", "--out", str(tmp_path / "out"), *argv],
                          env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == EXIT_BAD_INPUT, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert list(tmp.iterdir()) == []


def test_a_failing_run_in_process_closes_every_unpacked_fmu(fmu_dir, tmp_path, monkeypatch):
    from orchestrator.runs.runner import run_scenario

    monkeypatch.setenv("TMPDIR", str(tmp_path))
    monkeypatch.setattr(tempfile, "tempdir", None)
    with pytest.raises(ScenarioError, match="initialization failed"):
        run_scenario(Scenario(plant={"q0[2]": 0.0}, stop=0.05), fmu_dir)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("argv,words", [
    (["--step", "1e-320"], ["communication steps", "RPIC_MAX_SUBSTEPS"]),
    (["--stop", "1e9"], ["1e+12 communication steps", "RPIC_MAX_SUBSTEPS"]),
    (["--stop", "1e6"], ["4e+09 RK4 substeps", "plant.max_substep"]),
    (["--set", "plant.max_substep=1e-7", "--stop", "1e3"], ["1e+10 RK4 substeps", "max_substep = 1e-07"]),
])
def test_absurd_runs_are_refused_up_front_with_the_estimate(capsys, tmp_path, argv, words):
    one_line(capsys, main(["run", "--out", str(tmp_path), *argv]), EXIT_BAD_INPUT, *words)
    assert not list(tmp_path.iterdir())


def test_the_limit_is_adjustable(monkeypatch):
    Scenario(stop=1e3).effective_parameters()  # 4e6 substeps: fine
    monkeypatch.setenv("RPIC_MAX_SUBSTEPS", "1e6")
    with pytest.raises(ScenarioError, match="4e\\+06 RK4 substeps"):
        Scenario(stop=1e3).effective_parameters()
    monkeypatch.setenv("RPIC_MAX_SUBSTEPS", "many")
    with pytest.raises(ScenarioError, match="RPIC_MAX_SUBSTEPS"):
        Scenario().effective_parameters()


@pytest.mark.parametrize("argv", [["run", "--stop", "0.1"], ["run", "--stop", "1", "--step", "1e-2"],
                                  ["export-ssp", "--stop", "1"]])
def test_the_limit_is_that_of_the_run_asked_for_not_of_the_defaults(capsys, tmp_path, monkeypatch, argv):
    """The defaults' 8 s at 1 ms make 32 000 substeps; these runs at most 4000."""
    monkeypatch.setenv("RPIC_MAX_SUBSTEPS", "5000")
    out = ["--out", str(tmp_path / ("a.ssp" if argv[0] == "export-ssp" else "out"))]
    assert main([*argv, *out]) == 0, capsys.readouterr().err
    one_line(capsys, main(["run", "--stop", "2", "--out", str(tmp_path / "long")]), EXIT_BAD_INPUT,
             "8e+03 RK4 substeps", "above the limit of 5e+03")


@pytest.mark.parametrize("argv", [["--case", "rpic", "--set", "controller.mode=1"],
                                  ["--case", "pic_exact", "--set", "controller.mode=2"],
                                  ["--case", "ic", "--set", "controller.mode=1"]])
def test_a_set_that_contradicts_the_case_is_refused(capsys, tmp_path, argv):
    one_line(capsys, main(["run", "--out", str(tmp_path), "--stop", "0.01", *argv]), EXIT_BAD_INPUT,
             "contradicts case", "--case")


def test_a_mode_that_is_none_is_said_to_be_none(capsys, tmp_path):
    one_line(capsys, main(["run", "--out", str(tmp_path), "--stop", "0.01", "--set", "controller.mode=7"]),
             EXIT_BAD_INPUT, "controller.mode=7 is not a mode: the modes are 0 (IC), 1 (PIC) and 2 (RPIC)")


def test_a_consistent_mode_and_a_model_error_run_and_say_what_they_are(capsys, tmp_path):
    assert main(["run", "--out", str(tmp_path), "--stop", "0.01", "--case", "rpic", "--set",
                 "controller.mode=2"]) == 0
    assert "RPIC" in capsys.readouterr().out
    assert main(["run", "--out", str(tmp_path), "--stop", "0.01", "--case", "pic_exact", "--set",
                 "controller.mass_scale=1.5"]) == 0
    out = capsys.readouterr().out
    assert "PIC, m_hat = 1.5 m" in out and "exact model" not in out
    assert Scenario(case="pic_mass1.8", controller={"mass_scale": 1.0}).label == "PIC, exact model"
    assert Scenario(case="rpic", controller={"mass_scale": 2.0}).label == "RPIC"  # RPIC uses no estimate
    assert Scenario(case="pic_mass1.8").label == "PIC, m_hat = 1.8 m"


class Growth(Observer):
    """The CSV's size and the recorder's allocation while the run goes."""

    def __init__(self, path: Path):
        self.path, self.sizes, self.allocs = path, [], []

    def step_complete(self, ex):
        if ex.step_index % 100 == 0:
            self.sizes.append(self.path.stat().st_size if self.path.exists() else 0)
            self.allocs.append(sum(o._rows_alloc for o in ex.observers if hasattr(o, "_rows_alloc")))


def test_a_streamed_run_writes_as_it_goes_with_flat_memory_and_the_same_numbers(fmu_dir, run, tmp_path,
                                                                              monkeypatch):
    from orchestrator.runs import runner

    scenario = Scenario(case="rpic", stop=1.5)
    path = tmp_path / "rpic.csv"
    growth = Growth(path)
    real = runner.run_scenario
    monkeypatch.setattr("orchestrator.runs.stream.run_scenario",
                        lambda *a, **k: real(*a, observers=[growth], **k))
    result, summary = run_to_csv(scenario, fmu_dir, path, block=128)
    assert result.completed and result.rows == 1501 and len(result.time) == 0 and result.stopped_at == 1.5
    assert growth.sizes[1] > 0 and growth.sizes == sorted(growth.sizes) and growth.sizes[-1] < path.stat().st_size
    assert set(growth.allocs) == {128}  # one block, reused
    memory = run(scenario)
    mine = tmp_path / "memory.csv"
    memory.write_csv(mine, extra=analysis.series(memory).columns())
    assert path.read_text() == mine.read_text()  # the same CSV, digit for digit
    expected = analysis.summarize(memory).as_dict()
    got = summary.as_dict()
    assert got.keys() == expected.keys()
    for k, v in expected.items():
        assert got[k] == v or (v != v and got[k] != got[k]), k


def test_a_run_that_stops_streams_what_it_recorded(fmu_dir, run, tmp_path):
    scenario = Scenario(case="ic", stop=8.0)
    result, summary = run_to_csv(scenario, fmu_dir, tmp_path / "ic.csv", block=500)
    memory = run(scenario)
    assert not result.completed and result.error == memory.error and result.steps == memory.steps
    assert result.stopped_at == memory.stopped_at and summary.reason == analysis.summarize(memory).reason
    with open(tmp_path / "ic.csv") as fh:
        assert sum(1 for _ in csv.reader(fh)) == len(memory.time) + 1


def test_a_stiff_wall_at_the_default_substep_is_not_reported_fine(capsys, tmp_path, run):
    code = main(["run", "--out", str(tmp_path), "--case", "rpic", "--set", "plant.ke=1e9", "--step", "1e-4",
                 "--stop", "1"])
    captured = capsys.readouterr()
    assert code == EXIT_RUN_FAILED
    err = captured.err.strip().splitlines()
    assert len(err) == 1 and "not resolved" in err[0] and "max_substep" in err[0], err
    assert "plant not resolved" in captured.out
    with open(tmp_path / "rpic.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert max(abs(float(r["plant_energy_error"])) for r in rows) > 1e-3
    fine = analysis.summarize(run(Scenario(case="rpic")))
    assert fine.plant_resolved and fine.plant_energy_error < 1e-9 and fine.passive


def test_a_finer_substep_resolves_the_stiff_wall(run):
    s = analysis.summarize(run(Scenario(case="rpic", step=1e-4, stop=1.0,
                                        plant={"ke": 1e9, "max_substep": 1e-5})))
    assert s.completed and s.plant_energy_error < analysis.plant_energy_tolerance(s.E0_plus_S0)
    assert s.plant_resolved and not np.isnan(s.plant_energy_error)


def test_a_study_grid_over_mass_scale_still_builds_with_truthful_labels():
    from orchestrator.study.grid import Study

    study = Study(steps=(1e-3, 2e-3), cases=("pic_exact", "rpic"), algorithms=("gauss-seidel",),
                  grid=(("controller.mass_scale", (1.0, 1.5)),), base=Scenario(stop=1.0))
    labels = {r.scenario.label for r in study.runs()}
    assert labels == {"PIC, exact model", "PIC, m_hat = 1.5 m", "RPIC"}


@pytest.mark.parametrize("workers", ["0", "-2"])
def test_reproduce_refuses_a_worker_count_that_is_not_positive(capsys, tmp_path, workers):
    with pytest.raises(SystemExit) as e:
        main(["reproduce", "--out", str(tmp_path), "--workers", workers])
    one_line(capsys, e.value.code, EXIT_BAD_INPUT, "--workers must be at least 1")


def test_a_parameter_set_twice_to_two_values_is_refused(capsys, tmp_path):
    """The last --set won without a word."""
    one_line(capsys, main(["run", "--out", str(tmp_path), "--stop", "0.01", "--set", "controller.gamma=30",
                           "--set", "controller.gamma=40"]), EXIT_BAD_INPUT, "controller.gamma is set twice", "30", "40")
    assert main(["run", "--out", str(tmp_path / "same"), "--stop", "0.01", "--set", "controller.gamma=30",
                 "--set", "controller.gamma=30"]) == 0  # the same value twice says one thing


@pytest.mark.parametrize("argv", [["run", "--step", "0.2"], ["reproduce", "--step", "0.2"],
                                  ["export-ssp", "--step", "0.2"], ["budget", "--steps", "1e-2", "--trace-step", "0.2"]],
                         ids=lambda a: a[0])
def test_a_step_longer_than_the_run_is_refused(capsys, tmp_path, argv):
    """It ran one step of 0.1 s, and export-ssp wrote StepSize 0.2 with stopTime 0.1."""
    out = tmp_path / ("x.ssp" if argv[0] == "export-ssp" else "out")
    one_line(capsys, main([*argv, "--stop", "0.1", "--out", str(out)]), EXIT_BAD_INPUT,
             "step 0.2 s is longer than the run, 0.1 s")
    assert not out.exists()
