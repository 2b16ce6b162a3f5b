"""The FMUs as artifacts: the contract's variables, ModelStructure, fmpy validate, reference
results, self-containedness, and fmi2Error with a logged message for bad values."""
import math
import os
import subprocess
import sys
import textwrap
import xml.etree.ElementTree as ET
import zipfile

import numpy as np
import pytest
from fmpy.fmi1 import FMICallException
from fmpy.util import read_csv
from fmpy.validation import validate_fmu

from fmus import reference
from isolation import BLOCKER, fmpy_loader
from orchestrator.master.simulator import FmuError, Simulator

PLANT_PARAMETERS = ["m1", "m2", "I1", "I2", "l1", "l2", "L1", "L2", "ke", "de", "wall_point[1]", "wall_point[2]",
                    "wall_normal[1]", "wall_normal[2]", "q0[1]", "q0[2]", "qd0[1]", "qd0[2]", "max_substep", "port_guard"]
PLANT_INPUTS = ["tau[1]", "tau[2]", "fe_gain[1]", "fe_gain[2]", "fe_gain[3]", "fe_gain[4]", "fe_ref[1]", "fe_ref[2]",
                *[f"{v}_gain[{i}]" for v in ("q", "qd") for i in (1, 2, 3, 4)],
                *[f"{v}_ref[{i}]" for v in ("q", "qd") for i in (1, 2)]]
PLANT_OUTPUTS = ["q[1]", "q[2]", "qd[1]", "qd[2]", "fe[1]", "fe[2]", "x[1]", "x[2]", "xdot[1]", "xdot[2]",
                 "qdd[1]", "qdd[2]", "kinetic_energy", "wall_work", "actuator_work"]
CONTROLLER_PARAMETERS = ["mode", "valve", "mass_scale", "m1", "m2", "I1", "I2", "l1", "l2", "L1", "L2",
                         "md", "dd", "kd", "S0", "gamma", "c", "V[1]", "V[2]", "coupling_tank", "fe_feedthrough",
                         "motion_feedthrough", "tank_allowance"]
CONTROLLER_INPUTS = ["q[1]", "q[2]", "qd[1]", "qd[2]", "fe[1]", "fe[2]", "actuator_work"]
CONTROLLER_OUTPUTS = ["tau[1]", "tau[2]", "x_d[1]", "x_d[2]", "S", "alpha", "z", "E", "fe_gain[1]", "fe_gain[2]",
                      "fe_gain[3]", "fe_gain[4]", "fe_ref[1]", "fe_ref[2]",
                      *[f"{v}_gain[{i}]" for v in ("q", "qd") for i in (1, 2, 3, 4)],
                      *[f"{v}_ref[{i}]" for v in ("q", "qd") for i in (1, 2)], "tank_debt"]
LAYER_INPUTS = ["tau_in[1]", "tau_in[2]", "qd[1]", "qd[2]", "actuator_work"]
LAYER_OUTPUTS = ["tau[1]", "tau[2]", "generated_energy", "dissipated_energy"]
PAPER_DEFAULTS = {"m1": 5, "m2": 5, "I1": 0.3125, "I2": 0.3125, "l1": 0.25, "l2": 0.25, "L1": 0.5, "L2": 0.5,
                  "ke": 375, "de": 200, "md": 1, "dd": 10, "kd": 25, "S0": 0.02}


def description(fmu):
    with zipfile.ZipFile(fmu) as z:
        return ET.fromstring(z.read("modelDescription.xml"))


def variables(root):
    return {sv.get("name"): (i, sv) for i, sv in enumerate(root.find("ModelVariables"), start=1)}


@pytest.mark.parametrize("name", ["ArmWall", "ImpedanceController", "PassivityLayer"])
def test_fmpy_validate_finds_no_problem(fmu_dir, name):
    fmu = fmu_dir / f"{name}.fmu"
    assert validate_fmu(str(fmu)) == []
    out = subprocess.run([sys.executable, "-m", "fmpy.command_line", "validate", str(fmu)],
                         capture_output=True, text=True)
    if out.returncode != 0 and "No module named" in out.stderr:  # older fmpy: the console script only
        out = subprocess.run(["fmpy", "validate", str(fmu)], capture_output=True, text=True)
    assert "No problems found" in out.stdout, out.stdout + out.stderr


