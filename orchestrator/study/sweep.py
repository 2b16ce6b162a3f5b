"""Running a study's runs: one self-contained task per run, on Dask or in this process, with
every finished run persisted as it finishes so that a rerun computes only what is missing.

- The task (:func:`execute_run`) takes a Scenario and an :class:`FmuBundle` (the FMU files'
  bytes, which travel with the task and are written once per machine) and returns a :class:`RunOutcome`: one flat record of
  numbers and the trajectory (t, x, f_e) that errors against the reference are computed from.
  It never raises for a run's own failure: an FMU error, an exception or NaN become the record's
  status and error, so one bad run cannot take others down.
- A worker that dies mid-run (segfault, OOM kill) is the scheduler's business: the LocalCluster
  made here allows one retry (``distributed.scheduler.allowed-failures = 1``), then the run is
  recorded as ``lost``. Dask's ``retries=`` only re-runs tasks that *raise*, which ours do not.
- :class:`RunStore` keeps one ``<key>.npz`` per run, written atomically on the client (workers of
  a remote cluster need not share a file system). The key hashes the run's full configuration
  (case, timing, algorithm, every parameter override including the case's) and the FMU bytes.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Optional, Sequence

import numpy as np

from orchestrator.runs.scenario import FMU_OF, Scenario

#: Bump when the record's content or meaning changes: old records then no longer match.
RECORD_VERSION = 1
STATUS_OK, STATUS_STOPPED, STATUS_ERROR, STATUS_NAN, STATUS_LOST = "ok", "stopped", "error", "nan", "lost"
#: A lost run (its worker died twice) is not a result: a rerun tries it again.
RETRY_ON_RERUN = {STATUS_LOST}
TRAJECTORY = ("t", "x[1]", "x[2]", "fe[1]", "fe[2]")


class SweepError(RuntimeError):
    """The sweep cannot start (e.g. no scheduler answers); the message says what to fix."""


# -- the FMUs as bytes ----------------------------------------------------------------------------
@dataclass(frozen=True)
class FmuBundle:
    """The FMU files' bytes, so a task needs no shared file system."""

    files: tuple[tuple[str, bytes], ...]  # (file name, bytes)
    digest: str = ""

    @classmethod
    def from_dir(cls, fmu_dir: Path) -> "FmuBundle":
        files = []
        h = hashlib.sha256()
        for name in FMU_OF.values():
            path = Path(fmu_dir) / f"{name}.fmu"
            if not path.is_file():
                raise FileNotFoundError(f"no FMU at {path}")
            data = path.read_bytes()
            h.update(name.encode())
            h.update(data)
            files.append((path.name, data))
        return cls(tuple(files), h.hexdigest()[:20])

    def materialize(self, root: Optional[Path] = None) -> Path:
        """Write the FMUs into a folder named by their digest (once per machine) and return it."""
        folder = Path(root or tempfile.gettempdir()) / f"rpic-fmus-{self.digest}"
        for name, data in self.files:
            path = folder / name
            if path.is_file() and path.stat().st_size == len(data):
                continue
            folder.mkdir(parents=True, exist_ok=True)
            # several worker processes may race here: each writes its own file, then renames
            fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{name}.")
            with os.fdopen(fd, "wb") as fh:
                fh.write(data)
            os.replace(tmp, path)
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


Task = Callable[[Scenario, FmuBundle], RunOutcome]


def failed_outcome(status: str, error: str) -> RunOutcome:
    return RunOutcome({"status": status, "completed": False, "error": error, "steps": 0,
                       "wall_time": float("nan"), "passive": False})


# -- persistence ----------------------------------------------------------------------------------
class RunStore:
    """One ``<key>.npz`` per finished run: the record (as JSON) and the trajectory arrays."""

    def __init__(self, root: Path):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)

    def path(self, key: str) -> Path:
        return self.root / f"{key}.npz"

    def save(self, key: str, outcome: RunOutcome) -> Path:
        path = self.path(key)
        fd, tmp = tempfile.mkstemp(dir=self.root, prefix=f".{key}.", suffix=".npz")
        with os.fdopen(fd, "wb") as fh:
            np.savez_compressed(fh, record=np.array(json.dumps(outcome.record)),
                                **{_safe(n): a for n, a in outcome.trajectory.items()})
        os.chmod(tmp, 0o644)  # mkstemp makes it private; a result is not
        os.replace(tmp, path)  # a sweep killed mid-write leaves no half file under the real name
        return path

    def record(self, key: str) -> Optional[dict]:
        path = self.path(key)
        if not path.is_file():
            return None
        try:
            with np.load(path) as z:
                return json.loads(str(z["record"]))
        except Exception:  # a damaged file is as good as missing
            return None

    def trajectory(self, key: str) -> dict[str, np.ndarray]:
        with np.load(self.path(key)) as z:
            return {n: z[_safe(n)] for n in TRAJECTORY if _safe(n) in z}

    def done(self, key: str) -> bool:
        rec = self.record(key)
        return rec is not None and rec.get("status") not in RETRY_ON_RERUN


def _safe(name: str) -> str:
    return re.sub(r"\[(\d+)\]", r"_\1", name)


