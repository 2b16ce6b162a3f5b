"""What a run means for passivity: E (Eq. 4), E (Eq. 17), f_m (Eq. 16), R(t), the margin of
M - J^T Md J, and a verdict. Computed from the recorded truth with the true arm model of plant/.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from controller import impedance as imp
from controller.impedance import SINGULAR_POSE_CATEGORY
from controller.energy import robust_energy, task_energy
from controller.params import ControllerParams, Mode
from orchestrator.runs.runner import RunResult
from plant import arm as a
from plant.params import ArmParams

#: R above this fraction of E0 + S0 counts as energy the loop generated, not round-off.
R_TOLERANCE_FRACTION = 0.05


def sym2_min_eig(m: a.Mat2) -> float | np.ndarray:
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

    def columns(self) -> dict[str, np.ndarray]:
        return {"E4": self.E4, "E17": self.E17, "R": self.R, "f_m[1]": self.f_m[:, 0],
                "f_m[2]": self.f_m[:, 1], "min_eig_M_minus_JtMdJ": self.margin}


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

    def as_dict(self) -> dict:
        return asdict(self)


def series(result: RunResult) -> Series:
    """The analysis quantities at every recorded point, all points at once: plant/arm.py and
    controller/impedance.py take an array over the run in place of each float."""
    p = ArmParams.from_values(result.parameters["plant"])
    cp = ControllerParams.from_values(result.parameters["controller"])
    q, qd = tuple(result.vector("q").T), tuple(result.vector("qd").T)
    x, xdot, x_d = tuple(result.vector("x").T), tuple(result.vector("xdot").T), tuple(result.vector("x_d").T)
    fe, tau = result.vector("fe"), result.vector("tau")
    e4 = task_energy(cp.md, cp.kd, xdot, x, x_d)
    e17 = robust_energy(result["kinetic_energy"], cp.kd, x, x_d)
    with np.errstate(all="ignore"):  # non-finite or singular points become NaN, masked below
        m_true = a.mass_matrix(p, q[1])
        m_r, c_r = imp.rpic_model_estimate(p, q, qd, cp.md)
        margin = sym2_min_eig(tuple(u - v for u, v in zip(m_true, m_r)))
        m_hat, c_hat = (m_r, c_r) if cp.mode == Mode.RPIC else imp.scaled_model_estimate(cp.estimate, q, qd)
        c_true = a.coriolis_matrix(p, q[1], qd[0], qd[1])
        # right-limit acceleration at t_k under the torque applied from t_k on
        qdd = a.forward_dynamics(p, q, qd, tuple(tau.T), tuple(fe.T))
        mt = a.mat_vec(tuple(u - v for u, v in zip(m_true, m_hat)), *qdd)
        ct = a.mat_vec(tuple(u - v for u, v in zip(c_true, c_hat)), *qd)
        det = m_hat[0] * m_hat[3] - m_hat[1] * m_hat[2]
        u = a.solve2(m_hat, mt[0] + ct[0], mt[1] + ct[1])
        ju = a.mat_vec(a.jacobian(p, *q), *u)
        f_m = np.column_stack((-cp.md * ju[0], -cp.md * ju[1]))
    regular = np.isfinite(q[0]) & np.isfinite(q[1]) & np.isfinite(qd[0]) & np.isfinite(qd[1]) & (det != 0.0)
    f_m[~regular] = np.nan
    e = e17 if cp.mode == Mode.RPIC else e4
    S = result["S"]
    n = len(result.time)
    R = e + S - (e[0] + S[0]) + result["wall_work"] if n else e
    return Series(e4, e17, e, R, f_m, margin, np.hypot(fe[:, 0], fe[:, 1]))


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


def summarize(result: RunResult, s: Series | None = None) -> Summary:
    s = s if s is not None else series(result)
    t = result.time
    touching = np.flatnonzero(s.fe_norm > 0.0)
    bound = float(s.E[0] + result["S"][0]) if len(t) else float("nan")

    def peak(a: np.ndarray, fn=np.nanmax) -> float:
        return float(fn(a)) if len(a) and np.isfinite(a).any() else float("nan")

    max_R, min_S = peak(s.R), peak(result["S"], np.nanmin)
    return Summary(
        case=result.scenario.case, algorithm=result.scenario.algorithm, step=result.scenario.step,
        completed=result.completed, stopped_at=result.stopped_at, error=result.error or "",
        reason=stop_reason(result),
        first_contact=float(t[touching[0]]) if len(touching) else float("nan"),
        peak_fe=peak(s.fe_norm), final_fe=float(s.fe_norm[-1]) if len(t) else float("nan"),
        E0_plus_S0=bound, max_E=peak(s.E), max_E4=peak(s.E4), max_E17=peak(s.E17),
        max_R=max_R, min_S=min_S, max_wall_work=peak(result["wall_work"]), min_margin=peak(s.margin, np.nanmin),
        passive=passivity_verdict(max_R, min_S, bound, result.completed),
    )


def coupling_energy(result: RunResult) -> np.ndarray:
    """The energy the coupling itself injects up to each communication point (NOTES 4).

    The plant integrates tau . qd continuously over a step (actuator_work) while the controller
    only sees the samples: its own account is sum_j tau_j . qd_j (t_{j+1} - t_j), with tau_j the
    torque held over [t_j, t_{j+1}) (as recorded) and qd_j the sample it was computed from.
    Positive: the zero-order hold delivered more energy than the controller believes it did.
    Any recording with ``time``, ``vector(prefix)`` and ``columns`` will do (libcosim's too).
    """
    t = result.time
    if len(t) == 0:
        return np.empty(0)
    power = np.einsum("ij,ij->i", result.vector("tau"), result.vector("qd"))
    sampled = np.concatenate([[0.0], np.cumsum(power[:-1] * np.diff(t))])
    work = result.columns["actuator_work"]
    return work - work[0] - sampled
