"""The worker processes of ``rpic reproduce`` and ``rpic budget``: a process pool that, when the
command is interrupted or fails, stops at once (runs not started are cancelled, the workers
running one are terminated) instead of waiting for every queued run, and leaves no process
behind. The workers ignore Ctrl-C, which a terminal sends to the whole process group: the
command decides what stops."""
from __future__ import annotations

import contextlib
import shutil
import tempfile
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from typing import Iterable, Iterator

from orchestrator.errors import warnings_in_one_line
from orchestrator.interrupt import ignore_interrupts, stopped_on_sigterm


def _worker_setup(scratch: str) -> None:
    warnings_in_one_line()
    ignore_interrupts()
    _die_with_the_command()
    # the worker's temporary files (its runs' unpacked FMUs) go into the pool's own folder, which
    # the command removes once its workers are gone: a worker killed before its cleanup (SIGKILL
    # after it did not stop on SIGTERM within 5 s) left about 1 MB per FMU behind
    tempfile.tempdir = scratch


def _die_with_the_command() -> None:
    """A command killed outright (SIGKILL: no cleanup runs) must not leave its workers running on,
    writing into its folder and holding it: on Linux the kernel kills a worker whose parent dies
    (prctl PR_SET_PDEATHSIG)."""
    import ctypes
    import os
    import signal
    import sys

    if not sys.platform.startswith("linux"):
        return
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL))  # 1: PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if os.getppid() == 1:  # the command died before the request was made
        os._exit(1)


class _Pool(ProcessPoolExecutor):
    """Every task runs ``stopped_on_sigterm``: a worker terminated in a run cleans up after it."""

    def submit(self, fn, /, *args, **kwargs) -> Future:
        return super().submit(stopped_on_sigterm, fn, *args, **kwargs)


@contextlib.contextmanager
def process_pool(workers: int) -> Iterator[ProcessPoolExecutor]:
    """Context: a pool of ``workers`` processes, shut down on the way out; at once on an error
    or an interruption. Their temporary files are in a folder of the pool's, removed with it."""
    scratch = tempfile.mkdtemp(prefix="rpic-pool-")
    try:
        with _stopped_on_the_way_out(_Pool(max_workers=workers, initializer=_worker_setup, initargs=(scratch,))) as pool:
            yield pool
    finally:  # every worker is gone by now, however it ended
        shutil.rmtree(scratch, ignore_errors=True)


@contextlib.contextmanager
def _stopped_on_the_way_out(pool: ProcessPoolExecutor) -> Iterator[ProcessPoolExecutor]:
    """Context: ``pool``, shut down on the way out; at once on an error or an interruption."""
    try:
        yield pool
    except BaseException:
        # the processes as the pool knows them (a private attribute since Python 3.2, still in
        # 3.13): shutdown(wait=False) alone leaves the running ones to finish their run
        processes = list(getattr(pool, "_processes", {}).values())
        results = getattr(pool, "_result_queue", None)  # shutdown forgets it
        pool.shutdown(wait=False, cancel_futures=True)
        for p in processes:
            p.terminate()
        for p in processes:
            p.join(timeout=5)
            if p.is_alive():  # a worker that does not stop on SIGTERM
                p.kill()
                p.join(timeout=5)
        _end_a_cut_result(results)
        raise
    pool.shutdown(wait=True)


def _end_a_cut_result(results) -> None:
    """A worker terminated while it sent its result (a case's arrays are tens of MB) leaves the
    pool's thread waiting for the rest of that message for ever, since this process holds the
    pipe's other end too, and Python's exit waits for that thread: the command hung after its
    line instead of exiting. This process never writes to the pipe, so its end is closed: the
    read ends (EOF, the pool counts itself broken) once every worker is gone."""
    writer = getattr(results, "_writer", None)
    if writer is not None:
        writer.close()


def as_they_end(futures: Iterable[Future], poll: float = 0.25) -> Iterator[Future]:
    """The futures as they end, like concurrent.futures.as_completed, but waking every ``poll``
    seconds: a signal may be delivered to one of the pool's threads, and a main thread blocked
    in a wait without a timeout would hear of it only when the next run ends."""
    pending = set(futures)
    while pending:
        done, pending = wait(pending, timeout=poll, return_when=FIRST_COMPLETED)
        yield from done


def ended_unheard(futures: Iterable[Future], heard: set) -> list[Future]:
    """The futures among ``futures`` not in ``heard`` that ended with a result: runs that ended
    before an interruption was heard count all the same."""
    return [f for f in futures if f not in heard and f.done() and not f.cancelled() and f.exception() is None]
