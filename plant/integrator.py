"""Advance the arm and wall over one communication step with the joint torque held (zero-order hold).

Fixed-step RK4 substeps no longer than ``max_substep``. The wall force is only piecewise smooth:
it jumps by de * d_dot at contact onset and has a kink at release. Stepping over those instants
pollutes every energy figure (NOTES 3), so each substep is integrated with the contact mode held
(the active Kelvin-Voigt law extended smoothly, or no force), and when the mode at the end of
the substep disagrees with the state, the zero of the switching function min(d, ke d + de d_dot)
is located with the Illinois method on the RK4 flow and the substep is restarted from there in
the other mode.

The state is (q1, q2, qd1, qd2, actuator_work, wall_work): the two work integrals ride along in
the same RK4 stages, so KE(t) - KE(0) - actuator_work + wall_work is integration error only.

With ArmWall's ``port_guard`` on, each step has a ``Guard`` (``port_guard_dynamics``): a
one-sided damper, inside ``derivatives``, that keeps the power the held torque delivers at or
below the power the sample accounted (see there). ``advance`` takes it as an argument, made once
per communication step; without one (the guard off) the code path is today's.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from math import ceil, cos, sin
from typing import NamedTuple, Optional, Sequence

from plant import arm, wall
from plant.params import ArmParams, WallParams

State = tuple[float, float, float, float, float, float]

_MAX_SWITCHES_PER_SUBSTEP = 8
_ROOT_ITERATIONS = 80


@dataclass(frozen=True)
class PlantModel:
    """The arm and wall as the constants the right-hand side needs, computed once."""

    arm: ArmParams
    wall: WallParams

    @cached_property
    def coefficients(self) -> tuple[float, ...]:
        p, w = self.arm, self.wall
        a = p.m1 * p.l1 ** 2 + p.I1 + p.m2 * (p.L1 ** 2 + p.l2 ** 2) + p.I2
        b = p.m2 * p.L1 * p.l2
        d = p.m2 * p.l2 ** 2 + p.I2
        return (a, b, d, p.L1, p.L2, w.ke, w.de, w.point[0], w.point[1], w.normal[0], w.normal[1])

    @cached_property
    def inertia_lower_bound(self) -> float:
        """A lower bound of the smallest eigenvalue of M(q) over every pose (kg m^2):
        min det M / max trace M, with det M = a d - d^2 - b^2 cos^2 q2 > 0."""
        a, b, d = self.coefficients[:3]
        return (a * d - d * d - b * b) / (a + 2.0 * b + d)


class Feed(NamedTuple):
    """The contact force fed through to the torque inside the plant's substeps (ArmWall's inputs
    fe_gain and fe_ref, from the controller): tau_eff(t) = tau + K (f_e(t) - f_ref), with K the
    controller's d tau / d f_e at the f_e = f_ref its tau was computed from."""

    k11: float
    k12: float
    k21: float
    k22: float
    r1: float
    r2: float


class Motion(NamedTuple):
    """The controller's first-order response to the motion, fed through to the torque inside the
    plant's substeps (ArmWall's inputs q_gain, qd_gain, q_ref, qd_ref): tau_eff(t) = tau +
    Kq (q(t) - q_ref) + Kqd (qd(t) - qd_ref), Kq and Kqd row-major, at the (q_ref, qd_ref) the
    controller's tau was computed from. Under Jacobi that reference is a step old, so the feed
    also corrects the controller's stale measurement."""

    a11: float
    a12: float
    a21: float
    a22: float
    b11: float
    b12: float
    b21: float
    b22: float
    q1: float
    q2: float
    w1: float
    w2: float


FeedGains = tuple[float, float]  # K n of a Feed: the torque per newton of the wall's normal force
MotionGains = tuple[float, float, float, float, float, float, float, float]  # Kq, Kqd of a Motion


Folded = tuple[float, float, Optional[FeedGains], Optional[MotionGains]]


