"""ArmWall.fmu's port_guard, on the FMU the project's builder makes, driven by fmpy's FMU2Slave:
the per-step guarantee actuator_work(t_k+1) - actuator_work(t_k) <= h tau_k . qd(t_k) at large
and random steps, the same numbers as the pure integrator (qdd under the torque actually
applied), the guard off bit-for-bit as before, the parameter in the contract and the shim's
table, and bad values refused naming it."""
import math
import zipfile

import numpy as np
import pytest
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave

from fmus.shim import table_header
from orchestrator.master.simulator import Simulator
from orchestrator.runs.scenario import Scenario, ScenarioError
from plant import integrator
from plant.params import PLANT_PARAMETERS, ArmParams, WallParams

OUT = ["q[1]", "q[2]", "qd[1]", "qd[2]", "fe[1]", "fe[2]", "qdd[1]", "qdd[2]", "kinetic_energy", "wall_work",
       "actuator_work"]


@pytest.fixture(scope="module")
def armwall(fmu_dir, tmp_path_factory):
    path = str(fmu_dir / "ArmWall.fmu")
    md = read_model_description(path)
    return md, extract(path, unzipdir=str(tmp_path_factory.mktemp("armwall_guard")))


def drive(armwall, torques, steps, integers=None, reals=None):
    """Run the FMU over (tau_k, h_k); rows of OUT at t_0, t_1, ... (t_k from a counter)."""
    md, folder = armwall
    vr = {v.name: v.valueReference for v in md.modelVariables}
    fmu = FMU2Slave(guid=md.guid, unzipDirectory=folder, modelIdentifier=md.coSimulation.modelIdentifier,
                    instanceName="guard")
    fmu.instantiate()
    try:
        fmu.setupExperiment(startTime=0.0)
        for name, v in (integers or {}).items():
            fmu.setInteger([vr[name]], [v])
        for name, v in (reals or {}).items():
            fmu.setReal([vr[name]], [v])
        fmu.enterInitializationMode()
        fmu.setReal([vr["tau[1]"], vr["tau[2]"]], list(torques[0]))
        fmu.exitInitializationMode()
        out_vr = [vr[n] for n in OUT]
        rows, t = [fmu.getReal(out_vr)], 0.0
        for k, (tau, h) in enumerate(zip(torques, steps)):
            fmu.setReal([vr["tau[1]"], vr["tau[2]"]], [float(tau[0]), float(tau[1])])
            fmu.doStep(currentCommunicationPoint=t, communicationStepSize=float(h))
            t = float(sum(steps[:k + 1]))
            rows.append(fmu.getReal(out_vr))
        fmu.terminate()
    finally:
        fmu.freeInstance()
    return np.array(rows)


def sequence(seed, n, h):
    rng = np.random.default_rng(seed)
    steps = list(rng.uniform(1e-3, 5e-2, n)) if h == "random" else [h] * n
    return [tuple(rng.normal(0.0, 1.0, 2)) for _ in range(n)], steps


START = {"qd0[1]": 1.5, "qd0[2]": -1.0}