def check_contract(root, parameters, inputs, outputs):
    vs = variables(root)
    for n in parameters:
        assert vs[n][1].get("causality") == "parameter", n
    for n in inputs:
        assert vs[n][1].get("causality") == "input", n
    for n in outputs:
        assert vs[n][1].get("causality") == "output", n
    for n, (_, sv) in vs.items():
        assert sv.get("description"), n
        typ = sv[0]
        if typ.tag == "Real" and n not in ("mass_scale", "wall_normal[1]", "wall_normal[2]", "alpha", "tank_allowance"):
            assert typ.get("unit"), f"{n} has no unit"
    assert set(vs) == set(parameters) | set(inputs) | set(outputs)
    return vs


def test_armwall_contract_and_model_structure(fmu_dir):
    root = description(fmu_dir / "ArmWall.fmu")
    vs = check_contract(root, PLANT_PARAMETERS, PLANT_INPUTS, PLANT_OUTPUTS)
    for n, v in PAPER_DEFAULTS.items():
        if n in vs:
            assert float(vs[n][1][0].get("start")) == v, n
    ms = root.find("ModelStructure")
    outs = ms.find("Outputs")
    assert [int(u.get("index")) for u in outs] == [vs[n][0] for n in PLANT_OUTPUTS]
    assert all(u.get("dependencies") == "" for u in outs)  # no direct feedthrough
    init = ms.find("InitialUnknowns")
    assert [int(u.get("index")) for u in init] == [vs[n][0] for n in PLANT_OUTPUTS]
    tau_idx = {str(vs["tau[1]"][0]), str(vs["tau[2]"][0])}
    for u in init:
        deps = set(u.get("dependencies").split())
        is_qdd = int(u.get("index")) in (vs["qdd[1]"][0], vs["qdd[2]"][0])
        assert (tau_idx <= deps) == is_qdd


def test_controller_contract_and_model_structure(fmu_dir):
    root = description(fmu_dir / "ImpedanceController.fmu")
    vs = check_contract(root, CONTROLLER_PARAMETERS, CONTROLLER_INPUTS, CONTROLLER_OUTPUTS)
    assert all(vs[n][1][0].tag == "Integer" for n in ("mode", "valve", "coupling_tank"))
    for n, v in PAPER_DEFAULTS.items():
        if n in vs:
            assert float(vs[n][1][0].get("start")) == v, n
    # inputs start at a regular pose: a master that reads tau before setting q must not hit J singular
    assert float(vs["q[2]"][1][0].get("start")) == pytest.approx(math.pi / 2)
    deps = {vs_name: u.get("dependencies") for u in root.find("ModelStructure").find("Outputs")
            for vs_name, (i, _) in vs.items() if i == int(u.get("index"))}
    index = {n: str(vs[n][0]) for n in vs}
    law = " ".join(index[n] for n in CONTROLLER_INPUTS[:6] + ["actuator_work"])
    assert deps["tau[1]"] == law and deps["tau[2]"] == law
    # with the coupling tank on, the centre, S (and alpha) are the state after the tank paid at this
    # point (tests/fmu/test_declared_dependencies.py measures it)
    assert deps["S"] == " ".join(index[n] for n in ("q[1]", "q[2]", "qd[1]", "qd[2]", "actuator_work"))
    assert deps["x_d[1]"] == deps["x_d[2]"] == deps["z"] == deps["E"] == deps["S"]
    assert deps["tank_debt"] == deps["S"]  # what the tank owes after this point's payment
    # added last, so every variable of before keeps its index and value reference
    assert vs["tank_debt"][0] == max(i for i, _ in vs.values())


def test_passivity_layer_contract_and_model_structure(fmu_dir):
    root = description(fmu_dir / "PassivityLayer.fmu")
    vs = check_contract(root, ["inertia_bound", "served_torque"], LAYER_INPUTS, LAYER_OUTPUTS)
    assert float(vs["inertia_bound"][1][0].get("start")) == 0.1
    assert vs["served_torque"][1][0].tag == "Integer" and vs["served_torque"][1][0].get("start") == "0"
    # added last, so every variable of before keeps its index and value reference
    assert vs["served_torque"][0] == max(i for i, _ in vs.values())
    assert all(float(vs[n][1][0].get("start")) == 0.0 for n in LAYER_INPUTS)
    by_index = {i: n for n, (i, _) in vs.items()}
    deps = {by_index[int(u.get("index"))]: u.get("dependencies") for u in root.find("ModelStructure").find("Outputs")}
    feed = " ".join(str(vs[n][0]) for n in LAYER_INPUTS)
    assert deps["tau[1]"] == feed and deps["tau[2]"] == feed  # direct feedthrough from all five inputs
    # the energies too: a read with the inputs of the last step's start pairs them with the sums before it
    assert deps["generated_energy"] == feed and deps["dissipated_energy"] == feed


