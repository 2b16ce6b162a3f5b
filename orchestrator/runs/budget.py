"""The energy budget of the sampled loop: where the energy R the loop generates comes from.

R(t) = E(t) + S(t) - (E0 + S0) + wall_work(t) (NOTES 5). Over a communication step from t_k to
t_k+1 (h_k long) its change splits exactly into five parts, each computed from the recorded
points alone:

- G, the port: the plant received ``actuator_work(t_k+1) - actuator_work(t_k)``, the integral of
  tau . qd(t) under the torque held at its input, while the samples account for
  h_k tau_k . qd(t_k) (NOTES 4). Nonzero only because qd moves within the step.
- L, the coupling element: -h_k (tau_c,k - tau_k) . qd(t_k), the sample-accounted energy an
  element between controller and plant withheld (tau_c the controller's torque, tau the one the
  plant held; zero for zoh and for the plant-side guard, whose effect is inside G).
- C, the controller's own discrete-time integration: the controller advances x_d and S over the
  step from held inputs (controller/centre.py). In continuous time S' + dE/dx_d . x_d' =
  xdot^T Dd xdot (Eqs. 8-10 with Eq. 9: the valve moves energy between S and the spring, and S
  earns the damper's power). C = [S(t_k+1) - S(t_k)] + [E(x_k+1, x_d,k+1) - E(x_k+1, x_d,k)]
  - h_k xdot_k^T Dd xdot_k: what the held x, the stale measurement (Jacobi) and RK4 add.
- H, the held torque against the dynamics the controller assumes: the rest of E's change,
  [E(x_k+1, x_d,k) - E(x_k, x_d,k)] - [KE(t_k+1) - KE(t_k)] + h_k (tau_c,k . qd_k + xdot_k^T Dd
  xdot_k). In continuous time with the model exact it is zero at every instant (Eq. 14 makes
  Md xdd + Dd xdot + Kd (x - x_d) = f_e, so dE/dt = xdot . f_e - xdot^T Dd xdot while dKE/dt =
  tau . qd + xdot . f_e); a held torque breaks that cancellation, and so does model error
  (PIC with m_hat != m). For RPIC, E is Eq. (17) and H is the same balance with KE inside E.
- P, the plant's integration: the change of KE - KE(0) - actuator_work + wall_work, which the
  plant's own integrator keeps at round-off when resolved.

G + L + C + H + P = R(t_k+1) - R(t_k) to round-off, by construction (a test checks it).

G + L = actuator_work(t_k+1) - actuator_work(t_k) - h_k tau_c,k . qd(t_k) is what the plant
received beyond the controller's own samples: the excess a passivity observer on the port sees
(with Gauss-Seidel, PassivityLayer's X). Part of it no coupling element can avoid, whatever torque the plant holds
or shapes over the step: the plant cannot give back more than it holds, its kinetic energy KE
plus the wall's elastic energy V = 1/2 ke max(d, 0)^2 (the most the Kelvin-Voigt wall can return:
its power f_n d_dot is at least dV/dt in contact, and out of contact with d > 0 it is 0 while
d_dot < 0), so actuator_work(t_k+1) - actuator_work(t_k) >= -(KE_k + V_k), and

- U, the unavoidable part: max(0, -h_k tau_c,k . qd(t_k) - KE_k - V_k); wherever it is positive,
  G + L >= U (to the plant's integration error P; a test checks it on runs with and without an
  element). It is positive where the controller's samples account the plant giving back more
  than it holds: a torque computed from a deep contact, braking an arm whose velocity the wall
  then reverses within the step.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controller.energy import loop_energy
from controller.params import ControllerParams
from orchestrator.runs.analysis import applied_torque, series
from orchestrator.runs.runner import RunResult
from plant import wall
from plant.params import WallParams

PARTS = ("G", "L", "C", "H", "P")
PART_NAMES = {
    "G": "port (sampled tau . qd)",
    "L": "coupling element",
    "C": "controller integration",
    "H": "held torque vs assumed dynamics",
    "P": "plant integration",
}


@dataclass
class Budget:
    """Per step (arrays of n - 1 entries for n recorded points), and R itself."""

    time: np.ndarray  # t_k, the start of each step
    parts: dict[str, np.ndarray]  # each part's value over each step
    R: np.ndarray  # at every recorded point (n entries)
    #: U over each step: the part of G + L that no torque held or shaped over the step avoids
    unavoidable: np.ndarray
    #: per step, whether the controller's torque brakes the sampled motion, tau_c,k . qd(t_k) < 0
    braking: np.ndarray

    def created(self) -> np.ndarray:
        """G + L over each step: what the plant received beyond the controller's samples."""
        return self.parts["G"] + self.parts["L"]

    def cumulative(self, part: str) -> np.ndarray:
        """The part summed up to each recorded point (n entries, 0 at the first)."""
        return np.concatenate([[0.0], np.cumsum(self.parts[part])])

    def residual(self) -> np.ndarray:
        """R's change over each step minus the sum of the parts: round-off only."""
        return np.diff(self.R) - sum(self.parts.values())

    def at_max_R(self) -> dict[str, float]:
        """Each part summed up to the point where R is largest: what makes the peak."""
        k = int(np.nanargmax(self.R)) if np.isfinite(self.R).any() else 0
        return {p: float(self.cumulative(p)[k]) for p in PARTS}


