"""The master's separation: execution, algorithm, observers; instances freed on every path."""
import pytest

from orchestrator.master.algorithms import algorithm_named
from orchestrator.master.execution import Execution
from orchestrator.master.observers import Observer
from orchestrator.runs.scenario import LOOP, Scenario
from orchestrator.master.simulator import FmuError, Simulator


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


def wire(ex, sims):
    """Add the simulators and the closed loop's connections."""
    for s in sims:
        ex.add_simulator(s)
    for c in LOOP:
        ex.connect(*c)


def test_observers_hear_every_event_in_order(fmu_dir):
    ex, sims = loop(fmu_dir)
    log = EventLog()
    ex.add_observer(log)
    with ex:
        wire(ex, sims)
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
            wire(ex, sims)
            ex.initialize(Scenario(case="ic").parameters(), stop_time=8.0)
            ex.run()
    assert log.events[-1] == ("ended", "FmuError")
    assert all(s._fmu is None and s._unzip_dir is None for s in sims)


def test_instances_are_freed_when_initialization_fails(fmu_dir):
    ex, sims = loop(fmu_dir)
    with pytest.raises(FmuError, match="m2"):
        with ex:
            wire(ex, sims)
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


def test_a_master_that_sets_inputs_only_at_t0_gets_the_same_loop(fmu_dir, run):
    """x_d(0) comes from the inputs the controller holds at its first step, so a naive master
    that skips the exchange during initialization still starts the centre at FK(q0)."""
    q0 = {"q0[1]": 0.2, "q0[2]": 1.3}
    ours = run(Scenario(case="rpic", plant=q0, stop=0.2))
    p, c = (Simulator(fmu_dir / "ArmWall.fmu", "plant"), Simulator(fmu_dir / "ImpedanceController.fmu", "c"))
    try:
        for sim, params in ((p, q0), (c, {"mode": 2})):
            sim.instantiate(0.0)
            sim.set_parameters(params)
            sim.enter_initialization_mode()
            sim.exit_initialization_mode()
        x = []
        for k in range(200):
            p.read_outputs()
            for n in ("q[1]", "q[2]", "qd[1]", "qd[2]", "fe[1]", "fe[2]"):
                c.inputs[c.input_index[n]] = p.outputs[p.output_index[n]]
            c.write_inputs()
            c.read_outputs()
            p.inputs[0], p.inputs[1] = c.outputs[0], c.outputs[1]
            p.write_inputs()
            x.append(p.outputs[p.output_index["x[1]"]])
            p.do_step(k * 1e-3, 1e-3)
            c.do_step(k * 1e-3, 1e-3)
    finally:
        p.close()
        c.close()
    assert ours["x_d[1]"][0] == pytest.approx(ours["x[1]"][0])
    assert x == pytest.approx(list(ours["x[1]"][:200]), rel=0, abs=1e-15)


class Compiled(Observer):
    """Whether the execution's program runs in the C step loop."""

    def simulation_initialized(self, ex):
        self.compiled = ex._program.compiled


def test_the_c_step_loop_runs_by_default_and_changes_no_number(fmu_dir, monkeypatch):
    """One ctypes call per step (orchestrator/master/step_kernel.c) or the same calls from Python
    (RPIC_MASTER_KERNEL=0): bit for bit the same run, in both algorithms."""
    from orchestrator.runs.runner import run_scenario

    for algorithm in ("gauss-seidel", "jacobi"):
        scenario = Scenario(case="rpic", stop=1.0, step=2e-3, algorithm=algorithm)
        runs = {}
        for env in ("1", "0"):
            monkeypatch.setenv("RPIC_MASTER_KERNEL", env)
            probe = Compiled()
            runs[env] = run_scenario(scenario, fmu_dir, observers=[probe])
            assert probe.compiled is (env == "1")
        fast, slow = runs["1"], runs["0"]
        assert fast.completed and slow.completed
        assert all((fast.columns[n] == slow.columns[n]).all() for n in fast.columns)


def test_a_failure_inside_the_c_step_loop_is_reported_as_from_python(fmu_dir, monkeypatch):
    """Which call failed, on which simulator, at what time, with the FMU's own message: the
    same report, and the same record up to it, as when Python makes the calls."""
    from orchestrator.runs.runner import run_scenario

    runs = {}
    for kernel in ("1", "0"):
        monkeypatch.setenv("RPIC_MASTER_KERNEL", kernel)
        runs[kernel] = run_scenario(Scenario(case="ic", stop=8.0, step=1e-3), fmu_dir)
    r = runs["1"]
    assert not r.completed and r.error == runs["0"].error
    assert "controller: fmi2GetReal returned Error: ImpedanceController: q = (" in r.error
    assert "near-singular" in r.error and r.error.startswith("stopped at t = ")
    assert r.steps > 100 and len(r.time) == r.steps + 1 and (r.time == runs["0"].time).all()


def test_without_a_c_compiler_the_python_loop_steps(fmu_dir, tmp_path, monkeypatch):
    """No compiled loop in the cache and none can be built: Python makes the calls."""
    from orchestrator.master import step_kernel
    from orchestrator.runs.runner import run_scenario

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.setattr(step_kernel, "_loaded", {})
    monkeypatch.setattr(step_kernel, "compile_c_library", lambda *a, **k: None)
    with pytest.warns(RuntimeWarning, match="C step loop"):
        assert step_kernel.load_kernel() is None and step_kernel.kernel_entry() is None
    probe = Compiled()
    assert run_scenario(Scenario(stop=0.05), fmu_dir, observers=[probe]).completed and probe.compiled is False
    monkeypatch.undo()
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert step_kernel.load_kernel() is not None and step_kernel.kernel_entry() is not None
