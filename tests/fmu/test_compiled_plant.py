"""ArmWall.fmu steps with the compiled integrator it ships (plant/compiled.py), and without it
(a build without a C compiler) or with a file in its place that does not load (a warning says
so) gives the same outputs bit for bit. Each variant runs in a child process of its own: the
FMU's slave module is imported once per process, so one process cannot hold two of them."""
from __future__ import annotations

import json
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from fmus.native import compile_c_library
from plant import compiled

if not sys.platform.startswith("linux"):
    pytest.skip("the FMUs' binary is Linux only", allow_module_level=True)

CHILD = r"""
import json, random, shutil, sys
from ctypes import byref
from fmpy import read_model_description
from fmpy.fmi2 import (FMU2Slave, addLoggerProxy, calloc, free, fmi2CallbackAllocateMemoryTYPE,
                       fmi2CallbackFreeMemoryTYPE, fmi2CallbackFunctions, fmi2CallbackLoggerTYPE)

def run(folder):
    md = read_model_description(folder)
    vr = {v.name: v.valueReference for v in md.modelVariables}
    log = []
    def logger(env, name, status, category, message):
        log.append([status, message.decode()])
    cb = fmi2CallbackFunctions()
    cb.logger = fmi2CallbackLoggerTYPE(logger)
    cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
    cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
    addLoggerProxy(byref(cb))
    fmu = FMU2Slave(guid=md.guid, unzipDirectory=folder, modelIdentifier=md.coSimulation.modelIdentifier,
                    instanceName="plant")
    fmu.instantiate(callbacks=cb, loggingOn=True)
    fmu.setupExperiment(startTime=0.0)
    fmu.setInteger([vr["port_guard"]], [1])
    fmu.enterInitializationMode()
    fmu.exitInitializationMode()
    outs = [vr[v.name] for v in md.modelVariables if v.causality == "output"]
    gains = [vr[f"{v}_gain[{i}]"] for v in ("q", "qd") for i in (1, 2, 3, 4)] + [vr[f"fe_gain[{i}]"] for i in (1, 2, 3, 4)]
    rng = random.Random(3)
    t, rows = 0.0, []
    for k in range(1500):
        fmu.setReal([vr["tau[1]"], vr["tau[2]"]], [rng.uniform(-5, 25), rng.uniform(-5, 25)])
        if k % 2:
            fmu.setReal(gains, [rng.uniform(-30, 0) for _ in range(8)] + [rng.uniform(-0.5, 0.5) for _ in range(4)])
        h = rng.choice([1e-3, 5e-3])
        fmu.doStep(t, h)
        t += h
        rows.append([v.hex() for v in fmu.getReal(outs)])
    fmu.terminate()
    fmu.freeInstance()
    return {"rows": rows, "log": log}

results = []
for folder in sys.argv[1:]:  # one after the other in this process, each folder removed after its run
    results.append(run(folder))
    shutil.rmtree(folder)
print(json.dumps(results))
"""


def run_child(*folders: Path) -> list[dict]:
    """The runs of ``folders`` in one child process, in turn, each folder removed after its run
    (as a host removes an FMU's extraction when it is done with it)."""
    out = subprocess.run([sys.executable, "-c", CHILD, *map(str, folders)], capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout)


def test_armwall_without_its_compiled_integrator_gives_the_same_outputs(fmu_dir, tmp_path):
    variants = ("as built", "none", "foreign", "altered", "first", "second")
    with zipfile.ZipFile(fmu_dir / "ArmWall.fmu") as z:
        shipped = [n for n in z.namelist() if n.endswith("/" + compiled.LIBRARY)]
        assert len(shipped) == 1, "ArmWall.fmu ships the compiled integrator beside its slave"
        folders = {v: tmp_path / v.replace(" ", "_") for v in variants}
        for folder in folders.values():
            z.extractall(folder)
    library = Path(shipped[0])
    (folders["none"] / library).unlink()
    (folders["foreign"] / library).write_bytes(b"\x7fELF but not a library")
    # a library whose torque is off by 1 mN m: the FMU must be seen to step with what it ships
    altered = tmp_path / "altered.c"
    source = compiled.SOURCE.read_text()
    assert source.count("double tau1 = r->tau1, tau2 = r->tau2;") == 1
    altered.write_text(source.replace("double tau1 = r->tau1, tau2 = r->tau2;",
                                      "double tau1 = r->tau1 + 1e-3, tau2 = r->tau2;"))
    assert compile_c_library(altered, folders["altered"] / library, ("-lm",), flags=compiled.FLAGS)
    runs = {v: run_child(folders[v])[0] for v in ("as built", "none", "foreign")}
    # one process, as a master that runs one FMU after another: the module is imported once, from
    # the first folder, which is gone when the next instance starts; each steps with its own library
    runs["first"], runs["altered"], runs["second"] = run_child(folders["first"], folders["altered"], folders["second"])
    assert all(runs[v]["log"] == [] for v in ("as built", "none", "first", "altered", "second"))
    assert any("compiled integrator does not load" in m and "integrating in Python" in m
               for _, m in runs["foreign"]["log"]), runs["foreign"]["log"]
    base = runs["as built"]["rows"]
    assert len(base) == 1500 and len({r[4] for r in base}) > 100  # fe moved: the arm met the wall
    for variant in ("none", "foreign", "first", "second"):
        assert runs[variant]["rows"] == base, variant
    assert runs["altered"]["rows"] != base
