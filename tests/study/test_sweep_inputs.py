"""Bad input to ``rpic sweep`` gets one clear line and a non-zero exit before any run starts."""
from __future__ import annotations

import csv
import importlib.util
import math
import socket

import pytest

from orchestrator.errors import EXIT_ENVIRONMENT

from orchestrator.cli.main import main
from orchestrator.study.grid import Study, StudyError, load_study, log_steps, parse_steps

HAVE_PYARROW = importlib.util.find_spec("pyarrow") is not None

TINY = ["--stop", "0.1", "--cases", "pic_exact", "--algorithms", "jacobi"]


def _sweep(tmp_path, fmu_dir, *args: str) -> list[str]:
    return ["sweep", "--in-process", "--out", str(tmp_path / "out"), "--fmu-dir", str(fmu_dir), *args]


@pytest.mark.parametrize("args, words", [
    (["--steps", "0,1e-3"], ["0.0", "positive"]),
    (["--steps=-1e-3,1e-3"], ["-0.001", "positive"]),
    (["--steps", "2e-3,1e-3"], ["sorted", "0.001", "0.002"]),
    (["--steps", "1e-3,1e-3"], ["sorted"]),
    (["--steps", "1e-3,abc"], ["'abc'", "not a number"]),
    (["--steps", ""], ["empty"]),
    (["--steps", "1e-3:1e-2:1"], ["count"]),
    (["--steps", "1e-3,0.5"], ["0.5", "not shorter than the run"]),
    (["--steps", "1e-3,nan"], ["nan"]),
    (["--grid", "controller.gamma="], ["controller.gamma", "no values", "empty grid"]),
    (["--grid", "controller.gamma"], ["controller.gamma", "form"]),
    (["--grid", "controller.gamma=1,x"], ["'x'"]),
    (["--grid", "controller.nosuch=1,2"], ["'nosuch'", "no parameter"]),
    (["--set", "plant.wallpoint[1]=0.6"], ["'wallpoint[1]'", "no parameter"]),
    (["--cases", ","], ["--cases", "empty"]),
    (["--algorithms", "jacobi,"], ["--algorithms 'jacobi,'", "empty item"]),  # a typo, not one algorithm
    (["--cases", "pic"], ["unknown case 'pic'"]),
    (["--algorithms", "euler"], ["unknown algorithm 'euler'"]),
    (["--reference-step", "1e-2", "--steps", "1e-3,2e-3"], ["reference step", "0.01"]),
    # values the FMUs would refuse, in the base, on an axis, together, or only in some groups
    (["--set", "plant.m1=0"], ["plant.m1", "got 0.0"]),
    (["--grid", "controller.c=1,0.1"], ["controller.c", "0.5569", "0.1"]),
    (["--set", "plant.wall_normal[1]=0", "--set", "plant.wall_normal[2]=0"], ["plant.wall_normal", "non-zero"]),
    (["--couplings", "zoh,layer", "--set", "layer.inertia_bound=-1"], ["layer.inertia_bound", "-1.0"]),
])
def test_bad_input_is_refused_before_any_run(tmp_path, fmu_dir, capsys, args, words):
    defaults = ["--stop", "0.1"] + ([] if "--cases" in args else ["--cases", "pic_exact"]) + \
        ([] if "--algorithms" in args else ["--algorithms", "jacobi"])
    code = main(_sweep(tmp_path, fmu_dir, *defaults, *args))
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.startswith("rpic: error:") and len(err.strip().splitlines()) == 1, err
    for w in words:
        assert w in err, (w, err)
    assert not (tmp_path / "out" / "runs").exists()  # nothing ran


