"""Our master against libcosim (libcosimpy from PyPI) on the same FMUs.

libcosim runs in a child process (orchestrator.libcosim_run.run_isolated): a failing FMU call
during its initialization aborts the whole process.
"""
from __future__ import annotations

import numpy as np
import pytest

from orchestrator.master.execution import Execution
from orchestrator.runs.analysis import coupling_energy
from orchestrator.interop.libcosim import NS_PER_S, EccoSettings, run_isolated
from orchestrator.runs.coupling import COUPLINGS
from orchestrator.master.algorithms import Jacobi
from orchestrator.master.timegrid import TimeGrid
from orchestrator.master.observers import TimeSeriesRecorder
from orchestrator.runs.runner import fmu_paths
from orchestrator.runs.scenario import CONTROLLER, LOOP, PLANT, Scenario
from orchestrator.master.simulator import Simulator

pytestmark = pytest.mark.external  # drives libcosim


class LibcosimTime(TimeGrid):
    """libcosim's time points: t_k = (t0 + k h) / 1e9 in integer nanoseconds. With them our Jacobi
    reproduces libcosim's fixed-step run bit for bit, which shows that the ulp-level differences
    of the plain Jacobi come from the representation of time alone."""

    def point(self, k: int) -> float:
        if 0 < self.steps <= k:
            return self.stop
        return (round(self.start * NS_PER_S) + k * round(self.step * NS_PER_S)) / NS_PER_S

SIGNALS = [f"{v}[{i}]" for v in ("q", "qd", "fe") for i in (1, 2)]
# with contact (first contact near 0.7 s), and a case away from the defaults
SCENARIOS = {
    "pic_exact": Scenario(case="pic_exact", stop=1.2, algorithm="jacobi"),
    "rpic_moved": Scenario(case="rpic", stop=1.0, algorithm="jacobi",
                           plant={"q0[1]": 0.05, "qd0[2]": 0.2, "wall_point[1]": 0.53},
                           controller={"gamma": 20.0, "valve": 1}),
}


def relative_error(a: np.ndarray, b: np.ndarray) -> float:
    """max |a - b| over the run, relative to b's range (1 if the signal is constant)."""
    rng = float(np.ptp(b)) or 1.0
    return float(np.max(np.abs(a - b))) / rng


@pytest.fixture(scope="module")
def libcosim(fmu_dir):
    cache: dict = {}

    def get(scenario: Scenario, **kw):
        key = (repr(scenario), repr(sorted(kw.items())))
        if key not in cache:
            cache[key] = run_isolated(scenario, fmu_dir, **kw)
        return cache[key]

    return get


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_jacobi_agrees_with_libcosim_fixed_step(name, run, libcosim):
    scenario = SCENARIOS[name]
    ours, theirs = run(scenario), libcosim(scenario)
    assert theirs.completed, theirs.error
    assert len(theirs.time) == len(ours.time) == round(scenario.stop / scenario.step) + 1
    np.testing.assert_allclose(theirs.time, ours.time, rtol=0, atol=1e-15)
    errors = {n: relative_error(theirs.columns[n], ours.columns[n]) for n in SIGNALS}
    assert max(errors.values()) <= 1e-9, errors
    if name == "pic_exact":
        assert np.abs(ours.vector("fe")).max() > 5.0  # the comparison includes the impact


def test_libcosim_time_representation_explains_the_rest(fmu_dir, libcosim):
    """libcosim hands the FMUs t_k = k h_ns / 1e9 and h_k = t_k+1 - t_k, which is off h by an
    ulp on some steps; our Jacobi given the same doubles reproduces it bit for bit."""
    scenario = SCENARIOS["pic_exact"]
    sims = {who: Simulator(p, who) for who, p in fmu_paths(fmu_dir, (PLANT, CONTROLLER)).items()}
    ex = Execution(scenario.step, 0.0, Jacobi())
    ex.grid = LibcosimTime(ex.grid.start, ex.grid.step)
    rec = TimeSeriesRecorder()
    ex.add_observer(rec)
    with ex:
        for who in (PLANT, CONTROLLER):
            ex.add_simulator(sims[who])
        for conn in LOOP:
            ex.connect(*conn)
        ex.initialize(scenario.parameters(), stop_time=scenario.stop)
        ex.run()
    theirs = libcosim(scenario)
    plant = rec.series(PLANT)
    for n in SIGNALS:
        np.testing.assert_array_equal(plant[:, sims[PLANT].output_index[n]], theirs.columns[n], err_msg=n)


