"""An output folder is one command's (orchestrator/cli/shared.py, ``claimed``): a second command
writing there while the first runs is refused, and so is another command's folder; a run refused
at initialization leaves no folder behind; the same command again replaces its results."""
from __future__ import annotations

import fcntl
import os

import pytest

from orchestrator.cli.main import main
from orchestrator.cli.shared import MARKER
from orchestrator.errors import EXIT_BAD_INPUT, EXIT_ENVIRONMENT

TINY_RUN = ["--stop", "0.05"]
TINY_SWEEP = ["sweep", "--in-process", "--stop", "0.05", "--cases", "rpic", "--algorithms", "jacobi", "--steps",
              "1e-3,2e-3", "--phases", "1", "--verify", "0"]


def test_a_folder_being_written_is_refused_in_one_line(tmp_path, fmu_dir, capsys):
    """The lock is the folder's own (flock on it), so removing the marker does not lift it."""
    out = tmp_path / "out"
    out.mkdir()
    (out / MARKER).write_text("run 4242\n")  # another rpic run, still running
    other = os.open(out, os.O_RDONLY | os.O_DIRECTORY)
    try:
        fcntl.flock(other, fcntl.LOCK_EX)
        code = main(["run", *TINY_RUN, "--fmu-dir", str(fmu_dir), "--out", str(out)])
        err = capsys.readouterr().err
        assert code == EXIT_ENVIRONMENT and err.count("\n") == 1, err
        assert f"'{out}' is being written by rpic run, process 4242; wait until it ends" in err
        assert [p.name for p in out.iterdir()] == [MARKER]
        (out / MARKER).unlink()
        assert main(["run", *TINY_RUN, "--fmu-dir", str(fmu_dir), "--out", str(out)]) == EXIT_ENVIRONMENT
        assert "is being written by another rpic command" in capsys.readouterr().err
    finally:
        os.close(other)


@pytest.mark.parametrize("content", [b"", b"\xff\xfe\x00\x81x\n", b"hello world\n"], ids=["empty", "binary", "words"])
def test_a_marker_that_is_not_ours_names_no_command(tmp_path, fmu_dir, capsys, content):
    out = tmp_path / "out"
    out.mkdir()
    (out / MARKER).write_bytes(content)
    assert main(["run", *TINY_RUN, "--fmu-dir", str(fmu_dir), "--out", str(out)]) == 0, capsys.readouterr().err
    assert (out / MARKER).read_text().split()[0] == "run"


def test_another_commands_folder_is_refused_and_left_as_it_is(tmp_path, fmu_dir, capsys):
    out = tmp_path / "out"
    assert main(["reproduce", *TINY_RUN, "--workers", "1", "--fmu-dir", str(fmu_dir), "--out", str(out)]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    capsys.readouterr()
    code = main([*TINY_SWEEP, "--fmu-dir", str(fmu_dir), "--out", str(out)])
    err = capsys.readouterr().err
    assert code == EXIT_BAD_INPUT and err.count("\n") == 1, err
    assert f"'{out}' holds the results of rpic reproduce; choose another --out for rpic sweep" in err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    # the same command refused before any case ends leaves the earlier results as they were
    code = main(["reproduce", *TINY_RUN, "--set", "plant.q0[2]=0", "--workers", "1", "--fmu-dir", str(fmu_dir),
                 "--out", str(out)])
    assert code == EXIT_BAD_INPUT and "near-singular" in capsys.readouterr().err
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.name != MARKER} == \
        {n: b for n, b in before.items() if n != MARKER}
    # the same command again: its results replace the earlier ones
    assert main(["reproduce", *TINY_RUN, "--workers", "1", "--fmu-dir", str(fmu_dir), "--out", str(out)]) == 0


def test_a_run_refused_at_initialization_leaves_no_folder(tmp_path, fmu_dir, capsys):
    out = tmp_path / "out"
    code = main(["run", *TINY_RUN, "--set", "plant.q0[2]=0", "--fmu-dir", str(fmu_dir), "--out", str(out)])
    assert code == EXIT_BAD_INPUT and "near-singular" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("command", [["run", *TINY_RUN], ["reproduce", *TINY_RUN, "--workers", "1"],
                                     ["budget", "--steps", "1e-3"], TINY_SWEEP, ["build-fmus"]],
                         ids=lambda c: c[0])
def test_a_file_where_the_folder_goes_is_one_line_and_left_as_it_is(tmp_path, fmu_dir, capsys, command):
    """`run` gave NotADirectoryError's traceback."""
    out = tmp_path / "afile"
    out.write_text("hi\n")
    fmus = [] if command[0] == "build-fmus" else ["--fmu-dir", str(fmu_dir)]
    code = main([*command, *fmus, "--out", str(out)])
    err = capsys.readouterr().err
    assert code == EXIT_ENVIRONMENT and err.count("\n") == 1 and f"'{out}'" in err, err
    assert out.read_text() == "hi\n"


def test_build_fmus_claims_its_folder_as_the_others_do(tmp_path, fmu_dir, capsys):
    """It wrote the FMUs among a reproduce's results, and a run's CSV went among its FMUs."""
    results = tmp_path / "results"
    assert main(["run", *TINY_RUN, "--fmu-dir", str(fmu_dir), "--out", str(results)]) == 0
    capsys.readouterr()
    assert main(["build-fmus", "--out", str(results)]) == EXIT_BAD_INPUT
    assert "holds the results of rpic run" in capsys.readouterr().err
    assert not list(results.glob("*.fmu"))
    fmus = tmp_path / "fmus"
    assert main(["build-fmus", "--out", str(fmus)]) == 0 and (fmus / MARKER).read_text().startswith("build-fmus ")
    assert main(["build-fmus", "--out", str(fmus)]) == 0  # the same command again: fine
    capsys.readouterr()
    assert main(["run", *TINY_RUN, "--fmu-dir", str(fmus), "--out", str(tmp_path / "r")]) == 0  # read, not claimed
    assert main(["run", *TINY_RUN, "--fmu-dir", str(fmu_dir), "--out", str(fmus)]) == EXIT_BAD_INPUT
    assert "holds the results of rpic build-fmus" in capsys.readouterr().err


@pytest.mark.parametrize("how", ["--fmu-dir", "RPIC_FMU_DIR"])
def test_the_fmus_are_not_built_among_another_commands_results(tmp_path, fmu_dir, capsys, monkeypatch, how):
    results = tmp_path / "results"
    assert main(["run", *TINY_RUN, "--fmu-dir", str(fmu_dir), "--out", str(results)]) == 0
    before = sorted(p.name for p in results.iterdir())
    capsys.readouterr()
    if how == "RPIC_FMU_DIR":
        monkeypatch.setenv("RPIC_FMU_DIR", str(results))
        argv = ["run", *TINY_RUN, "--out", str(tmp_path / "r")]
    else:
        argv = ["run", *TINY_RUN, "--fmu-dir", str(results), "--out", str(tmp_path / "r")]
    assert main(argv) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "holds the results of rpic run and not the FMUs" in err, err
    assert sorted(p.name for p in results.iterdir()) == before
