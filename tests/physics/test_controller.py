"""The control law (Eq. 14 and its RPIC closed form), the valve (Eqs. 8-12) and the centre."""
import math
import random

import numpy as np
import pytest

from controller import centre, law
from controller.impedance import (SingularJacobianError, impedance_torque, kinematics, rpic_model_estimate,
                                  rpic_torque, scaled_model_estimate)
from controller.params import C_MIN, ControllerParams, Mode, Valve
from controller.valve import alpha_eq12, alpha_saturating, z_value
from plant import arm
from plant.params import ArmParams

P = ArmParams()
RNG = random.Random(11)


def random_state():
    q = (RNG.uniform(-math.pi, math.pi), RNG.choice([-1, 1]) * RNG.uniform(0.2, math.pi - 0.2))
    qd = (RNG.uniform(-2, 2), RNG.uniform(-2, 2))
    fe = (RNG.uniform(-20, 20), RNG.uniform(-20, 20))
    x_d = (RNG.uniform(-1, 1), RNG.uniform(-1, 1))
    return q, qd, fe, x_d


@pytest.mark.parametrize("md", [1.0, 0.3, 2.5])
def test_eq14_with_rpic_estimate_is_the_pd_law_notes_2_1(md):
    """Eq. (14) with M_hat = J^T Md J, C_hat = J^T Md Jdot equals -J^T (Dd xdot + Kd (x - x_d)):
    the f_e terms cancel, so the printed Eq. (20)'s -J^T f_e is a misprint."""
    for _ in range(500):
        q, qd, fe, x_d = random_state()
        kin = kinematics(P, q, qd)
        m_hat, c_hat = rpic_model_estimate(P, q, qd, md)
        generic = impedance_torque(P, m_hat, c_hat, kin, fe, x_d, md, 10.0, 25.0)
        closed = rpic_torque(kin, x_d, 10.0, 25.0)
        scale = max(1.0, *map(abs, closed))
        assert abs(generic[0] - closed[0]) <= 1e-12 * scale
        assert abs(generic[1] - closed[1]) <= 1e-12 * scale
        # and the printed Eq. (20) is not it whenever f_e is not zero
        jtf = arm.mat_t_vec(kin.J, *fe)
        assert abs(closed[0] - jtf[0] - generic[0]) + abs(closed[1] - jtf[1] - generic[1]) > 1e-6


def test_exact_eq14_imposes_eq3_on_the_true_arm():
    """With the exact model, Eq. (14) makes Md xdd + Dd xdot + Kd (x - x_d) = f_e (Eq. 3)."""
    md, dd, kd = 1.0, 10.0, 25.0
    for _ in range(200):
        q, qd, fe, x_d = random_state()
        kin = kinematics(P, q, qd)
        m_hat, c_hat = scaled_model_estimate(P, q, qd)
        tau = impedance_torque(P, m_hat, c_hat, kin, fe, x_d, md, dd, kd)
        qdd = arm.forward_dynamics(P, q, qd, tau, fe)
        xdd = np.array(arm.mat_vec(kin.J, *qdd)) + np.array(arm.mat_vec(kin.Jdot, *qd))
        lhs = md * xdd + dd * np.array(kin.xdot) + kd * (np.array(kin.x) - np.array(x_d))
        assert np.allclose(lhs, fe, atol=1e-9)


def test_scaled_estimate_breaks_eq3_by_f_m():
    md, dd, kd = 1.0, 10.0, 25.0
    q, qd, fe, x_d = random_state()
    kin = kinematics(P, q, qd)
    m_hat, c_hat = scaled_model_estimate(P.scaled(1.8), q, qd)
    qdd = arm.forward_dynamics(P, q, qd, impedance_torque(P, m_hat, c_hat, kin, fe, x_d, md, dd, kd), fe)
    xdd = np.array(arm.mat_vec(kin.J, *qdd)) + np.array(arm.mat_vec(kin.Jdot, *qd))
    lhs = md * xdd + dd * np.array(kin.xdot) + kd * (np.array(kin.x) - np.array(x_d))
    assert np.abs(lhs - fe).max() > 1e-3


