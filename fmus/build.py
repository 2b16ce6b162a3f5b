"""Build ArmWall.fmu, ImpedanceController.fmu and PassivityLayer.fmu, self-contained, with the status shim."""
from __future__ import annotations

import ast
import contextlib
import os
import shutil
import sys
import tempfile
import time
import warnings
from pathlib import Path
from typing import Iterator, NamedTuple

from pythonfmu import FmuBuilder

from controller import layer_kernel
from fmus.native import CacheUnavailable, cache_key, cached_entry, compile_c_library, platform_key
from fmus.shim import FMI2_HEADER_FILES, compile_status_shim, install_status_shim
from plant import compiled

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
SLAVES = {"ArmWall": HERE / "armwall.py", "ImpedanceController": HERE / "impedance_controller.py",
          "PassivityLayer": HERE / "passivity_layer.py"}
# what travels inside each FMU besides the slave script and pythonfmu itself
PROJECT_FILES = {
    "ArmWall": [ROOT / "plant", HERE / "rpic_fmi.py"],
    "ImpedanceController": [ROOT / "plant", ROOT / "controller", HERE / "rpic_fmi.py"],
    # controller/passivity_layer.py reads plant/params.py's Parameter
    "PassivityLayer": [ROOT / "plant", ROOT / "controller", HERE / "rpic_fmi.py"],
}


def source_files() -> list[Path]:
    """Every file whose content decides what the FMUs do (for staleness checks)."""
    files = [HERE / "rpic_fmi.py", HERE / "status_shim.c", HERE / "build.py", HERE / "shim.py", HERE / "native.py",
             *SLAVES.values(), *FMI2_HEADER_FILES]
    for pkg in ("plant", "controller"):
        files += sorted((ROOT / pkg).glob("*.py"))
    return files + [lib.source for lib in SHIPPED_LIBRARIES.values()]


