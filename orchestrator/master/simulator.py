"""One FMU instance under the master: an fmpy FMU2Slave with fast, preallocated get/set.

fmpy's FMU2Slave.getReal builds two ctypes arrays and a list per call; at a 1 ms step with
six calls per step that is most of the master's overhead. Each Simulator therefore keeps one
value-reference array and one value buffer for its outputs and one for its inputs, calls the
raw fmi2 functions, and raises FmuError (with what the FMU logged) on a status above warning.
"""
from __future__ import annotations

import ctypes
import shutil
import tempfile
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import IO, NamedTuple, Optional, Sequence, Union

from fmpy import extract, read_model_description
from fmpy.fmi2 import (
    FMU2Slave,
    fmi2CallbackAllocateMemoryTYPE,
    fmi2CallbackFreeMemoryTYPE,
    fmi2CallbackFunctions,
    fmi2CallbackLoggerTYPE,
    fmi2Real,
    fmi2ValueReference,
)
from fmpy.fmi1 import calloc, free

from orchestrator.errors import BadInput, RunFailed
from orchestrator.master.algorithms import READ, STEP, WRITE
from orchestrator.master.limits import environment_limit

STATUS_NAMES = ["OK", "Warning", "Discard", "Error", "Fatal", "Pending"]

# The hot calls (fmi2GetReal, fmi2SetReal, fmi2DoStep) go through a prototype without argument
# types, called with ready-made ctypes arguments only: checking argument types costs more than
# the call itself (0.9 against 0.3 us), and the arguments never change type.
_RAW_CALL = ctypes.PYFUNCTYPE(ctypes.c_int)


#: The largest archive member or unpacked FMU (in bytes) that is read: far above any real FMU or
#: SSP package (ours are below 2 MB unpacked); RPIC_MAX_ARCHIVE_BYTES in the environment changes it.
DEFAULT_MAX_ARCHIVE_BYTES = 256 << 20
#: The most entries an FMU may have (ours have about 60).
MAX_ARCHIVE_ENTRIES = 100_000


def max_archive_bytes() -> int:
    """The size limit in force (RPIC_MAX_ARCHIVE_BYTES, default 256 MiB)."""
    return environment_limit("RPIC_MAX_ARCHIVE_BYTES", DEFAULT_MAX_ARCHIVE_BYTES, "a positive number of bytes", int)


class TooLarge(BadInput):
    """An archive above RPIC_MAX_ARCHIVE_BYTES: the limit is what to change, not the file."""


def size_refused(what: str, size: int, limit: int) -> TooLarge:
    return TooLarge(f"{what} is {size} bytes, above the limit of {limit} bytes; if it is genuine, raise "
                    f"RPIC_MAX_ARCHIVE_BYTES")


def unsafe_entry_name(name: str) -> bool:
    """An archive entry name that could land outside the folder it is unpacked into, or that
    tools read differently: absolute, with a drive or a backslash, with a '..' part, or a NUL."""
    return (name.startswith("/") or "\\" in name or "\0" in name or (len(name) > 1 and name[1] == ":")
            or ".." in PurePosixPath(name).parts)


def check_fmu_archive(source: Union[str, Path, IO[bytes]], what: str) -> None:
    """Refuse an FMU before anything of it is read or unpacked: not a zip archive, an unsafe
    entry name, too many entries, or more bytes unpacked than the limit (BadInput naming it)."""
    limit = max_archive_bytes()
    try:
        with zipfile.ZipFile(source) as z:
            infos = z.infolist()
    except (zipfile.BadZipFile, OSError, ValueError) as e:
        raise BadInput(f"{what} is not a readable FMU (not a zip archive: {e})") from None
    if len(infos) > MAX_ARCHIVE_ENTRIES:
        raise BadInput(f"{what} has {len(infos)} entries, more than {MAX_ARCHIVE_ENTRIES}: not an FMU of ours")
    bad = [i.filename for i in infos if unsafe_entry_name(i.filename)]
    if bad:
        raise BadInput(f"{what} has an unsafe entry name {bad[0]!r} (absolute, with a drive, a backslash or "
                       f"'..'); refusing to unpack it")
    total = sum(i.file_size for i in infos)
    if total > limit:
        raise size_refused(f"{what} unpacked", total, limit)


