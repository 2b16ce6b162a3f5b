"""PassivityLayer.fmu: a time-domain passivity observer and controller on the sampled power port
between the controller's torque and the plant (NOTES 5; controller/passivity_layer.py).

Connections: tau_in <- ImpedanceController.tau, qd and actuator_work <- ArmWall, tau -> ArmWall.tau.
tau is direct feedthrough from all five inputs, computed lazily when it is read; the state (W0,
A, D, h_ref) advances in fmi2DoStep with the inputs held and the torque the plant holds, which
served_torque says. Getters never raise (NOTES 7): a bad
input or parameter is logged naming it and reported as fmi2Error by the call that found it and
by every fmi2DoStep after it.
"""
from __future__ import annotations

from rpic_fmi import ContractSlave as Fmi2Slave  # the name pythonfmu's binary looks for
from rpic_fmi import Var

from controller import layer_kernel
from controller.passivity_layer import LATER_PARAMETERS, LAYER_PARAMETERS, LayerParams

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

        parameters = self.parameter_variables()
        variables = [v for v in parameters if v.name not in LATER_PARAMETERS]
        for slot, (n, unit, desc) in enumerate(INPUTS):
            variables.append(Var(n, "input", unit, desc, start=0.0, slot=slot))
        inputs = [n for n, _, _ in INPUTS]
        params = list(self.parameters)
        outputs = [
            ("tau[1]", "N.m", "joint torque 1 to the plant: tau_in[1] - beta qd[1], beta >= 0", inputs, params + inputs),
            ("tau[2]", "N.m", "joint torque 2 to the plant: tau_in[2] - beta qd[2], beta >= 0", inputs, params + inputs),
            ("generated_energy", "J", "energy the sampled port has generated as the observer sees it: "
             "actuator_work - actuator_work(t0) - sum tau . qd h", inputs, ["actuator_work"]),
            ("dissipated_energy", "J", "energy the layer has removed: sum (tau_in - tau) . qd h", inputs, ()),
        ]
        # the energies depend on every input as well: inputs still those of the last step's start
        # (a Jacobi master's read) pair the work with the sums of before that step (A_prev, D_prev)
        for slot, (n, unit, desc, deps, init_deps) in enumerate(outputs):
            variables.append(Var(n, "output", unit, desc, slot=slot, depends_on=deps, initial_depends_on=init_deps))
        # added after the first release, declared after its variables (their value references stay)
        variables += [v for v in parameters if v.name in LATER_PARAMETERS]
        # u: tau_in qd actuator_work; out: tau generated_energy dissipated_energy, computed on demand
        self.declare(variables)
        # the state (layer_kernel's layout) and the kernel that reads and steps on these buffers
        self.s = layer_kernel.new_state()
        buffers = (self.u, self.s, self.out, self.valid)
        self.kernel = (self.shipped_library(lambda folder: layer_kernel.load(folder, *buffers), "the compiled layer",
                                            "stepping")
                       or layer_kernel.PythonKernel(*buffers))
        self._configure()
        # the compiled kernel reads and steps straight from the shim, Python only to report
        self.attach_fast_path(self.kernel.native())

    def inputs_changed(self) -> None:
        self.valid[0] = 0  # every output depends directly on the inputs

    def outputs_now(self):
        """The outputs for the current inputs and state, computed on first demand."""
        return self.out if self.valid[0] else self.refresh()

    def _configure(self) -> bool:
        self.params = self.checked_parameters(LayerParams.from_values)
        self.kernel.configure(self.params)
        self.valid[0] = 0
        return self.params is not None

    def enter_initialization_mode(self):
        self._configure()

    def exit_initialization_mode(self):
        if self._configure():
            self.kernel.start()

    def refresh(self):
        """Compute the outputs for the current inputs and state into ``out``; on failure log it
        and serve the last good values (never raise: hosts die of it, NOTES 7)."""
        if self.params is None:  # the parameter's error was logged when it was checked
            self._serve_last()
        else:
            try:
                if self.kernel.refresh():
                    self._outputs_failed()
            except Exception as e:  # noqa: BLE001 - a getter must never raise
                self._outputs_failed(e)
        return self.out

    def _outputs_failed(self, error: "Exception | None" = None) -> None:
        v, c = self.u, layer_kernel.S_CANDIDATE
        why = error if error is not None else f"non-finite output {self.s[c:c + 4]!r}"
        self.fail(f"PassivityLayer: tau_in = ({v[0]!r}, {v[1]!r}) N.m, qd = ({v[2]!r}, {v[3]!r}) rad/s, "
                  f"actuator_work = {v[4]!r} J: {why}")
        self._serve_last()

    def _serve_last(self) -> None:
        """The last good outputs (0 before any) for the current inputs."""
        self.out[:] = self.s[layer_kernel.S_LAST_OUT:layer_kernel.S_LAST_OUT + 4]
        self.valid[0] = 1

    def do_step(self, current_time: float, step_size: float) -> bool:
        if not self.may_step(step_size):
            return False
        if self.params is None:  # the parameter's error was logged when it was checked
            self.fail("PassivityLayer: no valid parameters")
            return False
        # the plant holds the torque a master read last (layer_kernel's step says which)
        if self.kernel.step(step_size):
            self._outputs_failed()
            return False
        return True
