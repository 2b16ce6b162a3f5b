"""Build ArmWall.fmu and ImpedanceController.fmu, self-contained, with the status shim."""
from __future__ import annotations

import sys
import tempfile
import warnings
from pathlib import Path

from pythonfmu import FmuBuilder

from fmus.native import cache_root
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
    files = [HERE / "rpic_fmi.py", HERE / "status_shim.c", HERE / "build.py", HERE / "shim.py", HERE / "native.py",
             *SLAVES.values()]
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


def source_digest() -> str:
    """A hash of everything that goes into the FMUs (sources and the pythonfmu version)."""
    import hashlib

    import pythonfmu

    h = hashlib.sha256(pythonfmu.__version__.encode())
    for f in source_files():
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:16]


def default_fmu_dir() -> Path:
    """Where commands keep the FMUs they build: $RPIC_FMU_DIR, or a per-source cache folder."""
    import os

    env = os.environ.get("RPIC_FMU_DIR")
    if env:
        return Path(env)
    return cache_root() / f"fmus-{source_digest()}"


def ensure_fmus(out_dir: Path | None = None) -> dict[str, Path]:
    """The FMUs in out_dir (default: the cache for these sources), built when missing."""
    out_dir = Path(out_dir) if out_dir is not None else default_fmu_dir()
    paths = {n: out_dir / f"{n}.fmu" for n in SLAVES}
    if not all(p.is_file() for p in paths.values()):
        return build_fmus(out_dir)
    return paths
