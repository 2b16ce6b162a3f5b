"""A broken FMU in the FMU folder (cut short, without its modelDescription.xml, or another FMU
under its name) is refused by every command before anything runs: one line naming the file and
how to mend it, exit 2; a sweep stores nothing (a broken file is not a result of the runs)."""
from __future__ import annotations

import shutil
import zipfile

import pytest

from orchestrator.cli.main import main
from orchestrator.errors import EXIT_BAD_INPUT


def _cut(path):
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _without_description(path):
    tmp = path.with_suffix(".tmp")
    with zipfile.ZipFile(path) as a, zipfile.ZipFile(tmp, "w") as b:
        for info in a.infolist():
            if info.filename != "modelDescription.xml":
                b.writestr(info, a.read(info))
    tmp.replace(path)


def _another(path):
    shutil.copyfile(path.with_name("ImpedanceController.fmu"), path)


def _folder(path):
    path.unlink()
    path.mkdir()


def _damaged_member(path):
    """Bytes in the middle of the largest member changed, the zip's directory left intact."""
    with zipfile.ZipFile(path) as z:
        info = max(z.infolist(), key=lambda i: i.compress_size)
    data = bytearray(path.read_bytes())
    start = info.header_offset + 30 + len(info.filename.encode()) + len(info.extra)  # the local header
    middle = start + info.compress_size // 2
    data[middle:middle + 64] = bytes(b ^ 0x5A for b in data[middle:middle + 64])
    path.write_bytes(bytes(data))


BREAKS = {"cut short": (_cut, "is not a readable FMU"),
          "a folder under its name": (_folder, "is not a file: an FMU of that name goes there"),
          "a damaged member": (_damaged_member, "is not a readable FMU"),
          "no modelDescription.xml": (_without_description, "is not a readable FMU"),
          "another FMU under its name": (_another, "is the FMU 'ImpedanceController', not 'ArmWall'")}
COMMANDS = {
    "run": ["run", "--stop", "0.1"],
    "reproduce": ["reproduce", "--stop", "0.1", "--workers", "1"],
    "budget": ["budget", "--stop", "0.1", "--cases", "rpic", "--algorithms", "jacobi", "--steps", "1e-3",
               "--trace-step", "1e-3"],
    "export-ssp": ["export-ssp", "--stop", "0.1"],
    "sweep": ["sweep", "--in-process", "--stop", "0.1", "--cases", "rpic", "--algorithms", "jacobi", "--steps",
              "1e-3,2e-3", "--phases", "1", "--verify", "0"],
}


#: every break with run and sweep (the sweep once stored a broken file's errors as results), and
#: every command with one break: one check serves them all (cli/shared.py, fmu_dir)
CASES = sorted({(how, c) for how in BREAKS for c in ("run", "sweep")}
               | {("another FMU under its name", c) for c in COMMANDS} | {("cut short", c) for c in COMMANDS})


@pytest.mark.parametrize("how, command", CASES)
def test_a_broken_fmu_is_refused_before_any_run(tmp_path, fmu_dir, capsys, how, command):
    broken = tmp_path / "fmus"
    shutil.copytree(fmu_dir, broken)
    damage, words = BREAKS[how]
    damage(broken / "ArmWall.fmu")
    out = tmp_path / ("loop.ssp" if command == "export-ssp" else "out")
    code = main([*COMMANDS[command], "--fmu-dir", str(broken), "--out", str(out)])
    err = capsys.readouterr().err
    assert code == EXIT_BAD_INPUT, err
    assert err.count("\n") == 1 and str(broken / "ArmWall.fmu") in err and words in err, err
    if how != "a folder under its name":
        assert f"rpic build-fmus --out '{broken}'" in err
    assert not out.exists()  # nothing run, nothing stored
    if how == "a folder under its name":  # and nothing built over the user's folder
        assert sorted(p.name for p in broken.iterdir()) == sorted(p.name for p in fmu_dir.iterdir())
        assert not list((broken / "ArmWall.fmu").iterdir())
