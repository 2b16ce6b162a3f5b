"""The plant's parameters: one table (name, unit, description, default, valid range) that the
FMU, the master's runs, the SSP writer, the studies and the analysis all read, and the
validated parameter sets built from it.

The ranges are generous physical bounds, not tuning advice: a value outside them is a typo or a
unit mistake (a mass of 1e200 kg), and refusing it up front keeps the numerics from overflowing.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Mapping, Optional, Sequence


@dataclass(frozen=True)
class Parameter:
    """One FMU parameter: its contract name, unit, description, default and valid range.

    The range is [minimum, maximum], with the lower end excluded when ``exclusive`` (a mass > 0);
    ``choices`` lists the valid values of an Integer parameter (with a meaning each).
    """

    name: str
    unit: str
    description: str
    default: float
    minimum: float = -math.inf
    maximum: float = math.inf
    exclusive: bool = False
    choices: Optional[Mapping[int, str]] = None
    #: why the lower bound is where it is, said when a value falls below it
    minimum_reason: str = ""
    #: (switch, value): the parameter has an effect only while that parameter of the same FMU
    #: has that value (tank_allowance: coupling_tank = 1); a run that sets it otherwise is refused
    needs: Optional[tuple[str, int]] = None

    @property
    def integer(self) -> bool:
        return self.choices is not None

    def check(self, value: float) -> float:
        """``value`` as the parameter's type; ValueError naming the parameter when it is out of range."""
        if self.choices is not None:
            v = float(value)
            if not v.is_integer() or int(v) not in self.choices:  # a whole number said as one: "got 3", not 3.0
                raise ValueError(f"{self.name} must be {self.range_text()}, got {int(v) if v.is_integer() else value!r}")
            return int(v)
        v = float(value)
        low_ok = v > self.minimum if self.exclusive else v >= self.minimum
        if self.minimum_reason and v < self.minimum:
            raise ValueError(f"{self.name} must be at least {self.minimum:g} {self.unit} {self.minimum_reason}, "
                             f"got {value!r}")
        if not (low_ok and v <= self.maximum):  # also false for NaN
            raise ValueError(f"{self.name} must be {self.range_text()}, got {value!r}")
        return v

    def range_text(self) -> str:
        """The valid range in words: "in (0, 1e+04]", "in [-1000, 1000]", "one of 0 (IC), 1 (PIC)"."""
        if self.choices is not None:
            return "one of " + ", ".join(f"{k} ({v})" for k, v in self.choices.items())
        return f"in {'(' if self.exclusive else '['}{self.minimum:g}, {self.maximum:g}]"


def table(parameters: Sequence[Parameter]) -> dict[str, Parameter]:
    """Name -> Parameter, in the FMU's order."""
    return {p.name: p for p in parameters}


def defaults(parameters: Mapping[str, Parameter]) -> dict[str, float]:
    """Name -> default of a table."""
    return {name: p.default for name, p in parameters.items()}


def checked(parameters: Mapping[str, Parameter], values: Mapping[str, float]) -> dict[str, float]:
    """Every parameter of the table with ``values`` over the defaults, each checked; ValueError
    naming an unknown name or the first value out of range."""
    unknown = [n for n in values if n not in parameters]
    if unknown:
        raise ValueError(f"unknown parameter {', '.join(repr(u) for u in unknown)}; known: {', '.join(parameters)}")
    return {n: p.check(values.get(n, p.default)) for n, p in parameters.items()}


def positive(name: str, unit: str, description: str, default: float, maximum: float) -> Parameter:
    """A parameter in (0, maximum]."""
    return Parameter(name, unit, description, default, 0.0, maximum, exclusive=True)


def bounded(name: str, unit: str, description: str, default: float, bound: float) -> Parameter:
    """A parameter in [-bound, bound]."""
    return Parameter(name, unit, description, default, -bound, bound)


#: The smallest mass, inertia and length of a link: a positive value far below it (1e-200 m,
#: 1e-300 kg) passed the check and then made the mass matrix or the Jacobian singular in double
#: precision, a ZeroDivisionError at the first step rather than a refusal naming it.
ARM_MINIMUM = 1e-6


def arm(name: str, unit: str, description: str, default: float, maximum: float) -> Parameter:
    """A link's mass, inertia or length: in [ARM_MINIMUM, maximum]."""
    return Parameter(name, unit, description, default, ARM_MINIMUM, maximum,
                     minimum_reason="(far smaller links make the mass matrix or the Jacobian singular in double precision)")


#: Table 1 of the paper (NOTES 1): I_i about the centre of mass. The controller's model estimate
#: has the same rows (controller/params.py).
ARM_TABLE: tuple[Parameter, ...] = (
    arm("m1", "kg", "mass of link 1", 5.0, 1e4),
    arm("m2", "kg", "mass of link 2", 5.0, 1e4),
    arm("I1", "kg.m2", "inertia of link 1 about its centre of mass", 0.3125, 1e4),
    arm("I2", "kg.m2", "inertia of link 2 about its centre of mass", 0.3125, 1e4),
    arm("l1", "m", "joint 1 to centre of mass of link 1", 0.25, 100.0),
    arm("l2", "m", "joint 2 to centre of mass of link 2", 0.25, 100.0),
    arm("L1", "m", "length of link 1", 0.5, 100.0),
    arm("L2", "m", "length of link 2", 0.5, 100.0),
)
ARM_NAMES = tuple(p.name for p in ARM_TABLE)

