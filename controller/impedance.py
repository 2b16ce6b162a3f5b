"""The impedance law, Eq. (14), with selectable model estimates, and its RPIC closed form.

Eq. (14): tau = M_hat J^-1 { Md^-1 (-Dd xdot - Kd (x - x_d) + f_e) - Jdot qd } + C_hat qd - J^T f_e
with Md = md I, Dd = dd I, Kd = kd I. With the exact estimate it is Eq. (2).
"""
from __future__ import annotations

from typing import NamedTuple

from plant import arm
from plant.arm import Mat2, Vec2
from plant.params import ArmParams

#: |det J| / (L1 L2) = |sin q2| below this is treated as the singular stretched or folded pose.
SINGULARITY_TOLERANCE = 1e-2


#: The FMI log category under which ImpedanceController.fmu reports a SingularJacobianError, so a
#: host can tell the arm's stretched or folded pose from other failures without reading text.
SINGULAR_POSE_CATEGORY = "logSingularPose"


class SingularJacobianError(ValueError):
    """J(q) is too close to singular to invert (the arm is stretched or folded)."""


class Kinematics(NamedTuple):
    """What the control law needs of the measured motion, computed once per evaluation."""

    q: Vec2
    qd: Vec2
    x: Vec2
    xdot: Vec2
    J: Mat2
    Jdot: Mat2


def kinematics(p: ArmParams, q: Vec2, qd: Vec2) -> Kinematics:
    """x, xdot, J and Jdot of the model p at (q, qd)."""
    j = arm.jacobian(p, q[0], q[1])
    return Kinematics(q, qd, arm.forward_kinematics(p, q[0], q[1]), arm.mat_vec(j, qd[0], qd[1]), j,
                      arm.jacobian_dot(p, q[0], q[1], qd[0], qd[1]))


def scaled_model_estimate(est: ArmParams, q: Vec2, qd: Vec2) -> tuple[Mat2, Mat2]:
    """(M_hat, C_hat) from the arm model with the estimated parameters (IC, PIC)."""
    return arm.mass_matrix(est, q[1]), arm.coriolis_matrix(est, q[1], qd[0], qd[1])


def rpic_model_estimate(p: ArmParams, q: Vec2, qd: Vec2, md: float) -> tuple[Mat2, Mat2]:
    """Section 4: M_hat = J^T Md J and C_hat = J^T Md Jdot (NOTES 2.2: not 1/2 dM_hat/dt)."""
    j = arm.jacobian(p, q[0], q[1])
    jd = arm.jacobian_dot(p, q[0], q[1], qd[0], qd[1])
    jt = (j[0], j[2], j[1], j[3])
    m = arm.mat_mul(jt, j)
    cm = arm.mat_mul(jt, jd)
    return (md * m[0], md * m[1], md * m[2], md * m[3]), (md * cm[0], md * cm[1], md * cm[2], md * cm[3])


def check_regular(p: ArmParams, q2: float) -> None:
    """Raise SingularJacobianError when J(q) is too close to singular to invert."""
    ratio = abs(arm.jacobian_determinant(p, q2)) / (p.L1 * p.L2)
    if not ratio >= SINGULARITY_TOLERANCE:
        raise SingularJacobianError(
            f"J(q) is near-singular at q[2] = {q2!r} rad (|det J|/(L1 L2) = {ratio:.3g} "
            f"< {SINGULARITY_TOLERANCE}): the arm reached its stretched or folded pose"
        )


def impedance_torque(
    p: ArmParams, m_hat: Mat2, c_hat: Mat2, kin: Kinematics, fe: Vec2, x_d: Vec2,
    md: float, dd: float, kd: float,
) -> Vec2:
    """Eq. (14) for any estimate (M_hat, C_hat); ``kin`` is the motion under the model p."""
    check_regular(p, kin.q[1])
    x, xdot, qd = kin.x, kin.xdot, kin.qd
    jdqd = arm.mat_vec(kin.Jdot, qd[0], qd[1])
    # task-space acceleration demanded by Eq. (3), minus the Jdot qd drift
    a1 = (-dd * xdot[0] - kd * (x[0] - x_d[0]) + fe[0]) / md - jdqd[0]
    a2 = (-dd * xdot[1] - kd * (x[1] - x_d[1]) + fe[1]) / md - jdqd[1]
    u = arm.solve2(kin.J, a1, a2)
    mu = arm.mat_vec(m_hat, u[0], u[1])
    cq = arm.mat_vec(c_hat, qd[0], qd[1])
    jtf = arm.mat_t_vec(kin.J, fe[0], fe[1])
    return (mu[0] + cq[0] - jtf[0], mu[1] + cq[1] - jtf[1])


def force_gain(m_hat: Mat2, kin: Kinematics, md: float) -> Mat2:
    """d tau / d f_e of Eq. (14), row-major: M_hat J^-1 / md - J^T. Eq. (14) is affine in f_e,
    so tau(f_e) = tau(f_ref) + K (f_e - f_ref) exactly: what a plant fed this gain applies
    inside its substeps (ArmWall's fe_gain, fe_ref). Zero for RPIC, whose f_e terms cancel."""
    j11, j12, j21, j22 = kin.J
    m11, m12, m21, m22 = m_hat
    s = 1.0 / (md * (j11 * j22 - j12 * j21))  # J^-1 = adj(J) / det J, regular (checked by the torque)
    return ((m11 * j22 - m12 * j21) * s - j11, (m12 * j11 - m11 * j12) * s - j21,
            (m21 * j22 - m22 * j21) * s - j12, (m22 * j11 - m21 * j12) * s - j22)


def motion_gains(m_hat: Mat2, kin: Kinematics, md: float, dd: float, kd: float, rpic: bool) -> tuple:
    """(d tau / d q, d tau / d qd), row-major, of the law's impedance at first order: its
    stiffness and damping seen at the joints, -(kd, dd) M_hat / md for Eq. (14) (J^-1 Kd J =
    kd I), -(kd, dd) J^T J for RPIC; the terms from the pose dependence of M_hat, J and the
    Coriolis and Jdot terms are left out. What a plant fed them applies inside its substeps
    (ArmWall's q_gain, qd_gain) to follow the law between samples, and under Jacobi to correct a
    measurement a step old."""
    if rpic:
        j11, j12, j21, j22 = kin.J
        g11, g12, g22 = j11 * j11 + j21 * j21, j11 * j12 + j21 * j22, j12 * j12 + j22 * j22
        g21, a, b = g12, -kd, -dd
    else:
        g11, g12, g21, g22 = m_hat
        a, b = -kd / md, -dd / md
    return (a * g11, a * g12, a * g21, a * g22, b * g11, b * g12, b * g21, b * g22)


def rpic_torque(kin: Kinematics, x_d: Vec2, dd: float, kd: float) -> Vec2:
    """Eq. (20) corrected (NOTES 2.1): tau = -J^T (Dd xdot + Kd (x - x_d)).

    Eq. (14) with the RPIC estimate reduces to this exactly (the f_e terms cancel; the printed
    Eq. (20) keeps a spurious -J^T f_e). Needs no inverse of J, so it is regular everywhere.
    """
    x, xdot = kin.x, kin.xdot
    return arm.mat_t_vec(kin.J, -dd * xdot[0] - kd * (x[0] - x_d[0]), -dd * xdot[1] - kd * (x[1] - x_d[1]))
