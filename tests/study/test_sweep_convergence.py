"""Convergence orders, errors against the reference, the passive-step bracket and the energy
the coupling injects."""
from __future__ import annotations

import math

import numpy as np
import pytest

from orchestrator.runs import analysis
from orchestrator.study import convergence as cv
from orchestrator.runs.scenario import Scenario
from orchestrator.study.grid import Study
from orchestrator.study.executors import InProcessExecutor
from orchestrator.study.pipeline import run_study
from orchestrator.study.store import RunStore
from conftest import read_reference

# the wall 5 m away is out of the 1 m reach: free space, a smooth trajectory
FREE = Scenario(stop=0.5, plant={"wall_point[1]": 5.0})


@pytest.fixture(scope="module")
def free_space(fmu_dir, tmp_path_factory):
    study = Study(steps=(1e-3, 2e-3, 4e-3, 8e-3), cases=("pic_exact",), base=FREE, phases=1, verify=0)
    return run_study(study, fmu_dir, tmp_path_factory.mktemp("free"), InProcessExecutor(), progress=False,
                     write_outputs=False)


def test_gauss_seidel_converges_with_order_one_in_free_space(free_space):
    g = find_group(free_space, "pic_exact", "gauss-seidel")
    fit = g.fits["x_err_max"]
    assert fit.asymptotic and fit.points == 4 and (fit.h_min, fit.h_max) == (1e-3, 8e-3)
    assert abs(fit.order - 1.0) <= 0.2, fit
    assert abs(g.fits["x_err_rms"].order - 1.0) <= 0.2
    assert all(r["peak_fe"] == 0.0 for r in g.rows)  # never touched the wall
    # Jacobi's tau lags one step: same order, a larger constant
    j = find_group(free_space, "pic_exact", "jacobi")
    assert abs(j.fits["x_err_max"].order - 1.0) <= 0.2
    assert all(rj["x_err_max"] > rg["x_err_max"] for rj, rg in zip(j.rows, g.rows))


def test_errors_are_taken_at_the_coarse_points():
    t_ref = np.arange(0, 401) * 0.0025
    ref = {"t": t_ref, "x[1]": t_ref**2, "x[2]": 0 * t_ref, "fe[1]": 0 * t_ref, "fe[2]": np.sin(t_ref)}
    t = np.arange(0, 101) * 0.01  # every 4th reference point
    run = {"t": t, "x[1]": t**2 + 0.5 * t, "x[2]": 0 * t, "fe[1]": 0 * t, "fe[2]": np.sin(t) - 1e-3}
    e = cv.trajectory_errors(run, ref)
    assert e["x_err_max"] == pytest.approx(0.5, rel=1e-12)
    assert e["x_err_rms"] == pytest.approx(math.sqrt(np.mean((0.5 * t) ** 2)), rel=1e-12)
    assert e["fe_err_max"] == pytest.approx(1e-3, rel=1e-9) and e["fe_err_rms"] == pytest.approx(1e-3, rel=1e-9)
    assert e[cv.ERROR_SPAN] == t[-1]
    # a reference that stopped early (at 0.4975 s) is compared up to there, never extrapolated:
    # the run's points up to 0.49 s
    short = {k: v[:200] for k, v in ref.items()}
    es = cv.trajectory_errors(run, short)
    within = t[t <= short["t"][-1]]
    assert es[cv.ERROR_SPAN] == within[-1] == pytest.approx(0.49)
    assert es["x_err_max"] == pytest.approx(0.5 * within[-1], rel=1e-12)
    assert es["x_err_rms"] == pytest.approx(math.sqrt(np.mean((0.5 * within) ** 2)), rel=1e-12)
    # and so is a run that stopped early, against a whole reference
    cut = {k: v[:31] for k, v in run.items()}
    ec = cv.trajectory_errors(cut, ref)
    assert ec[cv.ERROR_SPAN] == pytest.approx(0.3) and ec["x_err_max"] == pytest.approx(0.15, rel=1e-12)
    # nothing in common: no errors
    assert all(math.isnan(v) for v in cv.trajectory_errors(run, {k: v[:1] for k, v in ref.items()}).values())


def test_the_fit_finds_the_asymptotic_range_and_reports_it():
    h = np.array([1e-4, 2e-4, 4e-4, 8e-4, 1.6e-3, 3.2e-3])
    e = 3.0 * h**2
    e[-2:] = [e[-3] * 1.1, e[-3] * 1.05]  # pre-asymptotic: saturated at large h
    fit = cv.fit_order(h, e)
    assert fit.asymptotic and fit.order == pytest.approx(2.0, abs=1e-9)
    assert (fit.h_min, fit.h_max, fit.points) == (1e-4, 8e-4, 4)
    # no three consecutive steps agree: flagged, not passed off as an order
    assert not cv.fit_order([1e-3, 2e-3, 4e-3, 8e-3], [1.0, 8.0, 1.0, 8.0]).asymptotic
    assert math.isnan(cv.fit_order([1e-3], [1.0]).order)


