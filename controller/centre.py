"""The impedance centre x_d and the storage S, advanced over a communication step.

Over [t_k, t_k + h) the controller holds its inputs (q, qd, f_e), so x and xdot are constant and
(x_d, S) obey x_d' = alpha V (Eq. 8) and S' = xdot^T Dd xdot + alpha z (Eq. 10, with Eq. 9).
That small ODE is smooth; RK4 with substeps of at most ``MAX_SUBSTEP`` integrates it.
"""
from __future__ import annotations

from math import ceil

from controller.params import ControllerParams
from controller.valve import alpha, z_value
from plant.arm import Vec2

MAX_SUBSTEP = 1e-3

CentreState = tuple[float, float, float]  # (x_d[1], x_d[2], S)


def rates(params: ControllerParams, x: Vec2, P: float, s: CentreState) -> CentreState:
    """(x_d', S') of Eqs. (8) and (10) with x and the damping power P held."""
    V = params.V
    z = z_value(params.kd, V, x, (s[0], s[1]))
    a = alpha(params, s[2], P, z)
    return (a * V[0], a * V[1], P + a * z)


def advance(params: ControllerParams, x: Vec2, P: float, s: CentreState, h: float) -> CentreState:
    """Integrate (x_d, S) over a communication step of length h with held inputs."""
    n = max(1, ceil(h / MAX_SUBSTEP - 1e-9))
    dt = h / n
    for _ in range(n):
        k1 = rates(params, x, P, s)
        k2 = rates(params, x, P, (s[0] + 0.5 * dt * k1[0], s[1] + 0.5 * dt * k1[1], s[2] + 0.5 * dt * k1[2]))
        k3 = rates(params, x, P, (s[0] + 0.5 * dt * k2[0], s[1] + 0.5 * dt * k2[1], s[2] + 0.5 * dt * k2[2]))
        k4 = rates(params, x, P, (s[0] + dt * k3[0], s[1] + dt * k3[1], s[2] + dt * k3[2]))
        w = dt / 6.0
        s = (
            s[0] + w * (k1[0] + 2.0 * (k2[0] + k3[0]) + k4[0]),
            s[1] + w * (k1[1] + 2.0 * (k2[1] + k3[1]) + k4[1]),
            s[2] + w * (k1[2] + 2.0 * (k2[2] + k3[2]) + k4[2]),
        )
    return s