@pytest.mark.parametrize("h", [0.02, 0.05, "random"])
def test_fmu_steps_never_generate_energy_where_the_guard_can_act(armwall, h):
    """Seeded random torques: every step that the pure integrator does without hitting the
    damping cap keeps W_k <= h p_k on the FMU to round-off; the FMU's numbers are the pure
    integrator's exactly (same code, vendored), qdd included: the acceleration at the step's end
    under the guard's tau_eff there."""
    torques, steps = sequence(17, 300, h)
    rows = drive(armwall, torques, steps, {"port_guard": 1}, START)
    i = {n: j for j, n in enumerate(OUT)}
    model = integrator.PlantModel(ArmParams(), WallParams())
    y = (0.0, math.pi / 2, START["qd0[1]"], START["qd0[2]"], 0.0, 0.0)
    contact = integrator.switching_value(model, y) > 0.0
    kept = 0
    for k, (tau, step) in enumerate(zip(torques, steps)):
        tau, step = (float(tau[0]), float(tau[1])), float(step)
        before, after = rows[k], rows[k + 1]
        p = tau[0] * before[i["qd[1]"]] + tau[1] * before[i["qd[2]"]]
        f = integrator.port_guard_dynamics(model, y, tau[0], tau[1], step, 2.5e-4)
        assert f.accounted_power == p
        y, contact = integrator.advance(model, y, contact, tau[0], tau[1], step, 2.5e-4, f)
        d = integrator.derivatives(model.coefficients, y, contact, tau[0], tau[1], f)
        assert list(after[[i["q[1]"], i["q[2]"], i["qd[1]"], i["qd[2]"]]]) == list(y[:4])
        assert (after[i["actuator_work"]], after[i["wall_work"]]) == (y[4], y[5])
        assert (after[i["qdd[1]"]], after[i["qdd[2]"]]) == (d[2], d[3])
        if not f.capped[0]:
            kept += 1
            g = (after[i["actuator_work"]] - before[i["actuator_work"]]) - step * p
            assert g <= 1e-12 * (step * abs(p) + abs(after[i["actuator_work"]]) + abs(before[i["actuator_work"]]))
    assert kept > len(steps) // 3


def test_fmu_energy_balance_with_the_guard(armwall):
    torques, steps = sequence(4, 300, 0.02)
    rows = drive(armwall, torques, steps, {"port_guard": 1}, START)
    i = {n: j for j, n in enumerate(OUT)}
    balance = rows[:, i["kinetic_energy"]] - rows[0, i["kinetic_energy"]] - rows[:, i["actuator_work"]] \
        + rows[:, i["wall_work"]]
    assert np.abs(balance).max() < 1e-5 * rows[:, i["kinetic_energy"]].max()


def test_guard_off_is_bit_for_bit_the_default(armwall):
    """port_guard = 0 set explicitly and port_guard left at its default are the same run, and
    with the guard on it is a different one (the parameter reaches the dynamics)."""
    torques, steps = sequence(9, 200, 0.02)
    absent = drive(armwall, torques, steps, reals=START)
    off = drive(armwall, torques, steps, {"port_guard": 0}, START)
    on = drive(armwall, torques, steps, {"port_guard": 1}, START)
    assert np.array_equal(absent, off)
    assert not np.array_equal(absent, on)


def test_port_guard_is_in_the_contract_and_the_shims_table(fmu_dir):
    p = PLANT_PARAMETERS["port_guard"]
    assert p.integer and p.default == 0 and dict(p.choices) == {0: "off", 1: "on"}
    md = read_model_description(str(fmu_dir / "ArmWall.fmu"))
    v = next(v for v in md.modelVariables if v.name == "port_guard")
    assert (v.type, v.causality, v.variability, int(v.start)) == ("Integer", "parameter", "fixed", 0)
    assert v.description
    with zipfile.ZipFile(fmu_dir / "ArmWall.fmu") as z:
        header = table_header(z.read("modelDescription.xml"))
    row = next(line for line in header.splitlines() if '"port_guard"' in line)
    assert f"{{{v.valueReference}u, T_INTEGER, C_PARAMETER, V_FIXED" in row


# port_guard = 2 or -1 at initialization: tests/fmu/test_fmus.py, with every bad parameter


def test_non_integer_port_guard_is_refused_naming_it(fmu_dir):
    with pytest.raises(ValueError, match="port_guard"):
        PLANT_PARAMETERS["port_guard"].check(0.5)
    with pytest.raises(ValueError, match=r"port_guard must be one of 0 \(off\), 1 \(on\), got 2$"):
        PLANT_PARAMETERS["port_guard"].check(2.0)  # a whole number said as one (it said 2.0)
    with pytest.raises(ScenarioError, match="port_guard"):
        Scenario(plant={"port_guard": 0.5}).effective_parameters()
    sim = Simulator(fmu_dir / "ArmWall.fmu", "ArmWall")
    sim.instantiate(0.0)
    try:
        with pytest.raises(ValueError, match="port_guard"):
            sim.set_parameters({"port_guard": 0.5})
    finally:
        sim.close()
