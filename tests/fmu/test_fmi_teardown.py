"""A clean teardown (issue 8, item 5).

Hosts that loaded the FMUs died at interpreter exit with `corrupted double-linked list` (SIGABRT)
after their results were saved. valgrind found it: pythonfmu 0.7's library keeps its interpreter
keeper in a static std::shared_ptr and resets it from an ELF destructor, which at exit runs
after the C++ static destructor already destroyed it, so the keeper is deleted twice
("Invalid read ... in finalizePythonInterpreter, block free'd by __run_exit_handlers"). The shim
now resets the keeper from an exit handler that runs first (docs/fmu-binary.md).

Here valgrind's memcheck watches instantiate, a run, terminate, free and the process's exit, in a
Python host (fmpy) and in the C host (tests/dropin_fmi2_host.c), and no invalid read, write or
free may appear (Python runs with PYTHONMALLOC=malloc, so that memcheck sees its heap; the one
suppression is a known false report inside the dynamic loader). And a host process started many
times, with glibc's heap checks on, must exit cleanly every time.
"""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
from fmpy import read_model_description

from c_hosts import DROPIN_HOST_SOURCE, compile_c_host

if not sys.platform.startswith("linux"):
    pytest.skip("the FMUs' binary is Linux only", allow_module_level=True)

# glibc's own heap checks: a double free or a corrupted chunk aborts at once
HEAP_CHECKS = {"MALLOC_CHECK_": "3", "MALLOC_PERTURB_": "165"}
SUPPRESSIONS = """
{
   ld.so-is_dst-strncmp-reads-past-a-strdup-ed-rpath
   Memcheck:Addr8
   fun:strncmp
   fun:is_dst
}
"""
BAD = re.compile(r"== (Invalid (read|write|free)|Mismatched free|.*free\(\) / delete / delete\[\])")

PY_HOST = """
import sys
from fmpy import read_model_description, extract
from fmpy.fmi2 import FMU2Slave
meas = ["q[1]", "q[2]", "qd[1]", "qd[2]", "fe[1]", "fe[2]"]
def load(path, name):
    md = read_model_description(path)
    f = FMU2Slave(guid=md.guid, unzipDirectory=extract(path), modelIdentifier=md.coSimulation.modelIdentifier,
                  instanceName=name)
    f.instantiate(); f.setupExperiment(startTime=0.0); f.enterInitializationMode()
    return f, {v.name: v.valueReference for v in md.modelVariables}
p, pv = load(sys.argv[1] + "/ArmWall.fmu", "plant")
c, cv = load(sys.argv[1] + "/ImpedanceController.fmu", "controller")
c.setReal([cv[n] for n in meas], p.getReal([pv[n] for n in meas]))
p.exitInitializationMode(); c.exitInitializationMode()
for k in range(int(sys.argv[2])):
    c.setReal([cv[n] for n in meas], p.getReal([pv[n] for n in meas]))
    p.setReal([pv["tau[1]"], pv["tau[2]"]], c.getReal([cv["tau[1]"], cv["tau[2]"]]))
    p.doStep(k * 1e-3, 1e-3); c.doStep(k * 1e-3, 1e-3)
x = p.getReal([pv["x[1]"]])[0]
p.terminate(); c.terminate(); p.freeInstance(); c.freeInstance()
print("saved", x)  # what a host does last, before the interpreter exits
"""


def valgrind() -> str:
    path = shutil.which("valgrind")
    if path is None:
        pytest.skip("valgrind is not installed")
    return path


@pytest.fixture(scope="module")
def c_host(tmp_path_factory) -> Path:
    return compile_c_host(DROPIN_HOST_SOURCE, tmp_path_factory.mktemp("host") / "dropin_fmi2_host")


def memcheck(cmd: list[str], env: dict[str, str], tmp_path: Path, stdin: str = "") -> str:
    supp = tmp_path / "ld.supp"
    supp.write_text(SUPPRESSIONS)
    log = tmp_path / "memcheck.txt"
    proc = subprocess.run([valgrind(), "--error-limit=no", f"--suppressions={supp}", f"--log-file={log}", *cmd],
                          input=stdin, capture_output=True, text=True, env=env, timeout=900)
    report = log.read_text()
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:] + report[-3000:]
    assert "ERROR SUMMARY" in report
    bad = [m.group(0) for m in BAD.finditer(report)]
    ours = [line for line in report.splitlines() if re.search(r"(pythonfmu_export|ArmWall\.so|ImpedanceController\.so)",
                                                              line) and "Invalid" in line]
    assert not bad and not ours, "\n".join(bad[:5]) + "\n" + report[-6000:]
    return proc.stdout


