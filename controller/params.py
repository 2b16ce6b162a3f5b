"""The controller's parameters: one table (name, unit, description, default, valid range) that
the FMU, the master's runs, the SSP writer, the studies and the analysis all read, and the
validated settings built from it."""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from enum import IntEnum
from functools import cached_property
from typing import Mapping

from plant.params import ARM_TABLE, ArmParams, Parameter, bounded, defaults, positive, table

#: Smallest c for which Eq. (12) satisfies condition (11): max_u 2u / (1 + e^u) (NOTES 2.3).
C_MIN = 0.5569


class Mode(IntEnum):
    """The ``mode`` parameter of ImpedanceController.fmu."""

    IC = 0  #: impedance control, alpha = 1 (the non-passive baseline)
    PIC = 1  #: passive impedance control with the estimate scaled by mass_scale
    RPIC = 2  #: robust PIC: M_hat = J^T Md J, C_hat = J^T Md Jdot


class Valve(IntEnum):
    """The ``valve`` parameter: how alpha is chosen inside condition (11)."""

    EQ12 = 0  #: alpha of Eq. (12)
    SATURATING = 1  #: alpha = 1 while (11) allows it, else the bound of (11)


#: ImpedanceController.fmu's parameters (NOTES 5): the paper's gains and NOTES 3's valve.
CONTROLLER_PARAMETERS: dict[str, Parameter] = table((
    Parameter("mode", "1", "0 = IC (alpha = 1), 1 = PIC, 2 = RPIC", 1, choices={0: "IC", 1: "PIC", 2: "RPIC"}),
    Parameter("valve", "1", "0 = Eq. (12), 1 = saturating", 0, choices={0: "Eq. 12", 1: "saturating"}),
    positive("mass_scale", "1", "model estimate: m_hat = s m, I_hat = s I (IC and PIC)", 1.0, 1e3),
    *(replace(p, description=f"model: {p.description}") for p in ARM_TABLE),
    positive("md", "kg", "desired inertia, Md = md I", 1.0, 1e6),
    positive("dd", "N.s/m", "desired damping, Dd = dd I", 10.0, 1e6),
    positive("kd", "N/m", "desired stiffness, Kd = kd I", 25.0, 1e6),
    positive("S0", "J", "initial storage S(0)", 0.02, 1e6),
    positive("gamma", "1/s", "storage decay bound of the valve, Eq. (11)", 50.0, 1e6),
    Parameter("c", "1/W", f"valve slope of Eq. (12), at least {C_MIN}", 1.0, C_MIN, 1e6,
              minimum_reason="for Eq. (12) to satisfy condition (11)"),
    bounded("V[1]", "m/s", "nominal velocity of the impedance centre, x", 1.0, 1e3),
    bounded("V[2]", "m/s", "nominal velocity of the impedance centre, y", 0.0, 1e3),
    Parameter("coupling_tank", "1", "0 = off, 1 = the controller's storage (the impedance's spring, then S) pays "
              "for the energy the sampled loop creates, and the spring gets it back where the loop has room "
              "(needs the input actuator_work from the plant)", 0,
              choices={0: "off", 1: "on"}),
    Parameter("fe_feedthrough", "1", "0 = off (fe_gain outputs 0), 1 = output d tau / d f_e (fe_gain) and the "
              "f_e it is taken at (fe_ref), for a plant that applies the force feedback inside its steps",
              0, choices={0: "off", 1: "on"}),
    Parameter("motion_feedthrough", "1", "0 = off (q_gain, qd_gain output 0), 1 = output the law's stiffness and "
              "damping at the joints (q_gain, qd_gain) and the q, qd they are taken at (q_ref, qd_ref), for a plant "
              "that applies them inside its steps", 0, choices={0: "off", 1: "on"}),
    Parameter("tank_allowance", "1", "with coupling_tank = 1: the share of E0 + S0 the loop may create before the "
              "tank pays (the passivity criterion allows 0.05)", 0.04, 0.0, 1.0, needs=("coupling_tank", 1)),
))
#: Switches added after the first release: the FMU declares them last (value references stay).
LATER_SWITCHES = ("coupling_tank", "fe_feedthrough", "motion_feedthrough")
#: Real parameters added after the switches' outputs: the FMU declares them after those.
LATER_SCALARS = ("tank_allowance",)
LATER_PARAMETERS = (*LATER_SWITCHES, *LATER_SCALARS)
_SCALARS = ("mass_scale", "md", "dd", "kd", "S0", "gamma", "c", *LATER_SCALARS)
_D = defaults(CONTROLLER_PARAMETERS)


@dataclass(frozen=True)
class ControllerParams:
    """Everything the controller needs, each value checked against CONTROLLER_PARAMETERS."""

    mode: Mode = Mode(_D["mode"])
    valve: Valve = Valve(_D["valve"])
    mass_scale: float = _D["mass_scale"]
    model: ArmParams = field(default_factory=ArmParams)
    md: float = _D["md"]
    dd: float = _D["dd"]
    kd: float = _D["kd"]
    S0: float = _D["S0"]
    gamma: float = _D["gamma"]
    c: float = _D["c"]
    V: tuple[float, float] = (_D["V[1]"], _D["V[2]"])
    coupling_tank: bool = bool(_D["coupling_tank"])  # controller/tank.py
    fe_feedthrough: bool = bool(_D["fe_feedthrough"])  # impedance.force_gain
    motion_feedthrough: bool = bool(_D["motion_feedthrough"])  # impedance.motion_gains
    tank_allowance: float = _D["tank_allowance"]  # controller/tank.py

    def __post_init__(self) -> None:
        t = CONTROLLER_PARAMETERS
        object.__setattr__(self, "mode", Mode(t["mode"].check(self.mode)))
        for name in LATER_SWITCHES:
            object.__setattr__(self, name, bool(t[name].check(getattr(self, name))))
        object.__setattr__(self, "valve", Valve(t["valve"].check(self.valve)))
        for name in _SCALARS:
            object.__setattr__(self, name, t[name].check(getattr(self, name)))
        object.__setattr__(self, "V", (t["V[1]"].check(self.V[0]), t["V[2]"].check(self.V[1])))
        self.estimate  # made and checked now, naming mass_scale, rather than at the first output

    @classmethod
    def from_values(cls, values: Mapping[str, float]) -> "ControllerParams":
        """The settings of a parameter mapping with every name of CONTROLLER_PARAMETERS."""
        return cls(mode=values["mode"], valve=values["valve"], model=ArmParams.from_values(values),
                   V=(values["V[1]"], values["V[2]"]), **{n: values[n] for n in (*_SCALARS, *LATER_SWITCHES)})

    @cached_property
    def estimate(self) -> ArmParams:
        """The arm model used by Eq. (14) in IC and PIC: m_hat = s m, I_hat = s I."""
        return self.model.scaled(self.mass_scale)
