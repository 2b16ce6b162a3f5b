"""The grid phase (issue 10, item 1): phase 0 is the run of before, bit for bit; phase theta makes
one first step of theta h, then steps of h, the last landing on the stop time; and at a fine
step every phase gives the same trajectory."""
from __future__ import annotations

import math

import numpy as np
import pytest

from orchestrator.master.algorithms import algorithm_named
from orchestrator.master.execution import Execution
from orchestrator.master.observers import TimeSeriesRecorder
from orchestrator.master.simulator import Simulator
from orchestrator.master.timegrid import TimeGrid
from orchestrator.runs.runner import run_scenario
from orchestrator.runs.scenario import LOOP, Scenario

# the wall at 0.52 m: first contact at 0.35-0.46 s, so the runs see impact and contact
CONTACT = {"wall_point[1]": 0.52}


def _explicit_run(fmu_dir, scenario: Scenario, phase) -> tuple[np.ndarray, np.ndarray]:
    """The loop wired by hand on an Execution made with an explicit phase argument."""
    kwargs = {} if phase is None else {"phase": phase}
    ex = Execution(scenario.step, scenario.start, algorithm_named(scenario.algorithm), **kwargs)
    rec = TimeSeriesRecorder()
    ex.add_observer(rec)
    with ex:
        for path, name in ((fmu_dir / "ArmWall.fmu", "plant"), (fmu_dir / "ImpedanceController.fmu", "controller")):
            ex.add_simulator(Simulator(path, name))
        for c in LOOP:
            ex.connect(*c)
        ex.initialize(scenario.parameters(), stop_time=scenario.stop)
        ex.run()
    return rec.time.copy(), rec.series("plant").copy()


@pytest.mark.parametrize("algorithm", ["gauss-seidel", "jacobi"])
def test_phase_zero_is_todays_run_bit_for_bit(fmu_dir, algorithm):
    scenario = Scenario(case="pic_exact", step=3e-3, stop=0.6, algorithm=algorithm, plant=CONTACT)
    assert scenario.phase == 0.0
    today = run_scenario(scenario, fmu_dir)
    t_explicit, plant_explicit = _explicit_run(fmu_dir, scenario, 0.0)
    t_default, plant_default = _explicit_run(fmu_dir, scenario, None)  # no phase argument at all
    assert today.completed and today.steps == 200
    assert np.array_equal(today.time, t_explicit) and np.array_equal(today.time, t_default)
    assert np.array_equal(plant_explicit, plant_default)
    names = Simulator(fmu_dir / "ArmWall.fmu", "p").output_names
    for i, n in enumerate(names):
        assert np.array_equal(today[n], plant_explicit[:, i]), n
    # the points are t_k = t0 + k h from the integer counter, the last one the stop time itself
    k = np.arange(len(today.time))
    assert np.array_equal(today.time[:-1], 0.0 + k[:-1] * 3e-3)
    assert today.time[-1] == 0.6
    assert np.abs(today["fe[1]"]).max() > 1.0  # it did hit the wall


def test_phase_zero_keeps_the_stored_keys_and_a_phase_makes_a_new_one():
    from orchestrator.study.task import run_key

    base = Scenario(step=1e-3)
    assert run_key(base, "d") == run_key(Scenario(step=1e-3, phase=0.0), "d")
    assert run_key(Scenario(step=1e-3, phase=0.5), "d") != run_key(base, "d")


class StepLog:
    """Wraps Simulator.do_step: every (simulator, t, h) the master asks for."""

    def __init__(self, monkeypatch):
        self.calls: list[tuple[str, float, float]] = []
        original = Simulator.do_step
        log = self.calls

        def do_step(sim, t, h):
            log.append((sim.name, t, h))
            return original(sim, t, h)

        monkeypatch.setattr(Simulator, "do_step", do_step)
        monkeypatch.setenv("RPIC_MASTER_KERNEL", "0")  # the Python loop, whose calls can be seen


@pytest.mark.parametrize("theta", [0.25, 0.5, 0.875, 0.1])
def test_a_run_at_phase_theta_makes_one_first_step_of_theta_h_then_steps_of_h(fmu_dir, monkeypatch, theta):
    h, stop = 4e-3, 0.3
    log = StepLog(monkeypatch)
    result = run_scenario(Scenario(step=h, stop=stop, phase=theta, plant=CONTACT), fmu_dir)
    assert result.completed
    for who in ("plant", "controller"):
        calls = [(t, dt) for name, t, dt in log.calls if name == who]
        steps = [dt for _, dt in calls]
        assert steps[0] == pytest.approx(theta * h, rel=1e-12)  # exactly one first step of theta h
        middle = steps[1:-1]
        assert middle and all(dt == pytest.approx(h, rel=1e-9) for dt in middle)
        assert 0.0 < steps[-1] <= h * (1 + 1e-9)
        # contiguous: every step starts where the last ended, the last ends on the stop time
        ts = [t for t, _ in calls]
        assert ts[0] == 0.0
        assert all(t1 == pytest.approx(t0 + dt0, abs=1e-12) for (t0, dt0), t1 in zip(calls, ts[1:]))
        assert ts[-1] + steps[-1] == pytest.approx(stop, abs=1e-12)
    # what was recorded: t0, then theta h, then theta h + k h, then the stop time itself
    expected = [0.0] + [(k - 1 + theta) * h for k in range(1, len(result.time) - 1)] + [stop]
    assert np.allclose(result.time, expected, rtol=0, atol=1e-15)
    assert result.time[-1] == stop
    assert len(result.time) - 1 == TimeGrid(0.0, h, theta, stop).steps == 1 + math.ceil(stop / h - theta - 1e-9)


def test_time_grid_points():
    g = TimeGrid(0.0, 0.1, 0.25, 1.0)
    assert [round(g.point(k), 12) for k in range(g.steps + 1)] == [0.0, 0.025, 0.125, 0.225, 0.325, 0.425, 0.525,
                                                                   0.625, 0.725, 0.825, 0.925, 1.0]
    assert TimeGrid(0.0, 0.1, 0.0, 1.0).steps == 10 and TimeGrid(0.0, 0.1, 0.0, 1.0).point(10) == 1.0
    with pytest.raises(ValueError, match="phase"):
        TimeGrid(0.0, 0.1, 1.0, 1.0)


def _spread(runs: list) -> float:
    """The largest distance of x between the phases' runs, on a common fine time base."""
    t = np.linspace(0.0, runs[0].time[-1], 2001)
    xs = [np.column_stack([np.interp(t, r.time, r["x[1]"]), np.interp(t, r.time, r["x[2]"])]) for r in runs]
    return max(float(np.hypot(*(a - b).T).max()) for a in xs for b in xs)


def test_at_a_fine_step_every_phase_gives_the_same_trajectory(fmu_dir):
    phases = (0.0, 0.25, 0.5, 0.75)
    spread = {}
    for h in (4e-3, 1e-3, 2.5e-4):
        runs = [run_scenario(Scenario(step=h, stop=0.6, phase=p, plant=CONTACT), fmu_dir) for p in phases]
        assert all(r.completed for r in runs)
        spread[h] = _spread(runs)
    # first order: the phases' trajectories come together like h (4x per 4x in h, with slack)
    assert spread[1e-3] < spread[4e-3] / 2.5 and spread[2.5e-4] < spread[1e-3] / 2.5, spread
    assert spread[2.5e-4] < 2e-5, spread  # m: at 0.25 ms the phases agree to tens of micrometres
