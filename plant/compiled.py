"""``integrator.advance_folded`` compiled from integrator.c, for ArmWall.fmu's steps.

The FMU build compiles integrator.c into LIBRARY and ships it beside the slave; the slave
loads it with ``load`` and steps through ``CompiledAdvance``, or through the Python integrator
when there is none (a build without a C compiler, a library that does not load): the same
doubles either way (a test holds them equal bit for bit), the compiled one in one call per
communication step instead of some forty Python evaluations of the right-hand side.
"""
from __future__ import annotations

import ctypes
from pathlib import Path
from typing import Callable, Optional, TypeVar

from plant.integrator import Folded, Guard, PlantModel, State

SOURCE: Path = Path(__file__).with_name("integrator.c")
LIBRARY = "plant_integrator.so"
#: what the compiler must be told so that each operation rounds as Python's does
FLAGS = ("-ffp-contract=off", "-fno-builtin")

_NO_GAINS = (0.0,) * 8
_NO_FEED = (0.0, 0.0)


class CompiledAdvance:
    """``integrator.advance_folded`` through integrator.c's rpic_advance, for one instance
    (its buffer is its own: one instance per FMU instance, no sharing between threads)."""

    def __init__(self, library: "str | Path"):
        fn = ctypes.CDLL(str(library)).rpic_advance
        fn.argtypes = (ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int)
        fn.restype = ctypes.c_long
        self._fn = fn
        self._buf = (ctypes.c_double * 22)()
        self._model: Optional[PlantModel] = None
        self._k = (ctypes.c_double * 11)()

    def __call__(self, model: PlantModel, y: State, contact: bool, fed: Folded, h: float, max_substep: float,
                 guard: Optional[Guard] = None) -> tuple[State, bool]:
        if model is not self._model:
            self._k[:] = model.coefficients
            self._model = model
        tau1, tau2, kf, km = fed
        flags = (1 if contact else 0) | (0 if kf is None else 2) | (0 if km is None else 4)
        if guard is None:
            accounted = beta_max = 0.0
        else:
            accounted, beta_max, flags = guard.accounted_power, guard.beta_max, flags | 8
        buf = self._buf
        buf[:] = (*y, tau1, tau2, *(kf or _NO_FEED), *(km or _NO_GAINS), accounted, beta_max, h, max_substep)
        r = self._fn(self._k, buf, flags)
        if guard is not None and r > 1:
            guard.capped[0] += r >> 1
        return tuple(buf[0:6]), bool(r & 1)


T = TypeVar("T")


def open_library(path: Path, make: Callable[[Path], T]) -> Optional[T]:
    """``make(path)``, the wrapper of a compiled library an FMU ships; None when ``path`` is not
    there (an FMU built without a C compiler). Raises OSError when the file is there but does
    not load (not a library for this machine, or one without the functions ``make`` binds)."""
    if not path.is_file():
        return None
    try:
        return make(path)
    except AttributeError as e:  # ctypes: the library lacks a function
        raise OSError(f"{path}: {e}") from None


def load(folder: "str | Path") -> Optional[CompiledAdvance]:
    """The compiled integrator of LIBRARY in ``folder`` (``open_library``)."""
    return open_library(Path(folder) / LIBRARY, CompiledAdvance)
