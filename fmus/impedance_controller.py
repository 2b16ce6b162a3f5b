"""ImpedanceController.fmu: IC / PIC / RPIC with the passivity valve (NOTES 5).

tau is direct feedthrough: it is computed lazily from the current inputs and state when it is
read, so a master may set q, qd, fe and read tau at the same communication point. x_d and S are
the controller's state, advanced in fmi2DoStep with the inputs held. Getters never raise (a
host such as libcosim dies on a Python exception in a getter): trouble is logged and reported as
fmi2Error by the call that found it and by every fmi2DoStep after it.
"""
from __future__ import annotations

import math

from rpic_fmi import ContractSlave as Fmi2Slave  # the name pythonfmu's binary looks for
from rpic_fmi import Var, vector

from controller import centre, law, tank
from controller.impedance import SINGULAR_POSE_CATEGORY, SingularJacobianError, kinematics
from controller.params import CONTROLLER_PARAMETERS, LATER_PARAMETERS, LATER_SCALARS, LATER_SWITCHES, \
    ControllerParams
from plant import arm

INPUTS = [
    ("q", "rad", "measured joint angle", (0.0, math.pi / 2)),
    ("qd", "rad/s", "measured joint velocity", (0.0, 0.0)),
    ("fe", "N", "measured contact force on the end effector", (0.0, 0.0)),
]
#: The plant's actuator_work, which only the coupling tank reads (controller/tank.py).
WORK_INPUT = ("actuator_work", "J", "energy the plant's actuators received since t0 (from ArmWall; read "
              "only with coupling_tank = 1)")
#: What the coupling tank has paid from the controller's storage and not given back, added after
#: every other variable (their value references stay).
TANK_DEBT = ("tank_debt", "J", "energy the coupling tank has paid from the impedance's spring and S and not "
             "given back (0 with coupling_tank = 0)")


