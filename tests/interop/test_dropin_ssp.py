"""SSP export (rpic export-ssp), running a package with our master (rpic run --ssp), and the
validation of bad packages: a clear error naming the element, and nothing run."""
from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np
import pytest
from fmpy.ssp.ssd import read_ssd

from orchestrator.cli.main import main
from orchestrator.runs.runner import run_scenario
from orchestrator.runs.scenario import Scenario
from orchestrator.interop.ssp import SSD_NAME, SspError, read_ssp, write_ssp

SCENARIO = Scenario(case="rpic", step=2e-3, stop=0.4, algorithm="jacobi",
                    plant={"q0[1]": 0.05, "wall_point[1]": 0.53}, controller={"gamma": 20.0, "valve": 1})


@pytest.fixture(scope="module")
def package(tmp_path_factory, fmu_dir) -> Path:
    return write_ssp(SCENARIO, fmu_dir, tmp_path_factory.mktemp("ssp") / "loop.ssp")


def test_package_layout_and_schema(package):
    with zipfile.ZipFile(package) as z:
        assert sorted(z.namelist()) == [SSD_NAME, "resources/ArmWall.fmu", "resources/ImpedanceController.fmu"]
    ssd = read_ssd(str(package), validate=True)  # fmpy checks it against the SSP 1.0 schema
    assert {c.name for c in ssd.system.elements} == {"plant", "controller"}
    assert len(ssd.system.connections) == 8


def test_round_trip_gives_the_scenario(package):
    back = read_ssp(package).scenario()
    assert (back.case, back.step, back.stop, back.start, back.algorithm) == \
        (SCENARIO.case, SCENARIO.step, SCENARIO.stop, SCENARIO.start, SCENARIO.algorithm)
    assert back.parameters() == SCENARIO.parameters()


def test_run_ssp_gives_what_the_scenario_gives(package, fmu_dir, tmp_path, capsys):
    assert main(["run", "--ssp", str(package), "--out", str(tmp_path)]) == 0
    assert "from " + str(package) in capsys.readouterr().out
    rows = np.genfromtxt(tmp_path / "rpic.csv", delimiter=",", names=True, deletechars="")
    direct = run_scenario(SCENARIO, fmu_dir)
    for n in ("q[1]", "q[2]", "fe[1]", "tau[1]"):
        np.testing.assert_allclose(rows[n], direct.columns[n], rtol=1e-11, atol=1e-12)
    assert len(rows) == round(SCENARIO.stop / SCENARIO.step) + 1


