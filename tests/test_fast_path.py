"""The status shim's fast path (fmus/status_shim.c, fmus/rpic_fmi.attach_fast_path).

fmi2GetReal and fmi2SetReal served from the slave's memory and fmi2DoStep called straight into
the slave must change nothing but the cost: the same numbers, bit for bit, as through pythonfmu's
wrapper alone (RPIC_FMU_FAST_PATH=0), in either algorithm, for any subset of variables, and
after fmi2Reset. Its error paths are the ones tests/test_fmus.py checks (NaN inputs, a singular
pose, a refused step): they run through the fast path too.
"""
from __future__ import annotations

import gc
import math

import numpy as np
import pytest
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave

from orchestrator.runner import run_scenario
from orchestrator.scenario import Scenario
from orchestrator.simulator import Simulator


def slaves_named(instance_name: str) -> list:
    """The Python slave objects pythonfmu created for an instance (they live in this process)."""
    return [o for o in gc.get_objects()
            if getattr(type(o), "__module__", "") in ("armwall", "impedance_controller")
            and getattr(o, "instance_name", None) == instance_name]


@pytest.mark.parametrize("name", ["ArmWall", "ImpedanceController"])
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