def fold(tau1: float, tau2: float, feed: "Optional[Sequence[float]]", motion: "Optional[Sequence[float]]",
         normal: tuple[float, float]) -> Folded:
    """The fed torque split into what is constant over the step and the gains on the state
    (``feed`` and ``motion`` in the layout of Feed and Motion; ``normal``: the wall's unit normal n):
    tau_eff(t) = tau + K (f_e(t) - f_ref) + Kq (q(t) - q_ref) + Kqd (qd(t) - qd_ref)
    = base + (K n) f_n(t) + Kq q(t) + Kqd qd(t), base = tau - K f_ref - Kq q_ref - Kqd qd_ref,
    taken once per communication step so that ``derivatives`` adds only the products (it runs
    sixteen times a step and more); the wall pushes along n alone (f_e = n f_n), so the force
    feed is the two gains K n. Returns (base1, base2, K n or None, (Kq, Kqd) or None)."""
    kf = km = None
    if feed is not None:
        k11, k12, k21, k22, r1, r2 = feed
        nx, ny = normal
        tau1, tau2 = tau1 - (k11 * r1 + k12 * r2), tau2 - (k21 * r1 + k22 * r2)
        kf = (k11 * nx + k12 * ny, k21 * nx + k22 * ny)
    if motion is not None:
        a11, a12, a21, a22, b11, b12, b21, b22, qr1, qr2, wr1, wr2 = motion
        tau1 -= a11 * qr1 + a12 * qr2 + b11 * wr1 + b12 * wr2
        tau2 -= a21 * qr1 + a22 * qr2 + b21 * wr1 + b22 * wr2
        km = (a11, a12, a21, a22, b11, b12, b21, b22)
    return tau1, tau2, kf, km


def derivatives(k: tuple[float, ...], y: State, contact: bool, tau1: float, tau2: float,
                guard: "Optional[Guard]" = None, feed: Optional[FeedGains] = None,
                motion: Optional[MotionGains] = None) -> State:
    """d/dt of the plant state, Eq. (1) with the wall force of the held contact mode; with the
    gains of a force ``feed`` and a ``motion`` feed (``fold``: tau1, tau2 are then the folded
    base) and a ``guard`` (port_guard on, see ``Guard``) under their effective torque, the feeds
    first.

    Written out in scalars because it runs forty times per 1 ms communication step; it is the
    same physics as ``arm.forward_dynamics`` with ``wall.contact_force`` (a test holds them equal).
    Feed and guard are inside, not wrappers around it, so that they cost no second call per stage.
    """
    a, b, d, L1, L2, ke, de, px, py, nx, ny = k
    q1, q2, w1, w2 = y[0], y[1], y[2], y[3]
    s1, c1 = sin(q1), cos(q1)
    s12, c12 = sin(q1 + q2), cos(q1 + q2)
    s2, c2 = sin(q2), cos(q2)
    j11 = -L1 * s1 - L2 * s12
    j12 = -L2 * s12
    j21 = L1 * c1 + L2 * c12
    j22 = L2 * c12
    if contact:
        vx = j11 * w1 + j12 * w2
        vy = j21 * w1 + j22 * w2
        fn = ke * ((px - L1 * c1 - L2 * c12) * nx + (py - L1 * s1 - L2 * s12) * ny) - de * (vx * nx + vy * ny)
        fx, fy = nx * fn, ny * fn
        pw = -(vx * fx + vy * fy)
        if feed is not None:  # K f_e = (K n) f_n; out of contact f_e = 0: the base alone
            kn1, kn2 = feed
            tau1, tau2 = tau1 + kn1 * fn, tau2 + kn2 * fn
    else:
        fx = fy = pw = 0.0
    if motion is not None:
        a11, a12, a21, a22, b11, b12, b21, b22 = motion
        tau1 += a11 * q1 + a12 * q2 + b11 * w1 + b12 * w2
        tau2 += a21 * q1 + a22 * q2 + b21 * w1 + b22 * w2
    power = tau1 * w1 + tau2 * w2  # the actuators' power, and the guard's test
    if guard is not None:
        excess = power - guard.accounted_power
        if excess > 0.0:
            ww = w1 * w1 + w2 * w2
            if ww > 0.0:
                beta = excess / ww
                if beta > guard.beta_max:
                    beta = guard.beta_max
                    guard.capped[0] += 1
                tau1, tau2 = tau1 - beta * w1, tau2 - beta * w2
                power = tau1 * w1 + tau2 * w2
    if contact:
        g1 = tau1 + j11 * fx + j21 * fy
        g2 = tau2 + j12 * fx + j22 * fy
    else:
        g1, g2 = tau1, tau2
    h = -b * s2
    r1 = g1 - h * (w2 * w1 + (w1 + w2) * w2)
    r2 = g2 + h * w1 * w1
    m11 = a + 2.0 * b * c2
    m12 = d + b * c2
    det = m11 * d - m12 * m12
    return (w1, w2, (d * r1 - m12 * r2) / det, (m11 * r2 - m12 * r1) / det, power, pw)


