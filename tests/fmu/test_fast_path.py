"""The status shim's fast path (fmus/status_shim.c, fmus/rpic_fmi.attach_fast_path).

fmi2GetReal and fmi2SetReal served from the slave's memory and fmi2DoStep called straight into
the slave must change nothing but the cost: the same numbers, bit for bit, as through pythonfmu's
wrapper alone (RPIC_FMU_FAST_PATH=0), in either algorithm, for any subset of variables, and
after fmi2Reset. Its error paths are the ones tests/test_fmus.py checks (NaN inputs, a singular
pose, a refused step): they run through the fast path too.
"""
from __future__ import annotations

import ctypes
import gc
import math

import numpy as np
import pytest
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave

from orchestrator.runs.runner import run_scenario
from orchestrator.runs.scenario import Scenario
from orchestrator.master.simulator import Simulator, _hold_gil


def slaves_named(instance_name: str, classes=("ArmWall", "ImpedanceController", "PassivityLayer")) -> list:
    """The Python slave objects pythonfmu created for an instance (they live in this process;
    each FMU's classes live in a module of its own build, so they are found by class name)."""
    return [o for o in gc.get_objects()
            if type(o).__name__ in classes and getattr(o, "instance_name", None) == instance_name]


@pytest.mark.parametrize("name", ["ArmWall", "ImpedanceController", "PassivityLayer"])
def test_the_fmus_take_the_fast_path_unless_told_not_to(fmu_dir, name, monkeypatch):
    for env, expected in ((None, True), ("0", False)):
        if env is not None:
            monkeypatch.setenv("RPIC_FMU_FAST_PATH", env)
        instance = f"fast-{name}-{env}"
        sim = Simulator(fmu_dir / f"{name}.fmu", instance)
        try:
            sim.instantiate(0.0)
            (slave,) = slaves_named(instance)
            assert hasattr(slave, "_fast_keep") is expected
        finally:
            sim.close()


@pytest.mark.parametrize("algorithm", ["gauss-seidel", "jacobi"])
@pytest.mark.parametrize("case", ["pic_exact", "rpic"])
def test_fast_path_gives_the_same_numbers_as_pythonfmu_alone(fmu_dir, monkeypatch, algorithm, case):
    scenario = Scenario(case=case, stop=1.5, step=2e-3, algorithm=algorithm)
    fast = run_scenario(scenario, fmu_dir)
    monkeypatch.setenv("RPIC_FMU_FAST_PATH", "0")
    slow = run_scenario(scenario, fmu_dir)
    assert fast.completed and slow.completed and fast.columns.keys() == slow.columns.keys()
    assert np.abs(fast.columns["fe[1]"]).max() > 0.0  # the run reaches the wall
    for n in fast.columns:
        assert np.array_equal(fast.columns[n], slow.columns[n]), n


def test_any_subset_of_variables_and_fmi2reset(fmu_dir, tmp_path):
    """Single values in any order (as fmpy's simulate_fmu moves them), then fmi2Reset: the new
    slave attaches again and repeats the first run exactly."""
    path = fmu_dir / "ImpedanceController.fmu"
    md = read_model_description(str(path))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    fmu = FMU2Slave(guid=md.guid, unzipDirectory=extract(str(path), unzipdir=str(tmp_path / "x")),
                    modelIdentifier=md.coSimulation.modelIdentifier, instanceName="fast-reset")

    def one_run() -> list[float]:
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        fmu.exitInitializationMode()
        got = []
        for k in range(50):
            t = k * 1e-3
            fmu.setReal([vr["fe[2]"], vr["q[1]"]], [-2.0 * t, 0.1 * math.sin(t)])
            fmu.setReal([vr["qd[1]"]], [0.1 * math.cos(t)])
            got += fmu.getReal([vr["alpha"], vr["tau[2]"], vr["S"], vr["tau[1]"]])
            fmu.doStep(currentCommunicationPoint=t, communicationStepSize=1e-3)
        got += fmu.getReal([vr["x_d[1]"], vr["x_d[2]"]])
        return got

    fmu.instantiate()
    try:
        (first,) = slaves_named("fast-reset")
        assert hasattr(first, "_fast_keep")
        before = one_run()
        fmu.reset()
        live = [s for s in slaves_named("fast-reset") if s is not first]
        assert len(live) == 1 and hasattr(live[0], "_fast_keep")
        after = one_run()
        assert after == before and len(set(before)) > 10
        fmu.terminate()
    finally:
        fmu.freeInstance()


