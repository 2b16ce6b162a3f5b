"""ArmWall.fmu steps with the compiled integrator it ships (plant/compiled.py), PassivityLayer.fmu
with its compiled kernel (controller/layer_kernel.py); without them (a build without a C
compiler) or with a file in their place that does not load (a warning says so) each gives the
same outputs bit for bit. Each variant runs in a child process of its own: the FMU's slave
module is imported once per process, so one process cannot hold two of them."""
from __future__ import annotations

import json
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from fmpy_hosts import CHILD_PREAMBLE
from fmus.build import SHIPPED_LIBRARIES
from fmus.native import compile_c_library

if not sys.platform.startswith("linux"):
    pytest.skip("the FMUs' binary is Linux only", allow_module_level=True)

CHILD = CHILD_PREAMBLE + r"""
import json, random, shutil, sys
from fmpy import read_model_description
from fmpy_hosts import host_callbacks, instantiate

def open_logged(folder, md):
    # an instance through fmpy whose log messages (formatted as a C host would) go to a list
    log = []
    fmu = instantiate(md, folder, host_callbacks(lambda r: log.append([r[1], r[3]])), "child")
    fmu.setupExperiment(startTime=0.0)
    return fmu, log

def closed(fmu, rows, log):
    fmu.terminate()
    fmu.freeInstance()
    return {"rows": rows, "log": log}

def run(folder):
    md = read_model_description(folder)
    if md.coSimulation.modelIdentifier == "PassivityLayer":
        return run_layer(folder, md)
    vr = {v.name: v.valueReference for v in md.modelVariables}
    fmu, log = open_logged(folder, md)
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
    return closed(fmu, rows, log)

def run_layer(folder, md):
    # each served_torque in turn: random inputs at random steps, read as Gauss-Seidel reads
    # (inputs, then outputs), as Jacobi reads (outputs, then inputs) or not at all before the step
    calls = []  # the slave's Python refresh and do_step, as the status shim calls them
    def count(frame, event, arg):
        code = frame.f_code
        if event == "call" and code.co_name in ("refresh", "do_step") and code.co_filename.endswith("passivity_layer.py"):
            calls.append(code.co_name)
    out = {"rows": [], "log": []}
    sys.setprofile(count)
    for served in (0, 1, 2):
        one = run_layer_with(folder, md, served)
        out["rows"] += one["rows"]
        out["log"] += one["log"]
    sys.setprofile(None)
    out["python_calls"] = len(calls)
    return out

def run_layer_with(folder, md, served):
    vr = {v.name: v.valueReference for v in md.modelVariables}
    fmu, log = open_logged(folder, md)
    fmu.setInteger([vr["served_torque"]], [served])
    fmu.enterInitializationMode()
    fmu.exitInitializationMode()
    ins = [vr[n] for n in ("tau_in[1]", "tau_in[2]", "qd[1]", "qd[2]", "actuator_work")]
    outs = [vr[n] for n in ("tau[1]", "tau[2]", "generated_energy", "dissipated_energy")]
    rng = random.Random(5)
    t, work, rows = 0.0, 0.0, []
    for k in range(1000):
        h = rng.choice([1e-3, 2e-2, rng.uniform(1e-4, 2e-2)])
        qd = [rng.choice([0.0, rng.gauss(0, 1)]), rng.gauss(0, 1)]
        tau = [rng.gauss(0, 5), rng.gauss(0, 5)]
        work += (tau[0] * qd[0] + tau[1] * qd[1]) * h * rng.uniform(0.5, 1.5)
        order = rng.choice(["gs", "jacobi", "blind"])
        if order == "jacobi":
            rows.append([v.hex() for v in fmu.getReal(outs)])
        fmu.setReal(ins, tau + qd + [work])
        if order == "gs":
            rows.append([v.hex() for v in fmu.getReal(outs)])
        fmu.doStep(t, h)
        t += h
    rows.append([v.hex() for v in fmu.getReal(outs)])
    return closed(fmu, rows, log)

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


#: per FMU (its library as the build makes it: fmus.build.SHIPPED_LIBRARIES): a change to its
#: source that shifts what it computes, and what the FMU logs when it does not load
LIBRARIES = {
    # the torque off by 1 mN m
    "ArmWall": (("double tau1 = r->tau1, tau2 = r->tau2;", "double tau1 = r->tau1 + 1e-3, tau2 = r->tau2;"),
                ("compiled integrator does not load", "integrating in Python")),
    # generated_energy off by 1 nJ
    "PassivityLayer": (("double generated = (u[4] - W0) - A;", "double generated = (u[4] - W0) - A + 1e-9;"),
                       ("compiled layer does not load", "stepping in Python")),
}


@pytest.mark.parametrize("name", list(LIBRARIES))
def test_an_fmu_without_its_compiled_library_gives_the_same_outputs(name, fmu_dir, tmp_path):
    (line, changed), warning = LIBRARIES[name]
    lib = SHIPPED_LIBRARIES[name]
    variants = ("as built", "none", "foreign", "altered", "first", "second")
    with zipfile.ZipFile(fmu_dir / f"{name}.fmu") as z:
        shipped = [n for n in z.namelist() if n.endswith("/" + lib.library)]
        assert len(shipped) == 1, f"{name}.fmu ships its compiled library beside its slave"
        folders = {v: tmp_path / v.replace(" ", "_") for v in variants}
        for folder in folders.values():
            z.extractall(folder)
    library = Path(shipped[0])
    (folders["none"] / library).unlink()
    (folders["foreign"] / library).write_bytes(b"\x7fELF but not a library")
    # a library that computes something else: the FMU must be seen to step with what it ships
    altered = tmp_path / "altered.c"
    text = lib.source.read_text()
    assert text.count(line) == 1
    altered.write_text(text.replace(line, changed))
    assert compile_c_library(altered, folders["altered"] / library, lib.libs, flags=lib.flags)
    runs = {v: run_child(folders[v])[0] for v in ("as built", "none", "foreign")}
    # one process, as a master that runs one FMU after another: the module is imported once, from
    # the first folder, which is gone when the next instance starts; each steps with its own library
    runs["first"], runs["altered"], runs["second"] = run_child(folders["first"], folders["altered"], folders["second"])
    assert all(runs[v]["log"] == [] for v in ("as built", "none", "first", "altered", "second"))
    assert any(all(w in m for w in warning) for _, m in runs["foreign"]["log"]), runs["foreign"]["log"]
    base = runs["as built"]["rows"]
    if name == "ArmWall":
        assert len(base) == 1500 and len({r[4] for r in base}) > 100  # fe moved: the arm met the wall
    else:  # the damper acted: tau differs from tau_in in many rows (generated and withheld energy moved)
        assert len(base) > 1000 and len({r[3] for r in base}) > 100
    for variant in ("none", "foreign", "first", "second"):
        assert runs[variant]["rows"] == base, variant
    assert runs["altered"]["rows"] != base
    if name == "PassivityLayer":  # the compiled kernel reads and steps without entering Python at all
        assert [runs[v]["python_calls"] for v in ("as built", "first", "altered", "second")] == [0] * 4
        assert min(runs[v]["python_calls"] for v in ("none", "foreign")) > 3000  # the Python kernel


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="process groups as on Linux")
def test_an_interrupted_compile_stops_the_compilers_own_processes(tmp_path, monkeypatch):
    """SIGTERM to build-fmus killed the compiler's driver alone: its cc1 went on after the command
    had exited, with its temporary files (an outside signal battery). A stand-in compiler starts
    a process of its own, as the driver starts cc1; the interruption stops both."""
    import signal
    import threading
    import time

    from fmus import native

    pid_file = tmp_path / "cc1.pid"
    driver = tmp_path / "cc.py"
    driver.write_text("import subprocess, sys, time\n"
                      "cc1 = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)'])\n"
                      f"open({str(pid_file)!r}, 'w').write(str(cc1.pid))\n"
                      "cc1.wait()\n")
    monkeypatch.setattr(native, "find_compiler", lambda: [sys.executable, str(driver)])

    main = threading.main_thread().ident

    def interrupt_once_cc1_runs():
        deadline = time.monotonic() + 30
        while not (pid_file.exists() and pid_file.read_text()) and time.monotonic() < deadline:
            time.sleep(0.01)
        signal.pthread_kill(main, signal.SIGINT)  # Ctrl-C, to the main thread waiting for the compiler

    threading.Thread(target=interrupt_once_cc1_runs, daemon=True).start()
    with pytest.raises(KeyboardInterrupt):
        native.compile_c_library(tmp_path / "x.c", tmp_path / "x.so")
    cc1 = int(pid_file.read_text())
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and _running(cc1):
        time.sleep(0.05)
    assert not _running(cc1), "the compiler's own process outlived the interruption"


def _running(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state != "Z"