def substeps(h: float, max_substep: float) -> tuple[int, float]:
    """How many RK4 substeps a communication step of length h makes, and their length."""
    n = max(1, ceil(h / max_substep - 1e-9))
    return n, h / n


#: The guard's damping is capped at lambda_min(M) / max(GUARD_TIME_CONSTANT, dt) (dt the RK4
#: substep): the guard damps no faster than this time constant, a property of the element and
#: not of the numerics, so a run converges as max_substep shrinks below it (a cap of
#: lambda_min / dt would make the guard itself change with max_substep, and without a cap the
#: exact law stalls an arm at rest); and beta dt / lambda_min(M) <= 1 keeps RK4 stable
#: (its interval reaches 2.78). 0.25 ms is the default max_substep: the strongest damping the
#: default substeps resolve.
GUARD_TIME_CONSTANT = 2.5e-4


class Guard:
    """ArmWall's ``port_guard`` over one communication step (see ``port_guard_dynamics``):
    what the step accounts, the damping cap, and how many evaluations hit it (a step with none
    keeps the guarantee). ``derivatives`` applies it."""

    __slots__ = ("accounted_power", "beta_max", "capped")

    def __init__(self, accounted_power: float, beta_max: float):
        self.accounted_power = accounted_power  # p_k = tau_k . qd(t_k) (W)
        self.beta_max = beta_max  # N m s/rad
        self.capped = [0]


def port_guard_dynamics(model: PlantModel, y: State, tau1: float, tau2: float, h: float,
                        max_substep: float) -> Guard:
    """The guard of ArmWall's ``port_guard`` for the communication step that starts at state y
    with the torque (tau1, tau2) held over a length h.

    The law: a sampled controller accounts its torque's power as p_k = tau_k . qd(t_k) over
    the whole step, while the plant receives tau_k . qd(t) at every instant; what the difference
    adds up to, G_k = integral of tau_k . qd dt - h p_k, is energy the sampling generates. The
    guard applies, inside every RK4 stage,

        tau_eff(t) = tau_k - beta(t) qd(t),
        beta(t) = min(beta_max, max(0, tau_k . qd(t) - p_k) / |qd(t)|^2)   (0 when qd = 0),

    so that the power delivered, tau_eff . qd = min(tau_k . qd, p_k), never exceeds the
    accounted power: a one-sided adaptive damper, the passivity controller of Hannaford and Ryu
    (IEEE Trans. Robotics and Automation 18(1), 2002, "Time-domain passivity control of haptic
    interfaces") acting continuously at the plant's side of the sampling instead of once per
    sample. It only removes energy (beta >= 0), never adds.

    The guarantee: actuator_work integrates tau_eff . qd in the same RK4 stages, and RK4's
    weights are positive and integrate a constant exactly, so over every step
    actuator_work(t_k+1) - actuator_work(t_k) <= h p_k up to round-off, i.e. G_k <= 0, as long
    as beta stays below its cap. The cap beta_max = lambda_min(M) / max(GUARD_TIME_CONSTANT, dt)
    keeps the explicit substeps stable and the element independent of them: the exact law needs unbounded damping when a braking torque
    (p_k < 0) meets a motion that comes to rest inside the step (no finite force can then take
    the accounted energy out), and there the guard removes what a damper of beta_max can; the
    guarantee does not hold in such a step. The dynamics see tau_eff, so the plant's energy
    balance KE(t) - KE(0) - actuator_work + wall_work stays at integration error.

    The kink of min(.) (where tau_k . qd(t) crosses p_k, e.g. right at t_k) makes the
    right-hand side only Lipschitz, so RK4 loses its fourth order locally around it; the
    energy guarantee above does not depend on the order.
    """
    p = tau1 * y[2] + tau2 * y[3]
    return Guard(p, model.inertia_lower_bound / max(GUARD_TIME_CONSTANT, substeps(h, max_substep)[1]))


