"""The PassivityLayer slave's two calls, a read (``refresh``) and a step (``step``), on the
buffers the slave shares with the status shim: in Python (``PythonKernel``, the specification
over controller/passivity_layer.py's law) or compiled from passivity_layer.c
(``CompiledKernel``, one ctypes call each, and two C entries the status shim calls itself,
without Python: ``native``). The same doubles either way (a test holds them
equal bit for bit); the build ships the compiled one in PassivityLayer.fmu, and the slave uses
the Python one when there is none (a build without a C compiler, a library that does not load).

Buffers: ``u`` the five inputs (tau_in[2], qd[2], actuator_work), ``out`` the four outputs
(tau[2], generated_energy, dissipated_energy), ``valid`` (valid[0]: out belongs to the current
inputs) and the state ``s``, S_SIZE doubles indexed by the S_ names below.
"""
from __future__ import annotations

import ctypes
from functools import partial
from pathlib import Path
from typing import Optional, Sequence

from controller import passivity_layer as layer
from controller.passivity_layer import LayerParams, LayerState
from plant.compiled import open_library

SOURCE: Path = Path(__file__).with_name("passivity_layer.c")
#: not passivity_layer.so: beside the slave script passivity_layer.py that name would be imported
#: in its place (an extension module wins); a hyphen keeps it out of every import
LIBRARY = "passivity-layer.so"
FLAGS = ("-ffp-contract=off",)  # every operation rounds as Python's does

# the state's layout (passivity_layer.c's enum)
S_W0, S_A, S_D, S_H_REF, S_A_PREV, S_D_PREV = range(6)  # LayerState
S_INERTIA_BOUND = 6  # LayerParams.inertia_bound
S_STARTED = 7  # 1.0 once initialization ended (the state exists); before, W0 is the actuator_work held
S_COMPUTED = 8  # 1.0: the outputs were computed since the last step
S_HAVE_STEP_INPUTS = 9  # 1.0: S_U_AT_STEP holds the inputs the last step started from
S_U_AT_STEP = 10  # 5 doubles
S_SERVED_FROM = 15  # 2 doubles: the tau_in of the outputs last computed (what a master read)
S_LAST_OUT = 17  # 4 doubles: the last good outputs
S_CANDIDATE = 21  # 4 doubles: the outputs of a refresh that were not all finite
S_CONFIGURED = 25  # 1.0 while the parameters are valid (what the compiled fast path checks)
S_SERVED_TORQUE = 26  # LayerParams.served_torque: which output the plant holds over a step
S_SIZE = 27
#: served_torque's values
LAST_READ, INPUTS_NOW, INPUTS_BEFORE = 0, 1, 2


def new_state() -> ctypes.Array:
    """The state of a layer before initialization ends."""
    return (ctypes.c_double * S_SIZE)()


def layer_state(s: Sequence[float]) -> LayerState:
    """The LayerState a state buffer holds (its initialization state before it started)."""
    return LayerState(*s[S_W0:S_D_PREV + 1])


class Kernel:
    """What both kernels share: the buffers and the parameters."""

    def __init__(self, u: ctypes.Array, s: ctypes.Array, out: ctypes.Array, valid: ctypes.Array):
        self.u, self.s, self.out, self.valid = u, s, out, valid
        self.params = LayerParams()

    def configure(self, params: Optional[LayerParams]) -> None:
        """Step with ``params`` from now on; None: the parameters set are not valid (the slave
        refuses to step and serves its last outputs)."""
        if params is not None:
            self.params = params
            self.s[S_INERTIA_BOUND] = params.inertia_bound
            self.s[S_SERVED_TORQUE] = params.served_torque
        self.s[S_CONFIGURED] = 0.0 if params is None else 1.0

    def native(self) -> Optional[tuple[int, int, int]]:
        """The status shim's compiled fast path (rpic_fmi.ContractSlave.attach_fast_path): None,
        this kernel has none."""
        return None

    def start(self) -> None:
        """Initialization ended: the state starts from the actuator_work held now (A = D = 0, no
        step yet). W0 is so the plant's initial value for a master that sets the inputs during
        initialization, as NOTES 4 says; 0, the input's start value, for one that does not,
        which is the plant's too."""
        s = self.s
        s[S_W0:S_D_PREV + 1] = list(LayerState(W0=self.u[4]))
        s[S_STARTED] = 1.0
        # what a Jacobi master reads at t0 (served_torque = 2): the outputs of the inputs held now
        s[S_U_AT_STEP:S_U_AT_STEP + 5] = self.u[:]

    def state(self) -> LayerState:
        """The state; during initialization that of the actuator_work held now (generated_energy
        is 0 there)."""
        return layer_state(self.s) if self.s[S_STARTED] != 0.0 else LayerState(W0=self.u[4])


