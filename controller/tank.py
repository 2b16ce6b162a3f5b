"""The coupling tank: the valve's storage S as the tank for the energy the sampled loop creates
(issue 11; the energy tanks of the two-layer approach, Franken, Stramigioli et al. 2011).

The plant reports the exact energy its actuators received, actuator_work W (the integral of
tau . qd). With it the controller can close the loop's energy balance at a communication point
from its own inputs and state:

    R_hat = E + S - (E0 + S0) + (W - W0) - (KE_hat - KE_hat0),

R of NOTES 5 with the wall's work written as the actuators' work minus the arm's kinetic
energy change (wall_work = W - W0 - (KE - KE0), exact for the plant's own integration), and KE
taken with the controller's estimate of the arm: KE_hat = 1/2 qd^T M_hat qd. E is Eq. (4) for
IC and PIC and Eq. (17) for RPIC, in which KE_hat cancels. With the exact model R_hat is R.

Whatever R_hat is above zero, the loop has created: the tank pays it, S <- S - R_hat, so that
R_hat = 0 after the payment, as long as S holds enough; an empty tank pays what it has and S
stays at 0 (the verdict then fails on min S > 0, and R shows what was not paid). The storage is
what the valve lets the centre spend (alpha grows with S), so the payment costs the centre's
travel, not the torque. What the tank cannot promise: S > 0 once the payments exceed what the
damper returns to it, and R <= 0 where R_hat is not R (model error) or where the controller's
inputs lag the plant (Jacobi: a step late).
"""
from __future__ import annotations

from typing import NamedTuple

from controller.energy import loop_energy
from controller.impedance import Kinematics
from controller.params import ControllerParams, Mode
from plant import arm


class TankOrigin(NamedTuple):
    """The balance's terms at t0: E0 + S0, W0 and KE_hat0."""

    energy: float
    work: float
    kinetic: float


def estimated_kinetic_energy(params: ControllerParams, kin: Kinematics) -> float:
    """1/2 qd^T M_hat qd with the controller's estimate (the model itself for RPIC, which uses none)."""
    est = params.model if params.mode == Mode.RPIC else params.estimate
    return arm.kinetic_energy(est, kin.q[1], kin.qd[0], kin.qd[1])


def balance_energy(params: ControllerParams, kin: Kinematics, x_d: tuple[float, float], kinetic: float) -> float:
    """The E that R is built on, with KE_hat for Eq. (17)'s kinetic energy."""
    return loop_energy(params, kinetic, kin.x, kin.xdot, x_d)


def origin(params: ControllerParams, kin: Kinematics, x_d: tuple[float, float], S: float, work: float) -> TankOrigin:
    """The origin of the balance at t0, from the first inputs and the initial state."""
    ke = estimated_kinetic_energy(params, kin)
    return TankOrigin(balance_energy(params, kin, x_d, ke) + S, work, ke)


def created_energy(params: ControllerParams, kin: Kinematics, x_d: tuple[float, float], S: float, work: float,
                   o: TankOrigin) -> float:
    """R_hat: the energy the loop has created up to this point, as the controller can tell."""
    ke = estimated_kinetic_energy(params, kin)
    return balance_energy(params, kin, x_d, ke) + S - o.energy + (work - o.work) - (ke - o.kinetic)


def paid(S: float, created: float) -> float:
    """The storage after the tank paid for what was created: nothing when nothing was, and at
    most what it holds. A negative S would undo the valve: Eq. (12) keeps S' >= -gamma S only for
    S >= 0, and below zero alpha grows with |S| and drives S and x_d away without bound."""
    if not created > 0.0 or not S > 0.0:
        return S
    return S - created if created < S else 0.0
