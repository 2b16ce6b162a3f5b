"""plant/arm.py and controller/impedance.py given arrays (one entry per instant, as the
analysis calls them) give, point by point, what they give on floats; and the analysis built on
them."""
import dataclasses
import numpy as np
import pytest

from controller import impedance
from orchestrator.runs import analysis
from plant import arm
from plant.params import ArmParams

P = ArmParams(m1=4.0, m2=6.0, I1=0.2, I2=0.4, l1=0.2, l2=0.3, L1=0.45, L2=0.55)
RNG = np.random.default_rng(7)
N = 200
Q = (RNG.uniform(-3, 3, N), RNG.uniform(0.2, 2.9, N))
QD = (RNG.uniform(-4, 4, N), RNG.uniform(-4, 4, N))
TAU = (RNG.uniform(-20, 20, N), RNG.uniform(-20, 20, N))
FE = (RNG.uniform(-30, 30, N), RNG.uniform(-30, 30, N))


def at(values, k):
    """Entry k of a tuple of arrays (scalars stay as they are)."""
    return tuple(float(np.broadcast_to(v, (N,))[k]) for v in values)


def close(array_result, float_results):
    got = np.array([at(array_result, k) for k in range(N)])
    want = np.array(float_results, dtype=float)
    np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-13)


CASES = {
    "mass_matrix": (lambda m: m.mass_matrix(P, Q[1]), lambda k: arm.mass_matrix(P, Q[1][k])),
    "coriolis_matrix": (lambda m: m.coriolis_matrix(P, Q[1], *QD),
                        lambda k: arm.coriolis_matrix(P, Q[1][k], QD[0][k], QD[1][k])),
    "jacobian": (lambda m: m.jacobian(P, *Q), lambda k: arm.jacobian(P, Q[0][k], Q[1][k])),
    "jacobian_dot": (lambda m: m.jacobian_dot(P, *Q, *QD),
                     lambda k: arm.jacobian_dot(P, Q[0][k], Q[1][k], QD[0][k], QD[1][k])),
    "forward_kinematics": (lambda m: m.forward_kinematics(P, *Q), lambda k: arm.forward_kinematics(P, Q[0][k], Q[1][k])),
    "forward_dynamics": (lambda m: m.forward_dynamics(P, Q, QD, TAU, FE),
                         lambda k: arm.forward_dynamics(P, at(Q, k), at(QD, k), at(TAU, k), at(FE, k))),
}


@pytest.mark.parametrize("name", list(CASES))
def test_arm_on_arrays_is_arm_on_floats(name):
    on_array, on_float = CASES[name]
    close(on_array(arm), [on_float(k) for k in range(N)])


def test_impedance_estimates_on_arrays_are_the_float_ones():
    imp = impedance
    m, c = imp.rpic_model_estimate(P, Q, QD, 2.5)
    close(m + c, [sum(impedance.rpic_model_estimate(P, at(Q, k), at(QD, k), 2.5), ()) for k in range(N)])
    m, c = imp.scaled_model_estimate(P.scaled(1.8), Q, QD)
    close(m + c, [sum(impedance.scaled_model_estimate(P.scaled(1.8), at(Q, k), at(QD, k)), ()) for k in range(N)])


def test_floats_stay_floats():
    """On floats the arm model never touches numpy (the controller calls it every step)."""
    assert all(type(v) is float for v in arm.mass_matrix(P, 0.7) + arm.jacobian_dot(P, 0.1, 0.7, 0.3, -0.2))


def test_series_marks_points_it_cannot_evaluate(run):
    """f_m at a non-finite state is NaN, the other points keep their values."""
    from orchestrator.runs.scenario import Scenario

    r = run(Scenario(case="pic_mass1.8", stop=0.5, step=1e-3))
    good = analysis.series(r)
    columns = dict(r.columns)
    columns["qd[2]"] = columns["qd[2]"].copy()
    columns["qd[2]"][10] = np.nan
    bad = analysis.series(dataclasses.replace(r, columns=columns))
    assert np.isnan(bad.f_m[10]).all() and np.isfinite(good.f_m).all()
    keep = np.arange(len(r.time)) != 10
    np.testing.assert_array_equal(bad.f_m[keep], good.f_m[keep])
    assert np.abs(good.f_m).max() > 0.0  # a wrong model estimate leaves a model-error force