def _hold_gil(function):
    """The same C function, called without releasing the GIL and without argument conversion."""
    return _RAW_CALL(ctypes.cast(function, ctypes.c_void_p).value)


class LogEntry(NamedTuple):
    """One message an FMU logged: its status, its category and its text."""

    status: int
    category: str
    message: str


class FmuError(RunFailed):
    """An FMI call returned Discard, Error or Fatal; carries the FMU's own log entries."""

    def __init__(self, instance: str, function: str, status: int, entries: Sequence[LogEntry]):
        self.instance, self.function, self.status = instance, function, status
        self.entries = list(entries)
        self.messages = [e.message for e in self.entries]
        detail = "; ".join(self.messages) if self.messages else "no message logged"
        super().__init__(f"{instance}: {function} returned {STATUS_NAMES[status]}: {detail}")


@dataclass(frozen=True)
class VariableInfo:
    """What the master needs of a model variable."""

    name: str
    value_reference: int
    causality: str
    type: str
    start: Optional[str]


def _make_callbacks(sink: list[LogEntry]) -> fmi2CallbackFunctions:
    """fmi2 callbacks whose logger appends a LogEntry to ``sink``."""

    def log(component, instance_name, status, category, message):
        sink.append(LogEntry(int(status), (category or b"").decode("utf-8", "replace"),
                             message.decode("utf-8", "replace").replace("%%", "%")))

    callbacks = fmi2CallbackFunctions()
    # No fmpy.logging.addLoggerProxy here: it keeps one logger for the whole process, so with
    # two FMUs every message would land in the last one's sink. The status shim hands over
    # finished messages (format strings without arguments), so none is needed.
    callbacks.logger = fmi2CallbackLoggerTYPE(log)
    callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
    callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
    return callbacks


def read_fmu_description(path: Path, what: str, model_identifier: Optional[str] = None,
                         whole: bool = False):
    """The model description of the FMU at ``path`` (fmpy's ModelDescription), checked: a safe zip
    archive with a readable modelDescription.xml for co-simulation and, when given, this
    ``model_identifier`` (an FMU copied under another FMU's name is not that FMU); with ``whole``,
    every member read back against its CRC (what a command checks once before its runs).
    BadInput naming ``what`` otherwise."""
    check_fmu_archive(path, what)
    if whole:
        try:
            with zipfile.ZipFile(path) as z:
                damaged = z.testzip()
        except (zipfile.BadZipFile, zlib.error, OSError, ValueError) as e:  # zlib: a damaged compressed member
            raise BadInput(f"{what} is not a readable FMU ({e})") from None
        if damaged is not None:
            raise BadInput(f"{what} is not a readable FMU (its member {damaged!r} is damaged: the CRC does not match)")
    try:
        md = read_model_description(str(path))
    except Exception as e:  # noqa: BLE001 - fmpy raises many kinds for one unreadable file
        raise BadInput(f"{what} is not a readable FMU ({type(e).__name__}: {e})") from None
    if md.coSimulation is None:
        raise BadInput(f"{what} is not a co-simulation FMU")
    found = md.coSimulation.modelIdentifier
    if model_identifier is not None and found != model_identifier:
        raise BadInput(f"{what} is the FMU {found!r}, not {model_identifier!r}")
    return md


