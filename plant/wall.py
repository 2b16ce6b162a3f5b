"""The unilateral Kelvin-Voigt wall of NOTES 1.

With wall point p and unit normal n (pointing from the wall into free space) the penetration is
d = (p - x) . n and its rate d_dot = -xdot . n. In contact (d > 0) the wall pushes with
f_e = n max(0, ke d + de d_dot); it never pulls.
"""
from __future__ import annotations

from plant.params import WallParams

Vec2 = tuple[float, float]


def penetration(w: WallParams, x: Vec2) -> float:
    """d = (p - x) . n: positive inside the wall. Only arithmetic, so the components of x may as
    well be arrays of points (then d is their array)."""
    return (w.point[0] - x[0]) * w.normal[0] + (w.point[1] - x[1]) * w.normal[1]


def normal_force(w: WallParams, x: Vec2, xdot: Vec2) -> float:
    """The magnitude ke d + de d_dot of the Kelvin-Voigt law, unclamped (negative means pulling)."""
    nx, ny = w.normal
    return w.ke * penetration(w, x) - w.de * (xdot[0] * nx + xdot[1] * ny)


def switching_function(w: WallParams, x: Vec2, xdot: Vec2) -> float:
    """min(d, ke d + de d_dot): positive exactly when the wall pushes.

    Continuous in the state, so its zero crossings inside a substep are the contact onsets and
    releases that the integrator locates.
    """
    nx, ny = w.normal
    d = penetration(w, x)
    return min(d, w.ke * d - w.de * (xdot[0] * nx + xdot[1] * ny))


def in_contact(w: WallParams, x: Vec2, xdot: Vec2) -> bool:
    """True when the wall pushes on the end effector."""
    return switching_function(w, x, xdot) > 0.0


def contact_force(w: WallParams, x: Vec2, xdot: Vec2) -> Vec2:
    """f_e, the force of the wall on the end effector in the world frame."""
    if not in_contact(w, x, xdot):
        return (0.0, 0.0)
    fn = normal_force(w, x, xdot)
    return (w.normal[0] * fn, w.normal[1] * fn)