def test_near_singular_jacobian_is_a_clear_error_not_a_nan():
    q, qd = (0.3, 1e-4), (0.0, 0.0)
    kin = kinematics(P, q, qd)
    m_hat, c_hat = scaled_model_estimate(P, q, qd)
    with pytest.raises(SingularJacobianError, match=r"q\[2\]"):
        impedance_torque(P, m_hat, c_hat, kin, (0.0, 0.0), (0.5, 0.5), 1.0, 10.0, 25.0)
    # RPIC needs no inverse: finite at the same pose
    assert all(map(math.isfinite, rpic_torque(kin, (0.5, 0.5), 10.0, 25.0)))


def test_c_min_is_the_maximum_of_2u_over_1_plus_exp_u():
    u = np.linspace(0.01, 10, 200001)
    cmax = (2 * u / (1 + np.exp(u))).max()
    assert C_MIN <= cmax < C_MIN + 1e-4


@pytest.mark.parametrize("c", [C_MIN + 1e-4, 1.0, 5.0])
def test_eq12_satisfies_condition_11(c):
    """S_dot = P + alpha z >= -gamma S for every z when c >= 0.5569 (NOTES 2.3)."""
    gamma = 50.0
    for _ in range(20000):
        S, P_ = RNG.uniform(0, 0.05), RNG.uniform(0, 0.5)
        z = RNG.uniform(-50, 50) if RNG.random() < 0.5 else -(gamma * S + P_) * RNG.uniform(0.5, 4) / c
        a = alpha_eq12(S, P_, z, gamma, c)
        assert a >= 0.0  # 1 + tanh(cz/2) underflows to 0 for very negative cz: the valve is shut
        assert P_ + a * z >= -gamma * S - 1e-12


def test_eq12_breaks_condition_11_below_c_min():
    c, gamma, S, P_ = 0.4, 50.0, 0.01, 0.0
    z = -1.2785 / c  # u = -c z at the maximiser
    assert P_ + alpha_eq12(S, P_, z, gamma, c) * z < -gamma * S


def test_saturating_valve_is_one_until_condition_11_binds():
    gamma, S, P_ = 50.0, 0.01, 0.1
    assert alpha_saturating(S, P_, 3.0, gamma) == 1.0
    assert alpha_saturating(S, P_, -0.5, gamma) == 1.0  # budget 0.6 > 0.5
    a = alpha_saturating(S, P_, -2.0, gamma)
    assert a == pytest.approx(0.3) and P_ + a * -2.0 == pytest.approx(-gamma * S)


@pytest.mark.parametrize("bad", [dict(c=0.55), dict(kd=0.0), dict(md=-1.0), dict(gamma=0.0), dict(S0=0.0),
                                 dict(dd=float("nan")), dict(mode=3), dict(valve=2), dict(mass_scale=0.0)])
def test_bad_controller_parameters_are_refused_by_name(bad):
    name = next(iter(bad))
    with pytest.raises(ValueError, match=name):
        ControllerParams(**bad)


def test_storage_and_centre_follow_eqs_8_and_10():
    """With held inputs, x_d' = alpha V and S' = P + alpha z: check against a fine Euler run."""
    prm = ControllerParams(mode=Mode.PIC, valve=Valve.EQ12)
    x, P_ = (0.55, 0.5), 0.02
    s0 = (0.5, 0.5, 0.02)
    coarse = centre.advance(prm, x, P_, s0, 0.02)
    s = s0
    n = 200000
    for _ in range(n):
        r = centre.rates(prm, x, P_, s)
        s = tuple(a + 0.02 / n * b for a, b in zip(s, r))
    assert np.allclose(coarse, s, atol=1e-7)
    # the valve keeps S above S0 e^{-gamma t}
    assert coarse[2] >= s0[2] * math.exp(-prm.gamma * 0.02)


def test_ic_moves_the_centre_at_V_whatever_the_storage():
    prm = ControllerParams(mode=Mode.IC)
    s = centre.advance(prm, (0.5, 0.5), 0.0, (0.5, 0.5, 0.02), 0.1)
    assert s[0] == pytest.approx(0.5 + 0.1 * prm.V[0]) and s[1] == pytest.approx(0.5)
    out = law.evaluate(prm, (0.0, math.pi / 2), (0.0, 0.0), (0.0, 0.0), s)
    assert out.alpha == 1.0 and out.z == pytest.approx(z_value(prm.kd, prm.V, (0.5, 0.5), s[:2]))
