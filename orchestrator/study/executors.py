"""Where a study's tasks run: in this process, or on Dask (a LocalCluster by default, or an
existing scheduler), with a progress bar of done / failed / remaining runs.

A worker that dies mid-run (segfault, OOM kill) is the scheduler's business: the LocalCluster
made here allows one retry (``distributed.scheduler.allowed-failures = 1``), then the run is
recorded as ``lost``. Dask's ``retries=`` only re-runs tasks that *raise*, which ours do not.
"""
from __future__ import annotations

import contextlib
import os
import re
import sys
import tempfile
import time
from typing import Callable, Iterator, Optional, Sequence

from orchestrator.errors import BadInput, EnvironmentProblem
from orchestrator.interrupt import STOP, interrupted, signals_deferred
from orchestrator.runs.scenario import Scenario
from orchestrator.study.task import STATUS_ERROR, STATUS_LOST, FmuBundle, RunOutcome, Task, execute_run, \
    failed_outcome, warm_up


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
            if STOP.is_set():  # the user interrupted: what the run returned is not a result
                raise interrupted()
            on_done(key, outcome)


class DaskExecutor:
    """One Dask task per run on a distributed Client; outcomes are handed over as they finish.

    At most one task per worker thread is assigned to a worker at a time. The scheduler counts
    a dead worker against every task assigned to it, queued ones included, so with more on a
    worker one run that kills its worker twice would take innocent queued runs down with it.
    When the scheduler queues tasks itself (worker-saturation at most 1.0, as on the local
    cluster) and there are more runs than twice the threads, all are submitted at once and the
    rest wait in the scheduler's queue, which hands a worker its next run as it reports the last
    one; otherwise this client submits one run per thread and the next as one finishes.
    The FMU bytes (1.5 MB) reach each worker once, as a worker plugin (worker_fmus.FmuPlugin),
    and a task carries only their digest: inside each task they went from the client through the
    scheduler to the worker for every run. Not scattered data: that lives on workers, and when
    the workers holding it die, every task that needs it is cancelled; a plugin lives on the
    scheduler and is installed on every worker that joins, a worker restarted after a death
    included.
    """

    def __init__(self, client, task: Task = execute_run):
        self.client = client
        self.task = task
        #: (key, submitted, received) in time.perf_counter() seconds, for overhead measurements
        self.timeline: list[tuple[str, float, float]] = []

    def _scheduler_queues(self) -> bool:
        """Whether the scheduler keeps queued runs to itself and gives each worker thread at most
        one (``distributed.scheduler.worker-saturation`` at most 1.0, as on the local cluster made
        here): only then may more runs than threads be submitted at once."""
        try:
            return float(self.client.run_on_scheduler(_worker_saturation)) <= 1.0
        except Exception:  # noqa: BLE001 - a scheduler that will not say: one run per thread from here
            return False

    def warm_up(self, bundle: FmuBundle) -> dict:
        """Every worker ready to run (task.warm_up): seconds it took, by worker address."""
        return self.client.run(warm_up, bundle)

    def map(self, jobs: Sequence[tuple[str, Scenario]], bundle: FmuBundle, on_done: OnDone) -> None:
        from distributed import KilledWorker, as_completed

        from orchestrator.study.worker_fmus import FmuPlugin, run_installed

        if not jobs:
            return
        pending = longest_first(jobs)
        pending.reverse()  # pop() from the end
        slots = max(1, sum(self.client.nthreads().values()))
        futures: dict = {}
        plugin = FmuPlugin(bundle)
        self.client.register_plugin(plugin, name=plugin.name)

        def submit() -> None:
            key, scenario = pending.pop()
            fut = self.client.submit(run_installed, self.task, scenario, plugin.digest, key=f"rpic-run-{key}",
                                     pure=False)
            futures[fut] = (key, time.perf_counter())
            done.add(fut)

        done = as_completed()
        try:
            if len(pending) > 2 * slots and self._scheduler_queues():
                # all at once, in one graph: the scheduler keeps them in its queue and hands a
                # worker its next run the moment it reports the last, without waiting for this
                # client to fetch the result and submit
                order = pending[::-1]
                pending.clear()
                submitted = time.perf_counter()
                futs = self.client.map(run_installed, [self.task] * len(order), [s for _, s in order],
                                       [plugin.digest] * len(order), key=[f"rpic-run-{k}" for k, _ in order],
                                       pure=False)
                for (key, _), fut in zip(order, futs):
                    futures[fut] = (key, submitted)
                    done.add(fut)
            while pending and len(futures) < slots:
                submit()
            for fut in done:
                key, submitted = futures.pop(fut)
                try:
                    outcome = fut.result()
                except KilledWorker as e:  # its worker died, again after the allowed retry
                    outcome = failed_outcome(STATUS_LOST, f"{type(e).__name__}: {e}")
                except Exception as e:  # noqa: BLE001 - the task itself raised: that run's error
                    outcome = failed_outcome(STATUS_ERROR, f"{type(e).__name__}: {e}")
                fut.release()
                self.timeline.append((key, submitted, time.perf_counter()))
                if pending:
                    submit()
                on_done(key, outcome)
        finally:
            for fut in futures:
                fut.release()
            with contextlib.suppress(Exception):  # a client already gone has no plugins to remove
                self.client.unregister_worker_plugin(plugin.name)