#: ArmWall.fmu's parameters (NOTES 5), defaults of NOTES 3's scenario.
PLANT_PARAMETERS: dict[str, Parameter] = table(ARM_TABLE + (
    positive("ke", "N/m", "wall stiffness", 375.0, 1e9),
    Parameter("de", "N.s/m", "wall damping", 200.0, 0.0, 1e9),
    bounded("wall_point[1]", "m", "a point on the wall, x", 0.55, 1e3),
    bounded("wall_point[2]", "m", "a point on the wall, y", 0.0, 1e3),
    bounded("wall_normal[1]", "1", "wall normal into free space, x", -1.0, 1e3),
    bounded("wall_normal[2]", "1", "wall normal into free space, y", 0.0, 1e3),
    bounded("q0[1]", "rad", "initial joint angle 1", 0.0, 1e3),
    bounded("q0[2]", "rad", "initial joint angle 2 (end effector at (0.5, 0.5) m)", math.pi / 2, 1e3),
    bounded("qd0[1]", "rad/s", "initial joint velocity 1", 0.0, 1e3),
    bounded("qd0[2]", "rad/s", "initial joint velocity 2", 0.0, 1e3),
    Parameter("max_substep", "s", "longest RK4 substep inside a communication step", 2.5e-4, 1e-7, 1.0),
    Parameter("port_guard", "1", "0 = off, 1 = a damper inside the substeps that keeps the held torque's power "
              "at or below the sampled tau . qd (plant/integrator.py, port_guard_dynamics)", 0,
              choices={0: "off", 1: "on"}),
))


def requirepositive(name: str, value: float) -> float:
    """Return ``value`` as a float, or raise ValueError naming it when it is not finite and > 0."""
    v = float(value)
    if not math.isfinite(v) or v <= 0.0:
        raise ValueError(f"{name} must be a finite positive number, got {value!r}")
    return v


_D = defaults(PLANT_PARAMETERS)


@dataclass(frozen=True)
class ArmParams:
    """Table 1: masses (kg), inertias about the centres of mass (kg m^2), centre-of-mass
    distances l (m) and link lengths L (m); each checked against ARM_TABLE."""

    m1: float = _D["m1"]
    m2: float = _D["m2"]
    I1: float = _D["I1"]
    I2: float = _D["I2"]
    l1: float = _D["l1"]
    l2: float = _D["l2"]
    L1: float = _D["L1"]
    L2: float = _D["L2"]

    def __post_init__(self) -> None:
        for p in ARM_TABLE:
            object.__setattr__(self, p.name, p.check(getattr(self, p.name)))

    @classmethod
    def from_values(cls, values: Mapping[str, float]) -> "ArmParams":
        """The arm of a parameter mapping that holds (at least) m1 .. L2."""
        return cls(*(values[n] for n in ARM_NAMES))

    def scaled(self, mass_scale: float) -> "ArmParams":
        """The estimate m_hat = s m, I_hat = s I of Section 5 (lengths are known exactly)."""
        s = requirepositive("mass_scale", mass_scale)
        try:
            return replace(self, m1=s * self.m1, m2=s * self.m2, I1=s * self.I1, I2=s * self.I2)
        except ValueError as e:  # the product left the table's range: the scale is what to change
            raise ValueError(f"mass_scale = {mass_scale!r} gives a model estimate out of range: {e}") from None


@dataclass(frozen=True)
class WallParams:
    """Kelvin-Voigt wall (NOTES 1): stiffness ke (N/m), damping de (N s/m), a point on the wall
    and the normal pointing from the wall into free space (normalised on construction)."""

    ke: float = _D["ke"]
    de: float = _D["de"]
    point: tuple[float, float] = (_D["wall_point[1]"], _D["wall_point[2]"])
    normal: tuple[float, float] = (_D["wall_normal[1]"], _D["wall_normal[2]"])

    def __post_init__(self) -> None:
        t = PLANT_PARAMETERS
        object.__setattr__(self, "ke", t["ke"].check(self.ke))
        object.__setattr__(self, "de", t["de"].check(self.de))
        px, py = t["wall_point[1]"].check(self.point[0]), t["wall_point[2]"].check(self.point[1])
        nx, ny = t["wall_normal[1]"].check(self.normal[0]), t["wall_normal[2]"].check(self.normal[1])
        norm = math.hypot(nx, ny)
        if norm < 1e-12:  # it is normalized: a shorter one is a typo, and (1e-200, 0) squared underflows
            raise ValueError(f"wall_normal must be non-zero, of length at least 1e-12, got ({nx!r}, {ny!r})")
        object.__setattr__(self, "point", (px, py))
        object.__setattr__(self, "normal", (nx / norm, ny / norm))

    @classmethod
    def from_values(cls, values: Mapping[str, float]) -> "WallParams":
        return cls(values["ke"], values["de"], (values["wall_point[1]"], values["wall_point[2]"]),
                   (values["wall_normal[1]"], values["wall_normal[2]"]))


def plant_settings(values: Mapping[str, float]) -> tuple[ArmParams, WallParams]:
    """The arm and the wall of ArmWall's parameters (every name of PLANT_PARAMETERS); ValueError
    naming a value out of range or a zero wall normal."""
    return ArmParams.from_values(values), WallParams.from_values(values)
