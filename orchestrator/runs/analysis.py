"""What a run means for passivity: E (Eq. 4), E (Eq. 17), f_m (Eq. 16), R(t), the margin of
M - J^T Md J, the plant's own energy balance, and a verdict. Computed from the recorded truth
with the true arm model of plant/.

Every quantity is per point or a running extreme, so a run can be analysed in chunks as it is
recorded (``Accumulator``; a long ``rpic run`` streams its CSV this way) with the same result as
all at once (``summarize``).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from controller import impedance as imp
from controller.impedance import SINGULAR_POSE_CATEGORY
from controller.energy import robust_energy, task_energy
from controller.params import ControllerParams, Mode
from orchestrator.runs.coupling import LAYER, column_name
from orchestrator.runs.runner import RunResult
from plant import arm
from plant.params import ArmParams

#: R above this fraction of E0 + S0 counts as energy the loop generated, not round-off.
R_TOLERANCE_FRACTION = 0.05
#: The plant's own energy balance KE(t) - KE(0) - actuator_work + wall_work may be off by this
#: fraction of E0 + S0 (a fifth of R's tolerance, so it cannot decide the verdict), and at least
#: PLANT_ENERGY_FLOOR J; beyond it the plant's integration is not resolved (the defaults stay
#: below 1e-9 J). A stiffer wall needs a shorter plant.max_substep.
PLANT_ENERGY_TOLERANCE_FRACTION = 0.01
PLANT_ENERGY_FLOOR = 1e-6


def sym2_min_eig(m: arm.Mat2) -> float | np.ndarray:
    """Smallest eigenvalue of a symmetric 2x2 matrix (of each, for arrays of entries)."""
    mean, half = 0.5 * (m[0] + m[3]), 0.5 * (m[0] - m[3])
    return mean - np.hypot(half, 0.5 * (m[1] + m[2]))


@dataclass
class Series:
    """Per communication point."""

    E4: np.ndarray  # Eq. (4)
    E17: np.ndarray  # Eq. (17)
    E: np.ndarray  # the energy that fits the mode: Eq. (4) for IC and PIC, Eq. (17) for RPIC
    R: np.ndarray  # E + S - (E0 + S0) + wall_work
    f_m: np.ndarray  # (n, 2), Eq. (16)
    margin: np.ndarray  # smallest eigenvalue of M - J^T Md J
    fe_norm: np.ndarray
    #: the plant's own balance KE(t) - KE(0) - actuator_work + wall_work: zero when resolved
    plant_energy_error: np.ndarray

    def columns(self) -> dict[str, np.ndarray]:
        return {"E4": self.E4, "E17": self.E17, "R": self.R, "f_m[1]": self.f_m[:, 0],
                "f_m[2]": self.f_m[:, 1], "min_eig_M_minus_JtMdJ": self.margin,
                "plant_energy_error": self.plant_energy_error}


@dataclass
class Summary:
    """The table row of one run."""

    case: str
    algorithm: str
    step: float
    completed: bool
    stopped_at: float
    error: str
    reason: str  # why it stopped early, in a few words ("" when it completed)
    first_contact: float
    peak_fe: float
    final_fe: float
    E0_plus_S0: float
    max_E: float
    max_E4: float
    max_E17: float
    max_R: float
    min_S: float
    max_wall_work: float
    min_margin: float
    passive: bool
    #: the largest |KE(t) - KE(0) - actuator_work + wall_work| (J), and whether it is within
    #: tolerance: False means the plant's integration is not resolved (lower plant.max_substep)
    plant_energy_error: float = float("nan")
    plant_resolved: bool = True
    #: what the run is, from its parameters (Scenario.label): the case's label or, with another
    #: mass_scale, the model error actually used
    label: str = ""
    coupling: str = "zoh"

    def as_dict(self) -> dict:
        return asdict(self)

    def plant_verdict(self) -> str:
        """One sentence on the plant's integration when it is not resolved ("" when it is)."""
        if self.plant_resolved:
            return ""
        return (f"the plant's integration is not resolved: its energy balance is off by "
                f"{self.plant_energy_error:.3g} J (tolerance {plant_energy_tolerance(self.E0_plus_S0):.3g} J); "
                f"lower plant.max_substep")


def plant_energy_tolerance(bound: float) -> float:
    """How far the plant's energy balance may be off (J) for a run whose E0 + S0 is ``bound``."""
    return max(PLANT_ENERGY_TOLERANCE_FRACTION * bound, PLANT_ENERGY_FLOOR) if bound == bound else PLANT_ENERGY_FLOOR


