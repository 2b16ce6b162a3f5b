"""The control law (Eq. 14 and its RPIC closed form), the valve (Eqs. 8-12) and the centre, on
the Table 1 arm and on an asymmetric one; the storage and centre rates against values worked
out by hand at states where alpha is not 1."""
import math
import random

import numpy as np
import pytest

import independent as ref

from controller import centre, law
from controller.impedance import (SingularJacobianError, impedance_torque, kinematics, rpic_model_estimate,
                                  rpic_torque, scaled_model_estimate)
from controller.params import C_MIN, ControllerParams, Mode, Valve
from controller.valve import alpha_eq12, alpha_saturating, z_value
from plant import arm
from plant.params import ArmParams

P = ArmParams()
RNG = random.Random(11)
on_each_arm = pytest.mark.parametrize("arm_", list(ref.ARMS.values()), ids=list(ref.ARMS))


def random_state():
    q = (RNG.uniform(-math.pi, math.pi), RNG.choice([-1, 1]) * RNG.uniform(0.2, math.pi - 0.2))
    qd = (RNG.uniform(-2, 2), RNG.uniform(-2, 2))
    fe = (RNG.uniform(-20, 20), RNG.uniform(-20, 20))
    x_d = (RNG.uniform(-1, 1), RNG.uniform(-1, 1))
    return q, qd, fe, x_d


@on_each_arm
@pytest.mark.parametrize("md", [1.0, 0.3, 2.5])
def test_eq14_with_rpic_estimate_is_the_pd_law_notes_2_1(md, arm_):
    """Eq. (14) with M_hat = J^T Md J, C_hat = J^T Md Jdot equals -J^T (Dd xdot + Kd (x - x_d)):
    the f_e terms cancel, so the printed Eq. (20)'s -J^T f_e is a misprint."""
    for _ in range(500):
        q, qd, fe, x_d = random_state()
        kin = kinematics(arm_, q, qd)
        m_hat, c_hat = rpic_model_estimate(arm_, q, qd, md)
        generic = impedance_torque(arm_, m_hat, c_hat, kin, fe, x_d, md, 10.0, 25.0)
        closed = rpic_torque(kin, x_d, 10.0, 25.0)
        scale = max(1.0, *map(abs, closed))
        assert abs(generic[0] - closed[0]) <= 1e-12 * scale
        assert abs(generic[1] - closed[1]) <= 1e-12 * scale
        # and the printed Eq. (20) is not it whenever f_e is not zero
        jtf = arm.mat_t_vec(kin.J, *fe)
        assert abs(closed[0] - jtf[0] - generic[0]) + abs(closed[1] - jtf[1] - generic[1]) > 1e-6


@on_each_arm
def test_exact_eq14_imposes_eq3_on_the_true_arm(arm_):
    """With the exact model, Eq. (14) makes Md xdd + Dd xdot + Kd (x - x_d) = f_e (Eq. 3)."""
    md, dd, kd = 1.0, 10.0, 25.0
    for _ in range(200):
        q, qd, fe, x_d = random_state()
        kin = kinematics(arm_, q, qd)
        m_hat, c_hat = scaled_model_estimate(arm_, q, qd)
        tau = impedance_torque(arm_, m_hat, c_hat, kin, fe, x_d, md, dd, kd)
        qdd = arm.forward_dynamics(arm_, q, qd, tau, fe)
        xdd = np.array(arm.mat_vec(kin.J, *qdd)) + np.array(arm.mat_vec(kin.Jdot, *qd))
        lhs = md * xdd + dd * np.array(kin.xdot) + kd * (np.array(kin.x) - np.array(x_d))
        assert np.allclose(lhs, fe, atol=1e-9)


@on_each_arm
@pytest.mark.parametrize("scale", [1.8, 0.6])
def test_scaled_estimate_breaks_eq3_by_exactly_the_f_m_of_eq16(arm_, scale):
    """Eq. (15): with M_hat != M the residual of Eq. (3) is f_m = -Md J M_hat^-1 (M~ qdd + C~ qd)
    (Eq. 16); qdd, M, C and J from the independent references, tau from Eq. (14)."""
    md, dd, kd = 1.0, 10.0, 25.0
    for _ in range(100):
        q, qd, fe, x_d = random_state()
        kin = kinematics(arm_, q, qd)
        m_hat, c_hat = scaled_model_estimate(arm_.scaled(scale), q, qd)
        tau = impedance_torque(arm_, m_hat, c_hat, kin, fe, x_d, md, dd, kd)
        M, C, J = ref.mass_matrix(arm_, q), ref.coriolis_matrix(arm_, q, qd), ref.jacobian(arm_, q)
        w = np.array(qd)
        qdd = np.linalg.solve(M, np.array(tau) + J.T @ np.array(fe) - C @ w)
        xdd = J @ qdd + ref.jacobian_dot(arm_, q, qd) @ w
        x, xdot = ref.end_effector(arm_, q), ref.end_effector_velocity(arm_, q, qd)
        residual = md * xdd + dd * xdot + kd * (x - np.array(x_d)) - np.array(fe)
        Mh, Ch = np.reshape(m_hat, (2, 2)), np.reshape(c_hat, (2, 2))
        f_m = -md * J @ np.linalg.solve(Mh, (M - Mh) @ qdd + (C - Ch) @ w)
        np.testing.assert_allclose(residual, f_m, rtol=0, atol=1e-5 * (1 + np.abs(f_m).max()))
        assert np.abs(f_m).max() > 1e-3


