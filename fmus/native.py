"""Native code on this machine: compiling one C file into a shared library with the system's C
compiler, and the per-user cache where compiled and built things are kept, each entry checked
against its content hash before it is used (``cached_entry``).

Both the FMUs' status shim (fmus/shim.py) and the master's optional C step loop
(orchestrator/master/step_kernel.py) are built with it; it knows nothing of either.
"""
from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import sysconfig
import time
import warnings
from pathlib import Path
from typing import Callable, Iterator


def cache_root() -> Path:
    """The project's per-user cache: $XDG_CACHE_HOME/rpic (default ~/.cache/rpic)."""
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "rpic"


def find_compiler() -> list[str] | None:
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
                      consequence: str | None = None, flags: tuple[str, ...] = ()) -> Path | None:
    """Compile one C file into the shared library ``out`` with the system's C compiler.

    Returns ``out``, or None when not on Linux, when no C compiler is found or when compilation
    fails; then, if ``consequence`` is given, a RuntimeWarning says why and what follows.
    """
    def give_up(why: str) -> None:
        if consequence is not None:
            warnings.warn(f"{why}; {consequence}", RuntimeWarning, stacklevel=3)

    if not sys.platform.startswith("linux"):
        return None
    compiler = find_compiler()
    name = Path(source).name
    if compiler is None:
        give_up(f"No C compiler found to build {name}")
        return None
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    cmd = [*compiler, "-std=c99", "-O2", "-fPIC", "-shared", "-Wall", "-Wextra", *flags, str(source), "-o", str(out),
           *libs]
    try:
        returncode, stderr = _compiled(cmd)
    except OSError as exc:
        give_up(f"Compiling {name} could not run ({exc})")
        return None
    if returncode != 0 or not out.is_file():
        give_up(f"Compiling {name} failed: {stderr.strip()}")
        return None
    return out


def _compiled(cmd: list[str]) -> tuple[int, str]:
    """Run the compiler in a process group of its own; its exit code and stderr. Interrupted
    (Ctrl-C, SIGTERM, any exception), the whole group is stopped: the driver alone was killed,
    and its cc1 went on running after the command had exited, leaving its temporary files (an
    outside signal battery). SIGTERM first, which lets the driver remove them."""
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        _, stderr = proc.communicate()
    except BaseException:
        _stop_group(proc)
        raise
    return proc.returncode, stderr


def _stop_group(proc: subprocess.Popen) -> None:
    """SIGTERM to the compiler's group, SIGKILL if the driver is still there after 5 s; then a
    moment for the rest of the group (cc1, as) to be gone, so none outlives the command."""
    for sig, wait in ((signal.SIGTERM, 5.0), (signal.SIGKILL, None)):
        try:
            os.killpg(proc.pid, sig)
            proc.wait(timeout=wait)
            break
        except ProcessLookupError:  # the group is gone
            return
        except subprocess.TimeoutExpired:
            continue
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline:
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.01)


# -- the hash-checked cache ---------------------------------------------------------------------
# An entry is a folder <kind>-<key>-<digest> in the cache with the files it was built with and a
# MANIFEST (JSON: file name -> sha256 of its bytes); <digest> is the sha256 of the MANIFEST, and
# <key> a hash of everything the files depend on. An entry is built in a private temporary folder
# inside the cache and renamed into place in one step, so a reader sees a whole entry or none; it
# is used only after every file's hash has been checked against its manifest, and a bad one (a
# truncated file, a foreign file, a file someone else could have written) is moved aside and
# rebuilt, never loaded.

MANIFEST = "MANIFEST"
_TEMP_PREFIX = ".build-"
_BAD_PREFIX = ".bad-"


class CacheUnavailable(OSError):
    """The cache cannot be used: it cannot be created or written, or it is not safely ours."""


def compiler_identity() -> str:
    """What the compiler is, for cache keys: its command, resolved path, size and modification
    time ("none" without one), so a compiler that appears, goes or changes makes a new key."""
    cmd = find_compiler()
    if cmd is None:
        return "none"
    path = os.path.realpath(shutil.which(cmd[0]) or cmd[0])
    try:
        st = os.stat(path)
    except OSError:
        return f"{' '.join(cmd)} {path}"
    return f"{' '.join(cmd)} {path} {st.st_size} {st.st_mtime_ns}"