def _energy(cp: ControllerParams, kinetic: np.ndarray, x: np.ndarray, xdot: np.ndarray,
            x_d: np.ndarray) -> np.ndarray:
    """The energy R is built on (controller.energy.loop_energy) at the given (n, 2) points."""
    return loop_energy(cp, kinetic, tuple(x.T), tuple(xdot.T), tuple(x_d.T))


def elastic_energy(w: WallParams, x: np.ndarray) -> np.ndarray:
    """V = 1/2 ke max(d, 0)^2 at (n, 2) end-effector points: the most the wall can give back."""
    return 0.5 * w.ke * np.maximum(wall.penetration(w, (x[:, 0], x[:, 1])), 0.0) ** 2


def budget(result: RunResult) -> Budget:
    """The budget of a whole recording (see the module's docstring)."""
    cp = ControllerParams.from_values(result.parameters["controller"])
    w = WallParams.from_values(result.parameters["plant"])
    s = series(result)
    t = result.time
    h = np.diff(t)
    x, xdot, x_d = result.vector("x"), result.vector("xdot"), result.vector("x_d")
    qd, ke, S = result.vector("qd"), result["kinetic_energy"], result["S"]
    tau_c, tau = result.vector("tau"), applied_torque(result)
    a, b = slice(0, -1), slice(1, None)
    with np.errstate(all="ignore"):
        power_applied = np.einsum("ij,ij->i", tau[a], qd[a])
        power_controller = np.einsum("ij,ij->i", tau_c[a], qd[a])
        damping = cp.dd * np.einsum("ij,ij->i", xdot[a], xdot[a])
        e_end = _energy(cp, ke[b], x[b], xdot[b], x_d[b])  # plant and centre at t_k+1
        e_moved = _energy(cp, ke[b], x[b], xdot[b], x_d[a])  # plant at t_k+1, centre still at t_k
        e_start = _energy(cp, ke[a], x[a], xdot[a], x_d[a])
        held = ke[a] + elastic_energy(w, x[a])
        parts = {
            "G": np.diff(result["actuator_work"]) - h * power_applied,
            "L": -h * (power_controller - power_applied),
            "C": np.diff(S) + (e_end - e_moved) - h * damping,
            "H": (e_moved - e_start) - np.diff(ke) + h * (power_controller + damping),
            "P": np.diff(s.plant_energy_error),
        }
        unavoidable = np.maximum(0.0, -h * power_controller - held)
    return Budget(t[:-1].copy(), parts, s.R, unavoidable, power_controller < 0.0)


def _largest(v: np.ndarray) -> float:
    """The largest finite value of ``v``; NaN when it has none (a run that blew up at once)."""
    return float(np.nanmax(v)) if np.isfinite(v).any() else float("nan")


def budget_row(result: RunResult, b: Budget) -> dict:
    """One table row: the run, its max R and final R, per part the sum over the run, the
    largest single step and the sum up to max R; what the plant received beyond the controller's
    samples (G + L summed over the steps where it is positive), the share of that created in
    steps where the controller's torque brakes the sampled motion, and U's sum and largest step;
    last, the run's parameter overrides (``plant.NAME``, ``controller.NAME``, ``layer.NAME``)."""
    sc = result.scenario
    finite = np.isfinite(b.R)
    row = {"case": sc.case, "algorithm": sc.algorithm, "coupling": sc.coupling, "step": sc.step,
           "phase": sc.phase, "completed": result.completed,
           "max_R": _largest(b.R),
           "final_R": float(b.R[-1]) if len(b.R) else float("nan"),
           "t_max_R": float(result.time[int(np.nanargmax(b.R))]) if finite.any() else float("nan")}
    peak = b.at_max_R()
    for p in PARTS:
        v = b.parts[p]
        row[f"{p}_sum"] = float(np.nansum(v))
        row[f"{p}_max_step"] = _largest(v)
        row[f"{p}_at_max_R"] = peak[p]
    row["residual_max"] = float(np.nanmax(np.abs(b.residual()))) if len(b.R) > 1 else 0.0
    created = np.maximum(b.created(), 0.0)
    total = float(np.nansum(created))
    row["created_sum"] = total
    row["created_braking_share"] = float(np.nansum(created[b.braking])) / total if total > 0.0 else 0.0
    row["U_sum"] = float(np.nansum(b.unavoidable))
    row["U_max_step"] = _largest(b.unavoidable)
    # the run's overrides, so that a row says what it ran with (the tank's allowance, the layer's
    # bound: a budget of several couplings gives each only what it uses)
    row.update({f"{who}.{n}": float(getattr(sc, who)[n]) for who, n in sc.overrides()})
    return row
