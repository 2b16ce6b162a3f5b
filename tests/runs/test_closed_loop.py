"""The closed loop through the master: the paper's claims, the energy ledger, Eq. (3) in free
space, convergence to the continuous-time reference, and the semantics of both algorithms."""
import math

import numpy as np
import pytest

from controller import law
from controller.params import ControllerParams
from orchestrator.runs import analysis
from orchestrator.runs.scenario import PAPER_CASES, Scenario

from conftest import REFERENCE_DIR, read_reference

BOUND = 0.02  # E0 + S0 of the default scenario
MARGIN = 1e-4  # J: what each energy claim must clear


def default(case, **kw):
    return Scenario(case=case, **kw)


@pytest.mark.parametrize("case", PAPER_CASES)
def test_plant_energy_balance_below_1e_9_joule(run, case):
    r = run(default(case))
    ke = r["kinetic_energy"]
    balance = ke - ke[0] - r["actuator_work"] + r["wall_work"]
    assert np.abs(balance).max() < 1e-9
    assert r["wall_work"].max() > 1e-3  # the run did press on the wall


def test_pic_exact_keeps_E_below_E0_plus_S0(run):
    s = analysis.summarize(run(default("pic_exact")))
    assert s.E0_plus_S0 == pytest.approx(BOUND)
    assert s.max_E <= BOUND - MARGIN
    assert s.final_fe <= 1.0 and s.passive


def test_pic_with_mass_error_exceeds_E0_plus_S0(run):
    s = analysis.summarize(run(default("pic_mass1.8")))
    assert s.max_E >= BOUND + MARGIN
    assert s.max_R > analysis.R_TOLERANCE_FRACTION * BOUND and not s.passive


def test_rpic_keeps_E17_below_E0_plus_S0(run):
    s = analysis.summarize(run(default("rpic")))
    assert s.max_E17 <= BOUND - MARGIN and s.max_E == s.max_E17
    assert s.final_fe <= 1.0 and s.passive
    assert s.min_margin > 0.0  # M - J^T Md J stays positive definite: E_m >= 0


def test_ic_is_not_passive_and_stops_cleanly_at_the_singular_pose(run):
    r = run(default("ic"))
    s = analysis.summarize(r)
    assert not r.completed and "near-singular" in r.error and "stopped at t =" in r.error
    assert 1.0 < r.stopped_at < 8.0 and len(r.time) == r.steps + 1
    assert not s.passive and s.min_S < 0.0
    assert all(np.isfinite(r[n]).all() for n in r.columns)


def test_f_m_is_identically_zero_for_exact_pic(run):
    s = analysis.series(run(default("pic_exact")))
    assert np.abs(s.f_m).max() < 1e-9
    s18 = analysis.series(run(default("pic_mass1.8")))
    assert np.abs(s18.f_m).max() > 1.0


def free_space(**kw):
    return Scenario(case="pic_exact", plant={"wall_point[1]": 5.0}, stop=1.0, **kw)


def integrate_eq3(t, x0, v0, x_d, md=1.0, dd=10.0, kd=25.0):
    """Md xdd + Dd xdot + Kd (x - x_d(t)) = 0 by RK4 on the recorded grid, x_d linear in between."""
    x, v = np.array(x0, float), np.array(v0, float)
    out = [x.copy()]
    for k in range(len(t) - 1):
        h = t[k + 1] - t[k]

        def xd(s):
            return x_d[k] + (x_d[k + 1] - x_d[k]) * s / h

        def f(s, x, v):
            return v, -(dd * v + kd * (x - xd(s))) / md

        k1 = f(0, x, v)
        k2 = f(h / 2, x + h / 2 * k1[0], v + h / 2 * k1[1])
        k3 = f(h / 2, x + h / 2 * k2[0], v + h / 2 * k2[1])
        k4 = f(h, x + h * k3[0], v + h * k3[1])
        x = x + h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        v = v + h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        out.append(x.copy())
    return np.array(out)


def test_exact_pic_in_free_space_follows_eq3_at_small_h(run):
    errors = []
    for h in (1e-3, 1e-4):
        r = run(free_space(step=h))
        x = r.vector("x")
        ref = integrate_eq3(r.time, x[0], r.vector("xdot")[0], r.vector("x_d"))
        errors.append(np.abs(x - ref).max())
    travel = np.abs(x - x[0]).max()
    assert travel > 0.01  # the centre moved the arm
    assert errors[1] < 1e-4 * travel
    assert errors[1] < errors[0] / 5  # the error is the sampling of the loop: it falls with h


