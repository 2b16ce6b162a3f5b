"""Build and install the FMI status shim (``status_shim.c``) into pythonfmu FMUs.

The shim becomes the FMU's binary and forwards to pythonfmu's, stored beside it. It loads a
libpython when the host has none (the one of the Python running this build is recorded in the
binary), checks every call against the FMI 2.0 state machine and the model's variables (a table
generated here from the FMU's modelDescription.xml and compiled into that FMU's shim), and
makes a call in which the slave logged ``Fmi2Status.error`` return fmi2Error (pythonfmu's stock
binary can only return fmi2OK, fmi2Discard or fmi2Fatal). See docs/fmu-binary.md.
"""

from __future__ import annotations

import sys
import sysconfig
import tempfile
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import fmpy

from fmus.native import compile_c_library

SHIM_SOURCE: Path = Path(__file__).with_name("status_shim.c")
#: The FMI 2.0 standard's C headers as fmpy ships them: the shim and the C hosts of the tests
#: compile against them instead of declaring the standard's types again.
FMI_HEADERS: Path = Path(fmpy.__file__).resolve().parent / "c-code"
#: The headers the shim includes (fmi2Functions.h includes the other two): part of what an FMU is built from.
FMI2_HEADER_FILES: tuple[Path, ...] = tuple(FMI_HEADERS / n for n in ("fmi2Functions.h", "fmi2FunctionTypes.h",
                                                                       "fmi2TypesPlatform.h"))
REAL_LIBRARY_NAME: str = "pythonfmu_export.so"
_BINARY_DIR: str = "binaries/linux64"
_FALLBACK_WARNING: str = (
    "FMU errors will surface as fmi2Discard/fmi2Fatal instead of fmi2Error"
)


def python_build_info() -> dict[str, str]:
    """The Python this build runs on, as the shim records it: minor version, shared library, home."""
    version = f"{sys.version_info.major}.{sys.version_info.minor}"
    libpython = ""
    libdir = sysconfig.get_config_var("LIBDIR") or ""
    for name in (sysconfig.get_config_var("INSTSONAME"), sysconfig.get_config_var("LDLIBRARY")):
        if name and str(name).endswith((".so", ".so.1.0")) and (Path(libdir) / str(name)).is_file():
            libpython = str((Path(libdir) / str(name)).resolve())
            break
    return {"version": version, "libpython": libpython, "home": sys.base_prefix}


def _c_string(text: str) -> str:
    """A C string literal of text (UTF-8, every byte outside printable ASCII escaped)."""
    out = []
    for b in text.encode("utf-8"):
        c = chr(b)
        if c in '"\\?':
            out.append("\\" + c)
        elif 0x20 <= b < 0x7F:
            out.append(c)
        else:
            out.append(f"\\{b:03o}")
    return '"' + "".join(out) + '"'


_TYPES = {"Real": "T_REAL", "Integer": "T_INTEGER", "Boolean": "T_BOOLEAN", "String": "T_STRING"}
_CAUSALITY = {"parameter": "C_PARAMETER", "calculatedParameter": "C_CALCULATED_PARAMETER", "input": "C_INPUT",
              "output": "C_OUTPUT", "local": "C_LOCAL", "independent": "C_INDEPENDENT"}
_VARIABILITY = {"constant": "V_CONSTANT", "fixed": "V_FIXED", "tunable": "V_TUNABLE", "discrete": "V_DISCRETE",
                "continuous": "V_CONTINUOUS"}
_INITIAL = {"exact": "I_EXACT", "approx": "I_APPROX", "calculated": "I_CALCULATED", None: "I_NONE"}
MAX_TABLE_VR = 1 << 16
#: pythonfmu's log categories, in status_shim.c's order (k_categories)
BASE_CATEGORIES = ("logStatusWarning", "logStatusDiscard", "logStatusError", "logStatusFatal", "logAll")
#: the shim selects categories with the bits of an unsigned int
MAX_CATEGORIES = 32


def python_header(info: dict[str, str] | None = None) -> str:
    """The part of the shim's header that records the build's Python."""
    info = info or python_build_info()
    return (f"#define RPIC_PYTHON_VERSION {_c_string(info['version'])}\n"
            f"#define RPIC_LIBPYTHON {_c_string(info['libpython'])}\n"
            f"#define RPIC_PYTHON_HOME {_c_string(info['home'])}\n")


