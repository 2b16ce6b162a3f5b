"""Build and install the FMI status shim (``status_shim.c``) into pythonfmu FMUs.

pythonfmu's stock binary can only return fmi2OK, fmi2Discard or fmi2Fatal.
The shim wraps it so that a Python slave which logs with
``Fmi2Status.error`` during a call makes that call return fmi2Error.
"""

from __future__ import annotations

import tempfile
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

from fmus.native import compile_c_library

SHIM_SOURCE: Path = Path(__file__).with_name("status_shim.c")
REAL_LIBRARY_NAME: str = "pythonfmu_export.so"
_BINARY_DIR: str = "binaries/linux64"
_FALLBACK_WARNING: str = (
    "FMU errors will surface as fmi2Discard/fmi2Fatal instead of fmi2Error"
)


def compile_status_shim(out_dir: Path) -> Path | None:
    """Compile ``status_shim.c`` into ``out_dir/status_shim.so``; None (with a warning) if it
    cannot be built: FMU errors then surface as fmi2Discard/fmi2Fatal instead of fmi2Error."""
    return compile_c_library(SHIM_SOURCE, Path(out_dir) / "status_shim.so", ("-ldl",), _FALLBACK_WARNING)


def _model_identifier(zf: zipfile.ZipFile) -> str:
    """Read the CoSimulation modelIdentifier from the FMU's modelDescription.xml."""
    root = ET.fromstring(zf.read("modelDescription.xml"))
    cs = root.find("CoSimulation")
    if cs is None or not cs.get("modelIdentifier"):
        raise ValueError("modelDescription.xml has no CoSimulation modelIdentifier")
    return str(cs.get("modelIdentifier"))


def install_status_shim(fmu_path: Path, shim_so: Path) -> None:
    """Rewrite the FMU zip in place so the shim wraps pythonfmu's binary.

    ``binaries/linux64/<modelIdentifier>.so`` is stored again as
    ``binaries/linux64/pythonfmu_export.so`` and the shim takes its name.
    Every other entry is copied unchanged (same bytes, same metadata).
    """
    fmu_path = Path(fmu_path)
    shim_bytes = Path(shim_so).read_bytes()
    with zipfile.ZipFile(fmu_path) as src:
        model_id = _model_identifier(src)
        binary = f"{_BINARY_DIR}/{model_id}.so"
        real_name = f"{_BINARY_DIR}/{REAL_LIBRARY_NAME}"
        names = src.namelist()
        if binary not in names:
            raise FileNotFoundError(f"{fmu_path} has no {binary}")
        if real_name in names:
            raise ValueError(f"{fmu_path} already contains {real_name} (shim installed?)")
        fd, tmp_name = tempfile.mkstemp(suffix=".fmu", dir=fmu_path.parent)
        tmp = Path(tmp_name)
        try:
            with open(fd, "wb") as fh, zipfile.ZipFile(fh, "w") as dst:
                for info in src.infolist():
                    data = src.read(info)
                    if info.filename != binary:
                        dst.writestr(info, data)
                        continue
                    for name, payload in ((real_name, data), (binary, shim_bytes)):
                        new_info = zipfile.ZipInfo(name, date_time=info.date_time)
                        new_info.compress_type = info.compress_type
                        new_info.external_attr = info.external_attr
                        dst.writestr(new_info, payload)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
    tmp.replace(fmu_path)
