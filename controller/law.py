"""The controller's outputs at one instant: tau of Eq. (14) for the configured mode, alpha, z, E."""
from __future__ import annotations

from controller.centre import CentreState
from controller.energy import task_energy
from controller.impedance import impedance_torque, rpic_torque, scaled_model_estimate
from controller.params import ControllerParams, Mode
from controller.valve import alpha, damping_power, z_value
from plant import arm
from plant.arm import Vec2


def torque(params: ControllerParams, q: Vec2, qd: Vec2, fe: Vec2, x_d: Vec2) -> Vec2:
    """Joint torque: Eq. (14) with the scaled estimate (IC, PIC), Eq. (20) corrected (RPIC).

    Raises SingularJacobianError for IC and PIC near the stretched or folded pose.
    """
    p = params.model
    if params.mode == Mode.RPIC:
        return rpic_torque(p, q, qd, x_d, params.dd, params.kd)
    m_hat, c_hat = scaled_model_estimate(params.estimate, q, qd)
    return impedance_torque(p, m_hat, c_hat, q, qd, fe, x_d, params.md, params.dd, params.kd)


def task_motion(params: ControllerParams, q: Vec2, qd: Vec2) -> tuple[Vec2, Vec2]:
    """x and xdot from the controller's own kinematic model."""
    p = params.model
    return arm.forward_kinematics(p, q[0], q[1]), arm.mat_vec(arm.jacobian(p, q[0], q[1]), qd[0], qd[1])


def monitors(params: ControllerParams, x: Vec2, xdot: Vec2, s: CentreState) -> tuple[float, float, float]:
    """(alpha, z, E): the valve's scaling (Eqs. 11-12), z (Eq. 9) and E (Eq. 4)."""
    x_d = (s[0], s[1])
    z = z_value(params.kd, params.V, x, x_d)
    a = alpha(params, s[2], damping_power(params.dd, xdot), z)
    return a, z, task_energy(params.md, params.kd, xdot, x, x_d)
