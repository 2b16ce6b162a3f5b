"""The arm model: M, C, J, Jdot, the wall, and the integrator's scalar right-hand side, each on
the Table 1 arm and on an asymmetric one (and, where a wall is involved, on an axis-aligned and
an oblique wall), against independent references (tests/independent.py): M as the
Hessian of the links' kinetic energy, C from the Christoffel symbols of M, forward kinematics
by geometry, J and Jdot by finite differences, the wall force and its work by hand."""
import math
import random

import numpy as np
import pytest

import independent as ref
from plant import arm, integrator, wall
from plant.params import ArmParams, WallParams

ARMS, WALLS = ref.ARMS, ref.WALLS
on_each_arm = pytest.mark.parametrize("P", list(ARMS.values()), ids=list(ARMS))
on_each_wall = pytest.mark.parametrize("W", list(WALLS.values()), ids=list(WALLS))


def states(n=50, seed=7):
    rng = random.Random(seed)
    for _ in range(n):
        yield (rng.uniform(-math.pi, math.pi), rng.uniform(-math.pi, math.pi),
               rng.uniform(-3, 3), rng.uniform(-3, 3))


def m2(a):
    return np.array(a, dtype=float).reshape(2, 2)


@on_each_arm
def test_mass_matrix_symmetric_positive_definite(P):
    for q1, q2, _, _ in states():
        M = m2(arm.mass_matrix(P, q2))
        assert M[0, 1] == M[1, 0]
        assert np.linalg.eigvalsh(M).min() > 0.01


def test_mass_matrix_table_1_values_at_right_angle():
    # q2 = pi/2: cos q2 = 0, so M11 = m1 l1^2 + I1 + m2 (L1^2 + l2^2) + I2 = 2.5625
    M = arm.mass_matrix(ARMS["table1"], math.pi / 2)
    assert M == pytest.approx((0.3125 + 0.3125 + 5 * (0.25 + 0.0625) + 0.3125, 5 * 0.0625 + 0.3125,
                               5 * 0.0625 + 0.3125, 5 * 0.0625 + 0.3125))


@pytest.mark.parametrize("q2,expected", [
    # m1 l1^2 + I1 + m2 (L1^2 + l2^2 + 2 L1 l2 c2) + I2, m2 (l2^2 + L1 l2 c2) + I2, m2 l2^2 + I2
    (math.pi / 2, (1.32329, 0.16103, 0.16103)),
    (0.0, (1.80065, 0.39971, 0.16103)),
    (math.pi, (0.84593, -0.07765, 0.16103)),
])
def test_mass_matrix_of_the_asymmetric_arm_by_hand(q2, expected):
    m11, m12, m21, m22 = arm.mass_matrix(ARMS["asymmetric"], q2)
    assert (m11, m12, m22) == pytest.approx(expected, rel=1e-12, abs=1e-12) and m21 == m12


@on_each_arm
def test_mass_matrix_is_the_hessian_of_the_links_kinetic_energy(P):
    for q1, q2, _, _ in states():
        np.testing.assert_allclose(m2(arm.mass_matrix(P, q2)), ref.mass_matrix(P, (q1, q2)), rtol=1e-12, atol=1e-13)


@on_each_arm
def test_kinetic_energy_is_that_of_the_links(P):
    for q1, q2, w1, w2 in states():
        assert arm.kinetic_energy(P, q2, w1, w2) == pytest.approx(ref.kinetic_energy(P, (q1, q2), (w1, w2)),
                                                                  rel=1e-12, abs=1e-13)


@on_each_arm
def test_coriolis_matrix_is_the_christoffel_form_of_the_mass_matrix(P):
    for q1, q2, w1, w2 in states():
        np.testing.assert_allclose(m2(arm.coriolis_matrix(P, q2, w1, w2)), ref.coriolis_matrix(P, (q1, q2), (w1, w2)),
                                   rtol=0, atol=1e-8)


@on_each_arm
def test_dM_dt_minus_2C_is_skew(P):
    for q1, q2, w1, w2 in states():
        eps = 1e-6
        dM = (m2(arm.mass_matrix(P, q2 + eps * w2)) - m2(arm.mass_matrix(P, q2 - eps * w2))) / (2 * eps)
        N = dM - 2 * m2(arm.coriolis_matrix(P, q2, w1, w2))
        assert np.abs(N + N.T).max() < 1e-7


