"""The FMUs outside our master: fmpy's own simulator, and a C host that is not Python.

1. ``fmpy simulate`` (fmpy's command line) runs each FMU alone from an input CSV of what our
   master fed it; its outputs must be what our master recorded. The CSV holds the input at each
   t_k; fmpy interpolates between samples, so it sets exactly the sampled value at t_k and
   holds it over the step, like our master. The run is Jacobi, where each FMU's inputs over
   [t_k, t_k+1) are the other's outputs recorded at t_k, and fmpy records after each step.
2. A C program compiled here loads ArmWall's shared library with libpython preloaded and runs
   instantiate, doStep and getReal through the fmi2 functions.
"""
from __future__ import annotations

import os
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import numpy as np
import pytest
from fmpy import read_model_description
from fmpy.fmi2 import FMU2Slave

from c_hosts import DROPIN_HOST_SOURCE, compile_c_host
from fmus.native import find_compiler
from isolation import BLOCKER
from orchestrator.runs.scenario import Scenario

pytestmark = pytest.mark.external  # drives fmpy's simulate command line and a C host

SCENARIO = Scenario(case="pic_exact", stop=1.0, algorithm="jacobi")  # contact from about 0.7 s


def write_input_csv(path: Path, time: np.ndarray, columns: dict[str, np.ndarray]) -> Path:
    with path.open("w") as f:
        f.write(",".join(["time", *columns]) + "\n")
        for k, t in enumerate(time):
            f.write(",".join(repr(float(v)) for v in [t, *(c[k] for c in columns.values())]) + "\n")
    return path


def fmpy_simulate(fmu: Path, inputs: Path, outputs: list[str], stop: float, h: float, out: Path) -> np.ndarray:
    cmd = [sys.executable, "-m", "fmpy", "simulate", str(fmu), "--input-file", str(inputs),
           "--output-file", str(out), "--stop-time", repr(stop), "--output-interval", repr(h),
           "--output-variables", *outputs]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return np.genfromtxt(out, delimiter=",", names=True, deletechars="")


@pytest.mark.parametrize("who,fmu,inputs,outputs", [
    ("plant", "ArmWall", ["tau[1]", "tau[2]"],
     ["q[1]", "q[2]", "qd[1]", "qd[2]", "fe[1]", "fe[2]", "x[1]", "x[2]", "kinetic_energy", "wall_work",
      "actuator_work"]),
    ("controller", "ImpedanceController", ["q[1]", "q[2]", "qd[1]", "qd[2]", "fe[1]", "fe[2]"],
     ["tau[1]", "tau[2]", "x_d[1]", "x_d[2]", "S", "alpha", "E"]),
])
def test_fmpy_simulate_standalone_matches_our_master(who, fmu, inputs, outputs, run, fmu_dir, tmp_path):
    ours = run(SCENARIO)
    assert np.abs(ours.vector("fe")).max() > 5.0
    csv = write_input_csv(tmp_path / f"{who}_in.csv", ours.time, {n: ours.columns[n] for n in inputs})
    res = fmpy_simulate(fmu_dir / f"{fmu}.fmu", csv, outputs, SCENARIO.stop, SCENARIO.step, tmp_path / "out.csv")
    assert len(res) == len(ours.time)
    np.testing.assert_array_equal(res["time"], ours.time)
    for n in outputs:
        np.testing.assert_allclose(res[n], ours.columns[n], rtol=1e-13, atol=1e-15, err_msg=n)


def libpython() -> Path:
    lib = Path(sysconfig.get_config_var("LIBDIR")) / sysconfig.get_config_var("INSTSONAME")
    assert lib.is_file(), f"this Python has no shared libpython at {lib}"
    return lib


@pytest.fixture(scope="module")
def c_host(tmp_path_factory) -> Path:
    assert find_compiler(), "no C compiler on PATH"
    return compile_c_host(DROPIN_HOST_SOURCE, tmp_path_factory.mktemp("host") / "dropin_fmi2_host")


