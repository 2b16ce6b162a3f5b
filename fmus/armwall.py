"""ArmWall.fmu: the 2-link arm of Table 1 pressing on the Kelvin-Voigt wall (NOTES 1 and 5).

Input tau (held over each communication step); outputs the measured state, the contact force
and the energy ledger. No output depends directly on tau: qdd is the acceleration at the end of
the last step under the torque actually applied there: the torque held during the step, or with
``port_guard`` on, the guard's tau_eff at the step's end (at t0, under the torque set when
initialization ended; the guard applies no damping at the start of a step).

``port_guard`` = 1 replaces the step's right-hand side by ``integrator.port_guard_dynamics``
(a one-sided damper that keeps the delivered power at or below tau_k . qd(t_k), Hannaford and
Ryu 2002); the choice is made once per step, so the guard off costs nothing.

The inputs ``fe_gain[1..4]`` and ``fe_ref[1..2]`` (start 0: no effect) take the controller's
force feedback: inside the substeps the torque is tau + K (f_e(t) - f_ref) (integrator.Feed),
with K = d tau / d f_e row by row; PIC's Eq. (14) is affine in f_e, so the plant then applies
the controller's torque for the contact force of each instant, not of the step's start.

Each step is ``integrator.advance_folded``, through the compiled copy the build ships beside
this script (plant/compiled.py, one call per step) or, without one, in Python: the same doubles.
"""
from __future__ import annotations

from rpic_fmi import ContractSlave as Fmi2Slave  # the name pythonfmu's binary looks for
from rpic_fmi import Var, vector

from plant import arm, compiled, integrator, wall
from plant.params import PLANT_PARAMETERS, plant_settings

OUTPUTS = [
    ("q", "rad", "joint angle"),
    ("qd", "rad/s", "joint velocity"),
    ("fe", "N", "force of the wall on the end effector (world frame)"),
    ("x", "m", "end-effector position"),
    ("xdot", "m/s", "end-effector velocity"),
    ("qdd", "rad/s2", "joint acceleration at the end of the last step"),
]
SCALAR_OUTPUTS = [
    ("kinetic_energy", "J", "1/2 qd^T M qd"),
    ("wall_work", "J", "energy delivered to the wall since t0 (integral of -xdot . fe)"),
    ("actuator_work", "J", "energy delivered by the joint torques since t0 (integral of tau . qd)"),
]

#: parameters added after the first release: declared after every other variable, so that the
#: value references of those stay what they were (hosts and scripts that hold them keep working)
DECLARED_LAST = ("port_guard",)
#: The force feedback's inputs (integrator.Feed), also declared after the first release's variables.
FEED_INPUTS = [(f"fe_gain[{i}]", "N.m/N", f"d tau[{(i + 1) // 2}] / d fe[{2 - i % 2}] of the controller's law "
                f"(connect ImpedanceController.fe_gain[{i}]; 0: no feedback)") for i in (1, 2, 3, 4)] + [
               (f"fe_ref[{i}]", "N", f"the contact force component {i} the controller's tau was computed from "
                f"(connect ImpedanceController.fe_ref[{i}])") for i in (1, 2)]
#: The motion feed's inputs (integrator.Motion), declared after those.
MOTION_INPUTS = [(f"{v}_gain[{i}]", unit, f"d tau[{(i + 1) // 2}] / d {v}[{2 - i % 2}] of the controller's law "
                  f"(connect ImpedanceController.{v}_gain[{i}]; 0: no feedback)")
                 for v, unit in (("q", "N.m/rad"), ("qd", "N.m.s/rad")) for i in (1, 2, 3, 4)] + [
                (f"{v}_ref[{i}]", unit, f"the {what} component {i} the controller's tau was computed from "
                 f"(connect ImpedanceController.{v}_ref[{i}])")
                for v, unit, what in (("q", "rad", "joint angle"), ("qd", "rad/s", "joint velocity")) for i in (1, 2)]