def build_fmus(out_dir: Path) -> dict[str, Path]:
    """Write every FMU of SLAVES (ArmWall, ImpedanceController, PassivityLayer) into out_dir;
    returns name -> path. Each is built whole in a private folder beside them and renamed into
    place at the end, so that a build cut short (Ctrl-C, a full disk) leaves the FMUs that were
    there as they were: it left pythonfmu's intermediate file under an FMU's name, without the
    status shim, which a folder without a marker then served as it was (an outside battery)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    staged: dict[str, Path] = {}
    with tempfile.TemporaryDirectory(prefix="rpic_shim_") as tmp, _stage(out_dir) as stage:
        shim = compile_status_shim(Path(tmp))  # None (with a warning) without a C compiler
        libraries = {name: compile_shipped_library(name, Path(tmp)) for name in SHIPPED_LIBRARIES}  # likewise
        for name, script in SLAVES.items():
            library = libraries.get(name)
            files = PROJECT_FILES[name] + ([library] if library else [])
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                path = Path(FmuBuilder.build_FMU(script, dest=Path(stage) / f"{name}.fmu", project_files=files))
            sys.modules.pop(script.stem, None)
            vendor_namespace(path)
            if shim is not None:
                install_status_shim(path, shim)  # compiles this FMU's own shim (its variable table)
            path.chmod(0o644)
            staged[name] = path
        built = {name: out_dir / f"{name}.fmu" for name in staged}
        for name, path in staged.items():  # all built: three renames, not three builds, between old and new
            os.replace(path, built[name])
    return built


#: the private folders builds work in, beside the FMUs
STAGE_PREFIX = ".rpic-build-"
#: a private folder no build holds (its build was killed outright) is removed by a later build
#: once it is this old: one just made is not locked yet
STALE_STAGE = 60.0  # s


@contextlib.contextmanager
def _stage(out_dir: Path) -> Iterator[Path]:
    """A private folder in ``out_dir`` to build in, locked (flock) while this build runs and
    removed on the way out. A build killed outright (SIGKILL, no cleanup) left its folder, with a
    half-built FMU, for good; such folders go at the next build."""
    import fcntl

    _remove_stale_stages(out_dir)
    stage = Path(tempfile.mkdtemp(prefix=STAGE_PREFIX, dir=out_dir))
    held = os.open(stage, os.O_RDONLY | os.O_DIRECTORY)
    try:
        fcntl.flock(held, fcntl.LOCK_EX)
        yield stage
    finally:
        shutil.rmtree(stage, ignore_errors=True)
        os.close(held)


def _remove_stale_stages(out_dir: Path) -> None:
    """The private folders of builds that are gone: old enough, and locked by no build."""
    import fcntl

    now = time.time()
    for old in out_dir.glob(f"{STAGE_PREFIX}*"):
        try:
            if now - old.stat().st_mtime < STALE_STAGE:
                continue
            fd = os.open(old, os.O_RDONLY | os.O_DIRECTORY)
        except OSError:  # gone meanwhile, or not a folder: not ours to remove
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:  # a build works in it
            continue
        else:
            shutil.rmtree(old, ignore_errors=True)
        finally:
            os.close(fd)


class ShippedLibrary(NamedTuple):
    """A C file the build compiles into a library that an FMU ships beside its slave."""

    source: Path
    library: str  # its file name in the FMU, resources/<build>/<library>
    libs: tuple[str, ...]  # what it links with
    flags: tuple[str, ...]  # what makes each operation round as Python's does
    without: str  # what the FMU does without it


#: per FMU: its compiled library (plant/compiled.py, controller/layer_kernel.py load them); an FMU
#: without it (no C compiler) or whose library does not load computes in Python, the same numbers
SHIPPED_LIBRARIES = {
    # its integration some seven times slower in Python
    "ArmWall": ShippedLibrary(compiled.SOURCE, compiled.LIBRARY, ("-lm",), compiled.FLAGS,
                              "ArmWall.fmu integrates in Python (the same numbers, slower)"),
    "PassivityLayer": ShippedLibrary(layer_kernel.SOURCE, layer_kernel.LIBRARY, (), layer_kernel.FLAGS,
                                     "PassivityLayer.fmu computes in Python (the same numbers, slower)"),
}


def compile_shipped_library(name: str, out_dir: Path) -> Path | None:
    """SHIPPED_LIBRARIES[name] compiled into ``out_dir`` as the build compiles it; None, with a
    warning, without a working C compiler."""
    lib = SHIPPED_LIBRARIES[name]
    return compile_c_library(lib.source, Path(out_dir) / lib.library, lib.libs, lib.without, flags=lib.flags)


def source_digest() -> str:
    """A hash of everything that goes into the FMUs (sources and the pythonfmu version)."""
    import hashlib

    import pythonfmu

    h = hashlib.sha256(pythonfmu.__version__.encode())
    for f in source_files():
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:16]


FMU_FILES = tuple(f"{name}.fmu" for name in SLAVES)


def cache_entry_key() -> str:
    """What the cached FMUs depend on: every source file, pythonfmu's version and the machine
    (compiler present or not, its identity, Python, ABI, platform): FMUs built without the shim
    never stand in for FMUs built with it."""
    return cache_key({"sources": source_digest(), **platform_key()})


def cached_fmus() -> Path:
    """The folder of the FMUs in the user's cache for these sources and this machine: a
    verified entry (every file's hash checked, built in a private folder and renamed into place
    atomically), built when missing or damaged. Raises CacheUnavailable (an OSError) when the
    cache cannot be used; concurrent first calls all get the same, whole entry."""
    entry = cached_entry("fmus", cache_entry_key(), FMU_FILES, lambda folder: bool(build_fmus(folder)))
    if entry is None:  # build_fmus raises rather than returning nothing; keep the contract explicit
        raise CacheUnavailable("the FMUs could not be built into the cache")
    return entry


def given_folder(out_dir: Path | None = None) -> Path | None:
    """The user's folder of FMUs: out_dir, else $RPIC_FMU_DIR (used as it is); None: the cache."""
    if out_dir is None and os.environ.get("RPIC_FMU_DIR"):
        return Path(os.environ["RPIC_FMU_DIR"])
    return None if out_dir is None else Path(out_dir)


def ensure_fmus(out_dir: Path | None = None) -> dict[str, Path]:
    """The FMUs in out_dir, built there when missing; without out_dir, those of $RPIC_FMU_DIR
    (a folder of the user's, used as it is) or of the verified cache entry (cached_fmus)."""
    out_dir = given_folder(out_dir)
    if out_dir is None:
        folder = cached_fmus()
        return {n: folder / f"{n}.fmu" for n in SLAVES}
    paths = {n: out_dir / f"{n}.fmu" for n in SLAVES}
    for p in paths.values():  # a folder (or a device) under an FMU's name is not to be built over
        if p.exists() and not p.is_file():
            raise NotAnFmu(f"{p} is not a file: an FMU of that name goes there; move it away or choose "
                           f"another --fmu-dir")
    if not all(p.is_file() for p in paths.values()):
        return build_fmus(out_dir)
    return paths


