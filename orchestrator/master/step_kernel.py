"""The master's C step loop (step_kernel.c), compiled once into the user's cache and loaded.

The compiled loop is a hash-checked cache entry (fmus/native.py, ``cached_entry``): keyed by the
source, the compiler, the Python version and the machine, built in a private folder and renamed
into place, and loaded only through a descriptor whose bytes were checked against the entry's
manifest. A truncated or foreign library is rebuilt, never loaded.

The loop is optional. With RPIC_MASTER_KERNEL=0 in the environment there is none; when it cannot
be compiled (no C compiler) or cached (an unwritable cache), one warning says so and the
execution makes the same calls from Python: the same numbers, about 4 us more per step.
"""
from __future__ import annotations

import ctypes
import os
import warnings
from pathlib import Path
from typing import Callable, Optional

from fmus.native import CacheUnavailable, cache_key, cache_root, cached_entry, compile_c_library, open_verified, platform_key

KERNEL_SOURCE: Path = Path(__file__).with_name("step_kernel.c")
KIND = "step_kernel"
LIBRARY = "step_kernel.so"
_CONSEQUENCE = "the master steps in Python instead (the same numbers, a few us more per step)"

#: the loaded loop by cache key, so one process compiles, checks and loads it once
_loaded: dict[str, Callable[..., int]] = {}
_warned: set[str] = set()


def kernel_key() -> str:
    """Everything the compiled loop depends on: its source, the compiler, Python, the machine."""
    return cache_key({"source": KERNEL_SOURCE.read_bytes(), **platform_key()})


def _warn_once(message: str) -> None:
    if message not in _warned:
        _warned.add(message)
        warnings.warn(message, RuntimeWarning, stacklevel=3)


def _build(folder: Path) -> bool:
    return compile_c_library(KERNEL_SOURCE, folder / LIBRARY) is not None


def kernel_entry() -> Optional[Path]:
    """The verified cache entry holding the compiled loop, built when missing; None (with one
    warning) when it cannot be compiled or cached."""
    try:
        entry = cached_entry(KIND, kernel_key(), (LIBRARY,), _build)
    except CacheUnavailable as e:
        _warn_once(f"the C step loop cannot be cached: {e}; {_CONSEQUENCE}")
        return None
    if entry is None:
        _warn_once(f"the C step loop cannot be compiled (no working C compiler); {_CONSEQUENCE}")
    return entry


def load_kernel() -> Optional[Callable[..., int]]:
    """rpic_run_ops(ops, n, t, h, &status) as a ctypes function that keeps the GIL (the FMUs'
    Python slaves take it straight back), or None when there is no compiled loop."""
    if os.environ.get("RPIC_MASTER_KERNEL", "1") == "0":
        return None
    key = f"{cache_root()}:{kernel_key()}"
    if key in _loaded:
        return _loaded[key]
    entry = kernel_entry()
    if entry is None:
        return None
    try:
        fd = open_verified(entry, LIBRARY)
    except OSError as e:  # changed between the check and now: not loaded
        _warn_once(f"the cached C step loop is damaged ({e}); {_CONSEQUENCE}")
        return None
    try:
        # the descriptor stays open while the process lives, so its number, which names the
        # library to the dynamic loader, is never reused for another one
        proc = f"/proc/self/fd/{fd}"
        lib = ctypes.PyDLL(proc if os.path.exists(proc) else str(entry / LIBRARY))
    except OSError as e:  # e.g. a library this machine cannot load
        os.close(fd)
        _warn_once(f"the cached C step loop cannot be loaded ({e}); {_CONSEQUENCE}")
        return None
    fn = ctypes.PYFUNCTYPE(ctypes.c_int)(ctypes.cast(lib.rpic_run_ops, ctypes.c_void_p).value)
    fn._library = lib  # keeps the library loaded as long as the function lives
    _loaded[key] = fn
    return fn