class Simulator:
    """An instantiated FMU. ``outputs`` holds the values of every output as last read."""

    def __init__(self, fmu_path: Path, instance_name: str):
        self.name = instance_name
        self.fmu_path = Path(fmu_path)
        if not self.fmu_path.is_file():
            raise FileNotFoundError(f"{instance_name}: no FMU at {self.fmu_path}")
        self.model_description = read_fmu_description(self.fmu_path, f"{instance_name}: {self.fmu_path}")
        self.variables = {
            v.name: VariableInfo(v.name, v.valueReference, v.causality, v.type, v.start)
            for v in self.model_description.modelVariables
        }
        self.log: list[LogEntry] = []
        self._callbacks = _make_callbacks(self.log)
        self._fmu: Optional[FMU2Slave] = None
        self._unzip_dir: Optional[str] = None
        try:
            try:
                # a fresh private folder (mode 0700), ours before anything goes into it: an
                # interruption inside fmpy's extract left its folder, half-filled, unknown to close
                self._unzip_dir = tempfile.mkdtemp()
                extract(str(self.fmu_path), self._unzip_dir)
            except (zipfile.BadZipFile, zlib.error) as e:  # a damaged member
                raise BadInput(f"{instance_name}: {self.fmu_path} is not a readable FMU ({e})") from None
            self._setup()
        except BaseException:
            self.close()  # nothing unpacked is left behind
            raise

    def _setup(self) -> None:
        self.output_names = [n for n, v in self.variables.items() if v.causality == "output" and v.type == "Real"]
        self._out_vr, self.outputs = self._buffers(self.output_names)
        self.input_names = [n for n, v in self.variables.items() if v.causality == "input" and v.type == "Real"]
        self._in_vr, self.inputs = self._buffers(self.input_names)
        for i, n in enumerate(self.input_names):
            self.inputs[i] = float(self.variables[n].start or 0.0)
        self.output_index = {n: i for i, n in enumerate(self.output_names)}
        self.input_index = {n: i for i, n in enumerate(self.input_names)}

    def _buffers(self, names: Sequence[str]):
        vr = (fmi2ValueReference * len(names))(*[self.variables[n].value_reference for n in names])
        return vr, (fmi2Real * len(names))()

    # -- life cycle -------------------------------------------------------------------------
    def instantiate(self, start_time: float, stop_time: Optional[float] = None) -> None:
        md = self.model_description
        fmu = FMU2Slave(guid=md.guid, unzipDirectory=self._unzip_dir,
                        modelIdentifier=md.coSimulation.modelIdentifier, instanceName=self.name)
        self._fmu = fmu
        try:
            fmu.instantiate(callbacks=self._callbacks, loggingOn=True)
        except Exception as e:  # fmpy raises a bare Exception when fmi2Instantiate returns NULL
            self._fmu = None
            raise FmuError(self.name, "fmi2Instantiate", 3, self._drain() or [LogEntry(3, "", str(e))]) from None
        self._c = ctypes.c_void_p(fmu.component)
        f = fmu._functions
        # The hot calls keep the GIL: the FMU's Python slave takes it right back anyway
        # (PyGILState_Ensure), so releasing it costs a round trip and buys nothing.
        self._get_real = _hold_gil(f["fmi2GetReal"])
        self._set_real = _hold_gil(f["fmi2SetReal"])
        self._do_step = _hold_gil(f["fmi2DoStep"])
        self._t, self._h = ctypes.c_double(), ctypes.c_double()
        self._step_args = (self._c, self._t, self._h, ctypes.c_int(1))
        self._get_args = (self._c, self._out_vr, ctypes.c_size_t(len(self.outputs)), self.outputs)
        self._set_args = (self._c, self._in_vr, ctypes.c_size_t(len(self.inputs)), self.inputs)
        self._call("fmi2SetupExperiment", lambda: fmu.setupExperiment(startTime=start_time, stopTime=stop_time))

    def feed_inputs_from(self, outputs: ctypes.Array, offset: int) -> None:
        """Send every input straight from ``outputs[offset:]`` (another simulator's buffer,
        in input order): a connection that needs no copy. ``inputs`` becomes that view."""
        self._input_source = outputs  # keeps the memory alive as long as the view
        self.inputs = (fmi2Real * len(self.inputs)).from_buffer(outputs, offset * ctypes.sizeof(fmi2Real))
        self._set_args = (self._c, self._in_vr, ctypes.c_size_t(len(self.inputs)), self.inputs)

    def set_parameters(self, values: dict[str, float]) -> None:
        """Set parameters (or inputs) by name; unknown names raise KeyError naming them."""
        for name, value in values.items():
            info = self.variables.get(name)
            if info is None or info.causality not in ("parameter", "input"):
                raise KeyError(f"{self.name} has no parameter {name!r}")
            vr = [info.value_reference]
            if info.type == "Integer":
                if float(value) != int(value):
                    raise ValueError(f"{self.name}.{name} must be an integer, got {value!r}")
                self._call("fmi2SetInteger", lambda: self._fmu.setInteger(vr, [int(value)]))
            else:
                self._call("fmi2SetReal", lambda: self._fmu.setReal(vr, [float(value)]))

    def enter_initialization_mode(self) -> None:
        self._call("fmi2EnterInitializationMode", self._fmu.enterInitializationMode)

    def exit_initialization_mode(self) -> None:
        self._call("fmi2ExitInitializationMode", self._fmu.exitInitializationMode)

    def close(self) -> None:
        """Terminate and free the instance; safe to call on every path, errors included."""
        fmu, self._fmu = self._fmu, None
        try:
            if fmu is not None:
                try:
                    fmu.terminate()
                except Exception:  # noqa: BLE001 - a failed instance may refuse to terminate; free it anyway
                    pass
                try:
                    fmu.freeInstance()
                except Exception:  # noqa: BLE001
                    pass
        finally:  # an interruption that lands in the calls above still removes the unpacked FMU
            if self._unzip_dir is not None:
                shutil.rmtree(self._unzip_dir, ignore_errors=True)
                self._unzip_dir = None

    # -- the hot path -------------------------------------------------------------------------
    def read_outputs(self) -> None:
        """Refresh ``outputs`` with one fmi2GetReal of every Real output."""
        s = self._get_real(*self._get_args)
        if s > 1:
            self.raise_error(READ, s)

    def write_inputs(self) -> None:
        """Send ``inputs`` with one fmi2SetReal of every Real input."""
        s = self._set_real(*self._set_args)
        if s > 1:
            self.raise_error(WRITE, s)

    def do_step(self, t: float, h: float) -> None:
        self._t.value = t
        self._h.value = h
        s = self._do_step(*self._step_args)
        if s > 1:
            self.raise_error(STEP, s, t)

    def fmi_call(self, what: str) -> tuple[int, int, int, int, int]:
        """Addresses of the hot call ``what`` (READ, WRITE or STEP) for the C step loop: the fmi2
        function, the component, the value references, their count and the value buffer (the
        same calls as read_outputs, write_inputs and do_step make)."""
        if what == STEP:
            return ctypes.cast(self._do_step, ctypes.c_void_p).value, self._c.value, 0, 0, 0
        fn, (c, vr, n, values) = (self._get_real, self._get_args) if what == READ else (self._set_real, self._set_args)
        return ctypes.cast(fn, ctypes.c_void_p).value, c.value, ctypes.addressof(vr), n.value, ctypes.addressof(values)

    def raise_error(self, what: str, status: int, t: Optional[float] = None) -> None:
        """Raise FmuError for a hot call that returned ``status``, with what the FMU logged."""
        function = {READ: "fmi2GetReal", WRITE: "fmi2SetReal", STEP: "fmi2DoStep"}[what]
        self._fail(function, status, "" if t is None else f" at t = {t!r} s")

    # -- errors -------------------------------------------------------------------------------
    def _drain(self) -> list[LogEntry]:
        entries = [e for e in self.log if e.status >= 1]
        self.log.clear()
        return entries

    def _fail(self, function: str, status: int, where: str = "") -> None:
        raise FmuError(self.name, function + where, status, self._drain())

    def _call(self, function: str, thunk) -> None:
        from fmpy.fmi1 import FMICallException

        try:
            thunk()
        except FMICallException as e:
            self._fail(function, int(e.status))
