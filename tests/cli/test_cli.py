"""The command line: every bad input ends in one line on stderr and a non-zero exit; a run that
stops halfway keeps its CSV and says when and why."""
import argparse
import csv
import stat

import pytest

from orchestrator.cli.main import main
from orchestrator.errors import EXIT_BAD_INPUT, EXIT_ENVIRONMENT, EXIT_RUN_FAILED as EXIT_RUN_STOPPED


@pytest.fixture(autouse=True)
def fmus_here(fmu_dir, monkeypatch):
    monkeypatch.setenv("RPIC_FMU_DIR", str(fmu_dir))


def one_line_error(capsys, code, expected_code, *words):
    err = capsys.readouterr().err.strip()
    assert code == expected_code
    assert len(err.splitlines()) == 1, err
    for w in words:
        assert w in err, err
    return err


@pytest.mark.parametrize("argv,words", [
    (["--step", "0"], ["--step", "'0'"]),
    (["--step", "-1e-3"], ["--step", "'-1e-3'"]),  # a negative number with an exponent is a value, not an option
    (["--stop", "-2e0"], ["--stop", "'-2e0'"]),
    (["--stop", "0"], ["--stop"]),
    (["--stop", "nan"], ["--stop"]),
    (["--set", "controller.gama=50"], ["'gama'", "controller"]),
    (["--set", "plant.wall_point[3]=1"], ["'wall_point[3]'"]),
    (["--set", "gamma=50"], ["plant.NAME=VALUE"]),
    (["--set", "controller.gamma=fast"], ["'fast'"]),
    (["--set", "plant.m1=-5"], ["m1", "-5"]),
    (["--set", "plant.l2=0"], ["l2"]),
    (["--set", "plant.wall_normal[1]=0"], ["wall_normal"]),
    (["--set", "controller.c=0.5"], ["c must be at least 0.5569"]),
    (["--set", "controller.kd=0"], ["kd"]),
])
def test_bad_run_input_is_one_line_and_non_zero(capsys, tmp_path, argv, words):
    try:
        code = main(["run", "--out", str(tmp_path), "--stop", "0.01", *argv])
    except SystemExit as e:  # argparse's own refusals
        code = e.code
    one_line_error(capsys, code, EXIT_BAD_INPUT, *words)
    assert not list(tmp_path.glob("*.csv"))


