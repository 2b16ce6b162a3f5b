"""PassivityLayer.fmu: a time-domain passivity observer and controller on the sampled power port
between the controller's torque and the plant (NOTES 5; controller/passivity_layer.py).

Connections: tau_in <- ImpedanceController.tau, qd and actuator_work <- ArmWall, tau -> ArmWall.tau.
tau is direct feedthrough from all five inputs, computed lazily when it is read; the state (W0,
A, D, h_last) advances in fmi2DoStep with the inputs held. Getters never raise (NOTES 7): a bad
input or parameter is logged naming it and reported as fmi2Error by the call that found it and
by every fmi2DoStep after it.
"""
from __future__ import annotations

from rpic_fmi import ContractSlave as Fmi2Slave  # the name pythonfmu's binary looks for
from rpic_fmi import Var

from controller import passivity_layer as layer
from controller.passivity_layer import LAYER_PARAMETERS, LayerParams, LayerState

INPUTS = [
    ("tau_in[1]", "N.m", "the controller's joint torque 1 (connect ImpedanceController.tau[1])"),
    ("tau_in[2]", "N.m", "the controller's joint torque 2 (connect ImpedanceController.tau[2])"),
    ("qd[1]", "rad/s", "measured joint velocity 1 (connect ArmWall.qd[1])"),
    ("qd[2]", "rad/s", "measured joint velocity 2 (connect ArmWall.qd[2])"),
    ("actuator_work", "J", "the exact integral of tau . qd the plant received (connect ArmWall.actuator_work)"),
]


class PassivityLayer(Fmi2Slave):
    description = ("Time-domain passivity observer and controller between the controller's torque and the plant: "
                   "a damper that removes what the sampled port generated")
    lazy_outputs = True
    parameters = LAYER_PARAMETERS

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.params = None
        self.state = None  # LayerState from the end of initialization on
        self.last_out = [0.0] * 4
        self.served_from = (0.0, 0.0)  # the tau_in of the outputs last computed (what a master read)
        self.computed = False  # outputs computed since the last step
        self.u_at_step = None  # the inputs the last step started from

        variables = self.parameter_variables()
        for slot, (n, unit, desc) in enumerate(INPUTS):
            variables.append(Var(n, "input", unit, desc, start=0.0, slot=slot))
        inputs = [n for n, _, _ in INPUTS]
        params = list(self.parameters)
        outputs = [
            ("tau[1]", "N.m", "joint torque 1 to the plant: tau_in[1] - beta qd[1], beta >= 0", inputs, params + inputs),
            ("tau[2]", "N.m", "joint torque 2 to the plant: tau_in[2] - beta qd[2], beta >= 0", inputs, params + inputs),
            ("generated_energy", "J", "energy the sampled port has generated as the observer sees it: "
             "actuator_work - actuator_work(t0) - sum tau . qd h", ["actuator_work"], ["actuator_work"]),
            ("dissipated_energy", "J", "energy the layer has removed: sum (tau_in - tau) . qd h", (), ()),
        ]
        for slot, (n, unit, desc, deps, init_deps) in enumerate(outputs):
            variables.append(Var(n, "output", unit, desc, slot=slot, depends_on=deps, initial_depends_on=init_deps))
        # u: tau_in qd actuator_work; out: tau generated_energy dissipated_energy, computed on demand
        self.declare(variables)
        self._configure()
        self.attach_fast_path()

    def inputs_changed(self) -> None:
        self.valid[0] = 0  # every output but dissipated_energy depends directly on the inputs

    def outputs_now(self):
        """The outputs for the current inputs and state, computed on first demand."""
        return self.out if self.valid[0] else self.refresh()

    def _configure(self) -> bool:
        self.params = self.checked_parameters(LayerParams.from_values)
        self.valid[0] = 0
        return self.params is not None

    def enter_initialization_mode(self):
        self._configure()

    def exit_initialization_mode(self):
        if self._configure():
            self.state = LayerState(W0=self.u[4])  # A = D = 0, h_last = 0

    def _current_state(self) -> LayerState:
        """The state; W0 is the actuator_work held at the end of initialization (the plant's
        initial value for a master that sets the inputs during initialization, as NOTES 4 says;
        0, the input's start value, for one that does not, which is the plant's too). During
        initialization it is the actuator_work held now: generated_energy is 0 there."""
        return self.state if self.state is not None else LayerState(W0=self.u[4])

    def refresh(self):
        """Compute the outputs for the current inputs and state into ``out``; on failure log it
        and serve the last good values (never raise: hosts die of it, NOTES 7)."""
        out = self.last_out
        if self.params is not None:
            v = self.u[:]  # the five inputs at once (iterating the C array costs five times more)
            try:
                tau_in = (v[0], v[1])
                (t1, t2), g, d, _ = layer.outputs(self.params, self._current_state(), tau_in, (v[2], v[3]), v[4],
                                                  v == self.u_at_step)
                total = t1 + t2 + g + d
                if total - total != 0.0:  # some output is NaN or infinite
                    raise ValueError(f"non-finite output {[t1, t2, g, d]!r}")
                out = self.last_out = [t1, t2, g, d]
                self.served_from, self.computed = tau_in, True
            except Exception as e:  # noqa: BLE001 - a getter must never raise
                self.fail(f"PassivityLayer: tau_in = ({v[0]!r}, {v[1]!r}) N.m, qd = ({v[2]!r}, {v[3]!r}) rad/s, "
                          f"actuator_work = {v[4]!r} J: {e}")
        self.out[:] = out
        self.valid[0] = 1
        return self.out

    def do_step(self, current_time: float, step_size: float) -> bool:
        if not self.may_step(step_size):
            return False
        if self.params is None:  # the parameter's error was logged when it was checked
            self.fail("PassivityLayer: no valid parameters")
            return False
        # the plant holds the torque a master read last: after a Gauss-Seidel read the outputs of
        # these inputs; after a Jacobi read (outputs first, then inputs) those of the inputs
        # before; never read since the last step, the outputs of these inputs
        if not self.computed:
            self.outputs_now()
        if self._rpic_error is not None:  # the outputs for these inputs could not be computed
            return False
        v, out = self.u[:], self.last_out  # last_out: what ``out`` holds, as Python floats
        self.state = layer.advance(self._current_state(), self.served_from, (out[0], out[1]), (v[2], v[3]),
                                   step_size)
        self.u_at_step, self.computed = v, False
        self.valid[0] = 0
        return True
