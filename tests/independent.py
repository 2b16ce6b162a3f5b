"""Independent references for the physics tests: the arm from the geometry of its links, M and C
from its kinetic energy (Lagrange), the wall by hand. Nothing here calls plant/ or controller/.

The symmetric Table 1 arm (m1 = m2, I1 = I2, l1 = l2, L1 = L2) and the axis-aligned wall hide
mistakes that swap a link's parameter or a velocity component, so every physics test runs on
an asymmetric arm and an oblique wall as well.
"""
from __future__ import annotations

import cmath
import math

import numpy as np

from plant.params import ArmParams, WallParams

ARMS = {
    "table1": ArmParams(),
    "asymmetric": ArmParams(m1=4.2, m2=2.7, I1=0.21, I2=0.083, l1=0.23, l2=0.17, L1=0.52, L2=0.41),
}
WALLS = {
    "axis": WallParams(),
    "oblique": WallParams(point=(0.5, 0.1), normal=(-0.8, -0.6)),
}


def end_effector(p: ArmParams, q) -> np.ndarray:
    """Forward kinematics by geometry: the links as rotated vectors in the complex plane."""
    z = p.L1 * cmath.exp(1j * q[0]) + p.L2 * cmath.exp(1j * (q[0] + q[1]))
    return np.array([z.real, z.imag])


def end_effector_velocity(p: ArmParams, q, qd) -> np.ndarray:
    """xdot by geometry: d/dt of L1 e^{i q1} + L2 e^{i (q1 + q2)}."""
    z = 1j * qd[0] * p.L1 * cmath.exp(1j * q[0]) + 1j * (qd[0] + qd[1]) * p.L2 * cmath.exp(1j * (q[0] + q[1]))
    return np.array([z.real, z.imag])


def kinetic_energy(p: ArmParams, q, qd) -> float:
    """T of the two links: translation of each centre of mass plus rotation about it."""
    e1, e12 = cmath.exp(1j * q[0]), cmath.exp(1j * (q[0] + q[1]))
    w1, w12 = qd[0], qd[0] + qd[1]
    v1 = 1j * w1 * p.l1 * e1  # d/dt of l1 e^{i q1}
    v2 = 1j * w1 * p.L1 * e1 + 1j * w12 * p.l2 * e12
    return 0.5 * (p.m1 * abs(v1) ** 2 + p.I1 * w1 ** 2 + p.m2 * abs(v2) ** 2 + p.I2 * w12 ** 2)


def mass_matrix(p: ArmParams, q) -> np.ndarray:
    """The Hessian of T in qd (T is quadratic in qd, so polarisation gives it exactly)."""
    e = np.eye(2)
    t = [kinetic_energy(p, q, e[i]) for i in range(2)]
    m12 = kinetic_energy(p, q, e[0] + e[1]) - t[0] - t[1]
    return np.array([[2 * t[0], m12], [m12, 2 * t[1]]])


def mass_matrix_gradient(p: ArmParams, q, eps: float = 1e-6) -> np.ndarray:
    """dM/dq_k by central differences: entry [k, i, j] = d M_ij / d q_k."""
    out = np.empty((2, 2, 2))
    for k in range(2):
        dq = np.zeros(2)
        dq[k] = eps
        out[k] = (mass_matrix(p, np.add(q, dq)) - mass_matrix(p, np.subtract(q, dq))) / (2 * eps)
    return out


def coriolis_matrix(p: ArmParams, q, qd) -> np.ndarray:
    """C_ij = sum_k c_ijk qd_k with the Christoffel symbols of the first kind of M."""
    dM = mass_matrix_gradient(p, q)
    C = np.zeros((2, 2))
    for i in range(2):
        for j in range(2):
            for k in range(2):
                C[i, j] += 0.5 * (dM[k, i, j] + dM[j, i, k] - dM[i, j, k]) * qd[k]
    return C


def jacobian(p: ArmParams, q, eps: float = 1e-6) -> np.ndarray:
    """dx/dq by central differences of the geometric forward kinematics."""
    J = np.empty((2, 2))
    for j in range(2):
        dq = np.zeros(2)
        dq[j] = eps
        J[:, j] = (end_effector(p, np.add(q, dq)) - end_effector(p, np.subtract(q, dq))) / (2 * eps)
    return J


def jacobian_dot(p: ArmParams, q, qd, eps: float = 1e-4) -> np.ndarray:
    """dJ/dt = sum_k d^2 x / dq_j dq_k qd_k from mixed second differences of the kinematics."""
    Jd = np.zeros((2, 2))
    for j in range(2):
        for k in range(2):
            ej, ek = np.eye(2)[j] * eps, np.eye(2)[k] * eps
            q_ = np.asarray(q, float)
            h = (end_effector(p, q_ + ej + ek) - end_effector(p, q_ + ej - ek)
                 - end_effector(p, q_ - ej + ek) + end_effector(p, q_ - ej - ek)) / (4 * eps * eps)
            Jd[:, j] += h * qd[k]
    return Jd


def wall_force(w: WallParams, x, xdot, clamp: bool = True) -> np.ndarray:
    """NOTES 1 by hand: d = (p - x) . n, d_dot = -xdot . n, f_e = n max(0, ke d + de d_dot) if d > 0."""
    n = np.array(w.normal) / math.hypot(*w.normal)
    d = float(np.dot(np.subtract(w.point, x), n))
    d_dot = -float(np.dot(xdot, n))
    fn = w.ke * d + w.de * d_dot
    if clamp:
        fn = max(0.0, fn) if d > 0.0 else 0.0
    return n * fn