def rk4_step(k: tuple[float, ...], y: State, dt: float, contact: bool, tau1: float, tau2: float,
             guard: Optional[Guard] = None, feed: Optional[FeedGains] = None,
             motion: Optional[MotionGains] = None) -> State:
    """One classical RK4 step of length dt with the contact mode held (and the step's guard and
    folded feeds, see ``fold``)."""
    f = derivatives
    k1 = f(k, y, contact, tau1, tau2, guard, feed, motion)
    hd = 0.5 * dt
    y2 = (y[0] + hd * k1[0], y[1] + hd * k1[1], y[2] + hd * k1[2], y[3] + hd * k1[3], 0.0, 0.0)
    k2 = f(k, y2, contact, tau1, tau2, guard, feed, motion)
    y3 = (y[0] + hd * k2[0], y[1] + hd * k2[1], y[2] + hd * k2[2], y[3] + hd * k2[3], 0.0, 0.0)
    k3 = f(k, y3, contact, tau1, tau2, guard, feed, motion)
    y4 = (y[0] + dt * k3[0], y[1] + dt * k3[1], y[2] + dt * k3[2], y[3] + dt * k3[3], 0.0, 0.0)
    k4 = f(k, y4, contact, tau1, tau2, guard, feed, motion)
    s = dt / 6.0
    return (
        y[0] + s * (k1[0] + 2.0 * (k2[0] + k3[0]) + k4[0]),
        y[1] + s * (k1[1] + 2.0 * (k2[1] + k3[1]) + k4[1]),
        y[2] + s * (k1[2] + 2.0 * (k2[2] + k3[2]) + k4[2]),
        y[3] + s * (k1[3] + 2.0 * (k2[3] + k3[3]) + k4[3]),
        y[4] + s * (k1[4] + 2.0 * (k2[4] + k3[4]) + k4[4]),
        y[5] + s * (k1[5] + 2.0 * (k2[5] + k3[5]) + k4[5]),
    )


def switching(k: tuple[float, ...], y: State) -> float:
    """``wall.switching_function`` of a plant state, in scalars for the substep loop (a test
    holds the two equal)."""
    _, _, _, L1, L2, ke, de, px, py, nx, ny = k
    q1, q12, w1, w2 = y[0], y[0] + y[1], y[2], y[3]
    s1, c1, s12, c12 = sin(q1), cos(q1), sin(q12), cos(q12)
    vx = (-L1 * s1 - L2 * s12) * w1 - L2 * s12 * w2
    vy = (L1 * c1 + L2 * c12) * w1 + L2 * c12 * w2
    d = (px - L1 * c1 - L2 * c12) * nx + (py - L1 * s1 - L2 * s12) * ny
    return min(d, ke * d - de * (vx * nx + vy * ny))


