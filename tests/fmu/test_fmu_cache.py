"""The FMUs in the user's cache: a verified entry per sources and machine, rebuilt when damaged,
kept apart when built without a C compiler (no shim), whole for concurrent first runs."""
from __future__ import annotations

import os
import subprocess
import sys
import warnings
import zipfile
from pathlib import Path

import pytest

from fmus import build, native

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def cache(tmp_path, monkeypatch) -> Path:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    monkeypatch.delenv("RPIC_FMU_DIR", raising=False)
    return tmp_path / "cache" / "rpic"


def test_a_truncated_cached_fmu_is_rebuilt_not_loaded(cache):
    first = build.ensure_fmus()
    folder = first["ArmWall"].parent
    assert folder.parent == cache and all(zipfile.is_zipfile(p) for p in first.values())
    victim = first["ArmWall"]
    os.chmod(victim, 0o644)
    victim.write_bytes(victim.read_bytes()[:1000])  # a half-written or damaged file
    again = build.ensure_fmus()
    assert all(zipfile.is_zipfile(p) for p in again.values())
    assert native.verify_entry(again["ArmWall"].parent, build.FMU_FILES)


def test_fmus_built_without_a_compiler_are_cached_apart(cache, monkeypatch):
    with_shim = build.ensure_fmus()["ArmWall"].parent
    with monkeypatch.context() as m, warnings.catch_warnings():
        m.setattr(native, "find_compiler", lambda: None)
        warnings.simplefilter("ignore")  # the build says it falls back to pythonfmu's statuses
        without = build.ensure_fmus()["ArmWall"].parent
    assert without != with_shim and without.parent == with_shim.parent
    with zipfile.ZipFile(without / "ArmWall.fmu") as z:
        assert "binaries/linux64/pythonfmu_export.so" not in z.namelist()  # no shim inside
    assert build.ensure_fmus()["ArmWall"].parent == with_shim  # the compiler is back: its own entry


def test_four_concurrent_first_builds_all_get_one_whole_entry(tmp_path):
    env = {**os.environ, "XDG_CACHE_HOME": str(tmp_path / "cache"), "PYTHONPATH": str(ROOT)}
    env.pop("RPIC_FMU_DIR", None)
    code = "from fmus.build import ensure_fmus; print(ensure_fmus()['ArmWall'].parent)"
    procs = [subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) for _ in range(4)]
    results = [p.communicate(timeout=300) for p in procs]
    assert all(p.returncode == 0 for p in procs), [err for _, err in results]
    folders = {out.strip() for out, _ in results}
    assert len(folders) == 1
    assert native.verify_entry(Path(folders.pop()), build.FMU_FILES)


def test_a_build_cut_short_leaves_the_fmus_that_were_there(fmu_dir, tmp_path, monkeypatch):
    """An interrupted `rpic build-fmus` left pythonfmu's intermediate ArmWall.fmu (no status
    shim, mode 0600) over the good one, which a folder without a marker then served as it was
    (an outside battery). The FMUs are built in a private folder and renamed in at the end."""
    import shutil

    folder = tmp_path / "fmus"
    shutil.copytree(fmu_dir, folder)
    before = {p.name: p.read_bytes() for p in folder.iterdir()}
    real, calls = build.vendor_namespace, []

    def cut_short(path):
        calls.append(path)
        if len(calls) == 2:  # the second FMU: the first is built, whole, in the private folder
            raise KeyboardInterrupt
        return real(path)

    monkeypatch.setattr(build, "vendor_namespace", cut_short)
    with pytest.raises(KeyboardInterrupt):
        build.build_fmus(folder)
    assert {p.name: p.read_bytes() for p in folder.iterdir()} == before  # and no private folder left


def test_a_build_killed_outright_leaves_a_folder_the_next_build_removes(tmp_path):
    """SIGKILL runs no cleanup: the build's private folder, with its half-built FMU, stayed for
    good (the re-check). The next build removes it: unlocked and old. A folder a running build
    holds, or one just made (not locked yet), stays."""
    import fcntl
    import time

    def stage(name: str, age: float) -> Path:
        folder = tmp_path / f"{build.STAGE_PREFIX}{name}"
        folder.mkdir()
        (folder / "ArmWall.fmu").write_bytes(b"half")
        os.utime(folder, (time.time() - age,) * 2)
        return folder

    killed, running, young = stage("killed", 2 * build.STALE_STAGE), stage("running", 2 * build.STALE_STAGE), \
        stage("young", build.STALE_STAGE / 2)
    held = os.open(running, os.O_RDONLY | os.O_DIRECTORY)
    fcntl.flock(held, fcntl.LOCK_EX)  # as the build working in it holds it
    try:
        with build._stage(tmp_path) as mine:
            assert mine.name.startswith(build.STAGE_PREFIX) and mine.is_dir()
            assert {p.name for p in tmp_path.iterdir()} == {running.name, young.name, mine.name}
            os.utime(mine, (time.time() - 2 * build.STALE_STAGE,) * 2)  # a long build: its lock keeps it
            with build._stage(tmp_path):  # another build meanwhile
                assert mine.is_dir()
        assert {p.name for p in tmp_path.iterdir()} == {running.name, young.name}
    finally:
        os.close(held)


def test_an_interrupted_build_fmus_says_which_fmus_are_new(fmu_dir, tmp_path, monkeypatch, capsys):
    """The line was a bare 'interrupted' (an outside signal battery): it says which FMUs the
    build renamed in, as seen in the folder."""
    import shutil

    from orchestrator.cli.main import main

    folder = tmp_path / "fmus"
    shutil.copytree(fmu_dir, folder)
    real, calls = build.vendor_namespace, []

    def cut_short(path):
        calls.append(path)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(path)

    monkeypatch.setattr(build, "vendor_namespace", cut_short)
    assert main(["build-fmus", "--out", str(folder)]) == 130
    assert capsys.readouterr().err.strip().splitlines()[-1] == \
        f"rpic: interrupted (SIGINT): 0 of 3 FMUs built into '{folder}'; the rest as they were"
    # and cut between the renames at the end: the first FMU is the new one
    monkeypatch.setattr(build, "vendor_namespace", real)
    rename, renamed = os.replace, []

    def cut_after_one(src, dst):
        if Path(dst).parent == folder and Path(dst).suffix == ".fmu":
            if renamed:
                raise KeyboardInterrupt
            renamed.append(dst)
        return rename(src, dst)

    monkeypatch.setattr(build.os, "replace", cut_after_one)
    assert main(["build-fmus", "--out", str(folder)]) == 130
    assert capsys.readouterr().err.strip().splitlines()[-1] == \
        f"rpic: interrupted (SIGINT): 1 of 3 FMUs built into '{folder}' (ArmWall.fmu); the rest as they were"
