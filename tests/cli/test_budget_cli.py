"""``rpic budget``: a table, two figures, and one-line refusals."""
import csv

import pytest

from orchestrator.cli.main import main
from orchestrator.errors import EXIT_BAD_INPUT


@pytest.fixture(autouse=True)
def fmus_here(fmu_dir, monkeypatch):
    monkeypatch.setenv("RPIC_FMU_DIR", str(fmu_dir))


def test_budget_writes_its_table_and_figures(capsys, tmp_path):
    code = main(["budget", "--cases", "rpic", "--algorithms", "jacobi", "--steps", "5e-3,1e-2",
                 "--trace-step", "1e-2", "--stop", "1.5", "--phase", "0.25", "--out", str(tmp_path),
                 "--workers", "1"])
    assert code == 0
    rows = list(csv.DictReader((tmp_path / "budget.csv").open()))
    assert [float(r["step"]) for r in rows] == [5e-3, 1e-2]
    for r in rows:
        assert float(r["phase"]) == 0.25
        assert 0.0 <= float(r["U_sum"]) <= float(r["created_sum"]) and 0.0 <= float(r["created_braking_share"]) <= 1.0
        assert float(r["residual_max"]) < 1e-12
        parts = sum(float(r[f"{p}_sum"]) for p in "GLCHP")
        assert parts == pytest.approx(float(r["final_R"]), abs=1e-12)
    assert (tmp_path / "budget.png").stat().st_size > 0 and (tmp_path / "trace.png").stat().st_size > 0


@pytest.mark.parametrize("argv,word", [
    (["--cases", "pic"], "'pic'"), (["--couplings", "foh"], "'foh'"), (["--algorithms", "rk4"], "'rk4'"),
    (["--steps", "0"], "step"), (["--phase", "1"], "--phase"),
    # an empty list is no list, not the default
    (["--steps", ""], "--steps is empty"), (["--cases", ""], "--cases is empty"),
    (["--couplings", ""], "--couplings is empty"), (["--algorithms", ""], "--algorithms is empty"),
    # an empty item or a repeated step is a typo, not dropped
    (["--algorithms", "jacobi,"], "has an empty item"), (["--cases", "pic_exact,,rpic"], "has an empty item"),
    (["--steps", "1e-3,2e-3,1e-3"], "a step is given twice"),
    # what it would not use: the layer's parameters without the layer, a mode no case of it has
    (["--couplings", "zoh,guard", "--set", "layer.inertia_bound=0.1"], "add layer to --couplings"),
    (["--couplings", "zoh,layer", "--set", "controller.tank_allowance=0.02"], "add tank to --couplings"),
    (["--set", "controller.tank_allowance=0.02"], "add --coupling tank"),
    (["--cases", "pic_exact,rpic", "--set", "controller.mode=2"], "contradicts case 'pic_exact'"),
])
def test_budget_refuses_bad_input_in_one_line(capsys, tmp_path, argv, word):
    try:
        code = main(["budget", "--out", str(tmp_path), *argv])
    except SystemExit as e:
        code = e.code
    err = capsys.readouterr().err.strip()
    assert code == EXIT_BAD_INPUT and len(err.splitlines()) == 1 and word in err, err
    assert not (tmp_path / "budget.csv").exists()


def test_budget_takes_the_layers_parameters_to_its_layer_runs_and_a_mode_its_case_has(capsys, tmp_path):
    """Both were refused: --set was checked against the default case and zoh, whatever --cases and
    --couplings said; and --step and --algorithm were taken and ignored (they are --steps and
    --algorithms now, as argparse reads a prefix)."""
    code = main(["budget", "--cases", "rpic", "--algorithm", "jacobi", "--couplings", "zoh,layer", "--step", "1e-2",
                 "--trace-step", "1e-2", "--stop", "0.1", "--set", "layer.inertia_bound=0.05",
                 "--set", "controller.mode=2", "--out", str(tmp_path), "--workers", "1"])
    assert code == 0, capsys.readouterr().err
    rows = list(csv.DictReader((tmp_path / "budget.csv").open()))
    assert [(r["coupling"], r["algorithm"], float(r["step"])) for r in rows] == [("zoh", "jacobi", 1e-2),
                                                                                ("layer", "jacobi", 1e-2)]
    # each row says what it ran with (an outside battery: the rows did not show it)
    assert [(r["layer.inertia_bound"], r["controller.mode"]) for r in rows] == [("", "2.0"), ("0.05", "2.0")]


@pytest.mark.parametrize("command,key,value", [("budget", "step", "0.02"), ("budget", "algorithm", '"jacobi"'),
                                               ("budget", "case", '"rpic"'), ("reproduce", "case", '"rpic"')])