def applied_torque(result: RunResult) -> np.ndarray:
    """(n, 2) torque held at the plant's input from each point on: the controller's, or with the
    layer coupling the PassivityLayer's output."""
    layer = column_name(LAYER, "tau")
    return result.vector(layer) if f"{layer}[1]" in result.columns else result.vector("tau")


def series(result: RunResult, origin: "tuple[float, float] | None" = None) -> Series:
    """The analysis quantities at every recorded point, all points at once: plant/arm.py and
    controller/impedance.py take an array over the run in place of each float.

    ``origin`` is (E + S, KE) at the run's first point, for a chunk that does not start there
    (default: this recording's first point)."""
    p = ArmParams.from_values(result.parameters["plant"])
    cp = ControllerParams.from_values(result.parameters["controller"])
    q, qd = tuple(result.vector("q").T), tuple(result.vector("qd").T)
    x, xdot, x_d = tuple(result.vector("x").T), tuple(result.vector("xdot").T), tuple(result.vector("x_d").T)
    fe, tau = result.vector("fe"), applied_torque(result)
    e4 = task_energy(cp.md, cp.kd, xdot, x, x_d)
    e17 = robust_energy(result["kinetic_energy"], cp.kd, x, x_d)
    with np.errstate(all="ignore"):  # non-finite or singular points become NaN, masked below
        m_true = arm.mass_matrix(p, q[1])
        m_r, c_r = imp.rpic_model_estimate(p, q, qd, cp.md)
        margin = sym2_min_eig(tuple(u - v for u, v in zip(m_true, m_r)))
        m_hat, c_hat = (m_r, c_r) if cp.mode == Mode.RPIC else imp.scaled_model_estimate(cp.estimate, q, qd)
        c_true = arm.coriolis_matrix(p, q[1], qd[0], qd[1])
        # right-limit acceleration at t_k under the torque applied from t_k on
        qdd = arm.forward_dynamics(p, q, qd, tuple(tau.T), tuple(fe.T))
        mt = arm.mat_vec(tuple(u - v for u, v in zip(m_true, m_hat)), *qdd)
        ct = arm.mat_vec(tuple(u - v for u, v in zip(c_true, c_hat)), *qd)
        det = m_hat[0] * m_hat[3] - m_hat[1] * m_hat[2]
        u = arm.solve2(m_hat, mt[0] + ct[0], mt[1] + ct[1])
        ju = arm.mat_vec(arm.jacobian(p, *q), *u)
        f_m = np.column_stack((-cp.md * ju[0], -cp.md * ju[1]))
    regular = np.isfinite(q[0]) & np.isfinite(q[1]) & np.isfinite(qd[0]) & np.isfinite(qd[1]) & (det != 0.0)
    f_m[~regular] = np.nan
    e = e17 if cp.mode == Mode.RPIC else e4
    S, ke = result["S"], result["kinetic_energy"]
    if origin is None:
        origin = (float(e[0] + S[0]), float(ke[0])) if len(result.time) else (0.0, 0.0)
    R = e + S - origin[0] + result["wall_work"]
    balance = ke - origin[1] - result["actuator_work"] + result["wall_work"]
    return Series(e4, e17, e, R, f_m, margin, np.hypot(fe[:, 0], fe[:, 1]), balance)


def origin_of(result: RunResult, s: Series) -> tuple[float, float]:
    """(E + S, KE) at the first point of a recording, for ``series`` of the chunks after it."""
    return float(s.E[0] + result["S"][0]), float(result["kinetic_energy"][0])


#: Short words for the log categories whose failures a table names without quoting them.
REASONS = {SINGULAR_POSE_CATEGORY: "J(q) near-singular (stretched arm)"}


def stop_reason(result: RunResult) -> str:
    """Why the run stopped early, in a few words: the words for its FMU's log category, or the
    FMU's own message; "" for a completed run."""
    if result.completed:
        return ""
    return REASONS.get(result.reason_category, result.reason)


def passivity_verdict(max_R: float, min_S: float, bound: float, completed: bool) -> bool:
    """Passive: the loop generated no energy beyond round-off (R <= 5 % of E0 + S0), the storage
    stayed positive, and the run got to its end."""
    return bool(completed and max_R <= R_TOLERANCE_FRACTION * bound and min_S > 0.0)