def test_a_study_whose_every_run_fails_writes_its_tables_and_figures(tmp_path, fmu_dir, capsys):
    """The stretched arm (q0[2] = 0) is a valid pose the controller refuses at initialization:
    every run fails, each is recorded with its reason, and the figures have no value to scale
    their log axes by (they mark the steps instead)."""
    code = main(_sweep(tmp_path, fmu_dir, "--stop", "0.05", "--cases", "pic_exact", "--algorithms", "jacobi",
                       "--phases", "1", "--verify", "0", "--steps", "4e-3,8e-3", "--set", "plant.q0[2]=0"))
    out = capsys.readouterr().out
    assert code == 0 and "3 run(s) did not end well" in out, out
    rows = list(csv.DictReader(open(tmp_path / "out" / "runs.csv")))
    assert len(rows) == 3 and all(r["status"] == "error" and "near-singular" in r["error"] for r in rows)
    for name in ("convergence.csv", "summary.md", "errors.png", "passivity.png", "phase.png", "wall_time.png"):
        assert (tmp_path / "out" / name).stat().st_size > 0, name


def test_argparse_level_errors_exit_non_zero(tmp_path, fmu_dir, capsys):
    for args in (["--workers", "0"], ["--refine", "-1"], ["--stop", "-2"], ["--phases", "0"], ["--phases", "1.5"],
                 ["--verify", "-1"]):
        with pytest.raises(SystemExit) as e:
            main(_sweep(tmp_path, fmu_dir, *args))
        assert e.value.code == 2
        assert args[0] in capsys.readouterr().err


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_scheduler_that_does_not_answer_is_an_error_before_any_run(tmp_path, fmu_dir, capsys):
    """No scheduler at the address is the environment's problem (exit 4); a malformed address or
    contradictory options are the user's (exit 2)."""
    address = f"tcp://127.0.0.1:{_free_port()}"
    code = main(["sweep", "--scheduler", address, "--connect-timeout", "1", "--out", str(tmp_path / "out"),
                 "--fmu-dir", str(fmu_dir), *TINY, "--steps", "1e-2,2e-2"])
    err = capsys.readouterr().err
    assert code == EXIT_ENVIRONMENT and "no Dask scheduler answers at " + address in err, err
    assert not (tmp_path / "out" / "runs").exists()
    code = main(["sweep", "--scheduler", "localhost:8786", "--out", str(tmp_path / "out"), "--fmu-dir",
                 str(fmu_dir), *TINY])
    assert code == 2 and "tcp://HOST:PORT" in capsys.readouterr().err
    code = main(["sweep", "--scheduler", address, "--workers", "2", "--out", str(tmp_path / "out"),
                 "--fmu-dir", str(fmu_dir), *TINY])
    assert code == 2 and "--workers" in capsys.readouterr().err
    for extra in (["--scheduler", address], ["--workers", "2"], ["--connect-timeout", "5"]):
        code = main(["sweep", "--in-process", *extra, "--out", str(tmp_path / "out"), "--fmu-dir", str(fmu_dir), *TINY])
        err = capsys.readouterr().err
        assert code == 2 and "--in-process" in err and extra[0] in err, err
    # a local cluster is not connected to: the timeout would be ignored
    code = main(["sweep", "--connect-timeout", "3", "--out", str(tmp_path / "out"), "--fmu-dir", str(fmu_dir), *TINY])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "--connect-timeout" in err and "--scheduler" in err, err
    assert not (tmp_path / "out" / "runs").exists()


