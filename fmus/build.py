"""Build ArmWall.fmu and ImpedanceController.fmu, self-contained, with the status shim."""
from __future__ import annotations

import sys
import tempfile
import warnings
from pathlib import Path

from pythonfmu import FmuBuilder

from fmus.shim import compile_status_shim, install_status_shim

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
SLAVES = {"ArmWall": HERE / "armwall.py", "ImpedanceController": HERE / "impedance_controller.py"}
# what travels inside each FMU besides the slave script and pythonfmu itself
PROJECT_FILES = {
    "ArmWall": [ROOT / "plant", HERE / "rpic_fmi.py"],
    "ImpedanceController": [ROOT / "plant", ROOT / "controller", HERE / "rpic_fmi.py"],
}


def source_files() -> list[Path]:
    """Every file whose content decides what the FMUs do (for staleness checks)."""
    files = [HERE / "rpic_fmi.py", HERE / "status_shim.c", HERE / "build.py", *SLAVES.values()]
    for pkg in ("plant", "controller"):
        files += sorted((ROOT / pkg).glob("*.py"))
    return files


def build_fmus(out_dir: Path) -> dict[str, Path]:
    """Write ArmWall.fmu and ImpedanceController.fmu into out_dir; returns name -> path."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    built: dict[str, Path] = {}
    with tempfile.TemporaryDirectory(prefix="rpic_shim_") as tmp:
        shim = compile_status_shim(Path(tmp))
        for name, script in SLAVES.items():
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                path = Path(FmuBuilder.build_FMU(script, dest=out_dir / f"{name}.fmu",
                                                 project_files=PROJECT_FILES[name]))
            sys.modules.pop(script.stem, None)
            if shim is not None:
                install_status_shim(path, shim)
            built[name] = path
    return built


def fmus_are_current(out_dir: Path) -> bool:
    """True when both FMUs exist in out_dir and are newer than every source file."""
    paths = [Path(out_dir) / f"{n}.fmu" for n in SLAVES]
    if not all(p.exists() for p in paths):
        return False
    oldest = min(p.stat().st_mtime for p in paths)
    return all(f.stat().st_mtime <= oldest for f in source_files())


def ensure_fmus(out_dir: Path) -> dict[str, Path]:
    """The FMUs in out_dir, built first when missing or older than the sources."""
    if not fmus_are_current(out_dir):
        return build_fmus(out_dir)
    return {n: Path(out_dir) / f"{n}.fmu" for n in SLAVES}