def test_gauss_seidel_differs_from_libcosim_like_h(fmu_dir, run, libcosim):
    """Gauss-Seidel reads tau after the controller has seen q(t_k); libcosim's fixed step, like
    our Jacobi, one step later. The difference is O(h): it halves when h halves."""
    diffs = []
    for h in (4e-3, 2e-3, 1e-3):
        gs = run(Scenario(step=h, stop=1.2, algorithm="gauss-seidel"))
        lc = libcosim(Scenario(step=h, stop=1.2))
        diffs.append(float(np.max(np.abs(gs.vector("q") - lc.vector("q")))))
    ratios = [a / b for a, b in zip(diffs, diffs[1:])]
    assert all(1.8 < r < 2.2 for r in ratios), (diffs, ratios)
    assert 1e-5 < diffs[-1] < 2e-3  # a real difference, not round-off, and small


def test_exported_ssp_runs_in_libcosim_like_its_api(tmp_path, fmu_dir, libcosim):
    from orchestrator.interop.ssp import write_ssp

    scenario = SCENARIOS["rpic_moved"]
    path = write_ssp(scenario, fmu_dir, tmp_path / "loop.ssp")
    from_ssp = run_isolated(scenario, ssp=path)
    from_api = libcosim(scenario)
    assert from_ssp.completed, from_ssp.error
    for n in from_api.columns:
        np.testing.assert_array_equal(from_ssp.columns[n], from_api.columns[n], err_msg=n)


def test_ecco_with_a_power_bond_per_joint(run, libcosim):
    """ECCO adapts its step to the bonds' power residual (it shrinks at the impact); it records its step sizes and residuals, and injects less coupling energy than the
    fixed 1 ms step at a fraction of the steps."""
    stop = 1.5
    e = libcosim(Scenario(stop=stop), algorithm="ecco", ecco=EccoSettings())
    assert e.completed, e.error
    h = e.step_sizes
    assert e.time[-1] >= stop and len(h) == len(e.time) - 1
    assert h.min() < 1e-3 < h.max() and h.max() <= 1e-2 + 1e-12
    i_contact = int(np.argmax(np.abs(e.columns["fe[1]"]) > 0))
    assert 0.6 < e.time[i_contact] < 0.8
    assert h[i_contact: i_contact + 3].min() < 0.5 * h[i_contact - 3: i_contact].max()  # shrinks at the impact
    residual = e.power_residual()
    assert residual.shape == (len(e.time), 2) and np.all(np.isfinite(residual))
    ours = run(Scenario(stop=stop, algorithm="jacobi"))
    ec = coupling_energy(e)[-1]
    oc = coupling_energy(ours)[-1]
    assert abs(ec) < abs(oc) and len(h) < len(ours.time) - 1
    x_ecco = np.interp(ours.time, e.time, e.columns["x[1]"])
    assert np.max(np.abs(x_ecco - ours.columns["x[1]"])) < 2e-3  # the same motion


@pytest.mark.parametrize("coupling", [c for c in COUPLINGS if c != "zoh"])
def test_exported_package_with_a_coupling_element_runs_in_libcosim_like_our_jacobi(tmp_path, fmu_dir, run, coupling):
    """Each coupling is FMU parameters and connections only: libcosim runs the exported package
    (three FMUs for the layer) and agrees with our Jacobi to 1e-9, the impact included."""
    from orchestrator.interop.ssp import write_ssp

    scenario = Scenario(case="pic_exact", stop=1.2, step=4e-3, algorithm="jacobi", coupling=coupling)
    path = write_ssp(scenario, fmu_dir, tmp_path / "loop.ssp")
    theirs, ours = run_isolated(scenario, ssp=path), run(scenario)
    assert theirs.completed, theirs.error
    assert len(theirs.time) == len(ours.time)
    names = SIGNALS + ["S", "actuator_work"] + [n for n in ours.columns if n.startswith("layer.")]
    errors = {n: relative_error(theirs.columns[n], ours.columns[n]) for n in names}
    assert max(errors.values()) <= 1e-9, errors
    assert np.abs(ours.vector("fe")).max() > 5.0