def test_the_largest_passive_step_is_the_end_of_the_passive_prefix():
    steps = [1e-3, 2e-3, 4e-3, 8e-3]
    b = cv.passive_bracket(steps, [True, True, False, True])  # passive again at 8 ms: not trusted
    assert (b.largest, b.first_failing) == (2e-3, 4e-3)
    assert math.isnan(cv.passive_bracket(steps, [False] * 4).largest)
    assert math.isnan(cv.passive_bracket(steps, [True] * 4).first_failing)
    mid = cv.bisection_step(2e-3, 4e-3)
    assert mid == 0.00283 and cv.bisection_step(1e-3, 1.001e-3) is None


def test_refine_bisects_between_the_bracketing_grid_steps(fmu_dir, tmp_path):
    # R tolerance is 1e-3 J; with contact, Gauss-Seidel is passive at 1 ms and not at 4 ms
    study = Study(steps=(1e-3, 4e-3, 1.6e-2), cases=("pic_exact",), algorithms=("gauss-seidel",),
                  base=Scenario(stop=1.2, plant={"wall_point[1]": 0.52}), refine=2, phases=1, verify=0)
    out = run_study(study, fmu_dir, tmp_path, InProcessExecutor(), progress=False, write_outputs=False)
    g = out.groups[0]
    grid = cv.passive_bracket([r["step"] for r in g.rows if r["role"] == "grid"],
                              [r["passive"] for r in g.rows if r["role"] == "grid"])
    assert math.isfinite(grid.largest) and math.isfinite(grid.first_failing), "scenario must bracket"
    refined = [r for r in g.rows if r["role"] == "refine"]
    assert 1 <= len(refined) <= 2 and g.passive.refined
    assert grid.largest <= g.passive.largest < g.passive.first_failing <= grid.first_failing
    assert all(grid.largest < r["step"] < grid.first_failing for r in refined)
    assert g.passive.first_failing / g.passive.largest < grid.first_failing / grid.largest


def test_coupling_energy_is_the_zoh_residual_and_vanishes_with_h(run):
    sc = Scenario(stop=0.6, plant={"wall_point[1]": 0.52})
    e = {h: analysis.coupling_energy(run(Scenario(**{**sc.__dict__, "step": h}))) for h in (2e-3, 4e-3)}
    r = run(Scenario(**{**sc.__dict__, "step": 2e-3}))
    tau, qd = r.vector("tau"), r.vector("qd")
    by_hand = r["actuator_work"][-1] - sum(tau[k] @ qd[k] * (r.time[k + 1] - r.time[k]) for k in range(len(r.time) - 1))
    assert e[2e-3][0] == 0.0 and e[2e-3][-1] == pytest.approx(by_hand, rel=1e-9, abs=1e-15)
    assert 1.6 < e[4e-3][-1] / e[2e-3][-1] < 2.4  # first order in h


@pytest.mark.parametrize("order", [1.0, 2.0])
def test_the_reference_estimate_recovers_the_error_a_reference_hides(order):
    """Errors measured against a reference that errs like the runs, C (h^p - h_ref^p): the
    estimate finds C h_ref^p and p, where a fit of the measured errors alone overstates p."""
    steps, ref = [1e-4, 2e-4, 4e-4, 8e-4], 2.5e-5
    measured = [3.0 * (h ** order - ref ** order) for h in steps]
    est = cv.reference_estimate(steps, measured, ref)
    assert est.error == pytest.approx(3.0 * ref ** order, rel=1e-7)
    assert est.order == pytest.approx(order, rel=1e-7)
    assert cv.fit_order(steps, measured).order > order + 0.02  # what the table's fit says
    assert cv.reference_error(measured[0], steps[0], ref, order) == pytest.approx(3.0 * ref ** order, rel=1e-12)
    # nothing to estimate from
    assert math.isnan(cv.reference_estimate(steps[:1], measured[:1], ref).error)
    assert math.isnan(cv.reference_estimate(steps, [float("nan")] * 4, ref).error)
    assert math.isnan(cv.reference_estimate(steps, measured[::-1], ref).error)  # errors that grow as h shrinks
    assert math.isnan(cv.reference_error(measured[0], ref, steps[0], order))  # the reference is the coarser
    assert math.isnan(cv.reference_error(measured[0], steps[0], ref, 1e-18))  # (h / h_ref)^p rounds to 1