@pytest.mark.parametrize("name", ["ArmWall", "ImpedanceController", "PassivityLayer"])
def test_every_parameter_declares_its_range_and_the_fmu_holds_to_it(fmu_dir, name):
    """A tool (an SSP editor, fmpy's GUI) learns a parameter's range from min and max before it
    runs the FMU (an outside battery found none declared): the table's range, and a value just
    outside it is refused at initialization, one just inside taken."""
    from controller.params import CONTROLLER_PARAMETERS as C
    from controller.passivity_layer import LAYER_PARAMETERS as L
    from plant.params import PLANT_PARAMETERS as P

    table = {"ArmWall": P, "ImpedanceController": C, "PassivityLayer": L}[name]
    with zipfile.ZipFile(fmu_dir / f"{name}.fmu") as z:
        root = ET.fromstring(z.read("modelDescription.xml"))
    declared = {sv.get("name"): sv[0] for sv in root.iter("ScalarVariable") if sv.get("causality") == "parameter"}
    assert set(declared) == set(table)
    for pname, p in table.items():
        typed = declared[pname]
        lo, hi = (min(p.choices), max(p.choices)) if p.integer else (p.minimum, p.maximum)
        if p.exclusive:  # FMI's min is inclusive: the least double above the excluded end
            lo = math.nextafter(lo, math.inf)
        assert (typed.tag == "Integer") == p.integer, pname
        assert float(typed.get("min")) == lo and float(typed.get("max")) == hi, (pname, typed.attrib)
        assert lo <= float(typed.get("start")) <= hi
    # the FMU holds to what it declares (Parameter.check, the one copy of each range check, serves
    # every row): just outside either end of its first Real parameter is refused, naming it
    pname, p = next((n, p) for n, p in table.items() if not p.integer)
    for value in (math.nextafter(p.maximum, math.inf), math.nextafter(float(declared[pname].get("min")), -math.inf)):
        sim = open_sim(fmu_dir, name, {pname: value})
        try:
            with pytest.raises(FmuError) as e:
                sim.enter_initialization_mode()
                sim.exit_initialization_mode()
            assert e.value.status == 3 and pname in str(e.value), (value, e.value)
        finally:
            sim.close()


@pytest.mark.parametrize("model", reference.MODELS)
def test_fresh_standalone_run_matches_the_shipped_reference(fmu_dir, model):
    fresh = reference.simulate(fmu_dir / f"{model}.fmu", model)
    ref = read_csv(str(reference.reference_csv(model)))
    assert fresh.dtype.names == ref.dtype.names and len(fresh) == len(ref)
    for n in ref.dtype.names:
        scale = max(1.0, float(np.abs(ref[n]).max()))
        assert np.abs(fresh[n] - ref[n]).max() <= 1e-9 * scale, n
    if model == "ArmWall":  # the reference exercises contact onset and release
        fe = np.hypot(ref["fe[1]"], ref["fe[2]"])
        assert (fe > 0).any() and fe[-1] == 0.0


@pytest.mark.parametrize("name", ["ArmWall", "ImpedanceController", "PassivityLayer"])
def test_every_start_value_reads_back_as_the_fmus_own(fmu_dir, name, tmp_path):
    """A master that sets every start value of the XML, as FMI 2.0's master pseudocode does, sets
    the FMU's own defaults bit for bit (16 digits, pythonfmu's, made pi / 2 one unit off)."""
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave
    path = str(fmu_dir / f"{name}.fmu")
    md = read_model_description(path)
    starts = [(v.valueReference, v.name, float(v.start)) for v in md.modelVariables
              if v.type == "Real" and v.start is not None]
    assert any(n == "q0[2]" or n == "q[2]" for _, n, _ in starts) or name == "PassivityLayer"
    fmu = FMU2Slave(guid=md.guid, unzipDirectory=extract(path, unzipdir=str(tmp_path)),
                    modelIdentifier=md.coSimulation.modelIdentifier, instanceName="starts")
    fmu.instantiate()
    try:
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        got = fmu.getReal([vr for vr, _, _ in starts])
        assert [(n, g.hex()) for (_, n, _), g in zip(starts, got)] == [(n, x.hex()) for _, n, x in starts]
    finally:
        fmu.freeInstance()