def test_gauss_seidel_reads_tau_from_the_current_measurement(run):
    r = run(free_space(step=1e-3))
    prm = ControllerParams.from_values(r.parameters["controller"])
    for k in (0, 1, 250, 999):
        o = law.evaluate(prm, tuple(r.vector("q")[k]), tuple(r.vector("qd")[k]), tuple(r.vector("fe")[k]),
                         (r["x_d[1]"][k], r["x_d[2]"][k], r["S"][k]))
        assert o.tau == pytest.approx(tuple(r.vector("tau")[k]), rel=1e-12, abs=1e-12)


def test_jacobi_tau_lags_the_measurement_by_one_step(run):
    r = run(free_space(step=1e-3, algorithm="jacobi"))
    prm = ControllerParams.from_values(r.parameters["controller"])
    for k in (1, 250, 999):
        o = law.evaluate(prm, tuple(r.vector("q")[k - 1]), tuple(r.vector("qd")[k - 1]),
                         tuple(r.vector("fe")[k - 1]), (r["x_d[1]"][k], r["x_d[2]"][k], r["S"][k]))
        assert o.tau == pytest.approx(tuple(r.vector("tau")[k]), rel=1e-12, abs=1e-12)


def test_time_is_an_integer_count_that_lands_on_the_stop_time(run):
    r = run(Scenario(case="rpic", step=3e-4, stop=0.1))
    assert r.time[-1] == 0.1 and len(r.time) == math.ceil(0.1 / 3e-4) + 1
    assert np.allclose(np.diff(r.time[:-1]), 3e-4, rtol=0, atol=1e-15)


def sample(r, t, name):
    return np.interp(t, r.time, r[name])


@pytest.mark.parametrize("algorithm", ["gauss-seidel", "jacobi"])
def test_converges_to_a_fine_step_result_as_h_shrinks(run, algorithm):
    stop = 1.5  # through the first impact
    fine = run(Scenario(case="pic_exact", step=1.25e-4, stop=stop, algorithm=algorithm))
    errs = []
    for h in (4e-3, 2e-3, 1e-3, 5e-4):
        r = run(Scenario(case="pic_exact", step=h, stop=stop, algorithm=algorithm))
        errs.append(max(np.abs(r[n] - sample(fine, r.time, n)).max() for n in ("x[1]", "x[2]")))
    assert all(b < a for a, b in zip(errs, errs[1:]))
    order = np.polyfit(np.log([4e-3, 2e-3, 1e-3, 5e-4]), np.log(errs), 1)[0]
    assert 0.7 < order < 1.5  # first order in h, as zero-order hold coupling is


@pytest.mark.parametrize("case", PAPER_CASES)
def test_approaches_the_continuous_time_reference(run, case):
    ref = read_reference(case)
    errs = []
    for h in (2e-3, 1e-3, 2.5e-4):
        r = run(Scenario(case=case, step=h))
        t = r.time[::max(1, int(round(5e-3 / h)))]
        errs.append(max(np.abs(np.interp(t, ref["t"], ref[n]) - sample(r, t, n)).max() for n in ("x[1]", "x[2]")))
    assert errs[2] < errs[1] < errs[0]
    assert errs[2] < 1e-3  # m
    s = analysis.summarize(run(Scenario(case=case, step=2.5e-4)))
    summary = __import__("json").loads((REFERENCE_DIR / "scenario.json").read_text())["summary"][case]
    assert s.final_fe == pytest.approx(summary["final_fe_N"], abs=2e-3)
    assert s.first_contact == pytest.approx(summary["first_contact_s"], abs=2e-3)
    key = "max_E17_J" if case == "rpic" else "max_E_J"
    assert s.max_E == pytest.approx(summary[key], abs=5e-5)


@pytest.mark.parametrize("case,expected", [("pic_exact", 0.0196), ("pic_mass1.8", 0.0213), ("rpic", 0.0198)])
def test_saturating_valve_scenario_of_notes_3(run, case, expected):
    """NOTES 3's clearer contrast: saturating valve, V = (0.3, 0) m/s, gamma = 5 1/s."""
    s = analysis.summarize(run(Scenario(case=case, step=2.5e-4,
                                        controller={"valve": 1, "V[1]": 0.3, "gamma": 5.0})))
    assert s.max_E == pytest.approx(expected, abs=2e-4)
    assert (s.max_E > BOUND) == (case == "pic_mass1.8")
