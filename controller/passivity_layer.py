"""PassivityLayer: a time-domain passivity observer and controller on the sampled power port
between the controller's torque and the plant (issue 11, item 2; NOTES 5).

The plant receives tau . qd continuously over a step; what the samples account is tau_k . qd_k h.
The plant reports the exact integral, actuator_work W. The observer compares the two; the
controller is a damper tau = tau_in - beta qd that removes, over the next step, the energy the
plant has received beyond what the controller's own samples account (sum tau_in . qd h).

Pure functions, no FMI: the FMU (fmus/passivity_layer.py) keeps the state (W0, A, D, h_ref)
and applies ``outputs`` at each read and ``advance`` at each fmi2DoStep, through
controller/layer_kernel.py (in Python, or compiled from passivity_layer.c, its transcription). Every dot product is
``(a[0] * b[0] + a[1] * b[1]) * h`` in that order, so a hand computation can repeat it exactly.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, NamedTuple

from plant.params import Parameter, defaults, positive, table

#: 2 lambda_min(M(q)) of the default arm: 0.87 kg m2 at the default pose q2 = pi/2, 0.38 at
#: q2 = 0.1 (near the stretched pose).
LAYER_PARAMETERS: dict[str, Parameter] = table((
    positive("inertia_bound", "kg.m2",
             "bound on beta h (beta: the layer's damping, h: the longest step so far): a damper acting on a held "
             "velocity is stable for beta h below about twice the smallest eigenvalue of the arm's mass "
             "matrix (0.44 kg.m2 at the default pose, 0.19 near the stretched pose); the default keeps "
             "that margin down to q2 = 0.1", 0.1, 1e3),
    Parameter("served_torque", "1", "which output the plant holds over a step, for the observer's account: 0 = the "
              "one a master read last (right for every master that forwards what it reads last before it steps); "
              "1 = the one of the inputs held at fmi2DoStep (a master that sets inputs, then reads: Gauss-Seidel); "
              "2 = the one of the inputs held at the step before (a master that reads every output before it sets "
              "any input: Jacobi). With 1 or 2 no read changes the simulation", 0,
              choices={0: "last read", 1: "inputs now", 2: "inputs before"}),
))
#: added after the first release: declared after every other variable (their value references stay)
LATER_PARAMETERS = ("served_torque",)
_D = defaults(LAYER_PARAMETERS)


@dataclass(frozen=True)
class LayerParams:
    """The layer's settings, each value checked against LAYER_PARAMETERS."""

    inertia_bound: float = _D["inertia_bound"]
    served_torque: int = int(_D["served_torque"])

    def __post_init__(self) -> None:
        for name in LAYER_PARAMETERS:
            object.__setattr__(self, name, LAYER_PARAMETERS[name].check(getattr(self, name)))

    @classmethod
    def from_values(cls, values: Mapping[str, float]) -> "LayerParams":
        return cls(**{name: values[name] for name in LAYER_PARAMETERS})


class LayerState(NamedTuple):
    """What the layer remembers between communication points."""

    W0: float = 0.0  #: actuator_work at t0 (J)
    A: float = 0.0  #: sum_j tau_out_j . qd_j h_j: what the samples account for the plant's port (J)
    D: float = 0.0  #: sum_j (tau_in_j - tau_out_j) . qd_j h_j: what the layer withheld (J)
    #: the damper's step (s), 0 before the first step: the longest step so far, where a step
    #: shorter by no more than rounding (a grid t0 + k h) counts as the step it is. The step its
    #: torque is held over is not known when it is computed, and a short step before it (a master
    #: landing on an event) must not lift beta h over inertia_bound in the steps after it
    h_ref: float = 0.0
    #: A and D before the last step: what an actuator_work of the last step's start pairs with
    A_prev: float = 0.0
    D_prev: float = 0.0


class LayerOutputs(NamedTuple):
    tau: tuple[float, float]
    generated_energy: float
    dissipated_energy: float
    beta: float  #: the damping applied (N.m.s/rad), >= 0


#: A step at least this share of the damper's step is that step, rounded (see LayerState.h_ref).
SAME_STEP = 1.0 - 1e-9

#: Builds a NamedTuple of the fields in order without its Python-level __new__ (what _make does
#: inside): the two results of a step cost the slave 0.5 us less.
_new = tuple.__new__


def damping(excess: float, qd: tuple[float, float], h_ref: float, inertia_bound: float) -> float:
    """beta >= 0: 0 when there is no excess or no step yet; else the damping that removes
    ``excess`` over a step of h_ref at the held qd, at most inertia_bound / h_ref."""
    if not excess > 0.0 or not h_ref > 0.0:  # also 0 for a NaN excess
        return 0.0
    cap = inertia_bound / h_ref
    denom = h_ref * (qd[0] * qd[0] + qd[1] * qd[1])
    if denom == 0.0:  # |qd| = 0 (or h |qd|^2 below the smallest double): X / (h |qd|^2) is unbounded
        return cap
    return min(excess / denom, cap)


def outputs(params: LayerParams, state: LayerState, tau_in: tuple[float, float], qd: tuple[float, float],
            W: float, stale: bool = False) -> LayerOutputs:
    """The layer's outputs at a communication point, from the current inputs and the state.

    ``stale``: the inputs are still those of the last step's start (a Jacobi master reads every
    output before it sets any input), so actuator_work W is the plant's at that start and pairs
    with the sums as they were then (A_prev, D_prev); otherwise W is the plant's now and pairs
    with A and D. Either way the observer compares the work and the samples of the same steps."""
    A, D = (state.A_prev, state.D_prev) if stale else (state.A, state.D)
    generated = (W - state.W0) - A
    excess = generated - D
    beta = damping(excess, qd, state.h_ref, params.inertia_bound) if excess > 0.0 else 0.0
    if beta == 0.0:  # no excess: the controller's torque passes bit for bit
        tau = (tau_in[0], tau_in[1])
    else:
        tau = (tau_in[0] - beta * qd[0], tau_in[1] - beta * qd[1])
    return _new(LayerOutputs, (tau, generated, D, beta))


def advance(state: LayerState, tau_in: tuple[float, float], tau: tuple[float, float], qd: tuple[float, float],
            h: float) -> LayerState:
    """The state after a step of h in which the plant holds ``tau``, the output the layer served
    (computed from the controller's ``tau_in``), and starts at velocity ``qd``."""
    A = state.A + (tau[0] * qd[0] + tau[1] * qd[1]) * h
    D = state.D + ((tau_in[0] - tau[0]) * qd[0] + (tau_in[1] - tau[1]) * qd[1]) * h
    h_ref = h if h >= state.h_ref * SAME_STEP else state.h_ref
    return _new(LayerState, (state.W0, A, D, h_ref, state.A, state.D))
