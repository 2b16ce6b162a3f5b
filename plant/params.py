"""Parameter sets of the arm and the wall, validated on construction."""
from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace


def require_positive(name: str, value: float) -> float:
    """Return ``value`` as a float, or raise ValueError naming it when it is not finite and > 0."""
    v = float(value)
    if not math.isfinite(v) or v <= 0.0:
        raise ValueError(f"{name} must be a finite positive number, got {value!r}")
    return v


def require_nonnegative(name: str, value: float) -> float:
    """Return ``value`` as a float, or raise ValueError naming it when it is not finite and >= 0."""
    v = float(value)
    if not math.isfinite(v) or v < 0.0:
        raise ValueError(f"{name} must be a finite non-negative number, got {value!r}")
    return v


def require_finite(name: str, value: float) -> float:
    """Return ``value`` as a float, or raise ValueError naming it when it is NaN or infinite."""
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return v


@dataclass(frozen=True)
class ArmParams:
    """Table 1: masses (kg), inertias about the centres of mass (kg m^2), centre-of-mass
    distances l (m) and link lengths L (m)."""

    m1: float = 5.0
    m2: float = 5.0
    I1: float = 0.3125
    I2: float = 0.3125
    l1: float = 0.25
    l2: float = 0.25
    L1: float = 0.5
    L2: float = 0.5

    def __post_init__(self) -> None:
        for f in fields(self):
            object.__setattr__(self, f.name, require_positive(f.name, getattr(self, f.name)))

    def scaled(self, mass_scale: float) -> "ArmParams":
        """The estimate m_hat = s m, I_hat = s I of Section 5 (lengths are known exactly)."""
        s = require_positive("mass_scale", mass_scale)
        return replace(self, m1=s * self.m1, m2=s * self.m2, I1=s * self.I1, I2=s * self.I2)


@dataclass(frozen=True)
class WallParams:
    """Kelvin-Voigt wall (NOTES 1): stiffness ke (N/m), damping de (N s/m), a point on the wall
    and the normal pointing from the wall into free space (normalised on construction)."""

    ke: float = 375.0
    de: float = 200.0
    point: tuple[float, float] = (0.55, 0.0)
    normal: tuple[float, float] = (-1.0, 0.0)

    def __post_init__(self) -> None:
        object.__setattr__(self, "ke", require_positive("ke", self.ke))
        object.__setattr__(self, "de", require_nonnegative("de", self.de))
        px = require_finite("wall_point[1]", self.point[0])
        py = require_finite("wall_point[2]", self.point[1])
        nx = require_finite("wall_normal[1]", self.normal[0])
        ny = require_finite("wall_normal[2]", self.normal[1])
        norm = math.hypot(nx, ny)
        if norm < 1e-12:
            raise ValueError(f"wall_normal must be non-zero, got ({nx!r}, {ny!r})")
        object.__setattr__(self, "point", (px, py))
        object.__setattr__(self, "normal", (nx / norm, ny / norm))