@pytest.mark.parametrize("order", [1.0, 2.0])
def test_the_reference_estimate_does_not_amplify_the_errors_noise_near_the_smallest_step(order):
    """E = e / ((h / h_ref)^p - 1) divides by a small number when h_ref is just below h, but e
    shrinks with it: errors off by 1 % (every sign pattern over four steps) move E by a few %,
    least for a reference close to the smallest step, most for a far one (the slope's error
    counts ln(h / h_ref) times)."""
    steps = np.array([1e-4, 2e-4, 4e-4, 8e-4])

    def worst(ratio: float) -> float:
        ref = steps[0] / ratio
        out = 0.0
        for signs in np.array(np.meshgrid(*[[-1.0, 1.0]] * 4)).T.reshape(-1, 4):
            measured = 3.0 * (steps ** order - ref ** order) * (1.0 + 0.01 * signs)
            est = cv.reference_estimate(list(steps), list(measured), ref)
            out = max(out, abs(est.error / (3.0 * ref ** order) - 1.0))
        return out

    near = [worst(r) for r in (1.001, 1.01, 1.1)]
    assert max(near) < 0.03
    assert max(near) < worst(4.0) < worst(100.0) < 0.07


@pytest.fixture(scope="module")
def to_the_impact(fmu_dir, tmp_path_factory):
    """The default scenario through the first impact, four steps, the default reference step."""
    study = Study(steps=(1e-4, 2e-4, 4e-4, 8e-4), cases=("pic_exact",), base=Scenario(stop=1.0), phases=1,
                  verify=0)
    out = tmp_path_factory.mktemp("impact")
    return run_study(study, fmu_dir, out, InProcessExecutor(), progress=False, write_outputs=False), RunStore(out / "runs")


@pytest.mark.parametrize("algorithm", ["gauss-seidel", "jacobi"])
def test_the_reference_estimate_is_the_reference_runs_distance_from_the_continuous_time_one(
        to_the_impact, algorithm):
    """The estimate, made from the study's own runs, against what the reference run really is off
    the independent continuous-time reference (tests/reference), at that reference's samples."""
    outcome, store = to_the_impact
    g = find_group(outcome, "pic_exact", algorithm)
    est = g.reference_errors["x_err_max"]
    ct = read_reference("pic_exact")
    keep = ct["t"] <= 1.0 + 1e-9
    true = cv.trajectory_errors({n: v[keep] for n, v in ct.items()}, store.trajectory(g.reference["key"]))
    assert est.error == pytest.approx(true["x_err_max"], rel=0.1), (est, true)
    assert abs(est.order - 1.0) < 0.05  # a zero-order hold's, once the reference's error is added back
    assert g.fits["x_err_max"].order > 1.08  # the fit of the measured errors alone


def find_group(outcome, case: str, algorithm: str, axes: tuple = ()):
    """The group of (case, algorithm, axes) in a study's outcome, or None."""
    return next((g for g in outcome.groups if g.group == (case, algorithm, tuple(axes))), None)


def test_a_stopped_run_counts_with_its_errors_up_to_where_it_stopped_and_not_with_its_verdict():
    def row(phase, status, x_err, until, max_R):
        return {"step": 1e-3, "phase": phase, "role": "grid", "status": status, "passive": status == "ok",
                "stop": 8.0, "max_R": max_R, "max_E": 0.02, "x_err_max": x_err, "x_err_rms": x_err,
                "fe_err_max": x_err, "fe_err_rms": x_err, cv.ERROR_SPAN: until, "coupling_energy": 0.0,
                "wall_time": 1.0}
    (st,) = cv.per_step([row(0.0, "ok", 1e-4, 8.0, 1e-4), row(0.5, "stopped", 3e-4, 5.63, 5.0)])
    assert st.worst("x_err_max") == 3e-4 and st.best("x_err_max") == 1e-4  # the stopped run's errors count
    assert math.isnan(st.worst("max_R")) and st.median("max_R") == 1e-4  # its max R does not
    assert not st.passive and st.passive_phases == 1
    assert st.errors_until == 5.63
    (whole,) = cv.per_step([row(0.0, "ok", 1e-4, 8.0, 1e-4)])
    assert math.isnan(whole.errors_until)  # compared to the stop: nothing to say
    # an error, a NaN run or a lost one has no errors to count
    (bad,) = cv.per_step([row(0.0, "ok", 1e-4, 8.0, 1e-4), row(0.5, "error", 3e-4, 5.63, 5.0)])
    assert math.isnan(bad.worst("x_err_max"))