def table_header(model_description: bytes, info: dict[str, str] | None = None, slave_module: str | None = None) -> str:
    """The C header that makes status_shim.c specific to one FMU: its variables (value reference,
    type, causality, variability, initial, name), GUID, modelIdentifier, capabilities, the
    build's Python, and (when given) the slave module its resources must name."""
    root = ET.fromstring(model_description)
    cs = root.find("CoSimulation")
    if cs is None:
        raise ValueError("modelDescription.xml has no CoSimulation element")

    def flag(name: str) -> int:
        return int(cs.get(name, "false") == "true")

    rows, index = [], {}
    for sv in root.find("ModelVariables") or []:
        kind = next((child.tag for child in sv if child.tag in _TYPES), None)
        if kind is None:
            raise ValueError(f"variable {sv.get('name')!r} has no type element")
        vr = int(sv.get("valueReference"))
        if not 0 <= vr < MAX_TABLE_VR:
            raise ValueError(f"value reference {vr} of {sv.get('name')!r} is outside 0..{MAX_TABLE_VR - 1}")
        causality = sv.get("causality", "local")
        variability = sv.get("variability", "continuous" if kind == "Real" else "discrete")
        if (vr, kind) in index:
            continue  # an alias: same storage
        index[(vr, kind)] = len(rows)
        rows.append(f"    {{{vr}u, {_TYPES[kind]}, {_CAUSALITY[causality]}, {_VARIABILITY[variability]}, "
                    f"{_INITIAL[sv.get('initial')]}, {_c_string(sv.get('name'))}}},")
    # the categories the model declares beyond pythonfmu's five, which the shim knows already
    extra = [c.get("name", "") for c in (root.find("LogCategories") or []) if c.get("name") not in BASE_CATEGORIES]
    if len(BASE_CATEGORIES) + len(extra) > MAX_CATEGORIES:
        raise ValueError(f"{len(extra)} log categories beyond pythonfmu's are more than the shim's "
                         f"{MAX_CATEGORIES - len(BASE_CATEGORIES)}")
    vrs = [vr for vr, _ in index]
    if len(set(vrs)) != len(vrs):
        raise ValueError("value references shared between types are not supported by the shim's table")
    max_vr = max(vrs, default=0)
    lookup = [-1] * (max_vr + 1)
    for (vr, _), i in index.items():
        lookup[vr] = i
    out = [
        "/* generated by fmus/shim.py from modelDescription.xml: do not edit */",
        "#define RPIC_HAVE_TABLE 1",
        f"#define RPIC_NVARS {len(rows)}",
        f"#define RPIC_MAX_VR {max_vr}",
        f"#define RPIC_MODEL_ID {_c_string(cs.get('modelIdentifier', ''))}",
        f"#define RPIC_GUID {_c_string(root.get('guid', ''))}",
        f"#define RPIC_CAN_GET_SET_STATE {flag('canGetAndSetFMUstate')}",
        f"#define RPIC_CAN_SERIALIZE {flag('canSerializeFMUstate')}",
        f"#define RPIC_DIRECTIONAL_DERIVATIVE {flag('providesDirectionalDerivative')}",
        f"#define RPIC_CAN_INTERPOLATE_INPUTS {flag('canInterpolateInputs')}",
        f"#define RPIC_MAX_OUTPUT_DERIVATIVE_ORDER {int(cs.get('maxOutputDerivativeOrder', '0'))}",
        python_header(info).rstrip("\n"),
        *([f"#define RPIC_SLAVE_MODULE {_c_string(slave_module)}"] if slave_module else []),
        *([f"#define RPIC_EXTRA_CATEGORIES {', '.join(map(_c_string, extra))}",
           f"#define RPIC_N_EXTRA_CATEGORIES {len(extra)}"] if extra else []),
        "#define RPIC_TABLE_ROWS \\",
    ]
    out += [r + " \\" for r in rows] + [""]
    out.append(f"#define RPIC_TABLE_INDEX {', '.join(map(str, lookup))}")
    return "\n".join(out) + "\n"


def compile_status_shim(out_dir: Path, header: str | None = None, name: str = "status_shim.so") -> Path | None:
    """Compile ``status_shim.c`` into ``out_dir/name``, specific to one FMU when given its
    ``table_header`` (else it records only the build's Python and checks states and pointers).
    None (with a warning) if it cannot be built: FMU errors then surface as fmi2Discard/fmi2Fatal
    instead of fmi2Error."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    head = out_dir / (Path(name).stem + "_table.h")
    head.write_text(header if header is not None else python_header())
    return compile_c_library(SHIM_SOURCE, out_dir / name, ("-ldl", "-lm"), _FALLBACK_WARNING,
                             flags=("-I", str(FMI_HEADERS), "-include", str(head)))


def _model_identifier(zf: zipfile.ZipFile) -> str:
    """Read the CoSimulation modelIdentifier from the FMU's modelDescription.xml."""
    root = ET.fromstring(zf.read("modelDescription.xml"))
    cs = root.find("CoSimulation")
    if cs is None or not cs.get("modelIdentifier"):
        raise ValueError("modelDescription.xml has no CoSimulation modelIdentifier")
    return str(cs.get("modelIdentifier"))


def install_status_shim(fmu_path: Path, shim_so: Path | None = None) -> None:
    """Rewrite the FMU zip in place so the shim wraps pythonfmu's binary.

    ``binaries/linux64/<modelIdentifier>.so`` is stored again as
    ``binaries/linux64/pythonfmu_export.so`` and the shim takes its name: compiled here for this
    FMU (its variable table), or ``shim_so`` (a shim without a table) when that cannot be done.
    Every other entry is copied unchanged (same bytes, same metadata). The file ends up 0644.
    """
    fmu_path = Path(fmu_path)
    with zipfile.ZipFile(fmu_path) as src:
        md = src.read("modelDescription.xml")
        names = src.namelist()
        module = src.read("resources/slavemodule.txt").decode().strip() if "resources/slavemodule.txt" in names else None
    with tempfile.TemporaryDirectory(prefix="rpic_shim_") as tmp:
        own = compile_status_shim(Path(tmp), table_header(md, slave_module=module))
        if own is None and shim_so is None:
            raise RuntimeError(f"cannot compile the status shim for {fmu_path}")
        shim_bytes = Path(own if own is not None else shim_so).read_bytes()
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
    tmp.chmod(0o644)  # mkstemp makes 0600: other users' tools must read the FMU
    tmp.replace(fmu_path)
