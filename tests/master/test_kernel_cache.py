"""The C step loop's cache entry (fmus/native.py, cached_entry): trusted only after its hash is
checked, keyed by everything it depends on, built atomically so concurrent first runs all
succeed, and optional: a cache that cannot be used means Python steps, with one warning."""
from __future__ import annotations

import ctypes
import os
import subprocess
import sys
from pathlib import Path

import pytest

from fmus import native
from orchestrator.master import step_kernel

ROOT = Path(__file__).resolve().parents[2]
FOREIGN = "int rpic_run_ops(void *ops, int n, void *t, void *h, int *status) { return 42; }\n"


@pytest.fixture
def cache(tmp_path, monkeypatch):
    """An empty cache of the test's own, and no loop loaded yet in this process."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    monkeypatch.delenv("RPIC_MASTER_KERNEL", raising=False)
    monkeypatch.setattr(step_kernel, "_loaded", {})
    monkeypatch.setattr(step_kernel, "_warned", set())
    return tmp_path / "cache" / "rpic"


def call(kernel) -> int:
    """The loop with no ops: the real one answers -1 (every call returned OK)."""
    t, h, status = ctypes.c_double(), ctypes.c_double(), ctypes.c_int()
    return kernel(None, ctypes.c_int(0), t, h, ctypes.byref(status))


def entries(cache: Path) -> list[Path]:
    return sorted(cache.glob(f"{step_kernel.KIND}-*"))


def test_a_fresh_entry_holds_the_library_and_its_manifest(cache):
    kernel = step_kernel.load_kernel()
    assert kernel is not None and call(kernel) == -1
    (entry,) = entries(cache)
    assert sorted(os.listdir(entry)) == [native.MANIFEST, step_kernel.LIBRARY]
    assert native.verify_entry(entry, (step_kernel.LIBRARY,))
    assert not [p for p in cache.iterdir() if p.name.startswith(".")]  # no temporary folder left


@pytest.mark.parametrize("damage", ["truncated", "foreign"])
def test_a_truncated_or_foreign_library_is_rebuilt_never_loaded(cache, tmp_path, damage, monkeypatch):
    assert step_kernel.load_kernel() is not None
    (entry,) = entries(cache)
    lib = entry / step_kernel.LIBRARY
    good = lib.read_bytes()
    lib.unlink()  # a new file: this process has the old one loaded, and must not see it change
    if damage == "truncated":
        lib.write_bytes(good[:1000])
    else:  # a library with the expected symbol that is not ours
        src = tmp_path / "foreign.c"
        src.write_text(FOREIGN)
        assert native.compile_c_library(src, tmp_path / "foreign.so") is not None
        lib.write_bytes((tmp_path / "foreign.so").read_bytes())
    monkeypatch.setattr(step_kernel, "_loaded", {})  # a new process
    kernel = step_kernel.load_kernel()
    assert kernel is not None and call(kernel) == -1  # the real loop, rebuilt
    (fresh,) = entries(cache)
    assert native.verify_entry(fresh, (step_kernel.LIBRARY,))
    assert fresh.name != entry.name or (fresh / step_kernel.LIBRARY).stat().st_size > 1000


def test_an_entry_that_others_could_write_is_not_trusted(cache, monkeypatch):
    assert step_kernel.load_kernel() is not None
    (entry,) = entries(cache)
    os.chmod(entry, 0o777)
    assert not native.verify_entry(entry, (step_kernel.LIBRARY,))
    monkeypatch.setattr(step_kernel, "_loaded", {})
    assert call(step_kernel.load_kernel()) == -1
    (fresh,) = entries(cache)
    assert fresh.stat().st_mode & 0o777 == 0o700


def test_a_cache_folder_others_can_write_is_refused_with_one_warning(cache, fmu_dir):
    from orchestrator.runs.runner import run_scenario
    from orchestrator.runs.scenario import Scenario

    cache.mkdir(parents=True)
    os.chmod(cache, 0o777)
    with pytest.warns(RuntimeWarning, match="cannot be cached.*in Python"):
        assert step_kernel.load_kernel() is None
    assert run_scenario(Scenario(stop=0.02), fmu_dir).completed
    assert not entries(cache)


def test_the_key_covers_source_compiler_python_and_machine(monkeypatch):
    base = step_kernel.kernel_key()
    for name, value in [("compiler", "none"), ("python", "3.99.0"), ("machine", "riscv128"), ("abi", "x")]:
        key = dict(native.platform_key(), **{name: value})
        monkeypatch.setattr(step_kernel, "platform_key", lambda key=key: key)
        assert step_kernel.kernel_key() != base, name
    monkeypatch.undo()
    monkeypatch.setattr(step_kernel, "KERNEL_SOURCE", Path(native.__file__))  # another source
    assert step_kernel.kernel_key() != base


def test_without_a_c_compiler_python_steps_with_one_warning(cache, fmu_dir, monkeypatch):
    from orchestrator.runs.runner import run_scenario
    from orchestrator.runs.scenario import Scenario

    monkeypatch.setattr(step_kernel, "compile_c_library", lambda *a, **k: None)
    with pytest.warns(RuntimeWarning, match="cannot be compiled"):
        assert step_kernel.load_kernel() is None
    assert not entries(cache) and not [p for p in cache.iterdir() if p.name != native.LOCKS]
    assert run_scenario(Scenario(stop=0.02), fmu_dir).completed


def _env(tmp_path: Path, **extra) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("RPIC_", "XDG_"))}
    env.update(PYTHONPATH=str(ROOT), TMPDIR=str(tmp_path / "tmp"), **extra)
    (tmp_path / "tmp").mkdir(exist_ok=True)
    return env


def test_four_concurrent_first_runs_on_an_empty_cache_all_succeed(tmp_path, fmu_dir):
    env = _env(tmp_path, HOME=str(tmp_path / "home"), XDG_CACHE_HOME=str(tmp_path / "home" / ".cache"))
    procs = [subprocess.Popen([sys.executable, "-m", "orchestrator.cli", "run", "--fmu-dir", str(fmu_dir),
                               "--stop", "0.05", "--out", str(tmp_path / f"out{i}")],
                              env=env, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i in range(4)]
    results = [(p.wait(timeout=120), p.stderr.read()) for p in procs]
    for p in procs:
        p.stdout.close()
        p.stderr.close()
    assert [code for code, _ in results] == [0] * 4, results
    assert not any("warning" in err for _, err in results), results
    cache = tmp_path / "home" / ".cache" / "rpic"
    assert entries(cache) and all(native.verify_entry(e, (step_kernel.LIBRARY,)) for e in entries(cache))
    assert not [p for p in cache.iterdir() if p.name.startswith(".")]
    assert not list((tmp_path / "tmp").iterdir())


def test_rpic_run_with_an_unusable_home_and_built_fmus_succeeds(tmp_path, fmu_dir):
    """A HOME (and cache) that cannot be written: the run goes on in Python, one warning line."""
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("")
    env = _env(tmp_path, HOME=str(blocker / "home"))
    proc = subprocess.run([sys.executable, "-m", "orchestrator.cli", "run", "--fmu-dir", str(fmu_dir),
                           "--stop", "0.05", "--out", str(tmp_path / "out")],
                          env=env, cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("rpic: warning: the C step loop cannot be cached"), lines
    assert (tmp_path / "out" / "pic_exact.csv").is_file()


@pytest.mark.parametrize("command", [["reproduce", "--workers", "2"],
                                     pytest.param(["sweep", "--workers", "1", "--cases", "rpic", "--algorithms",
                                                   "jacobi", "--steps", "1e-3,2e-3", "--phases", "1", "--verify", "0"],
                                                  marks=pytest.mark.slow)],  # a Dask cluster: 13 s
                         ids=["reproduce", "sweep-on-dask"])
def test_workers_warn_in_one_line_too(tmp_path, fmu_dir, command):
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("")
    env = _env(tmp_path, HOME=str(blocker / "home"), MPLCONFIGDIR=str(tmp_path / "mpl"))  # matplotlib's own
    proc = subprocess.run([sys.executable, "-m", "orchestrator.cli", *command, "--fmu-dir", str(fmu_dir),
                           "--stop", "0.05", "--out", str(tmp_path / "out")],
                          env=env, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    # every warning one line of ours (a progress bar may run on the same line), none of Python's two
    assert "rpic: warning: the C step loop cannot be cached" in proc.stderr
    assert "RuntimeWarning" not in proc.stderr and "kernel_entry()" not in proc.stderr, proc.stderr
    if command[0] == "reproduce":
        lines = proc.stderr.strip().splitlines()
        assert all(ln.startswith(("rpic: warning: ", "[")) for ln in lines), lines


SLOW_BUILD = """
import sys, time
from pathlib import Path
from fmus import native

def build(folder: Path) -> bool:
    time.sleep(0.5)  # every process is still building when the first renames its entry
    (folder / "data").write_bytes(b"the same bytes")
    return True

entry = native.cached_entry("probe", "k" * 24, ("data",), build)
print(entry.name)
"""


def test_cached_entry_from_four_processes_at_once_gives_one_verified_entry(tmp_path):
    env = _env(tmp_path, XDG_CACHE_HOME=str(tmp_path / "cache"))
    procs = [subprocess.Popen([sys.executable, "-c", SLOW_BUILD], env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(4)]
    outs = [p.communicate(timeout=60) for p in procs]
    assert [p.returncode for p in procs] == [0] * 4, outs
    names = {out.strip() for out, _ in outs}
    cache = tmp_path / "cache" / "rpic"
    assert len(names) == 1 and sorted(p.name for p in cache.iterdir() if p.name != native.LOCKS) == sorted(names)
    assert native.verify_entry(cache / names.pop(), ("data",))