class ImpedanceController(Fmi2Slave):
    description = "Robust passive impedance controller (IC / PIC / RPIC) with the passivity valve"
    lazy_outputs = True
    parameters = CONTROLLER_PARAMETERS
    log_categories = {**Fmi2Slave.log_categories,
                      SINGULAR_POSE_CATEGORY: "J(q) is near-singular: the arm reached its stretched or folded pose"}

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.params = None
        self.state = None  # (x_d[1], x_d[2], S) from the first step on
        self.held = None  # (x, xdot^T Dd xdot) of the inputs the outputs were computed from
        self.tank_origin = None  # the coupling tank's balance at t0, fixed by the first step
        self.paid = None  # the state after the tank paid, for the inputs the outputs are of
        self.owed = 0.0  # what the coupling tank paid and has not given back (J)

        parameters = self.parameter_variables()
        variables = [v for v in parameters if v.name not in LATER_PARAMETERS]
        slot = 0
        for prefix, unit, desc, start in INPUTS:
            for i, n in enumerate(vector(prefix)):
                variables.append(Var(n, "input", unit, f"{desc}, component {i + 1}", start=start[i], slot=slot))
                slot += 1
        q, qd, fe, w = vector("q"), vector("qd"), vector("fe"), [WORK_INPUT[0]]
        params = list(self.parameters)
        # with coupling_tank = 1 the centre and S are the state after the tank paid for the current
        # inputs (q, qd and actuator_work), and every output of the centre follows them
        outputs = [
            ("tau[1]", "N.m", "joint torque 1, Eq. (14)", q + qd + fe + w),
            ("tau[2]", "N.m", "joint torque 2, Eq. (14)", q + qd + fe + w),
            ("x_d[1]", "m", "impedance centre, x (with coupling_tank, after the tank paid)", q + qd + w),
            ("x_d[2]", "m", "impedance centre, y (with coupling_tank, after the tank paid)", q + qd + w),
            ("S", "J", "storage of the valve, Eq. (10) (with coupling_tank, after the tank paid)", q + qd + w),
            ("alpha", "1", "scaling of the centre velocity, Eqs. (8), (11), (12)", q + qd + w),
            ("z", "W", "z = V^T Kd (x - x_d), Eq. (9)", q + qd + w),
            ("E", "J", "mechanic energy, Eq. (4)", q + qd + w),
        ]
        # added after the first release, declared after its variables (their value references stay)
        later = [(f"fe_gain[{i}]", "N.m/N", f"d tau[{(i + 1) // 2}] / d fe[{2 - i % 2}] of Eq. (14) with "
                  f"fe_feedthrough = 1 (0 otherwise, and for RPIC)", q) for i in (1, 2, 3, 4)] + [
                 (f"fe_ref[{i}]", "N", f"the contact force component {i} tau was computed from (the input "
                  f"fe[{i}]), where fe_gain is taken", fe[i - 1:i]) for i in (1, 2)] + [
                 (f"{v}_gain[{i}]", unit, f"d tau[{(i + 1) // 2}] / d {v}[{2 - i % 2}]: the law's {what} at the "
                  f"joints with motion_feedthrough = 1 (0 otherwise)", q)
                 for v, unit, what in (("q", "N.m/rad", "stiffness"), ("qd", "N.m.s/rad", "damping"))
                 for i in (1, 2, 3, 4)] + [
                 (f"{v}_ref[{i}]", unit, f"the {v}[{i}] tau was computed from (the input), where q_gain and qd_gain "
                  f"are taken", src[i - 1:i]) for v, unit, src in (("q", "rad", q), ("qd", "rad/s", qd)) for i in (1, 2)]
        for slot, (n, unit, desc, deps) in enumerate(outputs):
            init_deps = params + (q if n.startswith("x_d") else list(deps))
            variables.append(Var(n, "output", unit, desc, slot=slot, depends_on=deps, initial_depends_on=init_deps))
        variables.append(Var(WORK_INPUT[0], "input", WORK_INPUT[1], WORK_INPUT[2], start=0.0, slot=6))
        variables += [v for v in parameters if v.name in LATER_SWITCHES]
        for slot, (n, unit, desc, deps) in enumerate(later, start=len(outputs)):
            variables.append(Var(n, "output", unit, desc, slot=slot, depends_on=deps, initial_depends_on=params + deps))
        variables += [v for v in parameters if v.name in LATER_SCALARS]
        debt = q + qd + w  # paid or given back for these inputs, like S
        n_out = len(outputs) + len(later) + 1  # tank_debt last
        variables.append(Var(TANK_DEBT[0], "output", TANK_DEBT[1], TANK_DEBT[2], slot=n_out - 1,
                             depends_on=debt, initial_depends_on=params + debt))
        self.last_out = [0.0] * n_out  # the last good outputs, one per output slot
        # u: q qd fe (2 each), actuator_work; out: tau x_d S alpha z E fe_gain(4) fe_ref(2) q_gain(4)
        # qd_gain(4) q_ref(2) qd_ref(2) tank_debt, computed on demand while valid[0] is 0
        self.declare(variables)
        self._configure()
        self.attach_fast_path()

    def inputs_changed(self) -> None:
        self.valid[0] = 0  # tau, alpha, z and E depend directly on the inputs

    def outputs_now(self):
        """The outputs for the current inputs and state, computed on first demand."""
        return self.out if self.valid[0] else self.refresh()

    def _configure(self) -> bool:
        self.params = self.checked_parameters(ControllerParams.from_values)
        self.valid[0] = 0
        return self.params is not None

    def enter_initialization_mode(self):
        self._configure()

    def exit_initialization_mode(self):
        self._configure()

    def _current_state(self) -> centre.CentreState:
        """(x_d, S); until the first step x_d(0) = FK(q) of the inputs held now and S(0) = S0.

        x_d(0) is fixed by the first fmi2DoStep, from the inputs it holds: the plant's initial
        outputs whether the master set them during initialization (NOTES 4, libcosim) or only
        at t0.
        """
        if self.state is not None:
            return self.state
        x = arm.forward_kinematics(self.params.model, self.u[0], self.u[1])
        return (x[0], x[1], self.params.S0)

    def refresh(self):
        """Compute the outputs for the current inputs and state into ``out``; on failure log it
        and serve the last good values (never raise: hosts die of it, NOTES 7)."""
        self.held = None
        out = self.last_out
        if self.params is not None:
            u = self.u
            try:
                kin = self._kinematics()
                # the tank's balance needs M_hat, which the law computes next: once for both
                est = law.model_estimate(self.params, kin) if self.params.coupling_tank else None
                s, owed = self.paid = self._paid_state(self.state or self._current_state(), kin, est)
                o = law.evaluate_motion(self.params, kin, (u[4], u[5]), s, est)
                new = [o.tau[0], o.tau[1], s[0], s[1], s[2], o.alpha, o.z, o.E, *o.fe_gain, u[4], u[5],
                       *o.motion_gain, u[0], u[1], u[2], u[3], owed]
                total = sum(new)
                if total - total != 0.0:  # some output is NaN or infinite
                    raise ValueError(f"non-finite output {new!r}")
                self.held = (o.x, o.P)
                out = self.last_out = new
            except Exception as e:  # noqa: BLE001 - a getter must never raise
                why = str(e) if isinstance(e, (SingularJacobianError, ValueError)) else f"{type(e).__name__}: {e}"
                self.fail(f"ImpedanceController: q = ({u[0]!r}, {u[1]!r}) rad: {why}",
                          SINGULAR_POSE_CATEGORY if isinstance(e, SingularJacobianError) else None)
        self.out[:] = out
        self.valid[0] = 1
        return self.out

    def _kinematics(self):
        u = self.u
        return kinematics(self.params.model, (u[0], u[1]), (u[2], u[3]))

    def _tank_origin(self, s: centre.CentreState, kin) -> tank.TankOrigin:
        """The tank's balance at t0 from the inputs held now (their kinematics ``kin``)."""
        return tank.origin(self.params, kin, (s[0], s[1]), s[2], self.u[6])

    def _paid_state(self, s: centre.CentreState, kin, est=None) -> tuple[centre.CentreState, float]:
        """(state, owed) with the coupling tank's payment or give-back for the current inputs,
        whose kinematics are ``kin`` (and model estimate ``est``, law.model_estimate, if known)
        ((s, 0) when the tank is off): the state the outputs show and the next step starts
        from, and what the tank owes after it."""
        if not self.params.coupling_tank:
            return s, 0.0
        u = self.u
        origin = self.tank_origin or self._tank_origin(s, kin)
        created = tank.created_energy(self.params, kin, (s[0], s[1]), s[2], u[6], origin, est and est[0])
        if created - created != 0.0:  # NaN or infinite
            raise ValueError(f"actuator_work = {u[6]!r} J makes the balance non-finite")
        return tank.pay(self.params, kin.x, s, created, origin, self.owed)

    def do_step(self, current_time: float, step_size: float) -> bool:
        if not self.may_step(step_size):
            return False
        u = self.u
        # Gauss-Seidel read tau from these very inputs, so the motion is known; under Jacobi the
        # inputs changed after the read and only x and P are needed, not a whole evaluation
        held = self.held if self.valid[0] else None
        x, P = held or law.held_motion(self.params, (u[0], u[1]), (u[2], u[3]))
        s = self.state or self._current_state()
        if self.params.coupling_tank:
            first = self.tank_origin is None
            # the outputs' own payment when they are of these inputs (Gauss-Seidel)
            kin = None if held and not first else self._kinematics()
            if first:
                self.tank_origin = self._tank_origin(s, kin)
            try:
                s, self.owed = self.paid if kin is None else self._paid_state(s, kin)
            except (ArithmeticError, ValueError) as e:
                self.fail(f"ImpedanceController: the coupling tank's balance at t = {current_time!r} s: {e}")
                return False
        self.state = centre.advance(self.params, x, P, s, step_size)
        self.valid[0] = 0
        return True