class NotAnFmu(ValueError):
    """Something that is not a file stands where an FMU goes."""


# ---- vendoring under a namespace of the FMU's own (one process, many versions) -------------

_SLAVE_TEMPLATE = '''"""The slave pythonfmu loads for this FMU (written by rpic-cosim's build; see docs/fmu-binary.md).

Everything this FMU brings (its slave script, plant/, controller/, rpic_fmi, pythonfmu) lives in
the package {ns}, a name no other build uses, with the imports of those copies rewritten, so
FMUs from other versions of the project share a process without sharing modules. The class
below is the model: the slave's own class with every method pythonfmu or the status shim calls
guarded, so that no Python exception ever reaches pythonfmu's wrapper (pythonfmu 0.7 releases
the slave twice after one): an exception is logged as an error naming the call, and the call
returns fmi2Error.
"""
import sys as _sys

try:  # numpy where this FMU was built, for a host whose Python does not find it itself
    import numpy as _numpy  # noqa: F401
except ImportError:
    for _p in {numpy_paths!r}:
        if _p not in _sys.path:
            _sys.path.append(_p)

from {ns}.{module} import {model_id} as _Model
from {ns}.pythonfmu.enums import Fmi2Status as _Fmi2Status

_GETTER_DEFAULTS = {{"get_real": float("nan"), "get_integer": 0, "get_boolean": False, "get_string": ""}}
_GETTER_TYPES = {{"get_real": float, "get_integer": int, "get_boolean": bool, "get_string": str}}
_GUARDED = ("setup_experiment", "enter_initialization_mode", "exit_initialization_mode", "do_step", "terminate",
            "get_real", "get_integer", "get_boolean", "get_string", "set_real", "set_integer", "set_boolean",
            "set_string", "refresh", "_get_fmu_state", "_set_fmu_state")


def _report(slave, what, exc):
    message = f"{{type(slave).__name__}}.{{what}} raised {{type(exc).__name__}}: {{exc}}"
    try:
        if getattr(slave, "_rpic_error", None) is None:
            slave._rpic_error = message  # the slave refuses to step from now on
    except BaseException:  # noqa: BLE001 - an object that cannot take attributes
        pass
    try:
        slave.log(message, _Fmi2Status.error)
    except BaseException:  # noqa: BLE001
        queue = getattr(slave, "log_queue", None)
        if isinstance(queue, list):
            from {ns}.pythonfmu.logmsg import LogMsg
            queue.append(LogMsg(_Fmi2Status.error, "logStatusError", message))


def _guard(name, method):
    if name in _GETTER_DEFAULTS:
        default, cast = _GETTER_DEFAULTS[name], _GETTER_TYPES[name]

        def guarded(self, vrs):
            try:
                values = [cast(v) for v in method(self, vrs)]
                if len(values) != len(vrs):
                    raise ValueError(f"{{len(values)}} values for {{len(vrs)}} value references")
                return values
            except BaseException as exc:  # noqa: BLE001 - nothing may reach pythonfmu's wrapper
                _report(self, name, exc)
                return [default] * len(vrs)
    else:
        def guarded(self, *args):
            try:
                return method(self, *args)
            except BaseException as exc:  # noqa: BLE001
                _report(self, name, exc)
                return False if name == "do_step" else None
    guarded.__name__ = guarded.__qualname__ = name
    guarded.__doc__ = method.__doc__
    return guarded


class {model_id}(_Model):
    def __init__(self, **kwargs):
        try:
            super().__init__(**kwargs)
        except BaseException as exc:  # noqa: BLE001 - the shim makes fmi2Instantiate fail with it
            if not isinstance(getattr(self, "log_queue", None), list):
                self.log_queue = []
            _report(self, "__init__", exc)


for _name in _GUARDED:
    _method = getattr(_Model, _name, None)
    if callable(_method):
        setattr({model_id}, _name, _guard(_name, _method))
'''