class PythonKernel(Kernel):
    """``refresh`` and ``step`` in Python: passivity_layer.outputs and .advance on the buffers."""

    def refresh(self) -> int:
        """The outputs for the current inputs and state into ``out`` (and valid[0] = 1); 1, the
        last good outputs served and the bad ones in S_CANDIDATE, when one is not finite."""
        return self._refresh(self.u[:])  # the five inputs at once (iterating the C array costs five times more)

    def _refresh(self, v: list) -> int:
        """``refresh`` for the inputs ``v`` (passivity_layer.c's rpic_layer_refresh(u, ...))."""
        s = self.s
        # the inputs a step started from are there only once the state started
        stale = s[S_HAVE_STEP_INPUTS] != 0.0 and v == s[S_U_AT_STEP:S_U_AT_STEP + 5]
        (t1, t2), g, d, _ = layer.outputs(self.params, self.state(), (v[0], v[1]), (v[2], v[3]), v[4], stale)
        total = t1 + t2 + g + d
        bad = total - total != 0.0  # some output is NaN or infinite
        if bad:
            s[S_CANDIDATE:S_CANDIDATE + 4] = [t1, t2, g, d]
        else:
            s[S_LAST_OUT:S_LAST_OUT + 4] = [t1, t2, g, d]
            s[S_SERVED_FROM:S_SERVED_FROM + 2] = [v[0], v[1]]
            s[S_COMPUTED] = 1.0
        self.out[:] = s[S_LAST_OUT:S_LAST_OUT + 4]
        self.valid[0] = 1
        return int(bad)

    def step(self, h: float) -> int:
        """A step of h with the torque the plant holds, as served_torque says: the outputs a
        master read last (after a Gauss-Seidel read those of these inputs; after a Jacobi read,
        outputs first, those of the inputs before), or, never read since the last step, those of
        these inputs (LAST_READ); those of these inputs (INPUTS_NOW); those of the inputs held at
        the step before, with the state of now (INPUTS_BEFORE). 1 (and no step) when those could
        not be computed."""
        s = self.s
        v = self.u[:]
        mode = s[S_SERVED_TORQUE]
        if mode == INPUTS_BEFORE:  # the read a Jacobi master made, before it set these inputs
            if self._refresh(s[S_U_AT_STEP:S_U_AT_STEP + 5]):
                return 1
        elif (mode == INPUTS_NOW or s[S_COMPUTED] == 0.0 and not self.valid[0]) and self._refresh(v):
            return 1
        tau = (s[S_LAST_OUT], s[S_LAST_OUT + 1])
        after = layer.advance(self.state(), (s[S_SERVED_FROM], s[S_SERVED_FROM + 1]), tau, (v[2], v[3]), h)
        s[S_W0:S_D_PREV + 1] = list(after)
        s[S_STARTED] = 1.0
        s[S_U_AT_STEP:S_U_AT_STEP + 5] = v
        s[S_HAVE_STEP_INPUTS] = 1.0
        s[S_COMPUTED] = 0.0
        self.valid[0] = 0
        return 0


class CompiledKernel(Kernel):
    """``refresh`` and ``step`` through passivity_layer.c: one ctypes call each."""

    def __init__(self, library: "str | Path", u: ctypes.Array, s: ctypes.Array, out: ctypes.Array,
                 valid: ctypes.Array):
        super().__init__(u, s, out, valid)
        lib = ctypes.CDLL(str(library))
        if lib.rpic_layer_size() != S_SIZE:
            raise OSError(f"{library}: a state of {lib.rpic_layer_size()} doubles, not {S_SIZE}")
        refresh, step = lib.rpic_layer_refresh, lib.rpic_layer_step
        refresh.restype = step.restype = ctypes.c_int
        refresh.argtypes = (ctypes.c_void_p,) * 4
        step.argtypes = (ctypes.c_void_p,) * 4 + (ctypes.c_double,)
        # the buffers' addresses bound once: a read or a step is then one call
        buffers = [ctypes.addressof(b) for b in (u, s, out, valid)]
        self.refresh = partial(refresh, *buffers)
        self.step = partial(step, *buffers)
        # the status shim's entries, looked up here so that a library without them does not load
        self._ctx = (ctypes.c_void_p * 4)(*buffers)  # passivity_layer.c's Buffers
        self._native = (ctypes.cast(lib.rpic_layer_native_refresh, ctypes.c_void_p).value,
                        ctypes.cast(lib.rpic_layer_native_step, ctypes.c_void_p).value, ctypes.addressof(self._ctx))
        self._lib = lib  # the functions above live as long as the library is loaded

    def native(self) -> Optional[tuple[int, int, int]]:
        """(rpic_layer_native_refresh, rpic_layer_native_step, their buffers): what the status
        shim calls in place of the slave's refresh and do_step, without Python."""
        return self._native


def load(folder: "str | Path", u: ctypes.Array, s: ctypes.Array, out: ctypes.Array,
         valid: ctypes.Array) -> Optional[CompiledKernel]:
    """The compiled kernel of LIBRARY in ``folder`` on these buffers, None when there is none
    there (an FMU built without a C compiler). Raises OSError when the file is there but does
    not load (not a library for this machine, or not this kernel's)."""
    return open_library(Path(folder) / LIBRARY, lambda path: CompiledKernel(path, u, s, out, valid))
