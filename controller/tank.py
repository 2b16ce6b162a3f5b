"""The coupling tank: the controller's own storage, the impedance's spring and the valve's S, as
the tank for the energy the sampled loop creates (issue 11; the energy tanks of the two-layer
approach, Franken, Stramigioli et al. 2011).

The plant reports the exact energy its actuators received, actuator_work W (the integral of
tau . qd). With it the controller can close the loop's energy balance at a communication point
from its own inputs and state:

    R_hat = E + S - (E0 + S0) + (W - W0) - (KE_hat - KE_hat0),

R of NOTES 5 with the wall's work written as the actuators' work minus the arm's kinetic
energy change (wall_work = W - W0 - (KE - KE0), exact for the plant's own integration), and KE
taken with the controller's estimate of the arm: KE_hat = 1/2 qd^T M_hat qd. E is Eq. (4) for
IC and PIC and Eq. (17) for RPIC, in which KE_hat cancels. With the exact model R_hat is R.

Whatever R_hat is above the allowance a (E0 + S0) (parameter tank_allowance, a = 0.04: the
passivity criterion itself tolerates 0.05), the loop has created: the controller pays it from
its own storage, first from the impedance's spring, 1/2 kd |x - x_d|^2, by moving the centre
x_d towards x along x - x_d, then, once the spring is relaxed, from S (never below 0), so that
R_hat = a (E0 + S0) after the payment as long as the controller holds enough. The spring first:
S is what the valve spends by design (1.3 mJ at the impact, a few uJ after a second), and an
emptied S fails the criterion (min S > 0); the spring holds the contact's energy and relaxing
it lowers the very push that makes the held torque create energy. What it costs is force: the
relaxed centre presses less, for as long as the tank keeps what it paid. It keeps it only while
the loop needs it: the tank owes what it paid, and wherever R_hat is below the allowance it
gives back into the spring (x_d moves away from x along x - x_d) what it owes, up to the
allowance. So it only moves energy between the loop's storage and itself, never makes any, and
R_hat stays at most the allowance either way; where the loop dissipates after an impact what
the impact created, the spring, and with it the force, comes back (PIC at 1 ms with Jacobi: the
final force was 2.2 % lower in the worst phase while the tank kept what it paid, 0.76 % now).
What the tank cannot promise: R <= a (E0 + S0) where R_hat is not
R (model error) or where the controller's inputs lag the plant (Jacobi: a step late).
"""
from __future__ import annotations

from math import sqrt
from typing import NamedTuple

from controller.centre import CentreState
from controller.energy import loop_energy
from controller.impedance import Kinematics
from controller.params import ControllerParams, Mode
from plant import arm
from plant.arm import Mat2


class TankOrigin(NamedTuple):
    """The balance's terms at t0: E0 + S0, W0 and KE_hat0."""

    energy: float
    work: float
    kinetic: float


def estimated_kinetic_energy(params: ControllerParams, kin: Kinematics, m_hat: Mat2 | None = None) -> float:
    """1/2 qd^T M_hat qd with the controller's estimate (the model itself for RPIC, which uses
    none); ``m_hat`` when the caller has it already (the law needs it too: law.model_estimate)."""
    est = params.model if params.mode == Mode.RPIC else params.estimate
    return arm.kinetic_energy(est, kin.q[1], kin.qd[0], kin.qd[1], m_hat)


def origin(params: ControllerParams, kin: Kinematics, x_d: tuple[float, float], S: float, work: float) -> TankOrigin:
    """The origin of the balance at t0, from the first inputs and the initial state."""
    ke = estimated_kinetic_energy(params, kin)
    return TankOrigin(loop_energy(params, ke, kin.x, kin.xdot, x_d) + S, work, ke)


def created_energy(params: ControllerParams, kin: Kinematics, x_d: tuple[float, float], S: float, work: float,
                   o: TankOrigin, m_hat: Mat2 | None = None) -> float:
    """R_hat: the energy the loop has created up to this point, as the controller can tell
    (``m_hat``: M_hat at this motion for IC and PIC, if the caller has it)."""
    ke = estimated_kinetic_energy(params, kin, m_hat)
    return loop_energy(params, ke, kin.x, kin.xdot, x_d) + S - o.energy + (work - o.work) - (ke - o.kinetic)


def paid(S: float, created: float) -> float:
    """The storage after paying ``created`` from it: nothing when nothing was created, and at
    most what it holds. A negative S would undo the valve: Eq. (12) keeps S' >= -gamma S only for
    S >= 0, and below zero alpha grows with |S| and drives S and x_d away without bound."""
    if not created > 0.0 or not S > 0.0:
        return S
    return S - created if created < S else 0.0


def pay(params: ControllerParams, x: tuple[float, float], s: CentreState, created: float,
        o: TankOrigin, owed: float = 0.0) -> tuple[CentreState, float]:
    """((x_d, S), owed) after the tank paid what ``created`` (R_hat) exceeds the allowance: from
    the spring 1/2 kd |x - x_d|^2 first (x_d moves towards the end effector x), then from S; or,
    where R_hat is below the allowance, after it gave back what it owes (what it paid before and
    has not given back) into the spring, up to the allowance."""
    excess = created - params.tank_allowance * o.energy
    if not excess > 0.0 and not (excess < 0.0 and owed > 0.0):  # nothing to pay or give back (also NaN:
        return s, owed  # the caller refuses a non-finite balance); the common case, so it comes first
    ex, ey = x[0] - s[0], x[1] - s[1]
    spring = 0.5 * params.kd * (ex * ex + ey * ey)
    if excess < 0.0:  # give back: x_d moves away from x
        if not spring > 0.0:  # no direction to move it in
            return s, owed
        back = owed if owed < -excess else -excess
        grow = sqrt(1.0 + back / spring)
        return (x[0] - grow * ex, x[1] - grow * ey, s[2]), owed - back
    if excess < spring:  # keep the fraction of x - x_d that holds what is left: sqrt(1 - excess / spring)
        keep = sqrt(1.0 - excess / spring)
        return (x[0] - keep * ex, x[1] - keep * ey, s[2]), owed + excess
    S = paid(s[2], excess - spring)
    return (x[0], x[1], S), owed + spring + (s[2] - S)
