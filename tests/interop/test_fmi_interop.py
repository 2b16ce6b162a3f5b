"""Zero set-up (issue 8, item 1): the FMUs in hosts that nobody here wrote, with nothing set up.

The Modelica Association's reference simulator ``fmusim`` and the FMU Compliance Checker
``fmuCheck.linux64`` (both C, statically linked, no Python anywhere) run both FMUs from an empty
environment (``env -i PATH=/usr/bin:/bin``: no LD_PRELOAD, no PYTHONPATH, no PYTHONHOME), with
and without the fast path; the checker reports 0 warnings and 0 errors and fmusim's results are
fmpy's to the last digit fmusim writes (16). The tools are found through $RPIC_FMI_TOOLS (the folder; ``.ci/run``
sets it); without it these tests are skipped and say why. When no usable Python exists,
fmi2Instantiate returns NULL with a message that says what is missing.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave

from c_hosts import DROPIN_HOST_SOURCE, compile_c_host
from fmus.shim import compile_status_shim, table_header

if not sys.platform.startswith("linux"):
    pytest.skip("the FMUs' binary and the tools are Linux only", allow_module_level=True)

CLEAN = {"PATH": "/usr/bin:/bin"}  # what `env -i PATH=/usr/bin:/bin` leaves
FMUS = ["ArmWall", "ImpedanceController", "PassivityLayer"]
# constant inputs (fmusim and fmpy then agree on what is held over each step)
INPUTS = {
    "ArmWall": {"tau[1]": -4.0, "tau[2]": -6.0},  # pushes the arm into the wall
    "ImpedanceController": {"q[1]": 0.1, "q[2]": 1.4, "qd[1]": 0.2, "qd[2]": -0.1, "fe[1]": -2.0, "fe[2]": 0.0},
    # tau_in . qd < 0 with actuator_work held: the samples account less than the plant got, so
    # the damper acts (and is bounded) from the second step on
    "PassivityLayer": {"tau_in[1]": 1.0, "tau_in[2]": -1.0, "qd[1]": -0.5, "qd[2]": 0.25, "actuator_work": 0.0},
}

pytestmark = pytest.mark.external  # drives fmusim and the FMU Compliance Checker


def tool(name: str) -> Path:
    folder = os.environ.get("RPIC_FMI_TOOLS")
    if not folder:
        pytest.skip("RPIC_FMI_TOOLS is not set (the folder with fmusim and fmuCheck.linux64; .ci/run sets it)")
    path = Path(folder) / name
    if not os.access(path, os.X_OK):
        pytest.skip(f"RPIC_FMI_TOOLS={folder} has no executable {name}")
    return path


def clean_env(fast: bool) -> dict[str, str]:
    return dict(CLEAN) if fast else {**CLEAN, "RPIC_FMU_FAST_PATH": "0"}


@pytest.mark.parametrize("fast", [True, False], ids=["fast", "no-fast-path"])
@pytest.mark.parametrize("name", FMUS)
def test_compliance_checker_in_an_empty_environment(fmu_dir, tmp_path, name, fast):
    checker = tool("fmuCheck.linux64")
    proc = subprocess.run([str(checker), "-h", "1e-3", "-s", "1", "-o", str(tmp_path / "out.csv"),
                           str(fmu_dir / f"{name}.fmu")], capture_output=True, text=True, env=clean_env(fast),
                          cwd=tmp_path, timeout=300)
    report = proc.stdout + proc.stderr
    assert proc.returncode == 0, report[-3000:]
    summary = report[report.rindex("FMU reported:"):]
    assert "0 warning(s) and error(s)" in summary, report[-3000:]
    assert "0 Warning(s)" in summary and "0 Error(s)" in summary, report[-3000:]
    assert len((tmp_path / "out.csv").read_text().splitlines()) > 100  # it ran the simulation


@pytest.mark.parametrize("fast", [True, False], ids=["fast", "no-fast-path"])
@pytest.mark.parametrize("name", FMUS)
def test_fmusim_in_an_empty_environment_gives_fmpys_numbers(fmu_dir, tmp_path, name, fast, monkeypatch):
    fmusim = tool("fmusim")
    fmu = fmu_dir / f"{name}.fmu"
    inputs = INPUTS[name]
    csv_in = tmp_path / "in.csv"
    csv_in.write_text("time," + ",".join(inputs) + "\n"
                      + "\n".join(f"{t}," + ",".join(repr(v) for v in inputs.values()) for t in (0.0, 1.0)) + "\n")
    out = tmp_path / "fmusim.csv"
    proc = subprocess.run([str(fmusim), "--interface-type", "cs", "--stop-time", "1", "--output-interval", "0.001",
                           "--input-file", str(csv_in), "--output-file", str(out), str(fmu)],
                          capture_output=True, text=True, env=clean_env(fast), cwd=tmp_path, timeout=300)
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-3000:]
    ours = np.genfromtxt(out, delimiter=",", names=True, deletechars="")
    outputs = [n for n in ours.dtype.names if n != "time"]
    md = read_model_description(str(fmu))
    assert set(outputs) == {v.name for v in md.modelVariables if v.causality == "output"}

    # fmpy drives the same calls in the same order, with fmusim's time arithmetic (t_k = k h,
    # step = t_k+1 - t_k); fmusim's CSV carries 16 significant digits, hence rtol 1e-15
    if not fast:
        monkeypatch.setenv("RPIC_FMU_FAST_PATH", "0")
    vr = {v.name: v.valueReference for v in md.modelVariables}
    slave = FMU2Slave(guid=md.guid, unzipDirectory=extract(str(fmu), unzipdir=str(tmp_path / "x")),
                      modelIdentifier=md.coSimulation.modelIdentifier, instanceName="fmpy")
    slave.instantiate()
    ins, outs = [vr[n] for n in inputs], [vr[n] for n in outputs]
    try:
        slave.setupExperiment(startTime=0.0)
        slave.enterInitializationMode()
        slave.setReal(ins, list(inputs.values()))
        slave.exitInitializationMode()
        rows = [slave.getReal(outs)]
        for k in range(1000):
            t = k * 1e-3
            slave.setReal(ins, list(inputs.values()))
            slave.doStep(t, (k + 1) * 1e-3 - t)
            rows.append(slave.getReal(outs))
        slave.terminate()
    finally:
        slave.freeInstance()
    ref = np.array(rows)
    assert len(ours) == len(ref) == 1001
    np.testing.assert_allclose(ours["time"], np.arange(1001) * 1e-3, rtol=0, atol=1e-12)
    for i, n in enumerate(outputs):
        np.testing.assert_allclose(ours[n], ref[:, i], rtol=1e-15, atol=0, err_msg=n)
    if name == "ArmWall":
        assert np.abs(ours["fe[1]"]).max() > 0.0  # the run reaches the wall


def test_no_usable_python_is_a_logged_null(fmu_dir, tmp_path):
    """A binary whose recorded Python does not exist, in a host without libpython: NULL from
    fmi2Instantiate, and a message naming what is missing (not `undefined symbol`, not a crash)."""
    host = compile_c_host(DROPIN_HOST_SOURCE, tmp_path / "host")
    unzipped = tmp_path / "ArmWall"
    zipfile.ZipFile(fmu_dir / "ArmWall.fmu").extractall(unzipped)
    md_bytes = (unzipped / "modelDescription.xml").read_bytes()
    nowhere = {"version": "9.99", "libpython": str(tmp_path / "no" / "libpython9.99.so.1.0"),
               "home": str(tmp_path / "no")}
    shim = compile_status_shim(tmp_path / "shim", table_header(md_bytes, nowhere))
    assert shim is not None
    shutil.copy(shim, unzipped / "binaries" / "linux64" / "ArmWall.so")
    md = read_model_description(str(unzipped / "modelDescription.xml"))
    proc = subprocess.run([str(host), str(unzipped), "ArmWall", md.guid, "0.001", "2", "1", "19", "20", "21"],
                          input="0 0\n", capture_output=True, text=True, env=CLEAN, timeout=60)
    assert proc.returncode == 4, proc.stderr
    assert "fmi2Instantiate returned NULL" in proc.stderr
    assert "no usable Python" in proc.stderr and "Python 9.99" in proc.stderr
    assert "libpython9.99.so.1.0" in proc.stderr  # what it tried