class ArmWall(Fmi2Slave):
    description = "Planar 2-link arm (Table 1) in contact with a unilateral Kelvin-Voigt wall"
    parameters = PLANT_PARAMETERS

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.model = None
        self.y = None
        self.contact = False
        self.tau_held = (0.0, 0.0)
        self.port_guard = False
        self.guard = None  # the last step's Guard (port_guard on)
        #: the last step's torque with its feeds folded (integrator.fold): what the step held
        self.fed = (0.0, 0.0, None, None)
        self.advance = self._integrator()

        parameters = self.parameter_variables()
        variables = [v for v in parameters if v.name not in DECLARED_LAST]
        variables += [Var(n, "input", "N.m", f"joint torque {i + 1}", start=0.0, slot=i)
                      for i, n in enumerate(vector("tau"))]
        params = list(self.parameters)
        slot = 0
        for prefix, unit, desc in OUTPUTS:
            for i, n in enumerate(vector(prefix)):
                init_deps = params + (vector("tau") if prefix == "qdd" else [])
                variables.append(Var(n, "output", unit, f"{desc}, component {i + 1}", slot=slot,
                                     initial_depends_on=init_deps))
                slot += 1
        for n, unit, desc in SCALAR_OUTPUTS:
            variables.append(Var(n, "output", unit, desc, slot=slot, initial_depends_on=params))
            slot += 1
        variables += [v for v in parameters if v.name in DECLARED_LAST]
        variables += [Var(n, "input", unit, desc, start=0.0, slot=2 + i)
                      for i, (n, unit, desc) in enumerate(FEED_INPUTS + MOTION_INPUTS)]
        # u: tau(2), fe_gain(4), fe_ref(2), q_gain(4), qd_gain(4), q_ref(2), qd_ref(2);
        # out: q qd fe x xdot qdd (2 each), ke ww wa
        self.declare(variables)
        self._start()
        self.attach_fast_path()

    def _integrator(self):
        """integrator.advance_folded compiled (plant/compiled.py) from the library the build
        ships beside this script, or the Python one when there is none."""
        return (self.shipped_library(compiled.load, "the compiled integrator", "integrating")
                or integrator.advance_folded)

    def outputs_now(self) -> list[float]:
        return self.out

    def inputs_changed(self) -> None:
        pass  # tau only acts in the next fmi2DoStep: no output depends on it directly

    def _start(self) -> bool:
        """Build the model from the parameters and put the arm at (q0, qd0); False on bad values."""
        try:
            p = self.built_from = {n: self.parameters[n].check(v) for n, v in self.par.items()}
            a, w = plant_settings(p)
        except ValueError as e:
            self.fail(f"ArmWall: {e}")
            return False
        q0, qd0 = (p["q0[1]"], p["q0[2]"]), (p["qd0[1]"], p["qd0[2]"])
        self.model = integrator.PlantModel(a, w)
        self.port_guard = p["port_guard"] == 1
        self.guard, self.fed = None, (0.0, 0.0, None, None)
        self.y = (q0[0], q0[1], qd0[0], qd0[1], 0.0, 0.0)
        self.contact = integrator.switching_value(self.model, self.y) > 0.0
        self._update_outputs()
        return True

    def enter_initialization_mode(self):
        self._start()

    def exit_initialization_mode(self):
        # parameters are final now; the torque set during initialization is the first one held
        if self._start():
            self.tau_held = (self.u[0], self.u[1])
            self.fed = self._fed()
            self._update_outputs()

    def _fed(self) -> integrator.Folded:
        """The held torque with the force and motion feeds of the inputs held now folded in, a
        feed left out when its gains are all zero: inputs 2-7 are fe_gain and fe_ref (in the
        layout of integrator.Feed), 8-19 q_gain, qd_gain, q_ref and qd_ref (integrator.Motion)."""
        v = self.u[:20]
        return integrator.fold(v[0], v[1], v[2:8] if v[2] or v[3] or v[4] or v[5] else None,
                               v[8:20] if any(v[8:16]) else None, self.model.wall.normal)

    def _update_outputs(self) -> None:
        m, y = self.model, self.y
        x, xdot = integrator.task_state(m, y)
        # the integrator's carried mode, not wall.contact_force's sign test: right after a
        # located switch the switching function is zero to round-off
        if self.contact:
            fn = max(0.0, wall.normal_force(m.wall, x, xdot))
            fe = (m.wall.normal[0] * fn, m.wall.normal[1] * fn)
        else:
            fe = (0.0, 0.0)
        base1, base2, kf, km = self.fed
        d = integrator.derivatives(m.coefficients, y, self.contact, base1, base2, self.guard, kf, km)
        self.out[:] = [y[0], y[1], y[2], y[3], fe[0], fe[1], x[0], x[1], xdot[0], xdot[1], d[2], d[3],
                       arm.kinetic_energy(m.arm, y[1], y[2], y[3]), y[5], y[4]]

    def do_step(self, current_time: float, step_size: float) -> bool:
        if not self.may_step(step_size):
            return False
        u = self.u
        tau = self.tau_held = (u[0], u[1])
        max_substep = self.built_from["max_substep"]
        fed = self._fed()
        try:
            guard = (integrator.port_guard_dynamics(self.model, self.y, tau[0], tau[1], step_size, max_substep)
                     if self.port_guard else None)
            y, contact = self.advance(self.model, self.y, self.contact, fed, step_size, max_substep, guard)
            total = y[0] + y[1] + y[2] + y[3] + y[4] + y[5]
            finite = total - total == 0.0  # false when any entry is NaN or infinite
        except (ArithmeticError, ValueError) as e:  # overflow of a runaway state
            finite, y = False, str(e)
        if not finite:
            self.fail(f"ArmWall: the state became non-finite in the step from t = {current_time!r} s "
                                f"(q = ({self.y[0]!r}, {self.y[1]!r}) rad, tau = {self.tau_held!r} N m: {y})")
            return False
        self.y, self.contact, self.guard, self.fed = y, contact, guard, fed
        self._update_outputs()
        return True
