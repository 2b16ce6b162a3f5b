"""The mechanic energies of Section 2 and 4."""
from __future__ import annotations

from controller.params import ControllerParams, Mode
from plant.arm import Vec2


def task_energy(md: float, kd: float, xdot: Vec2, x: Vec2, x_d: Vec2) -> float:
    """Eq. (4): E = 1/2 xdot^T Md xdot + 1/2 (x - x_d)^T Kd (x - x_d)."""
    ex, ey = x[0] - x_d[0], x[1] - x_d[1]
    return 0.5 * md * (xdot[0] ** 2 + xdot[1] ** 2) + 0.5 * kd * (ex * ex + ey * ey)


def robust_energy(kinetic: float, kd: float, x: Vec2, x_d: Vec2) -> float:
    """Eq. (17) with E_m = 1/2 qd^T (M - J^T Md J) qd: E = 1/2 qd^T M qd + 1/2 kd |x - x_d|^2.

    ``kinetic`` is 1/2 qd^T M qd of the true arm (NOTES 2.4): an analysis quantity.
    """
    ex, ey = x[0] - x_d[0], x[1] - x_d[1]
    return kinetic + 0.5 * kd * (ex * ex + ey * ey)


def loop_energy(params: ControllerParams, kinetic, x: Vec2, xdot: Vec2, x_d: Vec2):
    """The E that R is built on (NOTES 5): Eq. (4) for IC and PIC, Eq. (17) for RPIC, with
    ``kinetic`` = 1/2 qd^T M qd. Floats, or arrays over a run."""
    if params.mode == Mode.RPIC:
        return robust_energy(kinetic, params.kd, x, x_d)
    return task_energy(params.md, params.kd, xdot, x, x_d)
