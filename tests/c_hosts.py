"""The tests' C hosts (interop/dropin_fmi2_host.c, the fuzz host of fmu/test_fmi_fuzz.py), compiled
against the FMI 2.0 standard's headers: the ones the status shim is built with (fmus/shim.py
FMI_HEADERS), so no host declares the standard's types again."""
from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from fmus.native import find_compiler
from fmus.shim import FMI_HEADERS

DROPIN_HOST_SOURCE = Path(__file__).resolve().parent / "interop" / "dropin_fmi2_host.c"


def compile_c_host(source: Path, exe: Path) -> Path:
    """``exe`` compiled from ``source`` with debug information (valgrind reads it) and every
    warning, by the compiler the FMU binary is built with; the test is skipped when there is none."""
    cc = find_compiler()
    if cc is None:
        pytest.skip("no C compiler")
    subprocess.run([*cc, "-std=c99", "-D_GNU_SOURCE", "-O1", "-g", "-Wall", "-Wextra", "-I", str(FMI_HEADERS),
                    "-o", str(exe), str(source), "-ldl", "-lm"], check=True)
    return exe