class _Extreme:
    """A running nanmax (or nanmin) that gives what the one over all points at once gives:
    NaN when no point was finite."""

    def __init__(self, fn):
        self.fn, self.value, self.finite = fn, float("nan"), False

    def add(self, a: np.ndarray) -> None:
        if not len(a) or np.isnan(a).all():
            return
        self.finite = self.finite or bool(np.isfinite(a).any())
        v = float(self.fn(a))
        self.value = v if self.value != self.value else float(self.fn([self.value, v]))

    def get(self) -> float:
        return self.value if self.finite else float("nan")


class Accumulator:
    """The summary of a run from its chunks, in order (``add``), as they are recorded."""

    def __init__(self):
        self.origin: "tuple[float, float] | None" = None
        self.bound = float("nan")
        self.first_contact = float("nan")
        self.final_fe = float("nan")
        self.rows = 0
        self._max = {k: _Extreme(np.nanmax) for k in ("fe", "E", "E4", "E17", "R", "ww", "balance")}
        self._min = {k: _Extreme(np.nanmin) for k in ("S", "margin")}

    def series(self, chunk: RunResult) -> Series:
        """The chunk's series against the run's first point (the chunk's own, for the first)."""
        s = series(chunk, self.origin)
        if self.origin is None and len(chunk.time):
            self.origin = origin_of(chunk, s)
        return s

    def add(self, chunk: RunResult, s: Series) -> None:
        t = chunk.time
        if not len(t):
            return
        if self.rows == 0:
            self.bound = float(s.E[0] + chunk["S"][0])
        touching = np.flatnonzero(s.fe_norm > 0.0)
        if len(touching) and self.first_contact != self.first_contact:
            self.first_contact = float(t[touching[0]])
        self.final_fe = float(s.fe_norm[-1])
        for k, a in (("fe", s.fe_norm), ("E", s.E), ("E4", s.E4), ("E17", s.E17), ("R", s.R),
                     ("ww", chunk["wall_work"]), ("balance", np.abs(s.plant_energy_error))):
            self._max[k].add(a)
        self._min["S"].add(chunk["S"])
        self._min["margin"].add(s.margin)
        self.rows += len(t)

    def summary(self, result: RunResult) -> Summary:
        """The summary, once the last chunk is in; ``result`` says how the run ended."""
        max_R, min_S = self._max["R"].get(), self._min["S"].get()
        balance = self._max["balance"].get()
        resolved = not balance > plant_energy_tolerance(self.bound)
        return Summary(
            case=result.scenario.case, algorithm=result.scenario.algorithm, step=result.scenario.step,
            completed=result.completed, stopped_at=result.stopped_at, error=result.error or "",
            reason=stop_reason(result), first_contact=self.first_contact,
            peak_fe=self._max["fe"].get(), final_fe=self.final_fe,
            E0_plus_S0=self.bound, max_E=self._max["E"].get(), max_E4=self._max["E4"].get(),
            max_E17=self._max["E17"].get(), max_R=max_R, min_S=min_S, max_wall_work=self._max["ww"].get(),
            min_margin=self._min["margin"].get(),
            passive=passivity_verdict(max_R, min_S, self.bound, result.completed) and resolved,
            plant_energy_error=balance, plant_resolved=resolved, label=result.scenario.label,
            coupling=result.scenario.coupling,
        )


def summarize(result: RunResult, s: Series | None = None) -> Summary:
    """The summary of a whole recording (one chunk)."""
    acc = Accumulator()
    acc.add(result, s if s is not None else acc.series(result))
    return acc.summary(result)


def coupling_energy(result: RunResult) -> np.ndarray:
    """The energy the coupling itself injects up to each communication point (NOTES 4).

    The plant integrates tau . qd continuously over a step (actuator_work) while the controller
    only sees the samples: its own account is sum_j tau_j . qd_j (t_{j+1} - t_j), with tau_j the
    torque held at the plant's input over [t_j, t_{j+1}) (as recorded) and qd_j the plant's
    velocity at t_j.
    Positive: the zero-order hold delivered more energy than the controller believes it did.
    Any recording with ``time``, ``vector(prefix)`` and ``columns`` will do (libcosim's too).
    """
    t = result.time
    if len(t) == 0:
        return np.empty(0)
    power = np.einsum("ij,ij->i", applied_torque(result), result.vector("qd"))
    sampled = np.concatenate([[0.0], np.cumsum(power[:-1] * np.diff(t))])
    work = result.columns["actuator_work"]
    return work - work[0] - sampled