def task_state(model: PlantModel, y: State) -> tuple[arm.Vec2, arm.Vec2]:
    """End-effector position and velocity of a plant state."""
    p = model.arm
    x = arm.forward_kinematics(p, y[0], y[1])
    xdot = arm.mat_vec(arm.jacobian(p, y[0], y[1]), y[2], y[3])
    return x, xdot


def switching_value(model: PlantModel, y: State) -> float:
    """The wall's switching function at a plant state (positive while the wall pushes)."""
    x, xdot = task_state(model, y)
    return wall.switching_function(model.wall, x, xdot)


def _locate_switch(
    k: tuple[float, ...], y: State, dt: float, contact: bool,
    tau1: float, tau2: float, phi_a: float, phi_b: float, guard: Optional[Guard] = None,
    feed: Optional[FeedGains] = None, motion: Optional[MotionGains] = None,
) -> float:
    """Time in (0, dt] at which the switching function changes sign along the held-mode flow.

    Illinois method; returns the end of the final bracket that lies on the new side, so the state
    there is consistent with the mode that follows.
    """
    ta, tb = 0.0, dt
    side = 0
    for _ in range(_ROOT_ITERATIONS):
        if tb - ta <= 1e-15 + 1e-13 * dt:
            break
        t = tb - phi_b * (tb - ta) / (phi_b - phi_a)
        if not ta < t < tb:
            t = 0.5 * (ta + tb)
        phi = switching(k, rk4_step(k, y, t, contact, tau1, tau2, guard, feed, motion))
        if (phi > 0.0) == (phi_b > 0.0):
            tb, phi_b = t, phi
            if side == -1:
                phi_a *= 0.5
            side = -1
        else:
            ta, phi_a = t, phi
            if side == 1:
                phi_b *= 0.5
            side = 1
    return tb


def advance(
    model: PlantModel, y: State, contact: bool, tau1: float, tau2: float, h: float, max_substep: float,
    guard: Optional[Guard] = None, feed: Optional[Feed] = None, motion: Optional[Motion] = None,
) -> tuple[State, bool]:
    """Integrate over a communication step of length h with tau held; returns (state, contact).

    ``contact`` is the wall mode at the start; it is carried between calls, not re-derived from
    the state, because right after a located switch the switching function is zero to round-off.
    ``guard``: the step's ``port_guard_dynamics`` when ArmWall's port_guard is on (the located
    switches then follow the guarded flow too); ``feed`` and ``motion``: the controller's force
    feedback and its response to the motion, when their gains are connected (``Feed``, ``Motion``).
    """
    return advance_folded(model, y, contact, fold(tau1, tau2, feed, motion, model.wall.normal), h, max_substep,
                          guard)


def advance_folded(model: PlantModel, y: State, contact: bool, fed: Folded, h: float, max_substep: float,
                   guard: Optional[Guard] = None) -> tuple[State, bool]:
    """``advance`` with the held torque and its feeds already folded (``fold``), as ArmWall
    takes them once per step for the step and its outputs."""
    k = model.coefficients
    n, dt = substeps(h, max_substep)
    tau1, tau2, feed, motion = fed
    for _ in range(n):
        rem = dt
        for _ in range(_MAX_SWITCHES_PER_SUBSTEP):
            y1 = rk4_step(k, y, rem, contact, tau1, tau2, guard, feed, motion)
            phi1 = switching(k, y1)
            if (phi1 > 0.0) == contact:
                y = y1
                break
            phi0 = switching(k, y)
            if (phi0 > 0.0) == (phi1 > 0.0):
                # No bracket: the switch is at the start of the substep (grazing or round-off).
                y, contact = y1, phi1 > 0.0
                break
            t = _locate_switch(k, y, rem, contact, tau1, tau2, phi0, phi1, guard, feed, motion)
            y = rk4_step(k, y, t, contact, tau1, tau2, guard, feed, motion)
            contact = not contact
            rem -= t
            if rem <= 1e-15:
                break
        else:
            y = rk4_step(k, y, rem, contact, tau1, tau2, guard, feed, motion)
    return y, contact