def _rewrite_imports(source: bytes, ns: str, names: set[str]) -> bytes:
    """source with every import of a vendored top-level name (names) taken from the package ns."""
    tree = ast.parse(source)
    lines = source.splitlines(keepends=True)
    starts = [0]
    for line in lines:
        starts.append(starts[-1] + len(line))
    edits = []
    for node in ast.walk(tree):
        new = None
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module.split(".")[0] in names:
            new = [ast.ImportFrom(module=f"{ns}.{node.module}", names=node.names, level=0)]
        elif isinstance(node, ast.Import) and any(a.name.split(".")[0] in names for a in node.names):
            new = []
            for a in node.names:
                if a.name.split(".")[0] not in names:
                    new.append(ast.Import(names=[a]))
                elif a.asname:
                    new.append(ast.Import(names=[ast.alias(name=f"{ns}.{a.name}", asname=a.asname)]))
                elif "." not in a.name:
                    new.append(ast.ImportFrom(module=ns, names=[ast.alias(name=a.name)], level=0))
                else:
                    new.append(ast.Import(names=[ast.alias(name=f"{ns}.{a.name}")]))
                    new.append(ast.ImportFrom(module=ns, names=[ast.alias(name=a.name.split(".")[0])], level=0))
        if new is not None:
            text = "; ".join(ast.unparse(n) for n in new).encode()
            begin = starts[node.lineno - 1] + node.col_offset
            end = starts[node.end_lineno - 1] + node.end_col_offset
            edits.append((begin, end, text))
    for begin, end, text in sorted(edits, reverse=True):
        source = source[:begin] + text + source[end:]
    return source


def vendor_namespace(fmu_path: Path) -> str:
    """Move everything in the FMU's resources/ into a package named for this build and make a
    guarded slave module the one pythonfmu loads; returns the package name.

    The name is rpic_<modelidentifier>_<12 hex digits of a hash of the GUID and the vendored
    files>: unique per build. Imports between the vendored files are rewritten to the package
    (ast-located, so comments and strings stay as they are).
    """
    import hashlib
    import importlib.util
    import xml.etree.ElementTree as ET
    import zipfile

    fmu_path = Path(fmu_path)
    with zipfile.ZipFile(fmu_path) as src:
        infos = src.infolist()
        data = {i.filename: src.read(i) for i in infos}
    root = ET.fromstring(data["modelDescription.xml"])
    model_id = root.find("CoSimulation").get("modelIdentifier")
    module = data["resources/slavemodule.txt"].decode().strip()
    vendored = [i for i in infos if i.filename.startswith("resources/") and i.filename != "resources/slavemodule.txt"
                and "__pycache__" not in i.filename and i.filename != "resources/"]
    names = set()
    for i in vendored:
        first = i.filename[len("resources/"):].split("/")[0]
        names.add(first[:-3] if first.endswith(".py") and "/" not in i.filename[len("resources/"):] else first)
    h = hashlib.sha256(root.get("guid", "").encode())
    for i in sorted(vendored, key=lambda i: i.filename):
        h.update(i.filename.encode())
        h.update(data[i.filename])
    ns = f"rpic_{model_id.lower()}_{h.hexdigest()[:12]}"
    spec = importlib.util.find_spec("numpy")
    numpy_paths = [str(Path(spec.origin).parent.parent)] if spec and spec.origin else []
    slave = _SLAVE_TEMPLATE.format(ns=ns, module=module, model_id=model_id, numpy_paths=numpy_paths)

    fd, tmp_name = tempfile.mkstemp(suffix=".fmu", dir=fmu_path.parent)
    tmp = Path(tmp_name)
    try:
        with open(fd, "wb") as fh, zipfile.ZipFile(fh, "w", zipfile.ZIP_DEFLATED) as dst:
            template = next(i for i in infos if i.filename == "resources/slavemodule.txt")

            def put(name: str, payload: bytes, like: zipfile.ZipInfo = template) -> None:
                info = zipfile.ZipInfo(name, date_time=like.date_time)
                info.compress_type = like.compress_type
                info.external_attr = like.external_attr
                dst.writestr(info, payload)

            for i in infos:
                if i.filename.startswith("resources/") and i not in vendored:
                    continue
                if i in vendored:
                    payload = data[i.filename]
                    if i.filename.endswith(".py"):
                        payload = _rewrite_imports(payload, ns, names)
                    put(f"resources/{ns}/{i.filename[len('resources/'):]}", payload, i)
                else:
                    dst.writestr(i, data[i.filename])
            put(f"resources/{ns}/__init__.py", f'"""What {model_id}.fmu brings, under a name of its own."""\n'.encode())
            put(f"resources/{ns}_slave.py", slave.encode())
            put("resources/slavemodule.txt", f"{ns}_slave".encode())
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    tmp.replace(fmu_path)
    return ns
