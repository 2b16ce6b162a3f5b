"""One process, many versions (issue 8, item 4).

Each FMU's build moves everything it brings (its slave, plant/, controller/, rpic_fmi,
pythonfmu) under a package named for that build, rpic_<model>_<hash>, and rewrites the imports of
those copies, so two FMUs from different versions of the project share a process without
sharing a module. Here a second version is built from a copy of the sources in which a default
differs (the wall stiffness ke), and both versions run side by side in one process.
"""
from __future__ import annotations

import ast
import os
import re
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
VENDORED = {"plant", "controller", "rpic_fmi", "pythonfmu", "armwall", "impedance_controller"}


@pytest.fixture(scope="module")
def other_version(tmp_path_factory) -> Path:
    """ArmWall.fmu and ImpedanceController.fmu built from sources where ke defaults to 500 N/m."""
    src = tmp_path_factory.mktemp("other_version")
    for pkg in ("fmus", "plant", "controller"):
        shutil.copytree(ROOT / pkg, src / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    params = src / "plant" / "params.py"
    text, n = re.subn(r'"wall stiffness", 375\.0', '"wall stiffness", 500.0', params.read_text())
    assert n == 1, "plant/params.py no longer declares ke's default as the test expects"
    params.write_text(text)
    out = src / "out"
    env = {**os.environ, "PYTHONPATH": str(src)}
    subprocess.run([sys.executable, "-c", f"from fmus.build import build_fmus; build_fmus({str(out)!r})"],
                   cwd=src, env=env, check=True, timeout=300)
    return out


def test_two_versions_share_a_process_without_sharing_modules(fmu_dir, other_version, tmp_path):
    script = tmp_path / "two_versions.py"
    script.write_text(textwrap.dedent(f"""
        import json, sys
        from fmpy import read_model_description, extract
        from fmpy.fmi2 import FMU2Slave

        def load(path, name):
            md = read_model_description(path)
            f = FMU2Slave(guid=md.guid, unzipDirectory=extract(path), modelIdentifier=md.coSimulation.modelIdentifier,
                          instanceName=name)
            f.instantiate(); f.setupExperiment(startTime=0.0); f.enterInitializationMode()
            return f, {{v.name: v.valueReference for v in md.modelVariables}}

        a, va = load({str(fmu_dir / "ArmWall.fmu")!r}, "a")
        b, vb = load({str(other_version / "ArmWall.fmu")!r}, "b")
        ca, _ = load({str(fmu_dir / "ImpedanceController.fmu")!r}, "ca")
        cb, _ = load({str(other_version / "ImpedanceController.fmu")!r}, "cb")
        ke = [a.getReal([va["ke"]])[0], b.getReal([vb["ke"]])[0]]
        for f in (a, b, ca, cb):
            f.exitInitializationMode()
            for k in range(10):
                f.doStep(k * 1e-3, 1e-3)
            f.terminate(); f.freeInstance()
        ns = sorted(n for n in sys.modules if n.startswith("rpic_") and "." not in n and not n.endswith("_slave"))
        walls = {{n: sys.modules[n + ".plant.params"].WallParams().ke for n in ns if n.startswith("rpic_armwall_")}}
        shared = sorted(n for n in ("plant", "controller", "rpic_fmi", "armwall", "impedance_controller")
                        if n in sys.modules)
        files = {{n: sys.modules[n].__file__ for n in ns}}
        print(json.dumps(dict(ke=ke, ns=ns, walls=walls, shared=shared, files=files)))
    """))
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    proc = subprocess.run([sys.executable, "-I", str(script)], capture_output=True, text=True, env=env,
                          cwd=tmp_path, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    import json

    r = json.loads(proc.stdout.splitlines()[-1])
    assert r["ke"] == [375.0, 500.0]  # each FMU runs its own version of plant/params.py
    assert len(r["ns"]) == 4  # two models, two versions: four packages
    assert sorted(r["walls"].values()) == [375.0, 500.0]
    assert r["shared"] == []  # nothing under the project's own top-level names
    assert all("resources" in f for f in r["files"].values())


def test_the_vendored_imports_are_rewritten(fmu_dir, tmp_path):
    """What the build does to the copies: every import of plant, controller, rpic_fmi and
    pythonfmu names the FMU's own package, and pythonfmu loads the guarded slave module."""
    import zipfile

    with zipfile.ZipFile(fmu_dir / "ImpedanceController.fmu") as z:
        names = z.namelist()
        module = z.read("resources/slavemodule.txt").decode().strip()
        ns = module[: -len("_slave")]
        assert re.fullmatch(r"rpic_impedancecontroller_[0-9a-f]{12}", ns)
        assert f"resources/{module}.py" in names
        tops = {n.split("/")[1] for n in names if n.startswith("resources/") and n.count("/") >= 1}
        assert tops == {ns, f"{module}.py", "slavemodule.txt"}
        for n in names:
            if n.endswith(".py") and n.startswith(f"resources/{ns}/"):
                for node in ast.walk(ast.parse(z.read(n))):  # code only: templates in strings stay
                    if isinstance(node, ast.ImportFrom) and node.level == 0:
                        assert node.module.split(".")[0] not in VENDORED, (n, node.module)
                    elif isinstance(node, ast.Import):
                        assert not {a.name.split(".")[0] for a in node.names} & VENDORED, (n, ast.unparse(node))