@on_each_arm
def test_forward_kinematics_by_geometry(P):
    assert arm.forward_kinematics(P, 0.0, 0.0) == pytest.approx((P.L1 + P.L2, 0.0))
    assert arm.forward_kinematics(P, math.pi / 2, -math.pi / 2) == pytest.approx((P.L2, P.L1))
    assert arm.forward_kinematics(P, 0.0, math.pi / 2) == pytest.approx((P.L1, P.L2))
    for q1, q2, _, _ in states():
        assert arm.forward_kinematics(P, q1, q2) == pytest.approx(tuple(ref.end_effector(P, (q1, q2))),
                                                                  rel=1e-13, abs=1e-13)


@on_each_arm
def test_jacobian_is_derivative_of_forward_kinematics(P):
    for q1, q2, _, _ in states():
        np.testing.assert_allclose(m2(arm.jacobian(P, q1, q2)), ref.jacobian(P, (q1, q2)), rtol=0, atol=1e-8)


@on_each_arm
def test_jacobian_dot_against_finite_differences(P):
    for q1, q2, w1, w2 in states():
        eps = 1e-6
        Jp = m2(arm.jacobian(P, q1 + eps * w1, q2 + eps * w2))
        Jm = m2(arm.jacobian(P, q1 - eps * w1, q2 - eps * w2))
        Jd = m2(arm.jacobian_dot(P, q1, q2, w1, w2))
        assert np.allclose((Jp - Jm) / (2 * eps), Jd, atol=1e-7)
        np.testing.assert_allclose(Jd, ref.jacobian_dot(P, (q1, q2), (w1, w2)), rtol=0, atol=1e-6)


@on_each_arm
def test_jacobian_determinant_vanishes_at_stretched_pose(P):
    assert arm.jacobian_determinant(P, 0.0) == 0.0
    for q1, q2, _, _ in states(10):
        assert np.linalg.det(ref.jacobian(P, (q1, q2))) == pytest.approx(arm.jacobian_determinant(P, q2), abs=1e-9)


def random_force(rng):
    return (rng.uniform(-20, 20), rng.uniform(-20, 20))


@on_each_arm
def test_forward_dynamics_solves_the_euler_lagrange_equations(P):
    """M qdd + C qd = tau + J^T f_e with M, C, J of the independent references."""
    rng = random.Random(3)
    for q1, q2, w1, w2 in states():
        tau, fe = random_force(rng), random_force(rng)
        qdd = np.array(arm.forward_dynamics(P, (q1, q2), (w1, w2), tau, fe))
        q, qd = (q1, q2), np.array([w1, w2])
        lhs = ref.mass_matrix(P, q) @ qdd + ref.coriolis_matrix(P, q, qd) @ qd
        rhs = np.array(tau) + ref.jacobian(P, q).T @ np.array(fe)
        np.testing.assert_allclose(lhs, rhs, rtol=0, atol=1e-6 * (1 + np.abs(rhs).max()))


@on_each_arm
@on_each_wall
def test_integrator_rhs_is_the_independent_model_in_each_contact_mode(P, W):
    """derivatives(): qdd of Eq. (1), actuator power tau . qd and wall power -xdot . f_e, with
    f_e by hand (in the contact mode the Kelvin-Voigt law extended smoothly, unclamped)."""
    model = integrator.PlantModel(P, W)
    k = model.coefficients
    rng = random.Random(5)
    contacts = 0
    for q1, q2, w1, w2 in states(100):
        q, qd = (q1, q2), np.array([w1, w2])
        x, xdot = ref.end_effector(P, q), ref.end_effector_velocity(P, q, qd)
        tau = (rng.uniform(-2, 2), rng.uniform(-2, 2))
        for contact in (False, True):
            fe = ref.wall_force(W, x, xdot, clamp=False) if contact else np.zeros(2)
            d = integrator.derivatives(k, (q1, q2, w1, w2, 0.0, 0.0), contact, *tau)
            qdd = np.linalg.solve(ref.mass_matrix(P, q), np.array(tau) + ref.jacobian(P, q).T @ fe
                                  - ref.coriolis_matrix(P, q, qd) @ qd)
            scale = 1 + np.abs(qdd).max()
            assert d[0] == w1 and d[1] == w2
            np.testing.assert_allclose(d[2:4], qdd, rtol=0, atol=1e-7 * scale)
            assert d[4] == pytest.approx(tau[0] * w1 + tau[1] * w2, rel=1e-12, abs=1e-12)
            assert d[5] == pytest.approx(-float(xdot @ fe), rel=1e-12, abs=1e-12)
        contacts += bool(np.any(ref.wall_force(W, x, xdot)))
    assert contacts >= 5  # the sample does cover states in contact