def _worker_saturation(dask_scheduler) -> float:
    return dask_scheduler.WORKER_SATURATION


def longest_first(jobs: Sequence[tuple[str, Scenario]]) -> list[tuple[str, Scenario]]:
    """The jobs, most communication steps first, so that the last runs to finish are short ones
    (what a run costs is not known before it ran; its number of steps is the estimate)."""
    return sorted(jobs, key=lambda j: -(j[1].stop - j[1].start) / j[1].step)


def _security_for(scheduler: str):
    """The Security for ``scheduler`` (from the Dask configuration); a tls:// address without
    one is refused up front rather than failing deep inside the handshake."""
    from distributed.security import Security

    security = Security()
    if scheduler.startswith(("tls://", "wss://")) and not security.tls_ca_file:
        raise BadInput(f"--scheduler {scheduler} needs a TLS configuration: set distributed.comm.tls.ca-file "
                       f"(and distributed.comm.tls.client.cert/key if the scheduler asks for them) in the Dask "
                       f"configuration, or use a tcp:// scheduler")
    return security


def _probe_scheduler(scheduler: str, timeout: float, security) -> None:
    """Ask ``scheduler`` who it is, bounded by ``timeout``: something that accepts connections
    but is not a Dask scheduler (a web server on that port) otherwise keeps the Client waiting
    for minutes. Runs in a thread of its own, so it needs no event loop of the caller's."""
    import asyncio
    import concurrent.futures

    from distributed.core import rpc

    async def identity() -> dict:
        async with rpc(scheduler, timeout=timeout, connection_args=security.get_connection_args("client")) as r:
            return await r.identity()

    def ask() -> dict:
        return asyncio.run(asyncio.wait_for(identity(), timeout))

    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        try:
            who = pool.submit(ask).result()
        except (OSError, TimeoutError, asyncio.TimeoutError) as e:
            why = str(e) or f"no answer within {timeout:g} s"
            raise EnvironmentProblem(f"no Dask scheduler answers at {scheduler} ({why}); start one or check "
                                     f"the address") from None
        except Exception as e:  # noqa: BLE001 - whatever answered spoke another protocol
            raise EnvironmentProblem(f"no Dask scheduler answers at {scheduler} (it answers, but not as one: "
                                     f"{type(e).__name__}); check the address") from None
    if not isinstance(who, dict) or who.get("type") != "Scheduler":
        what = who.get("type") if isinstance(who, dict) else type(who).__name__
        raise EnvironmentProblem(f"no Dask scheduler answers at {scheduler} (a {what} answers); check the address")


def _close_client(client, timeout: float) -> None:
    """Close the client, waiting at most ``timeout`` s (an interrupted sweep must not hang here)."""
    try:
        client.close(timeout=timeout)
    except Exception:  # noqa: BLE001 - a client that cannot close cleanly is gone anyway
        pass


@contextlib.contextmanager
def _local_cluster(**kw) -> Iterator[object]:
    """Context: a LocalCluster whose worker processes ignore SIGINT: Ctrl-C in a terminal reaches
    the whole process group, and the sweep, not each worker with a traceback of its own, handles
    it by closing the cluster. The workers get the ignoring from multiprocessing's fork server,
    started here with SIGINT ignored, so the sweep itself hears a signal during the start (held
    by signals_deferred, raised once the cluster is up, which is then closed; design.md,
    Hardening)."""
    import multiprocessing.forkserver
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        with _scratch_folder() as scratch, _new_cluster(scratch, **kw) as cluster:
            yield cluster
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:  # milliseconds: the server's fork and exec, which keep the ignoring
        multiprocessing.forkserver.ensure_running()
    finally:
        signal.signal(signal.SIGINT, previous)
    cluster, scratch = None, None
    try:
        try:
            with signals_deferred():
                scratch = _scratch_folder()
                cluster = _new_cluster(scratch.name, **kw)
        except Exception as e:
            if STOP.is_set():  # a SIGTERM to the process group killed the starting workers too
                raise interrupted() from None
            cause = _machine_cause(e)
            if cause is not None:  # Dask wraps it: "Cluster failed to start: [Errno 1] ..."
                raise EnvironmentProblem(f"the local Dask cluster did not start ({cause}); check the folder "
                                         f"DASK_TEMPORARY_DIRECTORY names, free memory and ports, or run "
                                         f"--in-process") from None
            raise
        yield cluster
    finally:
        if cluster is not None:
            cluster.close()
        if scratch is not None:
            scratch.cleanup()


def _new_cluster(scratch: str, **kw) -> object:
    """A LocalCluster whose servers keep their scratch folders in ``scratch``: the workers'
    (local_directory), the scheduler's and the nannies' (temporary-directory, read as they start)."""
    import dask
    from distributed import LocalCluster

    with dask.config.set({"temporary-directory": scratch}):
        return LocalCluster(local_directory=scratch, **kw)