def test_study_file(tmp_path, fmu_dir, capsys):
    f = tmp_path / "study.toml"
    f.write_text('steps = {min = 1e-2, max = 4e-2, count = 3}\ncases = ["pic_exact"]\nalgorithms = ["jacobi"]\n'
                 'stop = 0.1\nrefine = true\n[grid]\n"controller.gamma" = [20, 50]\n[plant]\n"wall_point[1]" = 0.6\n')
    kw = load_study(f)
    study = Study(**kw)
    assert study.steps == (0.01, 0.02, 0.04) and study.refine == 4 and study.base.stop == 0.1
    assert study.grid == (("controller.gamma", (20.0, 50.0)),) and study.base.plant == {"wall_point[1]": 0.6}
    assert len(study.runs()) == 2 * (1 + 3 * 8)  # a reference and every step at the 8 default phases
    for text, words in [("steps = [2e-3, 1e-3]\n", ["sorted"]), ("stpes = [1e-3]\n", ["unknown key", "stpes"]),
                        ("steps = [1e-3,\n", ["not valid TOML"]), ("[grid]\n\"controller.gamma\" = []\n",
                                                                    ["controller.gamma", "no values"]),
                        ("cases = []\n", ["empty grid"]),
                        ("steps = {min = 1e-4, max = 2e-2, count = 13, foo = 1}\n", ["no key 'foo'"]),
                        ("steps = {min = 1e-4, max = 2e-2, count = 3.5}\n", ["whole number", "3.5"]),
                        ("[grid]\n\"layer.inertia_bound\" = [0.1, 0.2]\n", ["layer.inertia_bound", "--couplings"]),
                        ("[controller]\ngamma = 30\n[grid]\n\"controller.gamma\" = [20, 50]\n",
                         ["controller.gamma is both set"]),
                        # a value the file gets wrong names the file (an outside README battery)
                        ("stop = -1\n", [f"study file {str(f)!r}: stop (-1.0) must be after start"]),
                        ("phases = 0\n", [f"study file {str(f)!r}: phases must be"]),
                        ("steps = [2e-3, 1e-3]\n", [f"study file {str(f)!r}: steps must be sorted"]),
                        ("[grid]\n\"plant.m1\" = [1, -1]\n", [f"study file {str(f)!r}: plant.m1 must be"]),
                        ("[plant]\nm1 = -1\n", [f"study file {str(f)!r}: plant.m1 must be"])]:
        f.write_text(text)
        code = main(_sweep(tmp_path, fmu_dir, "--study", str(f)))
        err = capsys.readouterr().err
        assert code == 2 and all(w in err for w in words), (text, err)


@pytest.mark.parametrize("args,words", [
    (["--set", "layer.inertia_bound=0.1"], ["layer.inertia_bound", "(zoh)", "add layer to --couplings"]),
    # a typo, with no layer among the couplings, ran and was dropped (an outside battery)
    (["--set", "layer.inertia_bnd=0.1"], ["layer (PassivityLayer.fmu) has no parameter 'inertia_bnd'"]),
    (["--couplings", "zoh,tank", "--grid", "layer.inertia_bnd=0.1,0.2"], ["has no parameter 'inertia_bnd'"]),
    (["--grid", "controller.tank_allowance=0.01,0.02", "--couplings", "zoh,layer"],
     ["controller.tank_allowance is used only with controller.coupling_tank = 1", "(zoh, layer)", "add tank to"]),
    (["--grid", "layer.inertia_bound=0.1,0.2", "--couplings", "zoh,guard"], ["(zoh, guard)", "--couplings"]),
    (["--grid", "controller.gamma=20,50", "--grid", "controller.gamma=30"], ["controller.gamma is given twice"]),
    (["--grid", "controller.gamma=20,50", "--set", "controller.gamma=30"], ["controller.gamma is both set"]),
])
def test_what_a_sweep_would_drop_is_refused_in_one_line(tmp_path, fmu_dir, capsys, args, words):
    """Layer parameters with no layer in the study changed nothing (rpic run refuses them), a
    second --grid of one axis replaced the first, and a --set of an axis was dropped."""
    code = main(_sweep(tmp_path, fmu_dir, *TINY, *args))
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and all(w in err for w in words), err
    assert not (tmp_path / "out").exists()


def test_default_grid_and_step_parsing():
    steps = log_steps(1e-4, 2e-2, 13)
    assert len(steps) == 13 and steps[0] == 1e-4 and steps[-1] == 2e-2
    assert all(b / a == pytest.approx((2e-2 / 1e-4) ** (1 / 12), rel=0.01) for a, b in zip(steps, steps[1:]))
    assert Study().steps == steps and len(Study().runs()) == 4 * 2 * (1 + 13 * 8)
    assert parse_steps("1e-3, 2e-3") == (1e-3, 2e-3)
    with pytest.raises(StudyError, match="min < max"):
        parse_steps("1e-2:1e-3:5")


