"""What both slaves share: declaring variables with units, fast get/set, ModelStructure, errors.

This module travels inside each FMU (as a top-level module of its resources folder), so it
imports only pythonfmu and the standard library.
"""
from __future__ import annotations

import ctypes
import math
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping, Optional, Sequence
from xml.etree.ElementTree import Element, SubElement

from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Integer, Real
from pythonfmu.default_experiment import DefaultExperiment
from pythonfmu.enums import Fmi2Initial, Fmi2Status

# SI exponents (kg, m, s) of every unit the contract uses, for <UnitDefinitions>.
UNITS: dict[str, dict[str, int]] = {
    "1": {},
    "kg": {"kg": 1},
    "kg.m2": {"kg": 1, "m": 2},
    "m": {"m": 1},
    "m/s": {"m": 1, "s": -1},
    "s": {"s": 1},
    "1/s": {"s": -1},
    "rad": {"rad": 1},
    "rad/s": {"rad": 1, "s": -1},
    "rad/s2": {"rad": 1, "s": -2},
    "N": {"kg": 1, "m": 1, "s": -2},
    "N.m": {"kg": 1, "m": 2, "s": -2},
    "J": {"kg": 1, "m": 2, "s": -2},
    "W": {"kg": 1, "m": 2, "s": -3},
    "1/W": {"kg": -1, "m": -2, "s": 3},
    "N/m": {"kg": 1, "s": -2},
    "N.s/m": {"kg": 1, "s": -1},
    "N.m/N": {"m": 1},  # a torque per force: a lever arm
    "N.m/rad": {"kg": 1, "m": 2, "s": -2, "rad": -1},
    "N.m.s/rad": {"kg": 1, "m": 2, "s": -1, "rad": -1},
}


@dataclass
class Var:
    """One variable of the contract: its name, causality, unit, description and start value."""

    name: str
    causality: str  # "parameter", "input" or "output"
    unit: str
    description: str
    start: Optional[float] = None
    integer: bool = False
    getter: Optional[Callable[[], float]] = None
    setter: Optional[Callable[[float], None]] = None
    #: outputs: names of the inputs it depends on directly (ModelStructure/Outputs)
    depends_on: Sequence[str] = field(default_factory=tuple)
    #: outputs: names it depends on during initialization (ModelStructure/InitialUnknowns)
    initial_depends_on: Sequence[str] = field(default_factory=tuple)
    #: inputs: index into ``slave.u``; outputs: index into ``slave.out`` (fast path)
    slot: Optional[int] = None
    #: parameters: the table's valid range, declared as min and max (None: unbounded that way)
    minimum: Optional[float] = None
    maximum: Optional[float] = None


# ---- the status shim's fast path (FastSpec in status_shim.c) --------------------------------

FAST_VERSION = 3


class FastSpec(ctypes.Structure):
    """What a slave hands the status shim: mirrors ``FastSpec`` in status_shim.c."""

    _fields_ = [
        ("version", ctypes.c_int),
        ("n_in", ctypes.c_int),
        ("n_out", ctypes.c_int),
        ("in_vr", ctypes.POINTER(ctypes.c_uint)),
        ("out_vr", ctypes.POINTER(ctypes.c_uint)),
        ("inputs", ctypes.POINTER(ctypes.c_double)),
        ("outputs", ctypes.POINTER(ctypes.c_double)),
        ("valid", ctypes.POINTER(ctypes.c_int)),
        ("do_step", ctypes.py_object),
        ("refresh", ctypes.py_object),
        ("log_queue", ctypes.py_object),
        ("native_refresh", ctypes.c_void_p),
        ("native_step", ctypes.c_void_p),
        ("native_ctx", ctypes.c_void_p),
    ]


def shim_library(slave) -> Optional[Path]:
    """The FMU's binary that loaded this slave: <fmu>/binaries/linux64/<modelIdentifier>.so."""
    if not sys.platform.startswith("linux") or not getattr(slave, "resources", None):
        return None
    path = Path(slave.resources).parent / "binaries" / "linux64" / f"{type(slave).__name__}.so"
    return path if path.is_file() else None


def _declared_range(p) -> dict[str, Optional[float]]:
    """A table row's range as modelDescription's min and max (None: unbounded that way): an
    Integer's choices' ends; an excluded lower end (a gain > 0) as the least double above it,
    since FMI's min is inclusive (a tool offering min=0 got an fmi2Error; an outside battery)."""
    if p.integer:
        return {"minimum": min(p.choices), "maximum": max(p.choices)}
    low = math.nextafter(p.minimum, math.inf) if p.exclusive else p.minimum
    return {"minimum": low if math.isfinite(low) else None,
            "maximum": p.maximum if math.isfinite(p.maximum) else None}