@pytest.mark.parametrize("preload", ["LD_PRELOAD", "dlopen RTLD_GLOBAL"])
def test_c_host_gets_the_numbers_fmpy_gets(preload, c_host, fmu_dir, tmp_path):
    fmu = fmu_dir / "ArmWall.fmu"
    unzipped = tmp_path / "ArmWall"
    zipfile.ZipFile(fmu).extractall(unzipped)
    md = read_model_description(str(fmu))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    ins = ["tau[1]", "tau[2]"]
    outs = ["q[1]", "q[2]", "qd[1]", "qd[2]", "fe[1]", "x[1]", "actuator_work"]
    h, n = 1e-3, 300
    tau = np.column_stack([-4.0 - 2.0 * np.sin(np.arange(n) * 0.1), np.full(n, -6.0)])  # into the wall

    import numpy
    # numpy for the embedded interpreter, and a sitecustomize that lets plant/ come only from
    # the FMU's resources: the project installed in the same site-packages cannot stand in
    isolated = tmp_path / "isolated"
    isolated.mkdir()
    (isolated / "sitecustomize.py").write_text(BLOCKER)
    env = {k: v for k, v in os.environ.items() if k not in ("LD_PRELOAD", "RPIC_HOST_LIBPYTHON")}
    env["PYTHONPATH"] = os.pathsep.join([str(isolated), str(Path(numpy.__file__).parents[1])])
    env["RPIC_IMPORT_LOG"] = str(tmp_path / "imports.log")
    env["LD_PRELOAD" if preload == "LD_PRELOAD" else "RPIC_HOST_LIBPYTHON"] = str(libpython())
    cmd = [str(c_host), str(unzipped), md.coSimulation.modelIdentifier, md.guid, repr(h), str(len(ins)),
           str(len(outs)), *[str(vr[v]) for v in ins + outs]]
    stdin = "".join(f"{float(a)!r} {float(b)!r}\n" for a, b in tau)
    proc = subprocess.run(cmd, input=stdin, capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    host = np.loadtxt(proc.stdout.splitlines())
    assert host.shape == (n + 1, 1 + len(outs))
    imported = (tmp_path / "imports.log").read_text().split()
    origins = imported[1::2]
    names = set(imported[0::2])  # top-level names: submodules follow their package
    assert any(n.startswith("rpic_armwall_") for n in names) and not names & {"plant", "controller", "rpic_fmi"}
    assert origins and all(o.startswith(str(unzipped / "resources")) for o in origins), imported

    # fmpy, the same calls in the same order
    slave = FMU2Slave(guid=md.guid, unzipDirectory=str(unzipped), modelIdentifier=md.coSimulation.modelIdentifier,
                      instanceName="fmpy")
    slave.instantiate()
    try:
        slave.setupExperiment(startTime=0.0)
        slave.enterInitializationMode()
        slave.setReal([vr[v] for v in ins], list(tau[0]))
        slave.exitInitializationMode()
        rows = [[0.0, *slave.getReal([vr[v] for v in outs])]]
        for k in range(n):
            slave.setReal([vr[v] for v in ins], list(tau[k]))
            slave.doStep(k * h, h)
            rows.append([(k + 1) * h, *slave.getReal([vr[v] for v in outs])])
        slave.terminate()
    finally:
        slave.freeInstance()
    ref = np.array(rows)
    np.testing.assert_array_equal(host, ref)
    assert np.abs(ref[:, 1 + outs.index("fe[1]")]).max() > 0.0  # the steps include contact


def test_c_host_with_nothing_set_up_runs_the_fmu(c_host, fmu_dir, tmp_path):
    """A host that neither preloads libpython nor sets PYTHONPATH (an empty environment): the
    FMU's binary loads the Python it was built with and finds numpy itself."""
    unzipped = tmp_path / "ArmWall"
    zipfile.ZipFile(fmu_dir / "ArmWall.fmu").extractall(unzipped)
    md = read_model_description(str(unzipped / "modelDescription.xml"))
    proc = subprocess.run([str(c_host), str(unzipped), "ArmWall", md.guid, "0.001", "2", "1", "19", "20", "21"],
                          input="0 0\n0 0\n", capture_output=True, text=True, env={"PATH": "/usr/bin:/bin"},
                          timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert np.loadtxt(proc.stdout.splitlines()).shape == (3, 2)