def _scratch_folder() -> "tempfile.TemporaryDirectory[str]":
    """The workers' scratch folder, one of the sweep's own in the folder Dask's configuration
    names (temporary-directory, DASK_TEMPORARY_DIRECTORY; else the system's), removed after the
    cluster: Dask's own, dask-scratch-space (the scheduler's, each nanny's and worker's), stayed
    behind in it after every sweep."""
    import dask

    parent = dask.config.get("temporary-directory", None) or None
    return tempfile.TemporaryDirectory(prefix="rpic-dask-", dir=parent, ignore_cleanup_errors=True)


def _machine_cause(e: BaseException) -> Optional[BaseException]:
    """The OSError or TimeoutError (the machine's) that ``e`` was raised from, if any: what makes a
    failed cluster start a broken environment rather than a bug."""
    seen = set()
    while e is not None and id(e) not in seen:
        if isinstance(e, (OSError, TimeoutError)):
            return e
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return None


#: The local cluster's settings: one retry for a run whose worker died; and as little as possible
#: beside the runs on the workers' cores: no statistical profiler sampling every worker's thread
#: every 10 ms, and the servers' event loops (worker, nanny, scheduler) woken rarely. A worker's
#: event loop runs beside the task's thread in the same process: each wake-up takes the GIL from
#: the run (every 20 ms for the tick alone by default).
LOCAL_CLUSTER_CONFIG = {
    "distributed.scheduler.allowed-failures": 1,
    # workers forked by the fork server that _local_cluster starts ignoring SIGINT
    "distributed.worker.multiprocessing-method": "forkserver",
    # one run per worker thread, the others in the scheduler's queue (DaskExecutor.map)
    "distributed.scheduler.worker-saturation": 1.0,
    "distributed.worker.profile.enabled": False,
    "distributed.admin.tick.interval": "1s",
    "distributed.admin.tick.limit": "30s",
    "distributed.admin.system-monitor.interval": "2s",
    "distributed.worker.memory.monitor-interval": "1s",
}

_ADDRESS = re.compile(r"^(tcp|tls|ws|wss|inproc|ucx)://[^\s:/]+(:\d+)?$")


@contextlib.contextmanager
def dask_client(scheduler: Optional[str] = None, workers: Optional[int] = None,
                timeout: float = 10.0) -> Iterator[object]:
    """A distributed Client: on the scheduler at ``scheduler`` (which must answer within
    ``timeout`` s and have at least one worker), or on a new LocalCluster of ``workers``
    single-threaded worker processes (default: one per core) that allows one retry of a run
    whose worker died."""
    import dask
    from distributed import Client

    if workers is not None and (isinstance(workers, bool) or workers < 1):
        raise BadInput(f"--workers must be a positive number of worker processes, got {workers!r}")
    if scheduler is not None:
        if workers is not None:
            raise BadInput("--workers starts a local cluster; it cannot be combined with --scheduler")
        if not _ADDRESS.match(scheduler):
            raise BadInput(f"--scheduler {scheduler!r} is not an address like tcp://HOST:PORT")
        security = _security_for(scheduler)
        _probe_scheduler(scheduler, timeout, security)
        try:
            client = Client(scheduler, timeout=timeout, security=security)
        except (OSError, TimeoutError) as e:
            raise EnvironmentProblem(f"no Dask scheduler answers at {scheduler} ({e}); start one or check "
                                     f"the address") from None
        try:
            if not client.scheduler_info().get("workers"):
                try:
                    client.wait_for_workers(1, timeout=timeout)
                except (TimeoutError, OSError):
                    raise EnvironmentProblem(f"the Dask scheduler at {scheduler} has no workers; start "
                                             f"dask worker {scheduler}") from None
            yield client
        finally:
            _close_client(client, timeout)
        return
    n = workers or os.cpu_count() or 1
    with dask.config.set(LOCAL_CLUSTER_CONFIG):
        import logging

        # the dashboard on a free port: None means Dask's default :8787, which a second local
        # cluster (another sweep, a test) finds taken and warns about. Dask's own log lines
        # silenced below CRITICAL: the sweep reports every failed run itself, by kind, and what
        # else a local cluster logs at ERROR is its shutdown racing a busy worker (Ctrl-C: a
        # worker still inside a run fails its heartbeat to the closed scheduler and logs a
        # traceback, seen once in a fresh-clone CI run), which would break the one-line report
        # asyncio's own logger too: a SIGTERM to the process group (a CI runner's, `timeout`'s) ends
        # the workers with the sweep, and the connections they leave log "Future exception was never
        # retrieved" with a traceback after the sweep's one line
        quiet = logging.getLogger("asyncio")
        level = quiet.level
        quiet.setLevel(logging.CRITICAL)
        try:
            with _local_cluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0",
                                silence_logs=logging.CRITICAL) as cluster, Client(cluster) as client:
                yield client
        finally:
            quiet.setLevel(level)