def test_every_declared_log_category_is_accepted_and_selects_its_messages(fmu_dir, tmp_path):
    """fmi2SetDebugLogging takes each category the model declares (the controller's own
    logSingularPose too), and a host that selects only that one, or only logStatusError (FMI
    2.0: every message of an fmi2Error), gets the singular pose's message; and so does one that
    selects a category without errors (it hid them, where logging off delivered them)."""
    from fmpy import extract, read_model_description
    from fmpy_hosts import host_callbacks, instantiate
    for name in ("ArmWall", "ImpedanceController", "PassivityLayer"):
        path = str(fmu_dir / f"{name}.fmu")
        md = read_model_description(path)
        declared = [c.name for c in md.logCategories]
        assert "logAll" in declared and ("logSingularPose" in declared) == (name == "ImpedanceController")
        folder = extract(path, unzipdir=str(tmp_path / name))
        fmu = instantiate(md, folder, host_callbacks(lambda r: None), name)
        try:
            for category in declared:
                fmu.setDebugLogging(True, [category])  # raises unless fmi2OK
        finally:
            fmu.freeInstance()
    md = read_model_description(str(fmu_dir / "ImpedanceController.fmu"))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    for selected in ("logSingularPose", "logStatusError", "logStatusWarning"):  # an error's message always
        log = []
        fmu = instantiate(md, tmp_path / "ImpedanceController", host_callbacks(log.append), selected)
        try:
            fmu.setDebugLogging(True, [selected])
            fmu.setupExperiment(startTime=0.0)
            fmu.enterInitializationMode()
            fmu.exitInitializationMode()
            fmu.setReal([vr["q[2]"]], [0.0])  # the stretched pose: J(q) singular
            del log[:]
            with pytest.raises(FMICallException) as e:
                fmu.getReal([vr["tau[1]"]])
            assert e.value.status == 3
            assert log and all(r[2] == "logSingularPose" for r in log), (selected, log)
            assert any("near-singular" in r[3] for r in log), (selected, log)
        finally:
            fmu.freeInstance()


def open_sim(fmu_dir, name, params=None):
    sim = Simulator(fmu_dir / f"{name}.fmu", name)
    sim.instantiate(0.0)
    sim.set_parameters(params or {})
    return sim


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf")])
@pytest.mark.parametrize("name,inp", [("ArmWall", "tau[1]"), ("ArmWall", "tau[2]")] +
                         [("ImpedanceController", n) for n in CONTROLLER_INPUTS] +
                         [("PassivityLayer", n) for n in LAYER_INPUTS])
def test_non_finite_input_is_fmi2error_naming_it(fmu_dir, name, inp, value):
    sim = open_sim(fmu_dir, name)
    try:
        sim.enter_initialization_mode()
        sim.exit_initialization_mode()
        sim.inputs[sim.input_index[inp]] = value
        with pytest.raises(FmuError) as e:
            sim.write_inputs()
        assert e.value.status == 3 and inp in str(e.value)
        with pytest.raises(FmuError) as e:  # and the instance refuses to go on
            sim.do_step(0.0, 1e-3)
        assert e.value.status == 3
    finally:
        sim.close()


@pytest.mark.parametrize("name,params,word", [
    ("ArmWall", {"m1": -5.0}, "m1"),
    ("ArmWall", {"L2": 0.0}, "L2"),
    ("ArmWall", {"wall_normal[1]": 0.0, "wall_normal[2]": 0.0}, "wall_normal"),
    ("ArmWall", {"max_substep": 0.0}, "max_substep"),
    ("ArmWall", {"port_guard": 2}, "port_guard"),
    ("ArmWall", {"port_guard": -1}, "port_guard"),
    ("ImpedanceController", {"c": 0.5}, "c must be at least 0.5569"),
    ("ImpedanceController", {"kd": -1.0}, "kd"),
    ("ImpedanceController", {"mode": 7}, "mode"),
    ("ImpedanceController", {"coupling_tank": 2}, "coupling_tank"),
    ("ImpedanceController", {"coupling_tank": -1}, "coupling_tank"),
    ("ImpedanceController", {"tank_allowance": 1.5}, "tank_allowance"),
    ("ImpedanceController", {"tank_allowance": -0.01}, "tank_allowance"),
    ("ImpedanceController", {"fe_feedthrough": 2}, "fe_feedthrough"),
    ("ImpedanceController", {"motion_feedthrough": -1}, "motion_feedthrough"),
    ("ImpedanceController", {"I2": 0.0}, "I2"),
    # positive but degenerate (an outside battery): refused here, naming them, not a ZeroDivisionError later
    ("ImpedanceController", {"L1": 1e-200}, "L1 must be at least 1e-06 m"),
    ("ImpedanceController", {"mass_scale": 5e-324}, "mass_scale = 5e-324 gives a model estimate out of range"),
    ("ArmWall", {"m1": 1e-300, "m2": 1e-300, "I1": 1e-300, "I2": 1e-300}, "m1 must be at least 1e-06 kg"),
    ("ArmWall", {"wall_normal[1]": -1e-200, "wall_normal[2]": 0.0}, "wall_normal must be non-zero, of length at least 1e-12"),
    ("PassivityLayer", {"inertia_bound": 0.0}, "inertia_bound"),
    ("PassivityLayer", {"inertia_bound": -0.2}, "inertia_bound"),
    ("PassivityLayer", {"served_torque": 3}, "served_torque"),
    ("PassivityLayer", {"served_torque": -1}, "served_torque"),
])
def test_bad_parameter_is_fmi2error_at_initialization(fmu_dir, name, params, word):
    sim = open_sim(fmu_dir, name, params)
    try:
        with pytest.raises(FmuError) as e:
            sim.enter_initialization_mode()
            sim.exit_initialization_mode()
        assert e.value.status == 3 and word in str(e.value)
    finally:
        sim.close()