def python_host_memcheck(fmu_dir, tmp_path, fast):
    script = tmp_path / "host.py"
    script.write_text(PY_HOST)
    env = {**os.environ, "PYTHONMALLOC": "malloc"}
    env.pop("RPIC_FMU_FAST_PATH", None)
    if not fast:
        env["RPIC_FMU_FAST_PATH"] = "0"
    out = memcheck([sys.executable, str(script), str(fmu_dir), "30"], env, tmp_path)
    assert out.startswith("saved")


def c_host_memcheck(c_host, fmu_dir, tmp_path, name, fast):
    unzipped = tmp_path / name
    zipfile.ZipFile(fmu_dir / f"{name}.fmu").extractall(unzipped)
    md = read_model_description(str(unzipped / "modelDescription.xml"))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    ins = [n for n in vr if md.modelVariables[list(vr).index(n)].causality == "input"]
    outs = [n for n in vr if md.modelVariables[list(vr).index(n)].causality == "output"][:3]
    env = {"PATH": "/usr/bin:/bin"}  # nothing set up: the binary finds its Python itself
    if not fast:
        env["RPIC_FMU_FAST_PATH"] = "0"
    # every input, in declaration order: ArmWall's tau, then its force and motion feeds (gains 0: none);
    # the controller's q, qd, fe, then actuator_work
    start = {"ArmWall": "-4 -6" + " 0" * 18, "ImpedanceController": "0 1.5707963267948966 0 0 0 0 0",
             "PassivityLayer": "1 -1 -0.5 0.25 0"}[name]
    assert len(start.split()) == len(ins), (name, ins)
    out = memcheck([str(c_host), str(unzipped), name, md.guid, "0.001", str(len(ins)), str(len(outs)),
                    *[str(vr[n]) for n in ins + outs]], env, tmp_path, stdin=(start + "\n") * 20)
    assert len(out.splitlines()) == 21  # t0 and 20 steps


def test_python_host_memcheck(fmu_dir, tmp_path):
    """The quick variant: both FMUs in one Python process, fast path on."""
    python_host_memcheck(fmu_dir, tmp_path, fast=True)


def test_c_host_memcheck(c_host, fmu_dir, tmp_path):
    """The quick variant in the C host: ArmWall, fast path off (everything through pythonfmu)."""
    c_host_memcheck(c_host, fmu_dir, tmp_path, "ArmWall", fast=False)


@pytest.mark.parametrize("fast", [True, False], ids=["fast", "no-fast-path"])
@pytest.mark.parametrize("name", ["ArmWall", "ImpedanceController", "PassivityLayer"])
@pytest.mark.slow
def test_c_host_memcheck_every_variant(c_host, fmu_dir, tmp_path, name, fast):
    c_host_memcheck(c_host, fmu_dir, tmp_path, name, fast)


@pytest.mark.slow
def test_python_host_memcheck_without_the_fast_path(fmu_dir, tmp_path):
    python_host_memcheck(fmu_dir, tmp_path, fast=False)


def start_many(cmd_for, n: int, env: dict[str, str], stdin: str = "") -> None:
    for k in range(n):
        proc = subprocess.run(cmd_for(k), input=stdin, capture_output=True, text=True, env=env, timeout=120)
        assert proc.returncode == 0 and "corrupted" not in proc.stderr and "free()" not in proc.stderr, \
            f"start {k}: exit {proc.returncode}\n{proc.stderr[-2000:]}"


@pytest.mark.parametrize("fast", [True, False], ids=["fast", "no-fast-path"])
def test_python_host_exits_cleanly_every_time(fmu_dir, tmp_path, fast):
    script = tmp_path / "host.py"
    script.write_text(PY_HOST)
    env = {**os.environ, **HEAP_CHECKS}
    env.pop("RPIC_FMU_FAST_PATH", None)
    if not fast:
        env["RPIC_FMU_FAST_PATH"] = "0"
    start_many(lambda k: [sys.executable, str(script), str(fmu_dir), str(5 + k % 7)], 12, env)


def test_c_host_exits_cleanly_every_time(c_host, fmu_dir, tmp_path):
    unzipped = tmp_path / "ArmWall"
    zipfile.ZipFile(fmu_dir / "ArmWall.fmu").extractall(unzipped)
    md = read_model_description(str(unzipped / "modelDescription.xml"))
    env = {"PATH": "/usr/bin:/bin", **HEAP_CHECKS}
    start_many(lambda k: [str(c_host), str(unzipped), "ArmWall", md.guid, "0.001", "2", "1", "19", "20", "21"], 12,
               env, stdin="-4 -6\n" * 10)


@pytest.mark.slow
def test_python_host_exits_cleanly_a_hundred_times(fmu_dir, tmp_path):
    script = tmp_path / "host.py"
    script.write_text(PY_HOST)
    env = {**os.environ, **HEAP_CHECKS}
    start_many(lambda k: [sys.executable, str(script), str(fmu_dir), str(1 + k % 13)], 100, env)