# -- progress -------------------------------------------------------------------------------------
class Progress:
    """A bar of done / failed / remaining runs (tqdm on stderr), or nothing."""

    def __init__(self, total: int, enabled: bool, label: str = "sweep"):
        self.total, self.done, self.failed = total, 0, 0
        self._bar = None
        if enabled and total:
            from tqdm import tqdm

            self._bar = tqdm(total=total, desc=label, unit="run", file=sys.stderr, dynamic_ncols=True)
            self._show()

    def _show(self) -> None:
        if self._bar is not None:
            self._bar.set_postfix_str(f"done {self.done}, failed {self.failed}, remaining "
                                      f"{self.total - self.done - self.failed}", refresh=True)

    def update(self, ok: bool) -> None:
        if ok:
            self.done += 1
        else:
            self.failed += 1
        if self._bar is not None:
            self._bar.update(1)
            self._show()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()


# -- executors ------------------------------------------------------------------------------------
OnDone = Callable[[str, RunOutcome], None]


class InProcessExecutor:
    """Runs the tasks one after the other in this process (the serial baseline)."""

    def __init__(self, task: Task = execute_run):
        self.task = task

    def map(self, jobs: Sequence[tuple[str, Scenario]], bundle: FmuBundle, on_done: OnDone) -> None:
        for key, scenario in jobs:
            try:
                outcome = self.task(scenario, bundle)
            except Exception as e:
                outcome = failed_outcome(STATUS_ERROR, f"{type(e).__name__}: {e}")
            on_done(key, outcome)


class DaskExecutor:
    """One Dask task per run on a distributed Client; outcomes are handed over as they finish.

    At most one task per worker thread is in the scheduler's hands at a time. The scheduler
    counts a dead worker against every task assigned to it, queued ones included, so with more
    in flight one run that kills its worker twice would take innocent queued runs down with it.
    The FMU bytes go inside each task (1.5 MB) rather than scattered once: scattered data
    lives on workers, and when the workers holding it die, every task that needs it is
    cancelled.
    """

    def __init__(self, client, task: Task = execute_run):
        self.client = client
        self.task = task
        #: (key, submitted, received) in time.perf_counter() seconds, for overhead measurements
        self.timeline: list[tuple[str, float, float]] = []

    def map(self, jobs: Sequence[tuple[str, Scenario]], bundle: FmuBundle, on_done: OnDone) -> None:
        from distributed import as_completed

        if not jobs:
            return
        # longest runs first, so that the last to finish are short ones
        pending = sorted(jobs, key=lambda j: -(j[1].stop - j[1].start) / j[1].step)
        pending.reverse()  # pop() from the end
        slots = max(1, sum(self.client.nthreads().values()))
        futures: dict = {}

        def submit() -> None:
            key, scenario = pending.pop()
            fut = self.client.submit(self.task, scenario, bundle, key=f"rpic-run-{key}", pure=False)
            futures[fut] = (key, time.perf_counter())
            done.add(fut)

        done = as_completed()
        try:
            while pending and len(futures) < slots:
                submit()
            for fut in done:
                key, submitted = futures.pop(fut)
                try:
                    outcome = fut.result()
                except Exception as e:  # KilledWorker after the allowed retry, or the task itself
                    lost = type(e).__name__ == "KilledWorker"
                    outcome = failed_outcome(STATUS_LOST if lost else STATUS_ERROR, f"{type(e).__name__}: {e}")
                fut.release()
                self.timeline.append((key, submitted, time.perf_counter()))
                if pending:
                    submit()
                on_done(key, outcome)
        finally:
            for fut in futures:
                fut.release()


_ADDRESS = re.compile(r"^(tcp|tls|ws|wss|inproc|ucx)://[^\s:/]+(:\d+)?$")


@contextlib.contextmanager
def dask_client(scheduler: Optional[str] = None, workers: Optional[int] = None,
                timeout: float = 10.0) -> Iterator[object]:
    """A distributed Client: on the scheduler at ``scheduler`` (which must answer within
    ``timeout`` s and have at least one worker), or on a new LocalCluster of ``workers``
    single-threaded worker processes (default: one per core) that allows one retry of a run
    whose worker died."""
    import dask
    from distributed import Client, LocalCluster

    if workers is not None and (isinstance(workers, bool) or workers < 1):
        raise SweepError(f"--workers must be a positive number of worker processes, got {workers!r}")
    if scheduler is not None:
        if workers is not None:
            raise SweepError("--workers starts a local cluster; it cannot be combined with --scheduler")
        if not _ADDRESS.match(scheduler):
            raise SweepError(f"--scheduler {scheduler!r} is not an address like tcp://HOST:PORT")
        try:
            client = Client(scheduler, timeout=timeout)
        except (OSError, TimeoutError) as e:
            raise SweepError(f"no Dask scheduler answers at {scheduler} ({e})") from None
        try:
            if not client.scheduler_info().get("workers"):
                try:
                    client.wait_for_workers(1, timeout=timeout)
                except (TimeoutError, OSError):
                    raise SweepError(f"the Dask scheduler at {scheduler} has no workers") from None
            yield client
        finally:
            client.close()
        return
    n = workers or os.cpu_count() or 1
    # one retry for a run whose worker died; no statistical profiler sampling every worker's
    # thread every 10 ms (it costs a CPU-bound run several per cent and nothing here reads it)
    with dask.config.set({"distributed.scheduler.allowed-failures": 1, "distributed.worker.profile.enabled": False}):
        import logging

        with LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
                          silence_logs=logging.ERROR) as cluster, Client(cluster) as client:
            yield client
