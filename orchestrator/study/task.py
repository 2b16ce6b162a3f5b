"""One run of a study as a self-contained task: the FMUs travel as bytes, the result comes back
as a flat record and the trajectory (t, x, f_e) that errors against the reference need.

The task never raises for a run's own failure: an FMU error, a bad value the FMU refused or
NaN become the record's status and error, so one bad run cannot take others down.
"""
from __future__ import annotations

import hashlib
import json
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from orchestrator.errors import EnvironmentProblem
from orchestrator.runs.runner import fmu_paths
from orchestrator.runs.scenario import CONTROLLER, FMU_OF, PLANT, Scenario

#: Bump when the record's content or meaning changes: old records then no longer match.
RECORD_VERSION = 2
STATUS_OK, STATUS_STOPPED, STATUS_ERROR, STATUS_NAN, STATUS_LOST = "ok", "stopped", "error", "nan", "lost"
#: The machine, not the run, failed (the cache, the disk, FMUs the worker could not write or
#: load): not a result, never stored; the sweep says what to fix.
STATUS_ENVIRONMENT = "environment"
#: A lost run (its worker died twice) is not a result: a rerun tries it again.
RETRY_ON_RERUN = {STATUS_LOST, STATUS_ENVIRONMENT}
TRAJECTORY = ("t", "x[1]", "x[2]", "fe[1]", "fe[2]")

# -- the FMUs as bytes ----------------------------------------------------------------------------
#: FMUs that sit between controller and plant when a run's coupling asks for them (NOTES 5):
#: a bundle carries them when the folder has them (rpic build-fmus writes them), so a worker
#: has every FMU a run may load.
COUPLING_FMUS = tuple(name for who, name in FMU_OF.items() if who not in (PLANT, CONTROLLER))


@dataclass(frozen=True)
class FmuBundle:
    """The FMU files' bytes, so a task needs no shared file system."""

    files: tuple[tuple[str, bytes], ...]  # (file name, bytes)
    digest: str = ""

    @classmethod
    def from_dir(cls, fmu_dir: Path) -> "FmuBundle":
        """The loop's FMUs in fmu_dir and the coupling elements it holds (COUPLING_FMUS)."""
        files = []
        h = hashlib.sha256()
        extra = [p for p in (Path(fmu_dir) / f"{name}.fmu" for name in COUPLING_FMUS) if p.is_file()]
        for path in [*fmu_paths(fmu_dir, (PLANT, CONTROLLER)).values(), *extra]:
            name = path.stem
            data = path.read_bytes()
            h.update(name.encode())
            h.update(data)
            files.append((path.name, data))
        return cls(tuple(files), h.hexdigest()[:20])

    def materialize(self) -> Path:
        """A folder holding exactly these FMUs: the verified cache entry of their bytes (written
        once per machine), or, when the cache cannot be used, a fresh private folder of this
        process (written once per process, removed at exit). Never a predictable shared path:
        what another user put there could be executed. OSError when neither can be written."""
        from fmus import native

        contents = dict(self.files)
        try:
            return _bundle_entry(contents, self.digest)
        except native.CacheUnavailable:
            return _private_copy(self.digest, contents)


#: The bundles this process wrote into private folders of its own (digest -> folder).
_PRIVATE_COPIES: dict[str, Path] = {}
BUNDLE_KIND = "fmu-bundle"


#: (cache key, entry name) of the bundles this process has seen, by digest: hashed once, not per run.
_ENTRY_NAMES: dict[str, tuple[str, str]] = {}


def _bundle_entry(contents: dict[str, bytes], digest: str = "") -> Path:
    """The cache entry of exactly ``contents``: an entry under their key whose manifest is not
    theirs (put there by someone else) is moved aside and the entry is built again."""
    from fmus import native

    if digest and digest in _ENTRY_NAMES:
        key, expected = _ENTRY_NAMES[digest]
    else:
        key = native.cache_key(contents)
        expected = native.entry_name(BUNDLE_KIND, key, contents)
        if digest:
            _ENTRY_NAMES[digest] = key, expected

    def build(folder: Path) -> bool:
        for name, data in contents.items():
            (folder / name).write_bytes(data)
        return True

    for _ in range(2):
        entry = native.cached_entry(BUNDLE_KIND, key, tuple(contents), build)
        if entry is None:
            break
        if entry.name == expected:
            return entry
        native.discard_entry(entry)
    raise native.CacheUnavailable(f"the cache keeps an entry for the FMUs that is not theirs ({native.cache_root()})")


def _private_copy(digest: str, contents: dict[str, bytes]) -> Path:
    folder = _PRIVATE_COPIES.get(digest)
    if folder is not None and folder.is_dir():
        return folder
    import atexit
    import shutil

    folder = Path(tempfile.mkdtemp(prefix="rpic-fmus-"))  # fresh, mode 0700
    atexit.register(shutil.rmtree, folder, True)
    for name, data in contents.items():
        with open(folder / name, "xb") as fh:  # the folder is new: nothing may be there yet
            fh.write(data)
    _PRIVATE_COPIES[digest] = folder
    return folder


