"""The passivity valve: the scaling alpha of the impedance centre's velocity, Eqs. (8)-(12)."""
from __future__ import annotations

from math import tanh

from controller.params import ControllerParams, Mode, Valve
from plant.arm import Vec2


def z_value(kd: float, V: Vec2, x: Vec2, x_d: Vec2) -> float:
    """Eq. (9): z = V^T Kd (x - x_d), in W."""
    return kd * (V[0] * (x[0] - x_d[0]) + V[1] * (x[1] - x_d[1]))


def damping_power(dd: float, xdot: Vec2) -> float:
    """xdot^T Dd xdot, the power the impedance's damper dissipates."""
    return dd * (xdot[0] * xdot[0] + xdot[1] * xdot[1])


def alpha_eq12(S: float, P: float, z: float, gamma: float, c: float) -> float:
    """Eq. (12), alpha = (gamma S + P)(1 + (1 - e^-cz)/(1 + e^-cz)) = (gamma S + P)(1 + tanh(cz/2)).

    Satisfies condition (11) for c >= 0.5569 1/W (NOTES 2.3).
    """
    return (gamma * S + P) * (1.0 + tanh(0.5 * c * z))


def alpha_saturating(S: float, P: float, z: float, gamma: float) -> float:
    """alpha = 1 while condition (11) allows it, else the bound -(gamma S + P)/z of (11)."""
    budget = gamma * S + P
    if z < 0.0 and z < -budget:
        return -budget / z
    return 1.0


def alpha(params: ControllerParams, S: float, P: float, z: float) -> float:
    """The scaling of Eq. (8) for the configured mode and valve (IC: alpha = 1)."""
    if params.mode == Mode.IC:
        return 1.0
    if params.valve == Valve.SATURATING:
        return alpha_saturating(S, P, z, params.gamma)
    return alpha_eq12(S, P, z, params.gamma, params.c)
