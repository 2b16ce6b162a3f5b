"""What the FMUs declare in ModelStructure is what they do: an output that changes when one
input alone changes must list that input among its dependencies (FMI 2.0, 2.2.8), whatever the
switches. A master that orders its calls by the declaration (or checks for algebraic loops)
must not be misled. Measured on the built FMUs through fmpy: every input nudged alone, at a
point where every part of the law acts (in contact, the coupling tank paying)."""
from __future__ import annotations

import shutil
import xml.etree.ElementTree as ET
import zipfile

import numpy as np
import pytest
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave

#: a pose in contact with the default wall, moving, with a contact force
INPUTS = {"q[1]": -0.2, "q[2]": 1.9, "qd[1]": 0.3, "qd[2]": -0.4, "fe[1]": -3.0, "fe[2]": 0.5,
          "actuator_work": 0.0}
NUDGE = 1e-4


def declared(path) -> dict[str, set[str]]:
    """Output name -> the names of the variables its ModelStructure entry depends on."""
    root = ET.fromstring(zipfile.ZipFile(path).read("modelDescription.xml"))
    names = [v.get("name") for v in root.find("ModelVariables")]
    return {names[int(u.get("index")) - 1]: {names[int(i) - 1] for i in (u.get("dependencies") or "").split()}
            for u in root.find("ModelStructure").find("Outputs")}


def observed(path, tmp_path, parameters: dict[str, int | float], start: dict[str, float],
             inputs: dict[str, float], steps: int = 1) -> dict[str, set[str]]:
    """Output name -> the inputs whose nudge alone changes it from ``inputs``, after a first step
    from ``start`` and ``steps - 1`` more from ``inputs``."""
    md = read_model_description(str(path))
    refs = {v.name: v.valueReference for v in md.modelVariables}
    kinds = {v.name: v.type for v in md.modelVariables}
    outs = [v.name for v in md.modelVariables if v.causality == "output"]
    folder = extract(str(path), unzipdir=str(tmp_path / path.stem))
    fmu = FMU2Slave(guid=md.guid, unzipDirectory=folder, modelIdentifier=md.coSimulation.modelIdentifier,
                    instanceName="probe")
    try:
        fmu.instantiate()
        fmu.setupExperiment(startTime=0.0)
        for n, v in parameters.items():
            (fmu.setInteger if kinds[n] == "Integer" else fmu.setReal)([refs[n]], [v])
        fmu.enterInitializationMode()
        fmu.setReal([refs[n] for n in start], list(start.values()))
        fmu.exitInitializationMode()
        for k in range(steps):
            if k == 1:
                fmu.setReal([refs[n] for n in inputs], list(inputs.values()))
            fmu.doStep(k * 1e-3, 1e-3)

        def read(values: dict[str, float]) -> list[float]:
            fmu.setReal([refs[n] for n in values], list(values.values()))
            return fmu.getReal([refs[n] for n in outs])

        base = read(inputs)
        out = {n: set() for n in outs}
        for name in inputs:
            nudged = read({**inputs, name: inputs[name] + NUDGE})
            for o, a, b in zip(outs, base, nudged):
                if a != b:
                    out[o].add(name)
            assert read(inputs) == base  # a read changes nothing: the outputs are of the inputs and the state
        return out
    finally:
        fmu.terminate()
        fmu.freeInstance()
        shutil.rmtree(folder, ignore_errors=True)


@pytest.mark.parametrize("mode", [1, 2])
@pytest.mark.parametrize("tank", [0, 1])
def test_the_controller_declares_every_input_its_outputs_follow(fmu_dir, tmp_path, mode, tank):
    path = fmu_dir / "ImpedanceController.fmu"
    switches = {"mode": mode, "coupling_tank": tank, "fe_feedthrough": 1, "motion_feedthrough": 1}
    # the tank pays nothing, from the spring alone, or empties it and pays from S, by the work
    # the plant reports; the spring alone only in a narrow band (4.0 to 4.4 mJ for RPIC here),
    # so the scan's steps (5 %) are finer than that
    seen = {o: set() for o in declared(path)}
    for work in np.geomspace(1e-4, 3e-2, 120):
        for o, ins in observed(path, tmp_path, switches, INPUTS, {**INPUTS, "actuator_work": work}).items():
            seen[o] |= ins
    decl = declared(path)
    undeclared = {o: sorted(ins - decl[o]) for o, ins in seen.items() if ins - decl[o]}
    assert not undeclared, undeclared
    # the probe sees the law: tau follows every input of the law, and with the tank the work too
    assert {"q[1]", "qd[2]"} <= seen["tau[1]"] and (mode == 2 or "fe[1]" in seen["tau[1]"])
    assert ("actuator_work" in seen["tau[1]"]) == bool(tank) and ("actuator_work" in seen["x_d[1]"]) == bool(tank)


def test_the_layer_declares_every_input_its_outputs_follow(fmu_dir, tmp_path):
    path = fmu_dir / "PassivityLayer.fmu"
    start = {"tau_in[1]": 2.0, "tau_in[2]": -1.0, "qd[1]": 0.3, "qd[2]": -0.4, "actuator_work": 0.0}
    # the plant got 10 mJ more than the samples account, so the damper acts (D > 0 after the steps)
    inputs = {**start, "actuator_work": 0.01}
    for steps in (1, 4):  # after 4 the damper has acted: D > 0, and D and D_prev differ
        seen = observed(path, tmp_path, {}, start, inputs, steps)
        decl = declared(path)
        assert all(ins <= decl[o] for o, ins in seen.items()), (steps, seen, decl)
        assert {"tau_in[1]", "qd[1]", "actuator_work"} <= seen["tau[1]"]


def test_the_plant_has_no_direct_feedthrough(fmu_dir, tmp_path):
    path = fmu_dir / "ArmWall.fmu"
    md = read_model_description(str(path))
    inputs = {v.name: 0.5 for v in md.modelVariables if v.causality == "input" and v.type == "Real"}
    seen = observed(path, tmp_path, {"port_guard": 1}, inputs, inputs)
    assert all(not ins for ins in seen.values()), {o: ins for o, ins in seen.items() if ins}
    assert all(not deps for deps in declared(path).values())
