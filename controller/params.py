"""Controller settings: mode, valve, model estimate and gains, validated on construction."""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from enum import IntEnum

from plant.params import ArmParams, require_finite, require_positive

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


@dataclass(frozen=True)
class ControllerParams:
    """Everything the controller needs; defaults are the paper's and NOTES 3's scenario."""

    mode: Mode = Mode.PIC
    valve: Valve = Valve.EQ12
    mass_scale: float = 1.0
    model: ArmParams = field(default_factory=ArmParams)
    md: float = 1.0
    dd: float = 10.0
    kd: float = 25.0
    S0: float = 0.02
    gamma: float = 50.0
    c: float = 1.0
    V: tuple[float, float] = (1.0, 0.0)

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "mode", Mode(int(self.mode)))
        except ValueError:
            raise ValueError(f"mode must be 0 (IC), 1 (PIC) or 2 (RPIC), got {self.mode!r}") from None
        try:
            object.__setattr__(self, "valve", Valve(int(self.valve)))
        except ValueError:
            raise ValueError(f"valve must be 0 (Eq. 12) or 1 (saturating), got {self.valve!r}") from None
        for name in ("mass_scale", "md", "dd", "kd", "S0", "gamma"):
            object.__setattr__(self, name, require_positive(name, getattr(self, name)))
        c = require_finite("c", self.c)
        if c < C_MIN:
            raise ValueError(
                f"c must be at least {C_MIN} 1/W for Eq. (12) to satisfy condition (11), got {self.c!r}"
            )
        object.__setattr__(self, "c", c)
        object.__setattr__(self, "V", (require_finite("V[1]", self.V[0]), require_finite("V[2]", self.V[1])))

    @cached_property
    def estimate(self) -> ArmParams:
        """The arm model used by Eq. (14) in IC and PIC: m_hat = s m, I_hat = s I."""
        return self.model.scaled(self.mass_scale)
