"""Python source that, run at start-up, lets the project's packages come from an FMU's
resources folder and from nowhere else: the proof that an FMU is self-contained in a process
where the project is installed too. Each import that gets through (and each of an FMU's own
packages, rpic_<model>_<build>) is logged to the file named
by $RPIC_IMPORT_LOG, if set."""

BLOCKER = """
import importlib.abc, importlib.machinery, os, sys
PROJECT = {"plant", "controller", "fmus", "orchestrator", "rpic_fmi"}
class OnlyFromFmu(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        top = name.split(".")[0]
        if (top not in PROJECT and not top.startswith("rpic_")) or path is not None:
            return None
        roots = [p for p in sys.path if p.endswith("resources")]
        spec = importlib.machinery.PathFinder.find_spec(name, roots)
        if spec is None:
            if top.startswith("rpic_"):
                return None
            raise ImportError(f"{name} is not inside the FMU")
        log = os.environ.get("RPIC_IMPORT_LOG")
        if log:
            with open(log, "a") as fh:
                fh.write(f"{name} {spec.origin}\\n")
        return spec
sys.meta_path.insert(0, OnlyFromFmu())
"""


def fmpy_loader(fmu_dir, probe: str) -> str:
    """Script text after BLOCKER: fails when ``probe`` (a package of the project) is importable,
    and defines load(name) -> (FMU2Slave in initialization mode, value references by name) for
    the FMUs in ``fmu_dir``."""
    return f"""
from fmpy import read_model_description, extract
from fmpy.fmi2 import FMU2Slave
try:
    import {probe}
    raise SystemExit("the project leaked into the process")
except ImportError:
    pass
def load(name):
    path = r"{fmu_dir}/" + name + ".fmu"
    md = read_model_description(path)
    f = FMU2Slave(guid=md.guid, unzipDirectory=extract(path),
                  modelIdentifier=md.coSimulation.modelIdentifier, instanceName=name)
    f.instantiate(); f.setupExperiment(startTime=0.0); f.enterInitializationMode()
    return f, {{v.name: v.valueReference for v in md.modelVariables}}
"""