def test_an_in_process_sweep_from_the_command_line(tmp_path, fmu_dir, capsys):
    one = ["--phases", "1", "--verify", "0"]
    code = main(_sweep(tmp_path, fmu_dir, *TINY, *one, "--steps", "1e-2,2e-2", "--grid", "controller.gamma=20,50"))
    out = capsys.readouterr().out
    assert code == 0
    assert "gamma=20" in out and "gamma=50" in out and "6 runs (6 computed now" in out
    for name in ("runs.csv", "summary.md", "errors.png", "passivity.png", "phase.png", "wall_time.png"):
        assert (tmp_path / "out" / name).is_file()
    assert (tmp_path / "out" / "runs.parquet").is_file() == HAVE_PYARROW
    header = (tmp_path / "out" / "runs.csv").read_text().splitlines()[0].split(",")
    assert {"controller.gamma", "plant.ke", "controller.c", "x_err_max", "coupling_energy", "wall_time",
            "steps"} <= set(header)
    assert main(_sweep(tmp_path, fmu_dir, *TINY, *one, "--steps", "1e-2,2e-2", "--grid", "controller.gamma=20,50")) == 0
    assert "6 runs (0 computed now" in capsys.readouterr().out


def test_a_coupling_axis_and_the_layers_parameters():
    """--couplings is an axis; the layer's parameters (an axis, or --set layer.NAME) reach the
    groups that have a layer, and every group's reference is the zoh run."""
    from orchestrator.cli.main import build_parser
    from orchestrator.cli.sweep import study_from

    p = build_parser()
    st = study_from(p.parse_args(["sweep", "--couplings", "zoh,layer", "--set", "layer.inertia_bound=0.1",
                                  "--grid", "controller.gamma=20,50", "--cases", "rpic", "--algorithms", "jacobi",
                                  "--steps", "1e-3,2e-3", "--phases", "2"]))
    runs = st.runs()
    assert {r.scenario.coupling for r in runs if r.role == "reference"} == {"zoh"}
    layered = [r for r in runs if r.role == "grid" and r.scenario.coupling == "layer"]
    plain = [r for r in runs if r.role == "grid" and r.scenario.coupling == "zoh"]
    assert len(layered) == len(plain) == 2 * 2 * 2  # gamma x steps x phases
    assert all(dict(r.scenario.layer) == {"inertia_bound": 0.1} for r in layered)
    assert all(not r.scenario.layer for r in plain)
    st = study_from(p.parse_args(["sweep", "--couplings", "layer", "--grid", "layer.inertia_bound=0.1,0.3",
                                  "--cases", "rpic", "--algorithms", "jacobi", "--steps", "1e-3"]))
    assert sorted({r.scenario.layer["inertia_bound"] for r in st.runs() if r.role == "grid"}) == [0.1, 0.3]
    # a coupling without the layer is one group, not one per value of a layer axis (the summary
    # showed zoh twice, labelled with values its runs do not have; an outside README battery)
    st = study_from(p.parse_args(["sweep", "--couplings", "zoh,layer", "--grid", "layer.inertia_bound=0.1,0.3",
                                  "--grid", "controller.gamma=20,50", "--cases", "rpic", "--algorithms", "jacobi",
                                  "--steps", "1e-3"]))
    axes = [dict(ax) for _, _, ax in st.groups()]
    assert [a for a in axes if a["coupling"] == "zoh"] == [{"coupling": "zoh", "controller.gamma": g} for g in (20.0, 50.0)]
    assert len([a for a in axes if a["coupling"] == "layer"]) == 4
    from orchestrator.study.pipeline import _row

    layered = next(g for g in st.groups() if dict(g[2])["coupling"] == "layer")
    ref, grid = _row("k", st.reference(layered), {}), _row("k", st.at_step(layered, 1e-3, "grid")[0], {})
    assert "layer.inertia_bound" not in ref and ref["coupling"] == "zoh"  # the zoh run it is, no layer value
    assert grid["layer.inertia_bound"] == 0.1 and grid["coupling"] == "layer"