def model_description(slave, root: Element) -> Element:
    """Complete pythonfmu's XML: units, <UnitDefinitions>, a full <ModelStructure>."""
    by_name = {v.name: v for v in slave._rpic_vars}
    index = {}
    for i, sv in enumerate(root.find("ModelVariables"), start=1):
        name = sv.get("name")
        index[name] = i
        unit, real = by_name[name].unit, sv.find("Real")
        if real is not None and unit != "1":
            real.set("unit", unit)
        if real is not None and by_name[name].start is not None:
            # pythonfmu writes 16 digits; a double needs up to 17 to read back as itself (pi/2)
            real.set("start", repr(float(by_name[name].start)))
        # the table's range, for a tool to show and check before it runs the FMU (which checks it again)
        typed = real if real is not None else sv.find("Integer")
        for key, bound in (("min", by_name[name].minimum), ("max", by_name[name].maximum)):
            if bound is not None and typed is not None:
                typed.set(key, repr(float(bound)) if real is not None else str(int(bound)))
    used = sorted({v.unit for v in slave._rpic_vars if not v.integer and v.unit != "1"})
    defs = Element("UnitDefinitions")
    for u in used:
        SubElement(SubElement(defs, "Unit", name=u), "BaseUnit",
                   {k: str(e) for k, e in UNITS[u].items()})
    if used:  # the schema wants at least one <Unit> in <UnitDefinitions>
        position = list(root).index(root.find("CoSimulation")) + 1
        root.insert(position, defs)

    structure = root.find("ModelStructure")
    for child in list(structure):
        structure.remove(child)
    outputs = [v for v in slave._rpic_vars if v.causality == "output"]
    out_node = SubElement(structure, "Outputs")
    for v in outputs:
        deps = " ".join(str(index[d]) for d in sorted(v.depends_on, key=index.get))
        attrib = {"index": str(index[v.name]), "dependencies": deps}
        if deps:
            attrib["dependenciesKind"] = " ".join("dependent" for _ in v.depends_on)
        SubElement(out_node, "Unknown", attrib)
    init_node = SubElement(structure, "InitialUnknowns")
    for v in outputs:
        deps = sorted(v.initial_depends_on, key=index.get)
        attrib = {"index": str(index[v.name]), "dependencies": " ".join(str(index[d]) for d in deps)}
        if deps:
            attrib["dependenciesKind"] = " ".join("dependent" for _ in deps)
        SubElement(init_node, "Unknown", attrib)
    return root


def vector(prefix: str, n: int = 2) -> list[str]:
    """Structured names prefix[1] .. prefix[n]."""
    return [f"{prefix}[{i}]" for i in range(1, n + 1)]