@on_each_arm
def test_near_singular_jacobian_is_a_clear_error_not_a_nan(arm_):
    q, qd = (0.3, 1e-4), (0.0, 0.0)
    kin = kinematics(arm_, q, qd)
    m_hat, c_hat = scaled_model_estimate(arm_, q, qd)
    with pytest.raises(SingularJacobianError, match=r"q\[2\]"):
        impedance_torque(arm_, m_hat, c_hat, kin, (0.0, 0.0), (0.5, 0.5), 1.0, 10.0, 25.0)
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


# --- Eqs. (8)-(10) by hand, where alpha is not 1 ---------------------------------------------
# kd = 25, gamma = 50, c = 1, V = (0.6, -0.8) (oblique, so that swapped components show).
OBLIQUE_V = (0.6, -0.8)
HAND = [
    # (valve, x, x_d, S, P, z = kd V . (x - x_d), alpha, (x_d1', x_d2', S'))
    # z = 25 (0.6 * 0.05 - 0.8 * -0.02) = 1.15; alpha = (50 * 0.01 + 0.3)(1 + tanh(0.575))
    (Valve.EQ12, (0.55, 0.48), (0.5, 0.5), 0.01, 0.3, 1.15, 1.2152174671185776,
     (0.7291304802711466, -0.9721739736948621, 1.6975000871863641)),
    # z = 25 (0.6 * -0.04 - 0.8 * 0.03) = -1.2; alpha = 0.8 (1 + tanh(-0.6)); S' = 0.3 - 1.2 alpha
    (Valve.EQ12, (0.46, 0.53), (0.5, 0.5), 0.01, 0.3, -1.2, 0.3703603464015718,
     (0.22221620784094306, -0.29628827712125744, -0.14443241568188614)),
    # saturating, z = -2 below the budget -(gamma S + P) = -0.6: alpha = 0.6 / 2 = 0.3, S' = -gamma S
    (Valve.SATURATING, (0.452, 0.564), (0.5, 0.5), 0.01, 0.1, -2.0, 0.3, (0.18, -0.24, -0.5)),
]


@pytest.mark.parametrize("valve,x,x_d,S,P_,z,a,expected", HAND, ids=["eq12-z>0", "eq12-z<0", "saturating"])
def test_centre_rates_by_hand_where_alpha_is_not_one(valve, x, x_d, S, P_, z, a, expected):
    prm = ControllerParams(mode=Mode.PIC, valve=valve, kd=25.0, gamma=50.0, c=1.0, V=OBLIQUE_V)
    assert abs(a - 1.0) > 0.2
    assert z_value(prm.kd, prm.V, x, x_d) == pytest.approx(z, rel=1e-12)
    assert centre.rates(prm, x, P_, (x_d[0], x_d[1], S)) == pytest.approx(expected, rel=1e-12, abs=1e-15)


def test_ic_centre_rates_have_alpha_one():
    prm = ControllerParams(mode=Mode.IC, kd=25.0, V=OBLIQUE_V)
    # z = 1.15 as above; alpha = 1 whatever S: S' = P + z
    assert centre.rates(prm, (0.55, 0.48), 0.3, (0.5, 0.5, 0.01)) == pytest.approx((0.6, -0.8, 1.45), rel=1e-12)


def test_law_reports_the_hand_alpha_and_z():
    """law.evaluate at a pose whose end effector is at x of the first hand case."""
    prm = ControllerParams(mode=Mode.PIC, valve=Valve.EQ12, kd=25.0, gamma=50.0, c=1.0, V=OBLIQUE_V)
    q, qd = (0.2, 1.9), (0.0, 0.0)  # at rest: P = 0
    x = arm.forward_kinematics(prm.model, *q)
    x_d = (x[0] - 0.05, x[1] + 0.02)  # x - x_d = (0.05, -0.02): z = 1.15
    out = law.evaluate(prm, q, qd, (0.0, 0.0), (x_d[0], x_d[1], 0.01))
    assert out.z == pytest.approx(1.15, rel=1e-9) and out.P == 0.0
    assert out.alpha == pytest.approx(0.5 * (1 + math.tanh(0.575)), rel=1e-12)


def test_centre_advance_integrates_the_hand_rates():
    """centre.advance over 20 ms against a fine RK4 of Eqs. (8)-(10) written out here."""
    prm = ControllerParams(mode=Mode.PIC, valve=Valve.EQ12, kd=25.0, gamma=50.0, c=1.0, V=OBLIQUE_V)
    x, P_ = (0.55, 0.48), 0.05

    def f(s):
        z = 25.0 * (0.6 * (x[0] - s[0]) - 0.8 * (x[1] - s[1]))
        a = (50.0 * s[2] + P_) * (1.0 + math.tanh(0.5 * z))
        return np.array([0.6 * a, -0.8 * a, P_ + a * z])

    s = np.array([0.5, 0.5, 0.01])
    n, h = 2000, 0.02 / 2000
    for _ in range(n):
        k1 = f(s)
        k2 = f(s + h / 2 * k1)
        k3 = f(s + h / 2 * k2)
        k4 = f(s + h * k3)
        s = s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    got = centre.advance(prm, x, P_, (0.5, 0.5, 0.01), 0.02)
    np.testing.assert_allclose(got, s, rtol=0, atol=1e-8)  # advance: RK4 at 1 ms substeps, error ~2e-9
    assert abs(got[2] - 0.01) > 1e-3  # S moved: the alpha z term was at work
