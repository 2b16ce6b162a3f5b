"""A small mutation check: six plausible mistakes, applied one at a time to a copy of the
source tree, must each make the named tests of their own layer fail (tests/mutation/README.md).

Each mutant runs in a subprocess on a temporary copy of plant/, controller/, fmus/,
orchestrator/, tests/ and pyproject.toml, with PYTHONPATH pointing at the copy, running only
the tests named in its row. The unmutated copy must pass those same tests, so a failure is
the mutation's doing. A row whose old text is not found exactly once fails loudly (here and in
the fast test below): the check can never pass vacuously. When a refactoring moves a target
line, update its old and new text in MUTATIONS, nothing else.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
TREE = ("plant", "controller", "fmus", "orchestrator", "tests", "pyproject.toml")


@dataclass(frozen=True)
class Mutation:
    name: str
    file: str  # relative to the project root
    old: str  # must occur exactly once in file
    new: str
    tests: tuple[str, ...]  # pytest node ids (file::function): each must fail


MUTATIONS = (
    Mutation("mass-matrix-I1-for-I2", "plant/arm.py",
             "m22 = p.m2 * p.l2 * p.l2 + p.I2", "m22 = p.m2 * p.l2 * p.l2 + p.I1",
             ("tests/physics/test_arm.py::test_mass_matrix_of_the_asymmetric_arm_by_hand",
              "tests/physics/test_arm.py::test_mass_matrix_is_the_hessian_of_the_links_kinetic_energy",
              "tests/physics/test_arm.py::test_kinetic_energy_is_that_of_the_links",
              "tests/physics/test_arm.py::test_forward_dynamics_solves_the_euler_lagrange_equations")),
    Mutation("wall-power-wrong-velocity", "plant/integrator.py",
             "pw = -(vx * fx + vy * fy)", "pw = -(vx * fx + vx * fy)",
             ("tests/physics/test_arm.py::test_integrator_rhs_is_the_independent_model_in_each_contact_mode",
              "tests/physics/test_arm.py::test_integrator_rhs_matches_the_generic_model",
              "tests/physics/test_arm.py::test_work_ledger_through_contact_onset_and_release")),
    Mutation("compiled-centripetal-sign", "plant/integrator.c",
             "double r2 = g2 + h * w1 * w1;", "double r2 = g2 - h * w1 * w1;",
             ("tests/physics/test_compiled_integrator.py::test_single_steps_are_the_python_integrators_bit_for_bit",
              "tests/physics/test_compiled_integrator.py::test_runs_stay_the_python_integrators_bit_for_bit")),
    Mutation("compiled-layer-stale-sums", "controller/passivity_layer.c",
             "        A = s[S_A_PREV];", "        A = s[S_A];",
             ("tests/physics/test_compiled_layer.py::test_the_compiled_kernel_is_the_python_kernel_bit_for_bit",)),
    Mutation("shared-estimate-of-the-model", "controller/law.py",
             "    return scaled_model_estimate(params.estimate, kin.q, kin.qd)",
             "    return scaled_model_estimate(params.model, kin.q, kin.qd)",
             ("tests/fmu/test_coupling_tank.py::test_the_estimate_the_slave_shares_gives_the_same_doubles",)),
    Mutation("f_m-coriolis-sign", "orchestrator/runs/analysis.py",
             "mt[0] + ct[0], mt[1] + ct[1]", "mt[0] - ct[0], mt[1] - ct[1]",
             ("tests/runs/test_eq16_along_a_run.py::test_f_m_is_the_residual_of_eq3_point_by_point",)),
    Mutation("storage-rate-without-alpha", "controller/centre.py",
             "P + a * z", "P + z",
             ("tests/physics/test_controller.py::test_centre_rates_by_hand_where_alpha_is_not_one",
              "tests/physics/test_controller.py::test_centre_advance_integrates_the_hand_rates")),
    Mutation("time-accumulated", "orchestrator/master/execution.py",
             "t_next = self.grid.point(k)", "t_next = t + self.step_size",
             ("tests/master/test_time_points.py::test_execution_time_points_are_t0_plus_k_h_exactly",)),
)
ALL_TESTS = tuple(dict.fromkeys(t for m in MUTATIONS for t in m.tests))


def occurrences(m: Mutation, root: Path = ROOT) -> int:
    return (root / m.file).read_text().count(m.old)


def copy_tree(dst: Path) -> Path:
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", ".pytest_cache")
    for name in TREE:
        src = ROOT / name
        if src.is_dir():
            shutil.copytree(src, dst / name, ignore=ignore)
        else:
            shutil.copy2(src, dst / name)
    return dst


def mutate(root: Path, m: Mutation) -> None:
    path = root / m.file
    text = path.read_text()
    n = text.count(m.old)
    if n != 1:
        pytest.fail(f"mutation {m.name}: {m.old!r} occurs {n} times in {m.file} (expected once); "
                    f"update its row in tests/mutation/test_mutations.py", pytrace=False)
    path.write_text(text.replace(m.old, m.new))


def environment(root: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTEST_ADDOPTS", "PYTHONPATH")}
    env["PYTHONPATH"] = str(root)
    env["PYTHONDONTWRITEBYTECODE"] = "1"
    return env


def outcomes(root: Path, tests: tuple[str, ...]) -> tuple[int, dict[str, list[str]], str]:
    """Run the named tests in the copy: (exit code, node id -> outcome of each of its cases, log)."""
    report = root / "report.xml"
    done = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "--junitxml", str(report),
                           *tests], cwd=root, env=environment(root), capture_output=True, text=True, timeout=900)
    found: dict[str, list[str]] = {t: [] for t in tests}
    if report.exists():
        for case in ET.parse(report).getroot().iter("testcase"):
            module = case.get("classname", "").replace(".", "/") + ".py"
            node = f"{module}::{case.get('name', '').split('[')[0]}"
            if node in found:
                kinds = [child.tag for child in case if child.tag in ("failure", "error", "skipped")]
                found[node].append(kinds[0] if kinds else "passed")
    return done.returncode, found, done.stdout[-4000:] + done.stderr[-2000:]


def test_every_mutation_target_is_found_exactly_once():
    """Fast, in the normal suite: a refactoring that moves a target line is told at once."""
    for m in MUTATIONS:
        assert occurrences(m) == 1, f"{m.name}: {m.old!r} not found exactly once in {m.file}; update MUTATIONS"
        for t in m.tests:
            path, _, func = t.partition("::")
            assert f"def {func}(" in (ROOT / path).read_text(), f"{m.name}: no test {t}"


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    """The unmutated copy and each mutant, run two at a time (one per core)."""
    def one(m: Mutation | None):
        root = copy_tree(tmp_path_factory.mktemp(m.name if m else "unmutated"))
        if m is not None:
            mutate(root, m)
        return outcomes(root, m.tests if m else ALL_TESTS)

    with ThreadPoolExecutor(max_workers=2) as pool:
        futures = {m.name if m else None: pool.submit(one, m) for m in (None, *MUTATIONS)}
        return {k: f.result() for k, f in futures.items()}


def test_the_unmutated_copy_passes_the_named_tests_and_imports_itself(results, tmp_path):
    code, found, log = results[None]
    assert code == 0, log
    for node, cases in found.items():
        assert cases and set(cases) == {"passed"}, f"{node}: {cases}\n{log}"
    root = copy_tree(tmp_path / "probe")
    probe = subprocess.run([sys.executable, "-c", "import plant, controller, orchestrator, fmus; "
                            "print('\\n'.join(m.__file__ for m in (plant, controller, orchestrator, fmus)))"],
                           cwd=tmp_path, env=environment(root), capture_output=True, text=True, check=True)
    assert all(line.startswith(str(root)) for line in probe.stdout.split()), probe.stdout


@pytest.mark.parametrize("m", MUTATIONS, ids=[m.name for m in MUTATIONS])
def test_each_mutation_fails_the_tests_of_its_layer(results, m):
    code, found, log = results[m.name]
    assert code == 1, f"pytest exited {code} (1 means: tests ran and some failed)\n{log}"
    survivors = [node for node, cases in found.items() if "failure" not in cases]
    assert not survivors, f"{m.name} survives {survivors}\n{log}"