@on_each_arm
@on_each_wall
def test_integrator_rhs_matches_the_generic_model(P, W):
    model = integrator.PlantModel(P, W)
    k = model.coefficients
    rng = random.Random(9)
    for q1, q2, w1, w2 in states():
        y = (q1, q2, w1, w2, 0.0, 0.0)
        tau = (rng.uniform(-2, 2), rng.uniform(-2, 2))
        x, xdot = integrator.task_state(model, y)
        contact = wall.in_contact(W, x, xdot)
        fe = wall.contact_force(W, x, xdot)
        d = integrator.derivatives(k, y, contact, *tau)
        qdd = arm.forward_dynamics(P, (q1, q2), (w1, w2), tau, fe)
        assert d[2:4] == pytest.approx(qdd, rel=1e-12, abs=1e-12)
        assert d[4] == pytest.approx(tau[0] * w1 + tau[1] * w2)
        assert d[5] == pytest.approx(-(xdot[0] * fe[0] + xdot[1] * fe[1]), abs=1e-12)
        assert integrator.switching(k, y) == pytest.approx(wall.switching_function(W, x, xdot), rel=1e-13, abs=1e-14)


def test_oblique_wall_force_by_hand():
    """p = (0.5, 0.1), n = (-0.8, -0.6): at x = (0.52, 0.13), d = 0.016 + 0.018 = 0.034 m."""
    w = WALLS["oblique"]
    x = (0.52, 0.13)
    # xdot = (0.1, -0.2): d_dot = -(-0.08 + 0.12) = -0.04 m/s, fn = 375 * 0.034 - 200 * 0.04 = 4.75 N
    assert wall.normal_force(w, x, (0.1, -0.2)) == pytest.approx(4.75, rel=1e-12)
    assert wall.contact_force(w, x, (0.1, -0.2)) == pytest.approx((-3.8, -2.85), rel=1e-12)
    assert wall.switching_function(w, x, (0.1, -0.2)) == pytest.approx(0.034, rel=1e-12)
    # xdot = (0.3, -0.6): d_dot = -0.12 m/s, fn = 12.75 - 24 < 0: the wall would pull, so it does nothing
    assert wall.contact_force(w, x, (0.3, -0.6)) == (0.0, 0.0)
    assert not wall.in_contact(w, x, (0.3, -0.6))
    # outside: d = (0.05, 0.05) . n = -0.07 m
    assert wall.contact_force(w, (0.45, 0.05), (-1.0, -1.0)) == (0.0, 0.0)
    # the normal is normalised: the same wall given by a longer normal
    w2 = WallParams(point=(0.5, 0.1), normal=(-1.6, -1.2))
    assert wall.contact_force(w2, x, (0.1, -0.2)) == pytest.approx((-3.8, -2.85), rel=1e-12)


@on_each_wall
def test_wall_force_is_the_hand_formula(W):
    rng = random.Random(13)
    for _ in range(500):
        x = (rng.uniform(0.3, 0.7), rng.uniform(-0.2, 0.6))
        xdot = (rng.uniform(-1, 1), rng.uniform(-1, 1))
        np.testing.assert_allclose(wall.contact_force(W, x, xdot), ref.wall_force(W, x, xdot), rtol=1e-12, atol=1e-12)


def approach(P, W, gap=0.02, speed=0.5, q=(0.3, 1.6), de=None):
    """A plant state `gap` m outside the wall, moving into it at `speed` m/s along -n, and the
    wall moved so that it is there (the arm's pose q and the wall's direction are kept)."""
    x = ref.end_effector(P, q)
    n = np.array(W.normal)
    wall_ = WallParams(ke=W.ke, de=W.de if de is None else de, point=tuple(x - gap * n), normal=W.normal)
    qd = np.linalg.solve(ref.jacobian(P, q), -speed * n)
    return wall_, (q[0], q[1], float(qd[0]), float(qd[1]), 0.0, 0.0)


