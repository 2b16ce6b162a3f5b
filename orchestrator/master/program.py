"""The algorithm's plan turned into calls: what the execution runs at every communication step.

With the C step loop (orchestrator/master/step_kernel.c) a whole step - every fmi2DoStep, then the
reads, copies and writes that settle the new point - is one ctypes call; without it the same
calls are made from Python, in the same order, with the same numbers.
"""
from __future__ import annotations

import ctypes
from typing import TYPE_CHECKING, Callable, Optional

from orchestrator.master.algorithms import READ, STEP, WRITE, Plan

if TYPE_CHECKING:
    from orchestrator.master.execution import Execution
    from orchestrator.master.simulator import Simulator

_GET, _SET, _STEP, _COPY = 0, 1, 2, 3
_KIND = {READ: _GET, WRITE: _SET, STEP: _STEP}


class _Op(ctypes.Structure):
    """One entry of the C loop's program: mirrors ``Op`` in step_kernel.c."""

    _fields_ = [("kind", ctypes.c_int), ("fn", ctypes.c_void_p), ("component", ctypes.c_void_p),
                ("vr", ctypes.c_void_p), ("n", ctypes.c_size_t), ("values", ctypes.c_void_p),
                ("src", ctypes.c_void_p)]


class Program:
    """The FMI calls and copies of one communication step (``step``) and of settling the values
    at a point (``exchange``, also used during initialization), in the algorithm's order."""

    def __init__(self, ex: "Execution", step_plan: Plan, exchange_plan: Plan,
                 kernel: Optional[Callable[..., int]] = None):
        steps = [ex.by_name[name] for what, name in step_plan if what == STEP]
        if len(steps) != len(step_plan):
            raise ValueError(f"a step plan may only step simulators, got {step_plan!r}")
        self._steps = [sim.do_step for sim in steps]
        self._exchange = [self._python_call(ex, what, ex.by_name[name]) for what, name in exchange_plan]
        self._kernel = kernel
        if kernel is None:
            return
        # what each op is, for the error report: (READ / WRITE / STEP, simulator)
        self._who: list[tuple[str, "Simulator"]] = []
        ops: list[_Op] = []
        for what, sim in [(STEP, s) for s in steps] + [(w, ex.by_name[n]) for w, n in exchange_plan]:
            if what == WRITE:
                for c in ex.input_copies(sim):
                    ops.append(_Op(_COPY, None, None, None, c.size, c.dst_address, c.src_address))
                    self._who.append((WRITE, sim))
            fn, component, vr, n, values = sim.fmi_call(what)
            ops.append(_Op(_KIND[what], fn, component, vr or None, n, values or None, None))
            self._who.append((what, sim))
        self._ops = (_Op * len(ops))(*ops)
        self._n_all = ctypes.c_int(len(ops))
        n_step = len(steps)
        self._exchange_ops = ctypes.byref(self._ops, n_step * ctypes.sizeof(_Op))
        self._n_exchange = ctypes.c_int(len(ops) - n_step)
        self._first_exchange = n_step
        self._t, self._h, self._status = ctypes.c_double(), ctypes.c_double(), ctypes.c_int()
        self._status_ref = ctypes.byref(self._status)

    @staticmethod
    def _python_call(ex: "Execution", what: str, sim: "Simulator") -> Callable[[], None]:
        if what == READ:
            return sim.read_outputs
        if what != WRITE:
            raise ValueError(f"an exchange plan may only read and write, got {what!r} for {sim.name}")
        copies, write = ex.input_copies(sim), sim.write_inputs
        if not copies:  # every input aliases its source's memory: only the write is left
            return write

        def send() -> None:
            for c in copies:
                c.dst[:] = c.src
            write()

        return send

    @property
    def compiled(self) -> bool:
        """True when the C step loop runs the calls."""
        return self._kernel is not None

    def step(self, t: float, h: float) -> None:
        """Step every simulator from t by h, then settle the values at t + h."""
        if self._kernel is None:
            for do_step in self._steps:
                do_step(t, h)
            for call in self._exchange:
                call()
            return
        self._t.value, self._h.value = t, h
        failed = self._kernel(self._ops, self._n_all, self._t, self._h, self._status_ref)
        if failed >= 0:
            self._raise(failed, t)

    def exchange(self, t: float) -> None:
        """Settle the values at the current point (t only names it in an error)."""
        if self._kernel is None:
            for call in self._exchange:
                call()
            return
        failed = self._kernel(self._exchange_ops, self._n_exchange, self._t, self._h, self._status_ref)
        if failed >= 0:
            self._raise(failed + self._first_exchange, t)

    def _raise(self, index: int, t: float) -> None:
        what, sim = self._who[index]
        sim.raise_error(what, self._status.value, t if what == STEP else None)
