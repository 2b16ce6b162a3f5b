"""The reference trajectories can be rebuilt: make_reference.py, run afresh, reproduces the
stored CSVs (the first 1.5 s, through the first impact, in the normal suite; all 8 s and the
summary figures of scenario.json in the slow one).

Tolerance. The program integrates at rtol 1e-11 and its samples are printed to 12 significant
digits; rebuilt here, it agrees with the stored files to about 1e-9 of each column's scale
(the largest magnitude in the column; 2.4e-9 at most, on fe after the impact). A test at 1e-7 of
the column's scale (plus 1e-12 in SI units, the print resolution of values of order one, for
columns that are zero up to round-off such as xdot[2] of the straight push) leaves room for
another libm or scipy's step control, and is still far below what any mistake in the model
moves: a wrong term of M, C, the wall or the valve shifts these trajectories by 1e-4 or more.
"""
import ast
import csv
import json
import subprocess
import sys

import numpy as np
import pytest

from conftest import REFERENCE_DIR

PROGRAM = REFERENCE_DIR / "make_reference.py"
CASES = ("pic_exact", "pic_mass1.8", "rpic")
REL_TO_SCALE, FLOOR = 1e-7, 1e-12

# Runs the program's main() and reports which modules of the project got imported.
_RUNNER = """
import runpy, sys, json
sys.argv = [sys.argv[1]] + sys.argv[2:]
try:
    runpy.run_path(sys.argv[0], run_name="__main__")
except SystemExit as e:
    if e.code:
        raise
project = sorted(m for m in sys.modules if m.split(".")[0] in ("plant", "controller", "orchestrator", "fmus"))
print(json.dumps(project))
"""


def read(path):
    with open(path) as fh:
        rows = list(csv.reader(fh))
    return rows[0], np.array(rows[1:], dtype=float)


def rebuild(out, *args):
    pytest.importorskip("scipy", reason="make_reference.py integrates with scipy's solve_ivp")
    done = subprocess.run([sys.executable, "-c", _RUNNER, str(PROGRAM), "--out", str(out), *args],
                          capture_output=True, text=True, timeout=600, cwd=out)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout.strip().splitlines()[-1]) == [], "the reference must not import the project"


def assert_reproduces(head, new, stored):
    assert len(new) == len(stored)
    assert (new[:, 0] == stored[:, 0]).all()  # the same grid, to the printed digit
    for i, name in enumerate(head[1:], start=1):
        scale = np.abs(stored[:, i]).max()
        err = np.abs(new[:, i] - stored[:, i]).max()
        assert err <= REL_TO_SCALE * scale + FLOOR, f"{name}: off by {err:.3g} (scale {scale:.3g})"


def test_the_program_is_independent_of_the_project():
    """No import of plant, controller, orchestrator or fmus anywhere in its source."""
    tree = ast.parse(PROGRAM.read_text())
    imported = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    imported |= {n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    assert not imported & {"plant", "controller", "orchestrator", "fmus"}
    assert imported <= {"__future__", "argparse", "json", "math", "sys", "dataclasses", "pathlib", "numpy", "scipy"}


@pytest.fixture(scope="module")
def first_impact(tmp_path_factory):
    out = tmp_path_factory.mktemp("reference")
    rebuild(out, "--stop", "1.5")
    return out


@pytest.mark.parametrize("case", CASES)
def test_rebuilds_the_stored_trajectories_through_the_first_impact(first_impact, case):
    head, new = read(first_impact / f"{case}.csv")
    stored_head, stored = read(REFERENCE_DIR / f"{case}.csv")
    assert head == stored_head
    stored = stored[: len(new)]
    assert new[-1, 0] == 1.5 and np.hypot(new[:, 9], new[:, 10]).max() > 5.0  # the impact is in
    assert_reproduces(head, new, stored)


@pytest.mark.slow
def test_rebuilds_all_8_s_and_the_summary_of_scenario_json(tmp_path):
    rebuild(tmp_path, "--sample", "0.001", "--summary", str(tmp_path / "summary.json"))
    stored_summary = json.loads((REFERENCE_DIR / "scenario.json").read_text())["summary"]
    new_summary = json.loads((tmp_path / "summary.json").read_text())
    for case in CASES:
        head, new = read(tmp_path / f"{case}.csv")
        _, stored = read(REFERENCE_DIR / f"{case}.csv")
        assert len(new) == 8001
        assert_reproduces(head, new[::5], stored)  # the stored files keep every fifth 1 ms sample
        got, want = new_summary[case], stored_summary[case]
        assert got["first_contact_s"] == pytest.approx(want["first_contact_s"], abs=1e-12)
        for key in ("peak_fe_N_on_1ms_grid", "final_fe_N", "max_E_J", "max_E17_J", "max_wall_work_J"):
            assert got[key] == pytest.approx(want[key], rel=1e-7), key
        assert got["min_S_J"] == pytest.approx(want["min_S_J"], rel=1e-6)  # S has decayed to ~1e-18 J
        assert got["max_R_J"] == pytest.approx(want["max_R_J"], abs=1e-9)  # round-off for the exact cases


def test_the_reference_keeps_its_books_through_contact_onset_and_release(tmp_path):
    """An audit of the model, not of the files: in continuous time the exact-model loop is
    lossless in the sense of Eq. (13) (PIC) and Eq. (19) (RPIC), so R = E + S - (E0 + S0) +
    wall_work stays 0, and KE - KE0 = actuator_work - wall_work, through an onset and a release
    (the stored cases never leave the wall): the arm thrown at a lightly damped wall, V = 0."""
    scenario = json.loads((REFERENCE_DIR / "scenario.json").read_text())
    scenario["plant"].update(de=20.0, qd0=[0.0, -2.0])  # xdot(0) = (1, 0) m/s, into the wall
    scenario["controller_common"]["V"] = [0.0, 0.0]
    (tmp_path / "bounce.json").write_text(json.dumps(scenario))
    rebuild(tmp_path, "--scenario", str(tmp_path / "bounce.json"), "--stop", "1", "--sample", "0.001",
            "--case", "pic_exact", "--case", "rpic")
    for case, energy in (("pic_exact", "E"), ("rpic", "E17")):
        head, data = read(tmp_path / f"{case}.csv")
        c = {name: data[:, i] for i, name in enumerate(head)}
        touching = np.diff((np.hypot(c["fe[1]"], c["fe[2]"]) > 0).astype(int))
        assert (touching == 1).sum() >= 1 and (touching == -1).sum() >= 1, case  # onset and release
        ledger = c["kinetic_energy"] - c["kinetic_energy"][0] - c["actuator_work"] + c["wall_work"]
        assert np.abs(ledger).max() < 1e-10, case
        R = c[energy] + c["S"] - (c[energy][0] + c["S"][0]) + c["wall_work"]
        assert np.abs(R).max() < 1e-10, case
        assert c["wall_work"].max() > 1e-3, case