@on_each_arm
@on_each_wall
def test_work_ledger_through_contact_onset_and_release(P, W):
    """KE(t) - KE(0) = actuator_work - wall_work through a bounce (onset and release located), and
    wall_work is the integral of -xdot . f_e with f_e by hand (trapezoid on a fine grid). A
    lightly damped wall, so that the arm bounces off it within the run."""
    W, y = approach(P, W, de=10.0)
    model = integrator.PlantModel(P, W)
    ke0 = arm.kinetic_energy(P, y[1], y[2], y[3])
    contact, tau = False, (0.05, -0.02)
    modes, power = [], []

    def wall_power(y):
        q, qd = (y[0], y[1]), np.array(y[2:4])
        x, xdot = ref.end_effector(P, q), ref.end_effector_velocity(P, q, qd)
        return -float(xdot @ ref.wall_force(W, x, xdot))

    power.append(wall_power(y))
    h = 5e-4
    for _ in range(1000):
        y, contact = integrator.advance(model, y, contact, *tau, h, 1.25e-4)
        modes.append(contact)
        power.append(wall_power(y))
    assert True in modes and modes[-1] is False and modes.index(True) > 0  # onset, then release
    balance = arm.kinetic_energy(P, y[1], y[2], y[3]) - ke0 - y[4] + y[5]
    assert abs(balance) < 1e-10
    assert abs(y[5]) > 1e-3  # the wall took (then gave back part of) real energy
    by_hand = np.trapezoid(power, dx=h)
    # the trapezoid's error is dominated by the interval across the onset, where the power jumps
    assert y[5] == pytest.approx(by_hand, abs=np.abs(power).max() * h)


@on_each_arm
def test_free_motion_without_torque_conserves_kinetic_energy(P):
    far = WallParams(point=(5.0, 0.0))
    model = integrator.PlantModel(P, far)
    y, contact = (0.2, 1.1, 1.5, -2.0, 0.0, 0.0), False
    ke0 = arm.kinetic_energy(P, y[1], y[2], y[3])
    for _ in range(2000):
        y, contact = integrator.advance(model, y, contact, 0.0, 0.0, 1e-3, 2.5e-4)
    assert not contact
    assert abs(arm.kinetic_energy(P, y[1], y[2], y[3]) - ke0) < 1e-9 * max(1.0, ke0)


def test_contact_onset_is_located_inside_the_substep():
    """The wall pushes from the located onset on: the state right after the first contact step
    agrees with a run at a 100x finer substep far better than a step that ignores the onset."""
    P, w = ARMS["table1"], WallParams()
    model = integrator.PlantModel(P, w)

    def to_contact(max_substep):
        y, c = (0.0, math.pi / 2, 0.0, 0.0, 0.0, 0.0), False
        for _ in range(600):  # contact begins in step 455
            y, c = integrator.advance(model, y, c, 0.0, -0.6, 1e-3, max_substep)
        return y

    coarse, fine = to_contact(1e-3), to_contact(1e-5)
    assert abs(coarse[5]) > 1e-4  # the wall has done work: contact happened
    assert max(abs(a - b) for a, b in zip(coarse, fine)) < 1e-7


@on_each_arm
@on_each_wall
def test_contact_onset_is_located_on_any_arm_and_wall(P, W):
    """The force jumps by de * d_dot = 40 N at onset: a substep that straddled it unlocated would
    leave an error of order 40 N x 2.5e-4 s in the momentum, not 1e-8."""
    W, y0 = approach(P, W, gap=0.0123, speed=0.2)
    model = integrator.PlantModel(P, W)

    def run(max_substep):
        y, c = y0, False
        for _ in range(80):  # onset near 60 ms
            y, c = integrator.advance(model, y, c, 0.01, -0.01, 1e-3, max_substep)
        return y, c

    (coarse, c1), (fine, c2) = run(2.5e-4), run(1e-5)
    assert c1 and c2 and abs(coarse[5]) > 1e-4
    assert max(abs(a - b) for a, b in zip(coarse, fine)) < 1e-7


def test_wall_never_pulls_and_rejects_a_zero_normal():
    w = WallParams()
    # inside the wall but moving out fast: the Kelvin-Voigt force would pull; the wall does not
    assert wall.contact_force(w, (0.56, 0.5), (-1.0, 0.0)) == (0.0, 0.0)
    fx, fy = wall.contact_force(w, (0.56, 0.5), (0.0, 0.0))
    assert fx == pytest.approx(-375.0 * 0.01) and fy == 0.0
    with pytest.raises(ValueError, match="wall_normal"):
        WallParams(normal=(0.0, 0.0))


@pytest.mark.parametrize("name", ["m1", "m2", "I1", "I2", "l1", "l2", "L1", "L2"])
def test_non_positive_arm_parameter_is_refused_by_name(name):
    with pytest.raises(ValueError, match=name):
        ArmParams(**{name: 0.0})
