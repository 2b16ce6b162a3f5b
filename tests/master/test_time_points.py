"""Time is counted, not accumulated (NOTES 4): t_k = t0 + k h bit for bit from an integer step
counter, and the last point is the stop time exactly. A tolerance cannot tell t += h from
t0 + k h (they part by an ulp or so), so these compare with ==."""
import math

import pytest

from orchestrator.master.algorithms import algorithm_named
from orchestrator.master.execution import Execution
from orchestrator.master.observers import Observer
from orchestrator.master.simulator import Simulator
from orchestrator.runs.scenario import LOOP, Scenario

# (t0, h, stop): t += h leaves t0 + k h at k = 10, 2 and 6; the last two stops are not multiples of h
GRIDS = [(0.0, 1e-3, 0.05), (0.25, 3e-4, 0.3), (0.0, 0.1, 1.05)]


class Clock(Observer):
    def __init__(self):
        self.times, self.counts = [], []

    def simulation_initialized(self, ex):
        self.times.append(ex.time)
        self.counts.append(ex.step_index)

    def step_complete(self, ex):
        self.times.append(ex.time)
        self.counts.append(ex.step_index)


def counted(t0, h, stop):
    n = math.ceil((stop - t0) / h - 1e-9)
    return [t0 + k * h for k in range(n)] + [stop]


def accumulated(t0, h, stop):
    out, t = [t0], t0
    for _ in range(len(counted(t0, h, stop)) - 1):
        t += h
        out.append(t)
    return out


@pytest.mark.parametrize("t0,h,stop", GRIDS)
@pytest.mark.parametrize("algorithm", ["gauss-seidel", "jacobi"])
def test_execution_time_points_are_t0_plus_k_h_exactly(fmu_dir, t0, h, stop, algorithm):
    want = counted(t0, h, stop)
    assert want[:-1] != accumulated(t0, h, stop)[:-1]  # the grid can tell the two apart
    ex = Execution(h, t0, algorithm_named(algorithm))
    clock = Clock()
    ex.add_observer(clock)
    with ex:
        for who, fmu in (("plant", "ArmWall"), ("controller", "ImpedanceController")):
            ex.add_simulator(Simulator(fmu_dir / f"{fmu}.fmu", who))
        for c in LOOP:
            ex.connect(*c)
        ex.initialize(Scenario(case="rpic").parameters(), stop_time=stop)
        ex.run()
    assert clock.counts == list(range(len(want)))
    assert clock.times == want  # bit for bit, the last one on the stop time
    assert ex.time == stop


def test_a_run_records_t0_plus_k_h_exactly(run):
    r = run(Scenario(case="rpic", step=3e-4, stop=0.3, start=0.25))
    assert r.time.tolist() == counted(0.25, 3e-4, 0.3)
    assert r.time[-1] == 0.3
