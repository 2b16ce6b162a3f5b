"""FMU instances made as a C host makes them, through fmpy: callbacks whose logger is fmpy's
printf-formatting proxy in front of a Python function (a C host formats the message before it
shows it), and an instance made with them. Used in process by fmu/test_status_shim.py and in
the child processes of fmu/test_fmi_misuse.py and fmu/test_compiled_libraries.py (whose scripts
begin with CHILD_PREAMBLE), where a crash is a failed test, not a dead test run.

fmpy's proxy keeps one logger for the whole process (orchestrator/master/simulator.py does
without it for that reason): with two instances alive, every message reaches the logger of the
callbacks made last."""
from __future__ import annotations

import ctypes
from ctypes import byref, c_char_p, c_int, c_void_p
from pathlib import Path
from typing import Callable

from fmpy.fmi2 import (FMU2Slave, addLoggerProxy, calloc, free, fmi2CallbackAllocateMemoryTYPE,
                       fmi2CallbackFreeMemoryTYPE, fmi2CallbackFunctions, fmi2CallbackLoggerTYPE)
from fmpy.model_description import ModelDescription

#: one logged message: (instance name, status, category, message)
LogRecord = tuple[str, int, str, str]

#: the first line of a child script that imports this module
CHILD_PREAMBLE = f"import sys; sys.path.insert(0, {str(Path(__file__).resolve().parent)!r})\n"


def _text(b: bytes | None) -> str:
    return (b or b"").decode("utf-8", "replace")


def host_callbacks(record: Callable[[LogRecord], object]) -> fmi2CallbackFunctions:
    """fmi2CallbackFunctions whose logger hands ``record`` each message, formatted as printf
    would, with fmpy's allocator."""

    def logger(env: object, name: bytes, status: int, category: bytes, message: bytes) -> None:
        record((_text(name), int(status), _text(category), _text(message)))

    cb = fmi2CallbackFunctions()
    cb.logger = fmi2CallbackLoggerTYPE(logger)  # the structure keeps the function alive
    cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
    cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
    addLoggerProxy(byref(cb))
    return cb


def instantiate(md: ModelDescription, folder: str | Path, callbacks: fmi2CallbackFunctions,
                name: str = "host", logging_on: bool = True, location: str | None = None) -> FMU2Slave:
    """An instance of the FMU unzipped in ``folder``, made with ``callbacks`` (kept as long as
    the instance); ``location``, if given, is passed to fmi2Instantiate as the resource location
    as it is, where fmpy would make a file URI of the folder."""
    fmu = FMU2Slave(guid=md.guid, unzipDirectory=str(folder), modelIdentifier=md.coSimulation.modelIdentifier,
                    instanceName=name)
    if location is None:
        fmu.instantiate(callbacks=callbacks, loggingOn=logging_on)
    else:
        f = fmu.dll.fmi2Instantiate
        f.restype, f.argtypes = c_void_p, [c_char_p, c_int, c_char_p, c_char_p, c_void_p, c_int, c_int]
        fmu.component = f(name.encode(), 1, md.guid.encode(), location.encode("utf-8", "surrogateescape"),
                          ctypes.addressof(callbacks), 0, int(logging_on))
    fmu.callbacks = callbacks
    return fmu