def test_malformed_and_missing_scenario_files(capsys, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("step = 1e-3\n[controller\ngamma = 5\n")
    one_line_error(capsys, main(["run", "--scenario", str(bad)]), EXIT_BAD_INPUT, "not valid TOML")
    one_line_error(capsys, main(["run", "--scenario", str(tmp_path / "none.toml")]), EXIT_BAD_INPUT,
                   "does not exist")
    typo = tmp_path / "typo.toml"
    typo.write_text("stpo = 1\n")
    one_line_error(capsys, main(["run", "--scenario", str(typo)]), EXIT_BAD_INPUT, "stpo")
    backwards = tmp_path / "backwards.toml"
    backwards.write_text("start = 2.0\nstop = 1.0\n")
    # a value the file gets wrong names the file; one the command line gets wrong does not
    one_line_error(capsys, main(["run", "--scenario", str(backwards)]), EXIT_BAD_INPUT,
                   f"scenario file {str(backwards)!r}: stop (1.0) must be after start (2.0)")
    late = tmp_path / "late.toml"
    late.write_text("start = 2.0\n")
    err = one_line_error(capsys, main(["run", "--scenario", str(late), "--stop", "1.5"]),
                         EXIT_BAD_INPUT, "stop (1.5) must be after start (2.0)")
    assert "scenario file" not in err
    table = tmp_path / "table.toml"  # a table's value the file gets wrong, as the run checks it: the file named
    table.write_text("[plant]\nm1 = -1\n")
    one_line_error(capsys, main(["run", "--scenario", str(table)]), EXIT_BAD_INPUT,
                   f"scenario file {str(table)!r}: plant.m1 must be at least")
    assert main(["run", "--scenario", str(table), "--set", "plant.m1=4", "--stop", "0.05",
                 "--out", str(tmp_path / "m1")]) == 0  # --set over the file's value: nothing to refuse
    capsys.readouterr()
    # TOML's true is a bool, which Python counts as 1: no step of 1 s
    truth = tmp_path / "truth.toml"
    truth.write_text("stop = 3.0\nstep = true\n")
    one_line_error(capsys, main(["run", "--scenario", str(truth), "--out", str(tmp_path)]), EXIT_BAD_INPUT,
                   f"scenario file {str(truth)!r}: step must be a finite number, got True")
    one_line_error(capsys, main(["run", "--scenario", str(tmp_path)]), EXIT_BAD_INPUT, "cannot be read: Is a directory", str(tmp_path))
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\xff\xfe\x00")
    one_line_error(capsys, main(["run", "--scenario", str(binary)]), EXIT_BAD_INPUT, "not a text (UTF-8) file")
    assert not list(tmp_path.glob("*.csv"))


def test_scenario_file_and_set_run_the_case_asked_for(capsys, tmp_path):
    sc = tmp_path / "s.toml"
    sc.write_text('case = "rpic"\nstep = 2e-3\nstop = 0.2\nalgorithm = "jacobi"\n'
                  '[plant]\n"wall_point[1]" = 0.57\n[controller]\ngamma = 20\n')
    code = main(["run", "--scenario", str(sc), "--set", "controller.gamma=30", "--out", str(tmp_path)])
    assert code == 0
    with open(tmp_path / "rpic.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 101 and float(rows[-1]["t"]) == pytest.approx(0.2)
    assert "RPIC" in capsys.readouterr().out


def test_ic_run_that_stops_halfway_keeps_its_csv(capsys, tmp_path):
    code = main(["run", "--case", "ic", "--out", str(tmp_path)])
    err = one_line_error(capsys, code, EXIT_RUN_STOPPED, "stopped at t =", "near-singular", "CSV keeps")
    with open(tmp_path / "ic.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) > 1000 and 1.0 < float(rows[-1]["t"]) < 8.0
    assert f"{float(rows[-1]['t']):.4g}"[:3] in err


def test_build_fmus_writes_all_three(capsys, tmp_path):
    assert main(["build-fmus", "--out", str(tmp_path)]) == 0
    assert {p.name for p in tmp_path.glob("*.fmu")} == {"ArmWall.fmu", "ImpedanceController.fmu", "PassivityLayer.fmu"}
    for p in tmp_path.glob("*.fmu"):  # they had mode 0600: readable by others
        assert stat.S_IMODE(p.stat().st_mode) == 0o644, (p, oct(p.stat().st_mode))


def test_reproduce_writes_csvs_figures_and_table(capsys, tmp_path):
    code = main(["reproduce", "--out", str(tmp_path), "--stop", "1.0"])
    out = capsys.readouterr().out
    assert code == 0
    for case in ("pic_exact", "pic_mass1.8", "rpic", "ic"):
        assert (tmp_path / f"{case}.csv").stat().st_size > 0
        assert (tmp_path / f"{case}.png").stat().st_size > 10000
    assert (tmp_path / "overlay.png").exists() and (tmp_path / "summary.md").exists()
    for label in ("PIC, exact model", "PIC, m_hat = 1.8 m", "RPIC", "IC (alpha = 1)", "max R (J)"):
        assert label in out


@pytest.mark.parametrize("argv", [["run", "--out="], ["reproduce", "--out="], ["budget", "--out="],
                                  ["sweep", "--out="], ["build-fmus", "--out="], ["export-ssp", "--out="],
                                  ["run", "--fmu-dir="], ["run", "--scenario="], ["run", "--ssp="],
                                  ["sweep", "--study="]], ids=lambda a: "".join(a))
def test_an_empty_path_is_refused_not_taken_for_the_current_folder(capsys, tmp_path, monkeypatch, argv):
    """`--out ''` (an unset shell variable) wrote into the current folder and claimed it."""
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as e:
        main(argv)
    err = capsys.readouterr().err
    assert e.value.code == 2 and err.count("\n") == 1 and f"{argv[1][:-1]} is empty" in err, err
    assert not list(tmp_path.iterdir())


SCENARIO_KEYS = {"case": '"rpic"', "step": "2e-3", "stop": "0.5", "start": "0.1", "algorithm": '"jacobi"',
                 "phase": "0.25", "coupling": '"guard"'}


@pytest.mark.parametrize("command", ["run", "reproduce", "budget", "export-ssp"])
def test_scenario_help_lists_the_file_keys_the_command_takes(capsys, tmp_path, command):
    """--scenario's help listed case, step and algorithm for budget, which refuses them."""
    from orchestrator.cli.main import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)).choices[command]
    listed = next(a.help for a in sub._actions if a.dest == "scenario")
    not_a_folder = tmp_path / "file"
    not_a_folder.write_text("")
    for key, value in SCENARIO_KEYS.items():
        sc = tmp_path / f"{key}.toml"
        sc.write_text(f"{key} = {value}\n")
        # a file the command takes fails only later, at the FMUs' folder (a broken environment, exit 4)
        code = main([command, "--scenario", str(sc), "--fmu-dir", str(not_a_folder), "--out", str(tmp_path / "out")])
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1, err
        taken = code == EXIT_ENVIRONMENT and "cannot build the FMUs" in err
        assert taken or (code == EXIT_BAD_INPUT and key in err), (key, code, err)
        assert (f"{key}," in listed) == taken, (key, listed, err)


@pytest.mark.parametrize("argv", [["run", "--out", "a", "--out", "b"], ["run", "--stop", "1", "--stop=0.05"],
                                  ["run", "--scenario", "A.toml", "--scenario", "B.toml"],
                                  ["reproduce", "--step", "1e-3", "--step", "2e-3"],
                                  ["budget", "--cases", "rpic", "--cases", "ic"],
                                  ["sweep", "--steps", "1e-3,2e-3", "--steps", "5e-3"]], ids=" ".join)
def test_an_option_given_twice_is_refused_not_the_last_taken(capsys, tmp_path, monkeypatch, argv):
    """argparse keeps the last of two: `--out a --out b` wrote only to b, and `--scenario A
    --scenario B` dropped A without a word (an outside README battery)."""
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as e:
        main(argv)
    err = capsys.readouterr().err
    option = next(a for a in argv[1:] if a.startswith("--")).split("=")[0]
    assert e.value.code == 2 and err.count("\n") == 1 and f"{option} is given twice" in err, err
    assert f"see rpic {argv[0]} --help" in err and not list(tmp_path.iterdir())


@pytest.mark.parametrize("argv", [["sweep", "--steps", "1e-3,2e-3", "--steps", "0.001, 0.002", "--stop", "x"],
                                  ["sweep", "--steps", "1e-3:2e-2:7", "--steps", "0.001:0.02:7.0", "--stop", "x"],
                                  ["budget", "--cases", "rpic,ic", "--cases", "rpic, ic", "--stop", "x"],
                                  ["run", "--out", "res", "--out", "res/", "--stop", "x"],
                                  ["run", "--out", "./res", "--out", "res", "--stop", "x"]], ids=" ".join)
def test_the_same_setting_written_twice_two_ways_is_one(capsys, tmp_path, monkeypatch, argv):
    """Refused as given twice, though both say the same (a re-check battery): now one setting,
    as the same text twice is. The parse goes on to the next mistake, --stop's."""
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as e:
        main(argv)
    err = capsys.readouterr().err
    assert e.value.code == 2 and "given twice" not in err and "--stop" in err, err


def test_a_path_and_a_number_are_not_read_as_the_same_setting(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as e:
        main(["run", "--out", "1", "--out", "1.0"])
    assert e.value.code == 2 and "--out is given twice" in capsys.readouterr().err


def test_an_unknown_option_points_at_the_commands_help(capsys):
    with pytest.raises(SystemExit) as e:
        main(["run", "--start", "1"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "unrecognized arguments: --start 1 (see rpic run --help)" in err, err


def test_a_bad_environment_limit_and_a_file_for_the_fmus_folder_say_what_to_fix(capsys, tmp_path, monkeypatch, fmu_dir):
    """RPIC_MAX_ARCHIVE_BYTES=abc ended in 'rebuild it: rpic build-fmus', which cannot help, and
    --fmu-dir naming a file in '[Errno 17] File exists' (an outside README battery)."""
    monkeypatch.setenv("RPIC_MAX_ARCHIVE_BYTES", "abc")
    err = one_line_error(capsys, main(["run", "--fmu-dir", str(fmu_dir), "--out", str(tmp_path / "a")]),
                         EXIT_BAD_INPUT, "RPIC_MAX_ARCHIVE_BYTES must be a positive number of bytes, got 'abc'")
    assert "rebuild" not in err
    monkeypatch.setenv("RPIC_MAX_ARCHIVE_BYTES", "1000")  # below every FMU: the limit is what to raise
    err = one_line_error(capsys, main(["run", "--fmu-dir", str(fmu_dir), "--out", str(tmp_path / "a")]),
                         EXIT_BAD_INPUT, "above the limit of 1000 bytes", "raise RPIC_MAX_ARCHIVE_BYTES")
    assert "rebuild" not in err
    monkeypatch.delenv("RPIC_MAX_ARCHIVE_BYTES")
    afile = tmp_path / "notes.txt"
    afile.write_text("mine\n")
    one_line_error(capsys, main(["run", "--fmu-dir", str(afile), "--out", str(tmp_path / "b")]), EXIT_ENVIRONMENT,
                   f"cannot build the FMUs in {str(afile)!r} (a file, not a folder)")
    assert afile.read_text() == "mine\n" and not (tmp_path / "b").exists()


def test_reproduce_takes_the_phase_its_scenario_file_could_give():
    """A scenario file's phase applied to reproduce, which had no --phase (an outside README battery)."""
    from orchestrator.cli.main import build_parser
    from orchestrator.cli.shared import scenario_from

    args = build_parser().parse_args(["reproduce", "--phase", "0.5"])
    assert scenario_from(args, {"case": "reproduce runs every case"}).phase == 0.5
