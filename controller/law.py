"""The controller's outputs at one instant: tau for the configured mode, alpha, z and E."""
from __future__ import annotations

from typing import NamedTuple

from controller.centre import CentreState
from controller.energy import task_energy
from controller.impedance import Kinematics, force_gain, impedance_torque, kinematics, motion_gains, \
    rpic_torque, scaled_model_estimate
from controller.params import ControllerParams, Mode
from controller.valve import alpha, damping_power, z_value
from plant.arm import Mat2, Vec2


class Outputs(NamedTuple):
    tau: Vec2
    alpha: float
    z: float
    E: float  # Eq. (4)
    x: Vec2  # end-effector position from the measured q
    P: float  # xdot^T Dd xdot, held over the next step by the centre's ODE
    fe_gain: tuple[float, float, float, float]  # d tau / d f_e (row-major) with fe_feedthrough, else 0
    motion_gain: tuple  # (d tau / d q, d tau / d qd), 8 values, with motion_feedthrough, else 0


def held_motion(params: ControllerParams, q: Vec2, qd: Vec2) -> tuple[Vec2, float]:
    """(x, xdot^T Dd xdot) of the measurement: all the centre's ODE needs over a step."""
    kin = kinematics(params.model, q, qd)
    return kin.x, damping_power(params.dd, kin.xdot)


NO_GAIN = (0.0, 0.0, 0.0, 0.0)
NO_MOTION_GAIN = NO_GAIN + NO_GAIN


def model_estimate(params: ControllerParams, kin: Kinematics) -> tuple[Mat2, Mat2] | None:
    """(M_hat, C_hat) that Eq. (14) uses at the measured motion (IC, PIC); None for RPIC, whose
    Eq. (20) needs none. For a caller that needs M_hat too (the coupling tank) and hands it on."""
    if params.mode == Mode.RPIC:
        return None
    return scaled_model_estimate(params.estimate, kin.q, kin.qd)


def torque(params: ControllerParams, kin: Kinematics, fe: Vec2, x_d: Vec2,
           estimate: tuple[Mat2, Mat2] | None = None) -> tuple[Vec2, tuple, tuple]:
    """Joint torque: Eq. (14) with the scaled estimate (IC, PIC; ``estimate`` when the caller
    has it already: ``model_estimate``), Eq. (20) corrected (RPIC); its gain d tau / d f_e when
    fe_feedthrough is on (NO_GAIN otherwise and for RPIC); and its motion gains when
    motion_feedthrough is on (NO_MOTION_GAIN otherwise).

    Raises SingularJacobianError for IC and PIC near the stretched or folded pose.
    """
    p = params
    if p.mode == Mode.RPIC:
        motion = motion_gains((), kin, p.md, p.dd, p.kd, True) if p.motion_feedthrough else NO_MOTION_GAIN
        return rpic_torque(kin, x_d, p.dd, p.kd), NO_GAIN, motion
    m_hat, c_hat = estimate or scaled_model_estimate(p.estimate, kin.q, kin.qd)
    tau = impedance_torque(p.model, m_hat, c_hat, kin, fe, x_d, p.md, p.dd, p.kd)
    return (tau, force_gain(m_hat, kin, p.md) if p.fe_feedthrough else NO_GAIN,
            motion_gains(m_hat, kin, p.md, p.dd, p.kd, False) if p.motion_feedthrough else NO_MOTION_GAIN)


def evaluate(params: ControllerParams, q: Vec2, qd: Vec2, fe: Vec2, s: CentreState) -> Outputs:
    """Everything the controller outputs for measured (q, qd, f_e) and centre state s."""
    return evaluate_motion(params, kinematics(params.model, q, qd), fe, s)


def evaluate_motion(params: ControllerParams, kin: Kinematics, fe: Vec2, s: CentreState,
                    estimate: tuple[Mat2, Mat2] | None = None) -> Outputs:
    """``evaluate`` for a measured motion whose kinematics (and, optionally, model estimate:
    ``model_estimate``) are known already."""
    x_d = (s[0], s[1])
    P = damping_power(params.dd, kin.xdot)
    z = z_value(params.kd, params.V, kin.x, x_d)
    tau, gain, motion = torque(params, kin, fe, x_d, estimate)
    return Outputs(
        tau, alpha(params, s[2], P, z), z,
        task_energy(params.md, params.kd, kin.xdot, kin.x, x_d), kin.x, P, gain, motion,
    )
