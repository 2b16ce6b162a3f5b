"""ImpedanceController.fmu: IC / PIC / RPIC with the passivity valve (NOTES 5).

tau is direct feedthrough: it is computed lazily from the current inputs and state when it is
read, so a master may set q, qd, fe and read tau at the same communication point. x_d and S are
the controller's state, advanced in fmi2DoStep with the inputs held. Getters never raise (a
host such as libcosim dies on a Python exception in a getter): trouble is logged and reported as
fmi2Error by the call that found it and by every fmi2DoStep after it.
"""
from __future__ import annotations

import math

import rpic_fmi
from rpic_fmi import ContractSlave as Fmi2Slave  # the name pythonfmu's binary looks for
from rpic_fmi import Var, vector

from controller import centre, law
from controller.impedance import SingularJacobianError
from controller.params import ControllerParams
from plant import arm
from plant.params import ArmParams

_C = ControllerParams()  # the paper's gains and NOTES 3's valve settings
_M = _C.model

REAL_PARAMETERS = [
    ("mass_scale", _C.mass_scale, "1", "model estimate: m_hat = s m, I_hat = s I (IC and PIC)"),
    ("m1", _M.m1, "kg", "model: mass of link 1"),
    ("m2", _M.m2, "kg", "model: mass of link 2"),
    ("I1", _M.I1, "kg.m2", "model: inertia of link 1 about its centre of mass"),
    ("I2", _M.I2, "kg.m2", "model: inertia of link 2 about its centre of mass"),
    ("l1", _M.l1, "m", "model: joint 1 to centre of mass of link 1"),
    ("l2", _M.l2, "m", "model: joint 2 to centre of mass of link 2"),
    ("L1", _M.L1, "m", "model: length of link 1"),
    ("L2", _M.L2, "m", "model: length of link 2"),
    ("md", _C.md, "kg", "desired inertia, Md = md I"),
    ("dd", _C.dd, "N.s/m", "desired damping, Dd = dd I"),
    ("kd", _C.kd, "N/m", "desired stiffness, Kd = kd I"),
    ("S0", _C.S0, "J", "initial storage S(0)"),
    ("gamma", _C.gamma, "1/s", "storage decay bound of the valve, Eq. (11)"),
    ("c", _C.c, "1/W", "valve slope of Eq. (12), at least 0.5569"),
    ("V[1]", _C.V[0], "m/s", "nominal velocity of the impedance centre, x"),
    ("V[2]", _C.V[1], "m/s", "nominal velocity of the impedance centre, y"),
]
INTEGER_PARAMETERS = [
    ("mode", int(_C.mode), "0 = IC (alpha = 1), 1 = PIC, 2 = RPIC"),
    ("valve", int(_C.valve), "0 = Eq. (12), 1 = saturating"),
]
INPUTS = [
    ("q", "rad", "measured joint angle", (0.0, math.pi / 2)),
    ("qd", "rad/s", "measured joint velocity", (0.0, 0.0)),
    ("fe", "N", "measured contact force on the end effector", (0.0, 0.0)),
]