def platform_key() -> dict[str, str]:
    """What native code built here depends on besides its sources: the compiler, the Python
    version and ABI, the operating system and the machine."""
    import platform

    return {"compiler": compiler_identity(), "python": sys.version, "abi": str(sysconfig.get_config_var("SOABI")),
            "platform": sys.platform, "machine": platform.machine()}


def cache_key(parts: dict[str, "str | bytes"]) -> str:
    """A short hash of every (name, value) an entry depends on (source bytes, compiler, ...)."""
    import hashlib

    h = hashlib.sha256()
    for name in sorted(parts):
        value = parts[name]
        data = value if isinstance(value, bytes) else str(value).encode()
        h.update(f"{name}\0{len(data)}\0".encode())
        h.update(data)
    return h.hexdigest()[:24]


def _sha256_fd(fd: int) -> str:
    import hashlib

    h = hashlib.sha256()
    os.lseek(fd, 0, os.SEEK_SET)
    while True:
        chunk = os.read(fd, 1 << 20)
        if not chunk:
            return h.hexdigest()
        h.update(chunk)


def _private(st: os.stat_result) -> bool:
    """Owned by this user and writable by no one else."""
    return st.st_uid == os.getuid() and not st.st_mode & 0o022


def _cache_dir() -> Path:
    """The cache folder, created (mode 0700) when missing; CacheUnavailable when it cannot be made
    or is not safely this user's (another owner, or writable by group or others)."""
    import stat

    root = cache_root()
    try:
        root.mkdir(mode=0o700, parents=True, exist_ok=True)
        st = os.lstat(root)
    except OSError as e:
        raise CacheUnavailable(f"cannot create the cache folder {root} ({e.strerror or e})") from None
    if not stat.S_ISDIR(st.st_mode) or not _private(st):
        raise CacheUnavailable(f"the cache folder {root} is not a folder of this user's that only they can "
                               f"write; remove it or set XDG_CACHE_HOME")
    return root


def _read_manifest(entry: Path) -> "dict[str, str] | None":
    """The manifest of a cache entry whose name matches its hash, or None."""
    import hashlib
    import json
    import stat

    try:
        st = os.lstat(entry)
        if not stat.S_ISDIR(st.st_mode) or not _private(st):
            return None
        fd = os.open(entry / MANIFEST, os.O_RDONLY | os.O_NOFOLLOW)
        try:
            data = os.read(fd, 1 << 16)
        finally:
            os.close(fd)
        if hashlib.sha256(data).hexdigest() != entry.name.rsplit("-", 1)[-1]:
            return None
        manifest = json.loads(data)
    except (OSError, ValueError):
        return None
    if not isinstance(manifest, dict) or not all(isinstance(v, str) for v in manifest.values()):
        return None
    return manifest


def open_verified(entry: Path, name: str) -> int:
    """An open read-only descriptor of ``entry/name`` whose bytes, read through that very
    descriptor, match the entry's manifest; OSError when they do not. Loading through
    /proc/self/fd/<fd> then loads exactly the bytes that were checked."""
    import stat

    manifest = _read_manifest(entry)
    if manifest is None or name not in manifest:
        raise OSError(f"{entry} is not a valid cache entry with {name}")
    fd = os.open(entry / name, os.O_RDONLY | os.O_NOFOLLOW)
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or not _private(st) or _sha256_fd(fd) != manifest[name]:
            raise OSError(f"{entry / name} does not match its recorded hash")
    except BaseException:
        os.close(fd)
        raise
    return fd


def verify_entry(entry: Path, files: "tuple[str, ...] | list[str]") -> bool:
    """True when the entry holds exactly ``files`` (and its MANIFEST), each matching its hash."""
    manifest = _read_manifest(entry)
    if manifest is None or set(manifest) != set(files):
        return False
    try:
        if set(os.listdir(entry)) != {*files, MANIFEST}:
            return False
        for name in files:
            os.close(open_verified(entry, name))
    except OSError:
        return False
    return True


def _discard(root: Path, entry: Path) -> None:
    """Move a bad entry aside (atomically, so nobody can start to use it) and delete it."""
    import tempfile

    try:
        aside = Path(tempfile.mkdtemp(prefix=_BAD_PREFIX, dir=root))
        os.rename(entry, aside / "entry")
        shutil.rmtree(aside, ignore_errors=True)
    except OSError:
        pass