def test_a_study_files_layer_table_reaches_the_layers_groups(tmp_path):
    """A study file held [plant] and [controller] but no [layer], which --set and [grid] take."""
    from orchestrator.cli.main import build_parser
    from orchestrator.cli.sweep import study_from

    f = tmp_path / "study.toml"
    f.write_text('couplings = ["zoh", "layer"]\ncases = ["rpic"]\nalgorithms = ["jacobi"]\nsteps = [1e-3, 2e-3]\n'
                 'phases = 2\n[layer]\ninertia_bound = 0.05\n')

    def layers(*argv: str) -> dict:
        st = study_from(build_parser().parse_args(["sweep", "--study", str(f), *argv]))
        grid = [r for r in st.runs() if r.role == "grid"]
        assert all(not r.scenario.layer for r in grid if r.scenario.coupling == "zoh")
        return {r.scenario.layer["inertia_bound"] for r in grid if r.scenario.coupling == "layer"}

    assert layers() == {0.05}
    assert layers("--set", "layer.inertia_bound=0.2") == {0.2}  # the command line over the file
    assert layers("--couplings", "layer") == {0.05}
    # checked against the couplings the study runs: the command line's replace the file's
    for argv, words in [(["--couplings", "zoh,guard"], ["study file", "layer.inertia_bound", "(zoh, guard)"]),
                        (["--grid", "layer.inertia_bound=0.1,0.2"], ["layer.inertia_bound is both set"])]:
        with pytest.raises(StudyError) as e:
            study_from(build_parser().parse_args(["sweep", "--study", str(f), *argv]))
        assert all(w in str(e.value) for w in words), e.value
    f.write_text('[layer]\ninertia_bound = 0.05\n')  # no couplings: zoh only
    with pytest.raises(StudyError, match="add layer to --couplings"):
        load_study(f)
    assert load_study(f, ("layer",))["base"].layer == {"inertia_bound": 0.05}


def test_a_study_with_many_groups_draws_a_row_per_case(tmp_path, fmu_dir):
    """Ten groups (two cases x five gammas): every figure a row per case, the legend beside it,
    so that no legend buries its axes; eight or fewer keep the single row of today."""
    from types import SimpleNamespace

    from matplotlib.image import imread

    from orchestrator.study import plots

    few = [SimpleNamespace(case=c) for c in ("pic_exact", "rpic") for _ in range(4)]
    assert plots._rows(SimpleNamespace(groups=few)) == [few]
    many = few + [SimpleNamespace(case="pic_exact")]
    assert [[g.case for g in row] for row in plots._rows(SimpleNamespace(groups=many))] == [["pic_exact"] * 5,
                                                                                            ["rpic"] * 4]
    args = ["--stop", "0.1", "--cases", "pic_exact,rpic", "--algorithms", "jacobi", "--phases", "1", "--verify", "0",
            "--steps", "2e-2", "--grid", "controller.gamma=10,20,50,100,200"]
    assert main(_sweep(tmp_path, fmu_dir, *args)) == 0
    # (height, width) in pixels at 110 dpi; one row: errors 8 x 11 in, passivity 4.8 high, wall time 4.5
    size = {n: imread(tmp_path / "out" / n).shape[:2] for n in ("errors.png", "passivity.png", "wall_time.png")}
    assert size["errors.png"][1] > 1.5 * 11 * 110, size  # four panels a row
    assert size["passivity.png"][0] > 1.4 * 4.8 * 110 and size["wall_time.png"][0] > 1.3 * 4.5 * 110, size


def test_the_shared_reference_of_a_coupling_study_is_one_row_recorded_as_the_zoh_run_it_is(tmp_path, fmu_dir):
    args = ["--stop", "0.05", "--cases", "rpic", "--algorithms", "jacobi", "--phases", "1", "--verify", "0",
            "--steps", "2.5e-3,5e-3,1e-2", "--couplings", "zoh,guard"]
    assert main(_sweep(tmp_path, fmu_dir, *args)) == 0
    rows = list(csv.DictReader((tmp_path / "out" / "runs.csv").open()))
    refs = [r for r in rows if r["role"] == "reference"]
    assert len(refs) == 1 and refs[0]["coupling"] == "zoh" and refs[0]["plant.port_guard"] == "0.0"  # one row a run
    assert len({r["key"] for r in rows}) == len(rows)
    assert {r["coupling"] for r in rows if r["role"] == "grid"} == {"zoh", "guard"}
    # the reference's own error is estimated from the zoh group, and given to every group sharing it
    conv = list(csv.DictReader((tmp_path / "out" / "convergence.csv").open()))
    estimates = {r["coupling"]: float(r["reference_error_x_err_max"]) for r in conv}
    assert estimates["zoh"] > 0.0 and estimates["guard"] == estimates["zoh"]
    orders = {r["coupling"]: float(r["reference_order_x_err_max"]) for r in conv}
    assert 0.9 < orders["zoh"] < 1.2 and math.isnan(orders["guard"])  # the order is the zoh group's own
    summary = (tmp_path / "out" / "summary.md").read_text()
    assert summary.count(f"off by about {estimates['zoh']:.2g} m") == 2