def test_controller_getters_never_raise_at_a_singular_pose(fmu_dir):
    """Reading tau at the stretched pose gives an fmi2Error with a message, not a crash."""
    sim = open_sim(fmu_dir, "ImpedanceController")
    try:
        sim.enter_initialization_mode()
        sim.exit_initialization_mode()
        sim.inputs[sim.input_index["q[2]"]] = 0.0
        sim.write_inputs()
        with pytest.raises(FmuError) as e:
            sim.read_outputs()
        assert e.value.status == 3 and "near-singular" in str(e.value)
        assert all(map(math.isfinite, sim.outputs))
    finally:
        sim.close()


def test_fmus_are_self_contained(fmu_dir, tmp_path):
    """Run the closed loop with plain fmpy in a process where the project is not importable."""
    script = tmp_path / "standalone.py"
    script.write_text(BLOCKER + fmpy_loader(fmu_dir, "plant") + textwrap.dedent("""
        p, pv = load("ArmWall"); c, cv = load("ImpedanceController")
        meas = ["q[1]", "q[2]", "qd[1]", "qd[2]", "fe[1]", "fe[2]"]
        c.setReal([cv[n] for n in meas], p.getReal([pv[n] for n in meas]))
        p.exitInitializationMode(); c.exitInitializationMode()
        for k in range(1000):
            c.setReal([cv[n] for n in meas], p.getReal([pv[n] for n in meas]))
            p.setReal([pv["tau[1]"], pv["tau[2]"]], c.getReal([cv["tau[1]"], cv["tau[2]"]]))
            p.doStep(k * 1e-3, 1e-3); c.doStep(k * 1e-3, 1e-3)
        print(p.getReal([pv["x[1]"]])[0], c.getReal([cv["S"]])[0])
        import sys
        try:  # each FMU keeps its code under a package of its own build: nothing leaks
            import plant
            raise SystemExit("plant leaked into the host's namespace")
        except ImportError:
            pass
        own = [m for n, m in sys.modules.items() if n.startswith("rpic_") and n.endswith(".plant")]
        assert len(own) == 2 and all("resources" in m.__file__ for m in own), own
        p.terminate(); c.terminate()
    """))
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    out = subprocess.run([sys.executable, "-I", str(script)], capture_output=True, text=True, env=env,
                         cwd=tmp_path, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr
    x1, S = map(float, out.stdout.split()[-2:])
    assert 0.5 < x1 < 0.56 and 0.0 < S < 0.02


@pytest.mark.parametrize("argv", [["--help"], ["--out", "x"]])
def test_the_reference_writer_rewrites_nothing_on_help_or_a_typo(argv, capsys):
    """`python -m fmus.reference --help` rewrote the stored reference CSVs."""
    before = {m: reference.reference_csv(m).stat().st_mtime_ns for m in reference.MODELS}
    with pytest.raises(SystemExit) as e:
        reference.main(argv)
    assert e.value.code == (0 if argv == ["--help"] else 2)
    said = capsys.readouterr()
    assert "python -m fmus.reference" in said.out + said.err
    assert {m: reference.reference_csv(m).stat().st_mtime_ns for m in reference.MODELS} == before