class ImpedanceController(Fmi2Slave):
    description = "Robust passive impedance controller (IC / PIC / RPIC) with the passivity valve"
    lazy_outputs = True

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self._rpic_error = None
        self.par = {name: start for name, start, _, _ in REAL_PARAMETERS}
        self.ipar = {name: start for name, start, _ in INTEGER_PARAMETERS}
        self.params = None
        self.state = None  # (x_d[1], x_d[2], S) from the first step on
        self.last_out = [0.0] * 8
        self.held = None  # (x, xdot^T Dd xdot) of the inputs the outputs were computed from

        variables = [Var(n, "parameter", "1", d, start=s, integer=True, getter=(lambda n=n: self.ipar[n]),
                         setter=(lambda v, n=n: self._set_ipar(n, v)))
                     for n, s, d in INTEGER_PARAMETERS]
        variables += [Var(n, "parameter", unit, d, start=s, getter=(lambda n=n: self.par[n]),
                          setter=(lambda v, n=n: self._set_par(n, v)))
                      for n, s, unit, d in REAL_PARAMETERS]
        slot = 0
        for prefix, unit, desc, start in INPUTS:
            for i, n in enumerate(vector(prefix)):
                variables.append(Var(n, "input", unit, f"{desc}, component {i + 1}", start=start[i], slot=slot))
                slot += 1
        q, qd, fe = vector("q"), vector("qd"), vector("fe")
        params = [n for n, _, _ in INTEGER_PARAMETERS] + [n for n, _, _, _ in REAL_PARAMETERS]
        outputs = [
            ("tau[1]", "N.m", "joint torque 1, Eq. (14)", q + qd + fe),
            ("tau[2]", "N.m", "joint torque 2, Eq. (14)", q + qd + fe),
            ("x_d[1]", "m", "impedance centre, x", ()),
            ("x_d[2]", "m", "impedance centre, y", ()),
            ("S", "J", "storage of the valve, Eq. (10)", ()),
            ("alpha", "1", "scaling of the centre velocity, Eqs. (8), (11), (12)", q + qd),
            ("z", "W", "z = V^T Kd (x - x_d), Eq. (9)", q),
            ("E", "J", "mechanic energy, Eq. (4)", q + qd),
        ]
        for slot, (n, unit, desc, deps) in enumerate(outputs):
            init_deps = params + (q if n.startswith("x_d") else list(deps))
            variables.append(Var(n, "output", unit, desc, slot=slot, depends_on=deps, initial_depends_on=init_deps))
        # u: q qd fe (2 each); out: tau x_d S alpha z E, computed on demand while valid[0] is 0
        rpic_fmi.register(self, variables)
        self._configure()
        rpic_fmi.attach_fast_path(self)

    def _set_ipar(self, name: str, value: int) -> None:
        self.ipar[name] = int(value)
        self.inputs_changed()

    def inputs_changed(self) -> None:
        self.valid[0] = 0  # tau, alpha, z and E depend directly on the inputs

    def outputs_now(self):
        """The outputs for the current inputs and state, computed on first demand."""
        return self.out if self.valid[0] else self.refresh()

    def _configure(self) -> bool:
        p = self.par
        try:
            model = ArmParams(p["m1"], p["m2"], p["I1"], p["I2"], p["l1"], p["l2"], p["L1"], p["L2"])
            self.params = ControllerParams(
                mode=self.ipar["mode"], valve=self.ipar["valve"], mass_scale=p["mass_scale"], model=model,
                md=p["md"], dd=p["dd"], kd=p["kd"], S0=p["S0"], gamma=p["gamma"], c=p["c"],
                V=(p["V[1]"], p["V[2]"]),
            )
        except ValueError as e:
            rpic_fmi.fail(self, f"ImpedanceController: {e}")
            return False
        self.valid[0] = 0
        return True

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
                s = self.state or self._current_state()
                o = law.evaluate(self.params, (u[0], u[1]), (u[2], u[3]), (u[4], u[5]), s)
                new = [o.tau[0], o.tau[1], s[0], s[1], s[2], o.alpha, o.z, o.E]
                total = sum(new)
                if total - total != 0.0:  # some output is NaN or infinite
                    raise ValueError(f"non-finite output {new!r}")
                self.held = (o.x, o.P)
                out = self.last_out = new
            except Exception as e:  # noqa: BLE001 - a getter must never raise
                why = str(e) if isinstance(e, (SingularJacobianError, ValueError)) else f"{type(e).__name__}: {e}"
                rpic_fmi.fail(self, f"ImpedanceController: q = ({u[0]!r}, {u[1]!r}) rad: {why}")
        self.out[:] = out
        self.valid[0] = 1
        return self.out

    def do_step(self, current_time: float, step_size: float) -> bool:
        if self._rpic_error is not None and rpic_fmi.step_refused(self):
            return False
        if not 0.0 < step_size < math.inf:  # also false for NaN
            rpic_fmi.fail(self, f"ImpedanceController: communication step size must be positive, got {step_size!r}")
            return False
        u = self.u
        # Gauss-Seidel read tau from these very inputs, so the motion is known; under Jacobi the
        # inputs changed after the read and only x and P are needed, not a whole evaluation
        held = self.held if self.valid[0] else None
        x, P = held or law.held_motion(self.params, (u[0], u[1]), (u[2], u[3]))
        self.state = centre.advance(self.params, x, P, self.state or self._current_state(), step_size)
        self.valid[0] = 0
        return True
