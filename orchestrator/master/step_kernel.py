"""The master's C step loop (step_kernel.c), compiled once into the user's cache and loaded.

Without a C compiler, or with RPIC_MASTER_KERNEL=0 in the environment, there is none and the
execution makes the same calls from Python: the same numbers, about 4 us more per step.
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import platform
from pathlib import Path
from typing import Callable, Optional

from fmus.native import cache_root, compile_c_library

KERNEL_SOURCE: Path = Path(__file__).with_name("step_kernel.c")


def kernel_path() -> Path:
    """Where the compiled loop lives: one file per version of its source and machine type."""
    digest = hashlib.sha256(KERNEL_SOURCE.read_bytes()).hexdigest()[:16]
    return cache_root() / f"step_kernel-{platform.machine()}-{digest}.so"


def load_kernel() -> Optional[Callable[..., int]]:
    """rpic_run_ops(ops, n, t, h, &status) as a ctypes function that keeps the GIL (the FMUs'
    Python slaves take it straight back), or None when there is no compiled loop."""
    if os.environ.get("RPIC_MASTER_KERNEL", "1") == "0":
        return None
    path = kernel_path()
    if not path.is_file():
        tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.so")
        if compile_c_library(KERNEL_SOURCE, tmp) is None:  # quietly: the Python loop does the same
            return None
        os.replace(tmp, path)  # atomic: parallel workers may compile at the same time
    try:
        lib = ctypes.PyDLL(str(path))
    except OSError:  # e.g. a cache shared with another kind of machine
        return None
    return ctypes.PYFUNCTYPE(ctypes.c_int)(ctypes.cast(lib.rpic_run_ops, ctypes.c_void_p).value)