def test_runs_csv_leaves_an_elements_parameter_blank_in_the_runs_that_do_not_use_it(tmp_path, fmu_dir):
    """zoh's rows showed the tank's default allowance, as if they had one (an outside battery):
    blank, as the layer's were already, and the tank's rows the value they ran with."""
    args = ["--stop", "0.05", "--cases", "rpic", "--algorithms", "jacobi", "--phases", "1", "--verify", "0",
            "--steps", "5e-3,1e-2", "--couplings", "zoh,tank", "--set", "controller.tank_allowance=0.02"]
    assert main(_sweep(tmp_path, fmu_dir, *args)) == 0
    rows = list(csv.DictReader((tmp_path / "out" / "runs.csv").open()))
    allowance = {(r["coupling"], r["controller.tank_allowance"]) for r in rows}
    assert allowance == {("zoh", ""), ("tank", "0.02")}, allowance
    assert {r["controller.gamma"] for r in rows} == {"50.0"}  # the others' defaults stay


def test_a_set_is_checked_against_the_studys_cases_not_the_default_one(tmp_path, fmu_dir, capsys):
    """controller.mode=2 with --cases rpic was refused as contradicting pic_exact, which the study
    does not run; with pic_exact among the cases it is refused, as it must be."""
    args = ["--stop", "0.05", "--algorithms", "jacobi", "--steps", "1e-2", "--phases", "1", "--verify", "0",
            "--set", "controller.mode=2"]
    assert main(_sweep(tmp_path, fmu_dir, "--cases", "rpic", *args)) == 0, capsys.readouterr().err
    capsys.readouterr()
    assert main(_sweep(tmp_path / "b", fmu_dir, "--cases", "rpic,pic_exact", *args)) == 2
    assert "contradicts case 'pic_exact'" in capsys.readouterr().err


def test_a_study_gives_each_coupling_the_element_parameters_it_uses():
    """The layer's and the tank's parameters in one study of zoh, layer and tank: each group gets
    what its coupling uses (an axis over the tank's allowance is the tank's groups' alone), and the
    shared zoh reference none of them. Before, the base had to be a coupling that takes them all."""
    from orchestrator.cli.main import build_parser
    from orchestrator.cli.sweep import study_from
    from orchestrator.study.grid import check_parameters

    args = build_parser().parse_args(["sweep", "--couplings", "zoh,layer,tank", "--cases", "pic_exact", "--algorithms",
                                      "jacobi", "--steps", "1e-3,2e-3", "--set", "layer.inertia_bound=0.2",
                                      "--grid", "controller.tank_allowance=0.01,0.03"])
    study = study_from(args)
    check_parameters(study)
    runs = {}
    for group in study.groups():
        assert study.reference(group).scenario.only_used() == study.reference(group).scenario
        ref = study.reference(group).scenario
        assert (ref.coupling, ref.controller, ref.layer) == ("zoh", {}, {})
        sc = study.at_step(group, 1e-3, "grid", (0.0,))[0].scenario
        runs.setdefault(sc.coupling, []).append((dict(sc.controller), dict(sc.layer)))
    assert runs == {"zoh": [({}, {})], "layer": [({}, {"inertia_bound": 0.2})],
                    "tank": [({"tank_allowance": 0.01}, {}), ({"tank_allowance": 0.03}, {})]}