class ContractSlave(Fmi2Slave):
    """What both slaves do alike: variables declared from the contract with fast get/set by slot,
    the full model description, checked parameters, errors that stick, the status shim's fast
    path. A slave script imports it *as* ``Fmi2Slave``: pythonfmu's binary finds the model class
    with the regex ``class X(Fmi2Slave):``, so the base must carry that name there.

    A subclass sets ``parameters`` (its table from plant/params.py or controller/params.py),
    calls ``declare`` with its variables and then ``attach_fast_path``, and provides
    ``outputs_now()`` and ``inputs_changed()`` (called after an input or parameter is set
    through Python).
    """

    #: name -> plant.params.Parameter: the FMU's parameters, their units, defaults and ranges
    parameters: Mapping[str, object] = {}
    #: True when outputs depend directly on the inputs and are computed when read: the status
    #: shim then calls ``refresh()`` before serving ``out`` while ``valid[0]`` is 0
    lazy_outputs = False

    author = "rpic-cosim"
    version = "0.1.0"
    license = "MIT"
    default_experiment = DefaultExperiment(start_time=0.0, stop_time=8.0, step_size=1e-3)

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self._rpic_error: Optional[str] = None  # the first error; every later step refuses with it
        self.par = {name: p.default for name, p in self.parameters.items()}

    # -- declaring the contract ----------------------------------------------------------------
    def parameter_variables(self) -> list[Var]:
        """A Var per row of ``parameters``, read from and written to ``par``."""
        return [Var(name, "parameter", p.unit, p.description, start=p.default, integer=p.integer,
                    getter=(lambda n=name: self.par[n]), setter=(lambda v, n=name: self._set_par(n, v)),
                    **_declared_range(p))
                for name, p in self.parameters.items()]

    def declare(self, variables: Sequence[Var]) -> None:
        """Register the variables with pythonfmu and build the tables that ``get_real`` etc. use.

        Inputs and outputs with a ``slot`` live in ``u`` and ``out``, C arrays of doubles (so
        that the status shim can serve fmi2GetReal and fmi2SetReal from them, see
        ``attach_fast_path``); ``valid[0]`` is nonzero while ``out`` belongs to the current inputs.
        """
        self._rpic_vars = list(variables)
        inputs = sorted((v for v in variables if v.slot is not None and v.causality == "input"), key=lambda v: v.slot)
        outputs = sorted((v for v in variables if v.slot is not None and v.causality == "output"), key=lambda v: v.slot)
        if [v.slot for v in inputs] != list(range(len(inputs))) or [v.slot for v in outputs] != list(range(len(outputs))):
            raise ValueError("input and output slots must be 0, 1, 2, ... without gaps")
        self.u = (ctypes.c_double * len(inputs))(*[v.start or 0.0 for v in inputs])
        self.out = (ctypes.c_double * len(outputs))()
        self.valid = (ctypes.c_int * 1)(0)
        for v in variables:
            kind = Integer if v.integer else Real
            getter, setter = v.getter, v.setter
            if v.slot is not None and v.causality == "input":
                getter = getter or (lambda j=v.slot: self.u[j])
                setter = setter or (lambda x, vr=len(self.vars): self.set_real((vr,), (x,)))
            elif v.slot is not None:
                getter = getter or (lambda j=v.slot: self.outputs_now()[j])
            kwargs = dict(description=v.description, getter=getter, setter=setter)
            if v.causality == "parameter":
                kwargs.update(causality=Fmi2Causality.parameter, variability=Fmi2Variability.fixed,
                              initial=Fmi2Initial.exact, start=v.start)
            elif v.causality == "input":
                kwargs.update(causality=Fmi2Causality.input, start=v.start)
            else:
                kwargs.update(causality=Fmi2Causality.output, initial=Fmi2Initial.calculated)
            self.register_variable(kind(v.name, **kwargs))
        pv = list(self.vars.values())
        self._real_get = [None if isinstance(x, Integer) else x.getter for x in pv]
        self._real_set = [None if isinstance(x, Integer) else x.setter for x in pv]
        self._in_slot = [v.slot if v.slot is not None and v.causality == "input" else -1 for v in variables]
        self._out_slot = [v.slot if v.slot is not None and v.causality == "output" else -1 for v in variables]
        # a master that moves every input or every output in slot order (ours does, each step)
        # gets the whole block at once
        self._all_inputs = sorted((i for i, j in enumerate(self._in_slot) if j >= 0), key=self._in_slot.__getitem__)
        self._all_outputs = sorted((i for i, j in enumerate(self._out_slot) if j >= 0), key=self._out_slot.__getitem__)

    def to_xml(self, model_options=dict()):
        return model_description(self, super().to_xml(model_options))

    # -- values ----------------------------------------------------------------------------------
    def get_real(self, vrs: Sequence[int]) -> list[float]:
        """Outputs by slot, the rest through their getters (replaces Fmi2Slave.get_real)."""
        if not vrs:  # the status shim's call to hand over queued messages: no side effects
            return []
        out = self.outputs_now()
        if vrs == self._all_outputs:
            return out[:]
        slots, g = self._out_slot, self._real_get
        return [out[j] if j >= 0 else g[i]() for i, j in zip(vrs, map(slots.__getitem__, vrs))]

    def set_real(self, vrs: Sequence[int], values: Sequence[float]) -> None:
        """Inputs by slot, the rest through their setters; a non-finite input is refused and logged."""
        if vrs == self._all_inputs:
            total = sum(values)
            if total - total == 0.0:  # all finite
                self.u[:] = values
                self.inputs_changed()
                return
        slots, s, u = self._in_slot, self._real_set, self.u
        changed = False
        for i, v in zip(vrs, values):
            j = slots[i]
            if j < 0:
                s[i](v)
            elif v - v == 0.0:  # false for NaN and +-inf
                u[j] = v
                changed = True
            else:
                self.fail(f"{self._rpic_vars[i].name} = {v!r} is not finite")
        if changed:
            self.inputs_changed()

    def refresh(self):
        """Lazy slaves: compute ``out`` for the current inputs and state, set ``valid[0]``."""
        raise NotImplementedError

    def _set_par(self, name: str, value: float) -> None:
        """A parameter set by the host: kept when finite (its range is checked when the model is
        built, at initialization), refused with an fmi2Error naming it otherwise."""
        if math.isfinite(value):
            self.par[name] = value
            self.inputs_changed()
        else:
            self.fail(f"{name} = {value!r} is not finite")

    # -- compiled libraries the build ships --------------------------------------------------------
    def shipped_library(self, load: Callable[[Path], object], what: str, doing: str):
        """``load(folder)`` on the folder the build put the slave's compiled libraries in, inside
        this instance's resources: not beside the slave's ``__file__``, which is where the process
        first imported the module from (once per process: docs/fmu-binary.md, "One process, many
        versions"), a folder its host may have removed since. None when there is none (the
        slave then computes in Python: the same numbers, slower), also, logged as a warning,
        when it does not load (``load`` raised OSError); None outside an FMU (pythonfmu's
        build, a test)."""
        if self.resources is None:
            return None
        try:
            # this module travels in that folder too, as <folder>.rpic_fmi (build.vendor_namespace)
            return load(Path(self.resources) / __name__.split(".")[0])
        except OSError as e:
            self.log(f"{type(self).__name__}: {what} does not load ({e}); {doing} in Python "
                     f"(the same numbers, slower)", Fmi2Status.warning)
            return None

    # -- errors ----------------------------------------------------------------------------------
    def checked_parameters(self, build):
        """``build(par)``: the validated settings of the parameters set now; None, with the error
        logged naming the bad one, when a value is out of its range."""
        try:
            return build(self.par)
        except ValueError as e:
            self.fail(f"{type(self).__name__}: {e}")
            return None

    def fail(self, message: str, category: Optional[str] = None) -> None:
        """Log an error; the FMU's status shim turns the call that logged it into fmi2Error.

        The first error is kept: after it every fmi2DoStep fails with the same message, since the
        instance is no longer in a valid state (FMI 2.0 allows only terminate/free after an error).
        """
        if self._rpic_error is None:
            self._rpic_error = message
        self.log(message, Fmi2Status.error, category)

    def may_step(self, step_size: float) -> bool:
        """False, with the reason logged as an error, when an earlier error makes stepping
        impossible or the communication step size is not positive."""
        if self._rpic_error is not None:
            if not self.log_queue:  # not already said during this very call
                self.log(f"cannot step: {self._rpic_error}", Fmi2Status.error)
            return False
        if not 0.0 < step_size < math.inf:  # also false for NaN
            self.fail(f"{type(self).__name__}: communication step size must be positive, got {step_size!r}")
            return False
        return True

    # -- the status shim's fast path --------------------------------------------------------------
    def attach_fast_path(self, native: Optional[tuple[int, int, int]] = None) -> bool:
        """Offer the status shim ``u``, ``out`` and the slave's do_step (and refresh); True if it
        took them. ``native``: the addresses of compiled functions that do what refresh and
        do_step do, int f(void *ctx) and int f(void *ctx, double h), returning 0 when they did
        it, and of their ctx: the shim calls them first and the Python methods only when they
        return nonzero (an error to report, a state they leave to Python).

        Then fmi2SetReal of finite inputs and fmi2GetReal of outputs never enter Python, and
        fmi2DoStep calls ``do_step`` straight from C instead of through pythonfmu's wrapper. False
        (and nothing changes) when the binary is pythonfmu's own or this process did not load it
        (pythonfmu instantiating the class to write the model description), or when the
        environment sets RPIC_FMU_FAST_PATH=0 (everything then goes through pythonfmu's wrapper,
        with the same results: a way to rule the fast path out when hunting a problem).
        """
        import _ctypes

        path = shim_library(self)
        if path is None or os.environ.get("RPIC_FMU_FAST_PATH", "1") == "0":
            return False
        try:  # the library the host loaded, not a second copy
            lib = ctypes.PyDLL(str(path), mode=os.RTLD_NOLOAD | os.RTLD_NOW)
        except OSError:
            return False
        try:
            attach = getattr(lib, "rpic_shim_attach", None)
            if attach is None:
                return False
            in_vr = (ctypes.c_uint * len(self.u))(*self._all_inputs)
            out_vr = (ctypes.c_uint * len(self.out))(*self._all_outputs)
            spec = FastSpec(FAST_VERSION, len(self.u), len(self.out), in_vr, out_vr,
                            ctypes.cast(self.u, ctypes.POINTER(ctypes.c_double)),
                            ctypes.cast(self.out, ctypes.POINTER(ctypes.c_double)),
                            ctypes.cast(self.valid, ctypes.POINTER(ctypes.c_int)),
                            ctypes.py_object(self.do_step), log_queue=ctypes.py_object(self.log_queue))
            if self.lazy_outputs:
                spec.refresh = ctypes.py_object(self.refresh)
            if native is not None:
                spec.native_refresh, spec.native_step, spec.native_ctx = native
            attach.restype = ctypes.c_int
            taken = attach(ctypes.byref(spec)) == 0
        finally:
            _ctypes.dlclose(lib._handle)  # drop our reference: the host's decides when it goes
        if taken:
            self._fast_keep = (spec, in_vr, out_vr)  # the shim holds pointers into these
        return taken