def test_run_ssp_takes_the_phase_and_refuses_another_coupling(package, fmu_dir, tmp_path, capsys):
    """Both were dropped without a word: the phase is the master's grid, the coupling the package's."""
    assert main(["run", "--ssp", str(package), "--phase", "0.5", "--stop", "0.1", "--out", str(tmp_path / "p")]) == 0
    t = np.genfromtxt(tmp_path / "p" / "rpic.csv", delimiter=",", names=True, deletechars="")["t"]
    assert t[1] == pytest.approx(0.5 * SCENARIO.step, abs=1e-15) and t[-1] == pytest.approx(0.1, abs=1e-15)
    assert main(["run", "--ssp", str(package), "--coupling", "zoh", "--stop", "0.01",
                 "--out", str(tmp_path / "z")]) == 0  # the package's own: fine
    capsys.readouterr()
    assert main(["run", "--ssp", str(package), "--coupling", "force", "--out", str(tmp_path / "f")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "coupled by 'zoh'" in err and "--coupling force" in err, err
    assert not (tmp_path / "f").exists()
    # the layer's parameters name the remedy --ssp has, not a --coupling it refuses
    assert main(["run", "--ssp", str(package), "--set", "layer.inertia_bound=0.1", "--out", str(tmp_path / "f")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "layer.inertia_bound" in err and "export the package again with --coupling layer" \
        in err, err
    assert not (tmp_path / "f").exists()
    assert main(["run", "--ssp", str(package), "--set", "controller.tank_allowance=0.02", "--out",
                 str(tmp_path / "f")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "tank_allowance" in err and "export the package again with --coupling tank" in err
    assert not (tmp_path / "f").exists()


def test_export_ssp_refuses_a_phase_it_cannot_write(tmp_path, fmu_dir, capsys):
    scenario = tmp_path / "s.toml"
    scenario.write_text("phase = 0.25\n")
    out = tmp_path / "x.ssp"
    assert main(["export-ssp", "--scenario", str(scenario), "--out", str(out), "--fmu-dir", str(fmu_dir)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no grid phase" in err and "0.25" in err, err
    assert not out.exists()


def test_export_ssp_command(tmp_path, fmu_dir, capsys):
    out = tmp_path / "x.ssp"
    assert main(["export-ssp", "--out", str(out), "--case", "pic_mass1.8", "--step", "0.005", "--stop", "2",
                 "--set", "controller.S0=0.03", "--fmu-dir", str(fmu_dir)]) == 0
    s = read_ssp(out).scenario()
    assert (s.case, s.step, s.stop) == ("pic_mass1.8", 0.005, 2.0)
    assert s.controller["mass_scale"] == 1.8 and s.controller["S0"] == 0.03
    assert main(["export-ssp", "--out", str(tmp_path / "x.zip"), "--fmu-dir", str(fmu_dir)]) == 2
    assert "must end in .ssp" in capsys.readouterr().err


def _rewrite(src: Path, dst: Path, drop: str = "", ssd=None) -> Path:
    """A copy of the package without member ``drop`` and with the SSD text passed through ``ssd``."""
    with zipfile.ZipFile(src) as zi, zipfile.ZipFile(dst, "w") as zo:
        for name in zi.namelist():
            if name == drop:
                continue
            data = zi.read(name)
            if name == SSD_NAME and ssd is not None:
                data = ssd(data.decode()).encode()
            zo.writestr(name, data)
    return dst


BAD = {
    "not a zip": (lambda p, d: (d.write_text("<ssd/>"), d)[1], "not an SSP package"),
    "no ssd": (lambda p, d: _rewrite(p, d, drop=SSD_NAME), "has no SystemStructure.ssd"),
    "fmu not carried": (lambda p, d: _rewrite(p, d, drop="resources/ImpedanceController.fmu"),
                        "component 'controller': its source 'resources/ImpedanceController.fmu' is not in the package"),
    "no such variable": (lambda p, d: _rewrite(p, d, ssd=lambda t: t.replace(
        'startConnector="fe[2]"', 'startConnector="fe[3]"')),
        "connection plant.fe[3] -> controller.fe[2]: ArmWall.fmu (component 'plant') has no variable 'fe[3]'"),
    "unknown parameter": (lambda p, d: _rewrite(p, d, ssd=lambda t: t.replace(
        'name="gamma"', 'name="gamma_typo"')), "component 'controller': 'resources/ImpedanceController.fmu' "
                                             "has no parameter 'gamma_typo'"),
    "wrong direction": (lambda p, d: _rewrite(p, d, ssd=lambda t: t.replace(
        'endConnector="tau[1]"', 'endConnector="q[1]"')), "plant.q[1] is an output, not an input"),
    "broken xml": (lambda p, d: _rewrite(p, d, ssd=lambda t: t[:200]), "is not well-formed XML"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_package_is_refused_before_anything_runs(case, package, tmp_path, capsys):
    make, message = BAD[case]
    bad = make(package, tmp_path / "bad.ssp")
    with pytest.raises(SspError) as err:
        read_ssp(bad)
    assert message in str(err.value)
    out = tmp_path / "out"
    assert main(["run", "--ssp", str(bad), "--out", str(out)]) == 2
    err_lines = capsys.readouterr().err.strip().splitlines()
    assert len(err_lines) == 1 and message in err_lines[0]
    assert not out.exists()  # nothing ran, nothing written


def test_export_ssp_onto_a_folder_leaves_no_part_file(tmp_path, fmu_dir, capsys):
    """A folder under the package's name: one line, exit 4, and the .part written beside it is gone."""
    (tmp_path / "d.ssp").mkdir()
    code = main(["export-ssp", "--out", str(tmp_path / "d.ssp"), "--stop", "0.1", "--fmu-dir", str(fmu_dir)])
    err = capsys.readouterr().err
    assert code == 4 and err.count("\n") == 1, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.ssp"] and not any((tmp_path / "d.ssp").iterdir())


def test_two_exports_to_one_file_leave_one_whole_package(tmp_path, fmu_dir):
    """They shared one .part file: one said it wrote a package whose members failed their CRC."""
    import subprocess
    import sys

    out = tmp_path / "cc.ssp"
    argv = [sys.executable, "-m", "orchestrator.cli", "export-ssp", "--out", str(out), "--fmu-dir", str(fmu_dir)]
    env = {**__import__("os").environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    procs = [subprocess.Popen([*argv, *extra], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for extra in (["--case", "rpic"], ["--case", "ic", "--coupling", "layer"])]
    codes = [p.wait(timeout=120) for p in procs]
    assert codes == [0, 0], [p.stderr.read() for p in procs]
    with zipfile.ZipFile(out) as z:
        assert z.testzip() is None  # every member whole: one of the two packages
    assert read_ssp(out).scenario().case in ("rpic", "ic")
    assert [p.name for p in tmp_path.iterdir()] == ["cc.ssp"] and (out.stat().st_mode & 0o777) == 0o644
