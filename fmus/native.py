"""Native code on this machine: compiling one C file into a shared library with the system's C
compiler, and the per-user cache where compiled and built things are kept.

Both the FMUs' status shim (fmus/shim.py) and the master's optional C step loop
(orchestrator/master/step_kernel.py) are built with it; it knows nothing of either.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import warnings
from pathlib import Path


def cache_root() -> Path:
    """The project's per-user cache: $XDG_CACHE_HOME/rpic (default ~/.cache/rpic)."""
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "rpic"


def _find_compiler() -> list[str] | None:
    """Return the C compiler command (possibly with flags), or None."""
    configured = sysconfig.get_config_var("CC")
    candidates: list[list[str]] = []
    if configured:
        candidates.append(str(configured).split())
    candidates += [["cc"], ["gcc"]]
    for cmd in candidates:
        if cmd and shutil.which(cmd[0]):
            return cmd
    return None


def compile_c_library(source: Path, out: Path, libs: tuple[str, ...] = (),
                      consequence: str | None = None) -> Path | None:
    """Compile one C file into the shared library ``out`` with the system's C compiler.

    Returns ``out``, or None when not on Linux, when no C compiler is found or when compilation
    fails; then, if ``consequence`` is given, a RuntimeWarning says why and what follows.
    """
    def give_up(why: str) -> None:
        if consequence is not None:
            warnings.warn(f"{why}; {consequence}", RuntimeWarning, stacklevel=3)

    if not sys.platform.startswith("linux"):
        return None
    compiler = _find_compiler()
    name = Path(source).name
    if compiler is None:
        give_up(f"No C compiler found to build {name}")
        return None
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    cmd = [*compiler, "-std=c99", "-O2", "-fPIC", "-shared", "-Wall", "-Wextra", str(source), "-o", str(out), *libs]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    except OSError as exc:
        give_up(f"Compiling {name} could not run ({exc})")
        return None
    if proc.returncode != 0 or not out.is_file():
        give_up(f"Compiling {name} failed: {proc.stderr.strip()}")
        return None
    return out