def entry_name(kind: str, key: str, contents: "dict[str, bytes]") -> str:
    """The name an entry of ``kind`` and ``key`` holding exactly ``contents`` has (its digest is
    that of their manifest), so a caller that knows the bytes can tell its entry from any other."""
    import hashlib
    import json

    manifest = {name: hashlib.sha256(data).hexdigest() for name, data in contents.items()}
    return f"{kind}-{key}-{hashlib.sha256(json.dumps(manifest, sort_keys=True).encode()).hexdigest()}"


def discard_entry(entry: Path) -> None:
    """Move an entry of the cache aside and delete it (one that is not what its caller wants)."""
    _discard(Path(entry).parent, Path(entry))


def find_entry(kind: str, key: str, files: "tuple[str, ...] | list[str]") -> "Path | None":
    """A verified entry of ``kind`` with ``key``, or None; bad ones found on the way are removed."""
    root = cache_root()
    try:
        candidates = sorted(root.glob(f"{kind}-{key}-*"))
    except OSError:
        return None
    for entry in candidates:
        if verify_entry(entry, files):
            return entry
        _discard(root, entry)
    return None


def cached_entry(kind: str, key: str, files: "tuple[str, ...] | list[str]",
                 build: "Callable[[Path], bool]") -> "Path | None":
    """The verified cache entry of ``kind`` with ``key``: found, or built by ``build(folder)``
    (which writes ``files`` into the empty private ``folder`` and returns False when it cannot).

    Returns None when ``build`` could not build; raises CacheUnavailable when the cache cannot
    be used (unwritable, not private). Any number of processes may call it at once: each builds
    in its own temporary folder and renames it into place; when another was first, its entry is
    checked and used; one builds at a time per key where the file system allows a lock.
    """
    found = find_entry(kind, key, files)
    if found is not None:
        return found
    root = _cache_dir()
    with _building(root, kind, key):
        found = find_entry(kind, key, files)  # another process built it while we waited
        if found is not None:
            return found
        return _build_entry(root, kind, key, files, build)


#: The folder of the builders' lock files, inside the cache folder.
LOCKS = "locks"


@contextlib.contextmanager
def _building(root: Path, kind: str, key: str) -> Iterator[None]:
    """One builder at a time per (kind, key): the others wait and then take its entry, so a
    build that is not byte-for-byte reproducible (an FMU's zip) still leaves one entry. Without
    a lock (a file system that refuses it) each process builds its own, which is still safe."""
    import fcntl

    try:
        (root / LOCKS).mkdir(mode=0o700, exist_ok=True)
        fh = open(root / LOCKS / f"{kind}-{key}", "a")
    except OSError:
        yield
        return
    with fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX)
        except OSError:
            pass
        yield


def _build_entry(root: Path, kind: str, key: str, files: "tuple[str, ...] | list[str]",
                 build: "Callable[[Path], bool]") -> "Path | None":
    import hashlib
    import json
    import tempfile

    try:
        tmp = Path(tempfile.mkdtemp(prefix=f"{_TEMP_PREFIX}{kind}-", dir=root))
    except OSError as e:
        raise CacheUnavailable(f"cannot write to the cache folder {root} ({e.strerror or e})") from None
    try:
        if not build(tmp):
            return None
        manifest = {}
        for name in files:
            path = tmp / name
            os.chmod(path, os.stat(path).st_mode & 0o555)  # read-only: never changed in place
            fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW)
            try:
                manifest[name] = _sha256_fd(fd)
            finally:
                os.close(fd)
        if set(os.listdir(tmp)) != set(files):
            for extra in set(os.listdir(tmp)) - set(files):
                shutil.rmtree(tmp / extra) if (tmp / extra).is_dir() else os.unlink(tmp / extra)
        data = json.dumps(manifest, sort_keys=True).encode()
        (tmp / MANIFEST).write_bytes(data)
        os.chmod(tmp / MANIFEST, 0o444)
        entry = root / f"{kind}-{key}-{hashlib.sha256(data).hexdigest()}"
        for _ in range(2):
            try:
                os.rename(tmp, entry)  # atomic; refused when the entry is already there
                return entry
            except OSError:
                if verify_entry(entry, files):  # another process was first: the same content
                    return entry
                _discard(root, entry)
        raise CacheUnavailable(f"cannot put a new entry into the cache folder {root}")
    except CacheUnavailable:
        raise
    except OSError as e:
        raise CacheUnavailable(f"cannot write to the cache folder {root} ({e.strerror or e})") from None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
