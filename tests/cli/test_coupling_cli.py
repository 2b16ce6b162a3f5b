"""``--coupling`` on the command line: runs, packages, and one-line refusals."""
import csv

import pytest

from orchestrator.cli.main import main
from orchestrator.errors import EXIT_BAD_INPUT
from orchestrator.interop.ssp import read_ssp


@pytest.fixture(autouse=True)
def fmus_here(fmu_dir, monkeypatch):
    monkeypatch.setenv("RPIC_FMU_DIR", str(fmu_dir))


@pytest.mark.parametrize("argv,words", [
    (["--coupling", "foh"], ["--coupling", "'foh'"]),
    (["--coupling", "layer", "--set", "layer.inertia_bound=-1"], ["inertia_bound", "-1"]),
    (["--set", "plant.port_guard=1"], ["port_guard", "choose coupling guard or force+guard (--coupling;"]),
    (["--set", "controller.fe_feedthrough=1"], ["fe_feedthrough", "choose coupling force or"]),
    (["--set", "layer.inertia_bound=0.1"], ["layer.inertia_bound", "--coupling layer"]),
    # a typo of the layer's, with no layer: its name, not a KeyError's traceback (an outside battery)
    (["--set", "layer.inertia_bnd=0.1"], ["layer (PassivityLayer.fmu) has no parameter 'inertia_bnd'"]),
    (["--coupling", "tank", "--set", "layer.inertia_bnd=0.1"], ["has no parameter 'inertia_bnd'"]),
])
def test_bad_coupling_input_is_one_line_and_exit_2(capsys, tmp_path, argv, words):
    try:
        code = main(["run", "--out", str(tmp_path), "--stop", "0.01", *argv])
    except SystemExit as e:
        code = e.code
    err = capsys.readouterr().err.strip()
    assert code == EXIT_BAD_INPUT and len(err.splitlines()) == 1, err
    for w in words:
        assert w in err, err
    assert not list(tmp_path.glob("*.csv"))


@pytest.mark.parametrize("command", ["run", "reproduce", "export-ssp"])
@pytest.mark.parametrize("from_file", [False, True])
def test_the_tanks_allowance_without_the_tank_is_refused_by_every_command(capsys, tmp_path, command, from_file):
    """It changed nothing, every call fmi2OK (a README battery took it for a real setting): now
    one line naming the coupling that uses it, from --set or a scenario file, and nothing written;
    with --coupling tank it is taken."""
    given = ["--set", "controller.tank_allowance=0.02"]
    if from_file:
        (tmp_path / "s.toml").write_text("[controller]\ntank_allowance = 0.02\n")
        given = ["--scenario", str(tmp_path / "s.toml")]
    out = tmp_path / ("x.ssp" if command == "export-ssp" else "out")
    code = main([command, "--out", str(out), "--stop", "0.01", *given])
    err = capsys.readouterr().err.strip()
    assert code == EXIT_BAD_INPUT and len(err.splitlines()) == 1, err
    assert "controller.tank_allowance" in err and err.endswith("add --coupling tank"), err
    assert not out.exists()
    if command != "reproduce":  # reproduce's four cases: the run below stands for it
        assert main([command, "--out", str(out), "--stop", "0.01", "--coupling", "tank", *given]) == 0
        assert out.exists()


@pytest.mark.parametrize("coupling,column", [("layer", "layer.generated_energy"), ("force", "fe_gain[1]")])
def test_a_coupled_run_and_its_package(capsys, tmp_path, coupling, column):
    assert main(["run", "--coupling", coupling, "--stop", "0.2", "--out", str(tmp_path / "run")]) == 0
    out = capsys.readouterr().out
    assert f"({coupling})" in out  # the table's label says the coupling
    header = next(csv.reader((tmp_path / "run" / "pic_exact.csv").open()))
    assert column in header
    assert main(["export-ssp", "--coupling", coupling, "--stop", "0.2", "--out", str(tmp_path / "loop.ssp")]) == 0
    assert read_ssp(tmp_path / "loop.ssp").scenario().coupling == coupling
    assert main(["run", "--ssp", str(tmp_path / "loop.ssp"), "--out", str(tmp_path / "ssp")]) == 0
    a = list(csv.reader((tmp_path / "run" / "pic_exact.csv").open()))
    b = list(csv.reader((tmp_path / "ssp" / "pic_exact.csv").open()))
    assert a == b