def test_a_scenario_files_key_the_command_takes_elsewhere_is_refused(capsys, tmp_path, command, key, value):
    """They were read and dropped: budget ran its own steps, algorithms and cases, reproduce every case."""
    f = tmp_path / "s.toml"
    f.write_text(f"{key} = {value}\nstop = 0.05\n")
    code = main([command, "--scenario", str(f), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == EXIT_BAD_INPUT and err.count("\n") == 1 and f"{key} = " in err and "would not be used" in err, err
    assert not (tmp_path / "out").exists()
    f.write_text("stpe = 1\n")  # a typo: what to write instead is what this command takes, not the key refused above
    assert main([command, "--scenario", str(f), "--out", str(tmp_path / "out")]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert "unknown key(s) ['stpe']; known: [" in err and f"'{key}'" not in err.split("known:")[1], err


def test_a_signal_while_the_figures_are_drawn_says_all_is_written(capsys, tmp_path, monkeypatch):
    """The signal is heard once the table and both figures are written; the line said only
    'interrupted'."""
    import os
    import signal

    from orchestrator.runs import budget_report

    draw = budget_report.trace_figure

    def signalled(*a, **k):
        os.kill(os.getpid(), signal.SIGTERM)
        return draw(*a, **k)

    monkeypatch.setattr(budget_report, "trace_figure", signalled)
    code = main(["budget", "--cases", "rpic", "--algorithms", "jacobi", "--steps", "1e-2", "--trace-step", "1e-2",
                 "--stop", "0.05", "--out", str(tmp_path), "--workers", "1"])
    err = capsys.readouterr().err.strip()
    assert code == 143 and err.splitlines()[-1] == (f"rpic: interrupted (SIGTERM): all 1 runs in budget.csv, and "
                                                    f"budget.png and trace.png, written to '{tmp_path}'"), err
    assert all((tmp_path / n).stat().st_size > 0 for n in ("budget.csv", "budget.png", "trace.png"))


def test_a_scenario_files_tables_are_checked_with_the_options_on_top(capsys, tmp_path):
    """A file's [layer] or [controller] mode was checked against the file's own coupling and case,
    before --coupling, --case, --couplings or --cases applied: refused where --set was not."""
    layer, mode = tmp_path / "layer.toml", tmp_path / "mode.toml"
    layer.write_text("[layer]\ninertia_bound = 0.1\n")
    mode.write_text("[controller]\nmode = 2\n")
    short = ["--stop", "0.05"]
    assert main(["run", "--coupling", "layer", "--scenario", str(layer), *short, "--out", str(tmp_path / "a")]) == 0
    assert main(["run", "--case", "rpic", "--scenario", str(mode), *short, "--out", str(tmp_path / "b")]) == 0
    assert main(["budget", "--couplings", "zoh,layer", "--scenario", str(layer), "--cases", "rpic", "--algorithms",
                 "jacobi", "--steps", "1e-2", "--trace-step", "1e-2", *short, "--workers", "1",
                 "--out", str(tmp_path / "c")]) == 0
    capsys.readouterr()
    # and what budget would drop is refused: the file's coupling beside --couplings, --coupling with --couplings
    both = tmp_path / "both.toml"
    both.write_text('coupling = "layer"\n')
    for argv, words in ((["--couplings", "zoh", "--scenario", str(both)], "coupling = 'layer' would not be used"),
                        (["--couplings", "zoh", "--coupling", "guard"], "give one of them")):
        assert main(["budget", *argv, "--out", str(tmp_path / "d")]) == EXIT_BAD_INPUT
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and words in err, err


def test_runs_that_ended_before_the_interruption_was_heard_count(capsys, tmp_path, monkeypatch):
    """A run may end between the last wake of the wait and the signal: reproduce counted such
    cases, budget wrote 'no run had ended'. Here every run has: all is written, the figures too
    (they were left out, an outside signal battery)."""
    from concurrent.futures import wait

    from orchestrator.runs import budget_report

    def interrupted_once_all_ended(futures, poll=0.25):
        wait(list(futures))
        raise KeyboardInterrupt
        yield  # a generator, as as_they_end is

    monkeypatch.setattr(budget_report, "as_they_end", interrupted_once_all_ended)
    code = main(["budget", "--cases", "rpic", "--algorithms", "jacobi", "--steps", "1e-2", "--trace-step", "2e-2",
                 "--stop", "0.05", "--out", str(tmp_path), "--workers", "1"])
    err = capsys.readouterr().err.strip()
    assert code == 130 and err.splitlines()[-1] == "rpic: interrupted (SIGINT): all 2 runs in budget.csv, and " \
        f"budget.png and trace.png, written to '{tmp_path}'", err
    with (tmp_path / "budget.csv").open() as fh:
        assert len(fh.readlines()) == 3
    assert (tmp_path / "budget.png").stat().st_size and (tmp_path / "trace.png").stat().st_size