FAST_PROBE = '''
from pythonfmu.enums import Fmi2Status

import rpic_fmi
from rpic_fmi import ContractSlave as Fmi2Slave
from rpic_fmi import Var


class FastProbe(Fmi2Slave):
    """y = u + t + h after a step; ``mode`` says how do_step misbehaves (0: it does not)."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.declare([Var("u", "input", "1", "input", start=0.0, slot=0),
                      Var("mode", "input", "1", "1 raise, 2 return False, 3 warn", start=0.0, slot=1),
                      Var("y", "output", "1", "u + t + h", slot=0)])
        self.attach_fast_path()

    def outputs_now(self):
        return self.out

    def inputs_changed(self):
        pass

    def do_step(self, current_time, step_size):
        mode = self.u[1]
        if mode == 1.0:
            raise ValueError("probe raised on purpose")
        if mode == 2.0:
            return False
        if mode == 3.0:
            self.log("probe warns", Fmi2Status.warning)
        self.out[0] = self.u[0] + current_time + step_size
        return True
'''


@pytest.fixture(scope="module")
def fast_probe(tmp_path_factory):
    """A minimal slave on the fast path, whose do_step can raise, fail or warn on request."""
    import shutil
    import sys

    from pythonfmu import FmuBuilder

    from fmus import rpic_fmi
    from fmus.shim import compile_status_shim, install_status_shim

    root = tmp_path_factory.mktemp("fast_probe")
    script = root / "fast_probe.py"
    script.write_text(FAST_PROBE)
    shutil.copy(rpic_fmi.__file__, root / "rpic_fmi.py")  # beside the script, as in fmus/
    fmu = FmuBuilder.build_FMU(script, dest=root / "out", project_files=[root / "rpic_fmi.py"])
    sys.modules.pop("fast_probe", None)
    shim = compile_status_shim(root / "shim")
    if shim is None:
        pytest.skip("no C compiler for the status shim")
    install_status_shim(fmu, shim)
    return fmu


@pytest.mark.parametrize("fast", [True, False])
def test_fast_do_step_statuses_and_messages(fast_probe, tmp_path, monkeypatch, fast):
    """Raising is fmi2Fatal naming the exception (and leaves no exception behind), returning
    False is fmi2Discard (with the shim's message), a logged warning is fmi2Warning with its message: as through pythonfmu.

    Not raising through pythonfmu: after a Python exception its wrapper (0.7.0) releases the
    slave in handle_py_exception and again when the instance is freed, a double decref that
    corrupts the heap. Our slaves never raise; on the fast path an exception never reaches it.
    """
    modes = (0.0, 1.0, 2.0, 3.0) if fast else (0.0, 2.0, 3.0)
    if not fast:
        monkeypatch.setenv("RPIC_FMU_FAST_PATH", "0")
    from fmpy.fmi2 import (fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE, fmi2CallbackFunctions,
                           fmi2CallbackLoggerTYPE)
    from fmpy.fmi1 import calloc, free

    md = read_model_description(str(fast_probe))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    log: list[tuple[int, str]] = []
    callbacks = fmi2CallbackFunctions()
    callbacks.logger = fmi2CallbackLoggerTYPE(lambda env, name, status, cat, msg: log.append((status, msg.decode())))
    callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
    callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)

    def do_step(fmu) -> int:
        """fmi2DoStep's status, called as our master calls it: holding the GIL, so that ctypes
        would raise any Python exception the call left behind."""
        raw = _hold_gil(fmu._functions["fmi2DoStep"])
        return raw(ctypes.c_void_p(fmu.component), ctypes.c_double(0.5), ctypes.c_double(0.25), ctypes.c_int(1))

    results = {}
    for mode in modes:
        name = f"probe{mode}-{fast}"
        fmu = FMU2Slave(guid=md.guid, unzipDirectory=extract(str(fast_probe), unzipdir=str(tmp_path / str(mode))),
                        modelIdentifier=md.coSimulation.modelIdentifier, instanceName=name)
        fmu.instantiate(callbacks=callbacks, loggingOn=True)
        try:
            (slave,) = slaves_named(name, classes=("FastProbe",))
            assert hasattr(slave, "_fast_keep") is fast
            fmu.setupExperiment(startTime=0.5)  # do_step starts where the FMU is
            fmu.enterInitializationMode()
            fmu.exitInitializationMode()
            fmu.setReal([vr["u"], vr["mode"]], [2.0, mode])
            log.clear()
            results[mode] = (do_step(fmu), list(log))
            if mode == 0.0:
                assert fmu.getReal([vr["y"]]) == [2.75]
        finally:
            fmu.freeInstance()
    assert results[0.0] == (0, [])
    if fast:
        assert results[1.0][0] == 4 and "ValueError('probe raised on purpose')" in results[1.0][1][0][1]
    # a step the slave gives up without a word: the shim says so (no status without a message)
    assert results[2.0][0] == 2 and [m[0] for m in results[2.0][1]] == [2]
    assert "could not complete the step" in results[2.0][1][0][1]
    assert results[3.0] == (1, [(1, "probe warns")])