def run_key(scenario: Scenario, fmu_digest: str) -> str:
    """A hash of everything that decides a run's outcome."""
    config = {
        "version": RECORD_VERSION, "case": scenario.case, "algorithm": scenario.algorithm,
        "step": repr(float(scenario.step)), "stop": repr(float(scenario.stop)), "start": repr(float(scenario.start)),
        "parameters": {who: {k: repr(float(v)) for k, v in sorted(vals.items())}
                       for who, vals in sorted(scenario.parameters().items())},
        "fmus": fmu_digest,
    }
    if scenario.phase:  # phase 0 keeps the keys of the runs stored before phases existed
        config["phase"] = repr(float(scenario.phase))
    if scenario.coupling != "zoh":  # and zoh those of the runs stored before couplings existed
        config["coupling"] = scenario.coupling
    return hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()[:24]


# -- the task -------------------------------------------------------------------------------------
@dataclass
class RunOutcome:
    """What one run gives back: a flat record and the trajectory (t, x, f_e) it recorded."""

    record: dict
    trajectory: dict[str, np.ndarray] = field(default_factory=dict)


def _finite_max(a: np.ndarray, absolute: bool = False) -> float:
    a = np.abs(a) if absolute else a
    return float(np.nanmax(a)) if len(a) and np.isfinite(a).any() else float("nan")


def execute_run(scenario: Scenario, bundle: FmuBundle) -> RunOutcome:
    """Run one scenario and reduce it to its record; never raises for the run's own failure."""
    from orchestrator.runs import analysis
    from orchestrator.runs.runner import run_scenario

    t0 = time.perf_counter()
    record: dict = {"status": STATUS_ERROR, "completed": False, "error": "", "steps": 0, "wall_time": float("nan")}
    try:
        result = run_scenario(scenario, bundle.materialize())
    except (EnvironmentProblem, OSError) as e:  # the cache, the disk, FMUs this worker cannot load
        return _environment_outcome(e, t0)
    except Exception as e:  # a bad value the FMU refused at initialization, or anything else
        record["error"] = f"{type(e).__name__}: {e}"
        record["task_time"] = time.perf_counter() - t0
        return RunOutcome(record)
    t_analysis = time.perf_counter()
    s = analysis.series(result)
    summary = analysis.summarize(result, s)
    coupling = analysis.coupling_energy(result)
    record.update(
        completed=result.completed, error=result.error or "", steps=result.steps, wall_time=result.wall_time,
        stopped_at=result.stopped_at, first_contact=summary.first_contact, peak_fe=summary.peak_fe,
        final_fe=summary.final_fe, E0_plus_S0=summary.E0_plus_S0, max_E=summary.max_E, max_R=summary.max_R,
        min_S=summary.min_S, max_wall_work=summary.max_wall_work,
        coupling_energy=float(coupling[-1]) if len(coupling) else float("nan"),
        max_abs_coupling_energy=_finite_max(coupling, absolute=True), passive=summary.passive,
    )
    record.update(plant_energy_error=float(summary.plant_energy_error), plant_resolved=bool(summary.plant_resolved))
    watched = [result[n] for n in ("x[1]", "x[2]", "fe[1]", "fe[2]", "S", "kinetic_energy")] + [s.E, s.R]
    bad = [int(np.argmax(~np.isfinite(a))) for a in watched if not np.isfinite(a).all()]
    if not result.completed:
        record["status"] = STATUS_STOPPED
    elif bad:
        record["status"] = STATUS_NAN
        record["error"] = f"non-finite values from t = {result.time[min(bad)]:.6g} s"
        record["passive"] = False
    else:
        record["status"] = STATUS_OK
    traj = {"t": result.time.copy(), **{n: result[n].copy() for n in TRAJECTORY[1:]}}
    record["analysis_time"] = time.perf_counter() - t_analysis
    record["task_time"] = time.perf_counter() - t0
    return RunOutcome(record, traj)


def _environment_outcome(e: BaseException, t0: float) -> RunOutcome:
    outcome = failed_outcome(STATUS_ENVIRONMENT, str(e) if isinstance(e, EnvironmentProblem) else
                             f"{type(e).__name__}: {e}")
    outcome.record["task_time"] = time.perf_counter() - t0
    return outcome


Task = Callable[[Scenario, FmuBundle], RunOutcome]


def warm_up(bundle: FmuBundle) -> float:
    """Make this process ready to run: the FMUs written, the modules a run and its analysis
    import, and the FMUs' own code loaded, by a run of a few steps. Returns its seconds (a
    worker process starts cold: these imports cost it about half a second)."""
    t0 = time.perf_counter()
    execute_run(Scenario(step=1e-3, stop=5e-3), bundle)
    return time.perf_counter() - t0


def failed_outcome(status: str, error: str) -> RunOutcome:
    return RunOutcome({"status": status, "completed": False, "error": error, "steps": 0,
                       "wall_time": float("nan"), "passive": False})


