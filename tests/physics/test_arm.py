"""The arm model: M, C, J, Jdot, and the integrator's scalar right-hand side against them."""
import math
import random

import numpy as np
import pytest

from plant import arm, integrator, wall
from plant.params import ArmParams, WallParams

P = ArmParams()
RNG = random.Random(7)


def states(n=50):
    for _ in range(n):
        yield (RNG.uniform(-math.pi, math.pi), RNG.uniform(-math.pi, math.pi),
               RNG.uniform(-3, 3), RNG.uniform(-3, 3))


def m2(a):
    return np.array(a, dtype=float).reshape(2, 2)


def test_mass_matrix_symmetric_positive_definite():
    for q1, q2, _, _ in states():
        M = m2(arm.mass_matrix(P, q2))
        assert M[0, 1] == M[1, 0]
        assert np.linalg.eigvalsh(M).min() > 0.05


def test_mass_matrix_table_1_values_at_right_angle():
    # q2 = pi/2: cos q2 = 0, so M11 = m1 l1^2 + I1 + m2 (L1^2 + l2^2) + I2 = 2.5625
    M = arm.mass_matrix(P, math.pi / 2)
    assert M == pytest.approx((0.3125 + 0.3125 + 5 * (0.25 + 0.0625) + 0.3125, 5 * 0.0625 + 0.3125,
                               5 * 0.0625 + 0.3125, 5 * 0.0625 + 0.3125))


def test_dM_dt_minus_2C_is_skew():
    for q1, q2, w1, w2 in states():
        eps = 1e-6
        dM = (m2(arm.mass_matrix(P, q2 + eps * w2)) - m2(arm.mass_matrix(P, q2 - eps * w2))) / (2 * eps)
        N = dM - 2 * m2(arm.coriolis_matrix(P, q2, w1, w2))
        assert np.abs(N + N.T).max() < 1e-7


def test_jacobian_is_derivative_of_forward_kinematics():
    for q1, q2, _, _ in states():
        eps = 1e-6
        J = m2(arm.jacobian(P, q1, q2))
        for i, dq in enumerate(((eps, 0), (0, eps))):
            xp = np.array(arm.forward_kinematics(P, q1 + dq[0], q2 + dq[1]))
            xm = np.array(arm.forward_kinematics(P, q1 - dq[0], q2 - dq[1]))
            assert np.allclose((xp - xm) / (2 * eps), J[:, i], atol=1e-8)


def test_jacobian_dot_against_finite_differences():
    for q1, q2, w1, w2 in states():
        eps = 1e-6
        Jp = m2(arm.jacobian(P, q1 + eps * w1, q2 + eps * w2))
        Jm = m2(arm.jacobian(P, q1 - eps * w1, q2 - eps * w2))
        assert np.allclose((Jp - Jm) / (2 * eps), m2(arm.jacobian_dot(P, q1, q2, w1, w2)), atol=1e-7)


def test_jacobian_determinant_vanishes_at_stretched_pose():
    assert arm.jacobian_determinant(P, 0.0) == 0.0
    J = m2(arm.jacobian(P, 0.3, 0.7))
    assert np.linalg.det(J) == pytest.approx(arm.jacobian_determinant(P, 0.7))


def test_integrator_rhs_matches_the_generic_model():
    w = WallParams()
    model = integrator.PlantModel(P, w)
    k = model.coefficients
    for q1, q2, w1, w2 in states():
        y = (q1, q2, w1, w2, 0.0, 0.0)
        tau = (RNG.uniform(-2, 2), RNG.uniform(-2, 2))
        x, xdot = integrator.task_state(model, y)
        contact = wall.in_contact(w, x, xdot)
        fe = wall.contact_force(w, x, xdot)
        d = integrator.derivatives(k, y, contact, *tau)
        qdd = arm.forward_dynamics(P, (q1, q2), (w1, w2), tau, fe)
        assert d[2:4] == pytest.approx(qdd, rel=1e-12, abs=1e-12)
        assert d[4] == pytest.approx(tau[0] * w1 + tau[1] * w2)
        assert d[5] == pytest.approx(-(xdot[0] * fe[0] + xdot[1] * fe[1]), abs=1e-12)
        assert integrator.switching(k, y) == pytest.approx(wall.switching_function(w, x, xdot), rel=1e-13, abs=1e-14)


def test_free_motion_without_torque_conserves_kinetic_energy():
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
    w = WallParams()
    model = integrator.PlantModel(P, w)

    def to_contact(max_substep):
        y, c = (0.0, math.pi / 2, 0.0, 0.0, 0.0, 0.0), False
        for _ in range(600):  # contact begins in step 455
            y, c = integrator.advance(model, y, c, 0.0, -0.6, 1e-3, max_substep)
        return y

    coarse, fine = to_contact(1e-3), to_contact(1e-5)
    assert abs(coarse[5]) > 1e-4  # the wall has done work: contact happened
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
