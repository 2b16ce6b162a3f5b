"""Kinematics and dynamics of the planar 2-link arm, Eq. (1): M(q) qdd + C(q, qd) qd = tau + J^T f_e.

2x2 matrices are row-major 4-tuples (a11, a12, a21, a22) and vectors 2-tuples. Every function
takes floats, or numpy arrays of the same shape in place of each float (one entry per instant
of a trajectory): they are written for both. Nothing branches on a value, and the only
functions applied are sin and cos, which ``_trig`` takes from math for a float and from numpy
otherwise, once per call. On floats that is about ten times faster than numpy at this size (the controller
evaluates them every step); on arrays the analysis evaluates a whole run in a few passes.
"""
from __future__ import annotations

import math
from typing import Any

from plant.params import ArmParams

Vec2 = tuple[Any, Any]  # two floats, or two arrays
Mat2 = tuple[Any, Any, Any, Any]


_MATH_TRIG = (math.sin, math.cos)


def _trig(a):
    """(sin, cos) for the kind of ``a``: math's for a float, numpy's elementwise ones otherwise
    (imported on demand: plant/ needs no numpy for floats)."""
    if type(a) is float:
        return _MATH_TRIG
    import numpy

    return numpy.sin, numpy.cos


def mass_matrix(p: ArmParams, q2: float) -> Mat2:
    """Inertia matrix M(q) of Eq. (1) (NOTES 1; I_i about the centre of mass)."""
    c2 = _trig(q2)[1](q2)
    m12 = p.m2 * (p.l2 * p.l2 + p.L1 * p.l2 * c2) + p.I2
    m11 = p.m1 * p.l1 * p.l1 + p.I1 + p.m2 * (p.L1 * p.L1 + p.l2 * p.l2 + 2.0 * p.L1 * p.l2 * c2) + p.I2
    m22 = p.m2 * p.l2 * p.l2 + p.I2
    return (m11, m12, m12, m22)


def coriolis_matrix(p: ArmParams, q2: float, qd1: float, qd2: float) -> Mat2:
    """C(q, qd) of Eq. (1), the factorisation that makes dM/dt - 2C skew-symmetric."""
    h = -p.m2 * p.L1 * p.l2 * _trig(q2)[0](q2)
    return (h * qd2, h * (qd1 + qd2), -h * qd1, 0.0)


def forward_kinematics(p: ArmParams, q1: float, q2: float) -> Vec2:
    """End-effector position x(q) in the world frame."""
    sin, cos = _trig(q1)
    q12 = q1 + q2
    return (p.L1 * cos(q1) + p.L2 * cos(q12), p.L1 * sin(q1) + p.L2 * sin(q12))


def jacobian(p: ArmParams, q1: float, q2: float) -> Mat2:
    """J(q) = dx/dq."""
    sin, cos = _trig(q1)
    q12 = q1 + q2
    s1, c1, s12, c12 = sin(q1), cos(q1), sin(q12), cos(q12)
    return (-p.L1 * s1 - p.L2 * s12, -p.L2 * s12, p.L1 * c1 + p.L2 * c12, p.L2 * c12)


def jacobian_determinant(p: ArmParams, q2: float) -> float:
    """det J(q) = L1 L2 sin q2: zero at the stretched (q2 = 0) and folded (q2 = pi) poses."""
    return p.L1 * p.L2 * _trig(q2)[0](q2)


def jacobian_dot(p: ArmParams, q1: float, q2: float, qd1: float, qd2: float) -> Mat2:
    """dJ/dt along the motion (the "J(qd)" of Eqs. (2) and (14))."""
    sin, cos = _trig(q1)
    q12, w12 = q1 + q2, qd1 + qd2
    s1, c1, s12, c12 = sin(q1), cos(q1), sin(q12), cos(q12)
    return (
        -p.L1 * c1 * qd1 - p.L2 * c12 * w12,
        -p.L2 * c12 * w12,
        -p.L1 * s1 * qd1 - p.L2 * s12 * w12,
        -p.L2 * s12 * w12,
    )


def kinetic_energy(p: ArmParams, q2: float, qd1: float, qd2: float, m: Mat2 | None = None) -> float:
    """1/2 qd^T M(q) qd (``m``: M(q) itself, when the caller has it already)."""
    m11, m12, _, m22 = m or mass_matrix(p, q2)
    return 0.5 * (m11 * qd1 * qd1 + 2.0 * m12 * qd1 * qd2 + m22 * qd2 * qd2)


def mat_vec(a: Mat2, v1: float, v2: float) -> Vec2:
    """a v for a 2x2 row-major matrix."""
    return (a[0] * v1 + a[1] * v2, a[2] * v1 + a[3] * v2)


def mat_t_vec(a: Mat2, v1: float, v2: float) -> Vec2:
    """a^T v for a 2x2 row-major matrix."""
    return (a[0] * v1 + a[2] * v2, a[1] * v1 + a[3] * v2)


def mat_mul(a: Mat2, b: Mat2) -> Mat2:
    """a b for 2x2 row-major matrices."""
    return (
        a[0] * b[0] + a[1] * b[2], a[0] * b[1] + a[1] * b[3],
        a[2] * b[0] + a[3] * b[2], a[2] * b[1] + a[3] * b[3],
    )


def solve2(a: Mat2, b1: float, b2: float) -> Vec2:
    """Solve a y = b by Cramer's rule (a is 2x2 and regular)."""
    det = a[0] * a[3] - a[1] * a[2]
    return ((a[3] * b1 - a[1] * b2) / det, (a[0] * b2 - a[2] * b1) / det)


def forward_dynamics(
    p: ArmParams, q: Vec2, qd: Vec2, tau: Vec2, fe: Vec2
) -> Vec2:
    """qdd from Eq. (1): M qdd = tau + J^T f_e - C qd."""
    q1, q2 = q
    qd1, qd2 = qd
    jt = mat_t_vec(jacobian(p, q1, q2), fe[0], fe[1])
    cq = mat_vec(coriolis_matrix(p, q2, qd1, qd2), qd1, qd2)
    return solve2(mass_matrix(p, q2), tau[0] + jt[0] - cq[0], tau[1] + jt[1] - cq[1])
