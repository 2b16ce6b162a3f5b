"""The master's separation: execution, algorithm, observers; instances freed on every path."""
import pytest

from orchestrator.algorithms import algorithm_named
from orchestrator.execution import Execution
from orchestrator.observers import Observer
from orchestrator.scenario import LOOP, Scenario
from orchestrator.simulator import FmuError, Simulator


class EventLog(Observer):
    def __init__(self):
        self.events = []

    def simulator_added(self, ex, sim):
        self.events.append(("added", sim.name))

    def variables_connected(self, ex, c):
        self.events.append(("connected", c.output))

    def simulation_initialized(self, ex):
        self.events.append(("initialized", ex.time))

    def step_complete(self, ex):
        self.events.append(("step", ex.time))

    def simulation_ended(self, ex, error):
        self.events.append(("ended", type(error).__name__ if error else None))


def loop(fmu_dir, algorithm="gauss-seidel", step=1e-3):
    ex = Execution(step, 0.0, algorithm_named(algorithm))
    sims = [Simulator(fmu_dir / "ArmWall.fmu", "plant"), Simulator(fmu_dir / "ImpedanceController.fmu", "controller")]
    return ex, sims


def test_observers_hear_every_event_in_order(fmu_dir):
    ex, sims = loop(fmu_dir)
    log = EventLog()
    ex.add_observer(log)
    with ex:
        for s in sims:
            ex.add_simulator(s)
        for c in LOOP:
            ex.connect(*c)
        ex.initialize(Scenario().parameters(), stop_time=0.005)
        ex.run()
    kinds = [e[0] for e in log.events]
    assert kinds == ["added"] * 2 + ["connected"] * 8 + ["initialized"] + ["step"] * 5 + ["ended"]
    assert log.events[-2] == ("step", 0.005) and log.events[-1] == ("ended", None)


def test_instances_are_freed_when_a_run_fails_halfway(fmu_dir):
    ex, sims = loop(fmu_dir)
    log = EventLog()
    ex.add_observer(log)
    with pytest.raises(FmuError, match="near-singular"):
        with ex:
            for s in sims:
                ex.add_simulator(s)
            for c in LOOP:
                ex.connect(*c)
            ex.initialize(Scenario(case="ic").parameters(), stop_time=8.0)
            ex.run()
    assert log.events[-1] == ("ended", "FmuError")
    assert all(s._fmu is None and s._unzip_dir is None for s in sims)


def test_instances_are_freed_when_initialization_fails(fmu_dir):
    ex, sims = loop(fmu_dir)
    with pytest.raises(FmuError, match="m2"):
        with ex:
            for s in sims:
                ex.add_simulator(s)
            for c in LOOP:
                ex.connect(*c)
            ex.initialize({"plant": {"m2": 0.0}, "controller": {}}, stop_time=1.0)
    assert all(s._fmu is None for s in sims)


def test_connections_and_parameters_are_checked_by_name(fmu_dir):
    ex, sims = loop(fmu_dir)
    with ex:
        for s in sims:
            ex.add_simulator(s)
        with pytest.raises(KeyError, match="torque"):
            ex.connect("controller", "torque[1]", "plant", "tau[1]")
        with pytest.raises(KeyError, match="tau\\[3\\]"):
            ex.connect("controller", "tau[1]", "plant", "tau[3]")
        with pytest.raises(KeyError, match="plnt"):
            ex.initialize({"plnt": {}}, stop_time=1.0)


@pytest.mark.parametrize("step", [0.0, -1e-3, float("nan")])
def test_step_must_be_positive(step):
    with pytest.raises(ValueError, match="step size"):
        Execution(step)


def test_unknown_algorithm_lists_the_known_ones():
    with pytest.raises(ValueError, match="gauss-seidel, jacobi"):
        algorithm_named("runge-kutta")
