"""Ctrl-C (SIGINT) and SIGTERM: a command stops where it is, keeps what it recorded, says so in
one line and exits with 128 + the signal's number (130, 143), as a shell reports a signal.

The command line installs the handler around a command (``stopping_on_signals``). The first
signal raises ``Interrupted``, a KeyboardInterrupt, wherever the main thread is; later ones are
ignored, so that the cleanup (the rows recorded written, worker processes stopped, a Dask
cluster closed) cannot be cut short. An FMU turns every exception raised inside it into an FMU
error, the interruption included, so code that sees an FMU error asks ``STOP`` whether the
interruption is what it is. Writes that must not be cut in half (a block of a CSV) run inside
``signals_deferred``.

``STOP`` is process-wide because a signal is: it is set only by the handler, in the process the
user signalled.
"""
from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
from typing import Any, Callable, Iterator, TypeVar

SIGNALS = (signal.SIGINT, signal.SIGTERM)
T = TypeVar("T")


class Interrupted(KeyboardInterrupt):
    """The command was stopped by the signal ``signum``; ``kept`` says what it leaves behind."""

    def __init__(self, signum: int = signal.SIGINT, kept: str = ""):
        super().__init__(signum, kept)
        self.signum, self.kept = int(signum), kept

    @property
    def exit_code(self) -> int:
        return 128 + self.signum

    def line(self) -> str:
        """The one line the command line prints."""
        name = signal.Signals(self.signum).name
        return f"interrupted ({name})" + (f": {self.kept}" if self.kept else "")


class Stop:
    """Whether, and by which signal, the user stopped this process; and whether the main thread
    is inside ``signals_deferred`` (the handler then only notes the signal)."""

    def __init__(self) -> None:
        self._event = threading.Event()
        self.signum = int(signal.SIGINT)
        self.deferring = 0
        self.pending = False
        self.ended = False  # the command has ended (``ignore_late_signals``)

    def request(self, signum: int) -> None:
        self.signum = int(signum)
        self._event.set()

    def is_set(self) -> bool:
        return self._event.is_set()

    def clear(self) -> None:
        self._event.clear()
        self.signum = int(signal.SIGINT)
        self.deferring, self.pending, self.ended = 0, False, False


STOP = Stop()


def interrupted(kept: str = "") -> Interrupted:
    """The Interrupted of the signal received (SIGINT when none was: a KeyboardInterrupt raised
    by other means)."""
    return Interrupted(STOP.signum, kept)


def _in_main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


@contextlib.contextmanager
def stopping_on_signals(restore: bool = True) -> Iterator[None]:
    """Context: the first SIGINT or SIGTERM raises Interrupted and sets STOP; the handlers of
    before come back on the way out and STOP is cleared (``restore``; the command line's own
    process instead goes on to ``ignore_late_signals``). Outside the main thread (where Python runs no signal handler)
    it does nothing."""
    if not _in_main_thread():
        yield
        return

    def first(signum, frame):
        if STOP.ended:  # the command has its exit code: nothing is left to stop
            return
        for s in SIGNALS:
            signal.signal(s, signal.SIG_IGN)
        STOP.request(signum)
        if STOP.deferring:  # raised as the deferring context ends
            STOP.pending = True
            return
        raise Interrupted(signum)

    STOP.clear()
    previous = {s: signal.signal(s, first) for s in SIGNALS}
    try:
        yield
    finally:
        if restore:  # and the stop was this context's: a run after it, in this process, is not stopped
            for s, handler in previous.items():
                signal.signal(s, handler)
            STOP.clear()


def ignore_late_signals() -> None:
    """For the command line's own process once its command has ended and said what it had to:
    a signal while Python shuts down (threads joined, temporary folders removed, 40-160 ms)
    undoes nothing the command did, so it is ignored and the process exits with the command's
    code. Python's own handlers killed the process by the signal, without a line, even a second
    signal after the first one's line. SIG_IGN, not a handler of ours: Python puts SIG_DFL back
    in place of its handlers early in its shutdown, but leaves an ignored signal ignored."""
    STOP.ended = True  # the handler of ``stopping_on_signals`` raises no more
    if _in_main_thread():
        for s in SIGNALS:
            signal.signal(s, signal.SIG_IGN)


@contextlib.contextmanager
def signals_deferred() -> Iterator[None]:
    """Context: a SIGINT or SIGTERM that arrives inside raises Interrupted as it ends, so that
    what is written inside is written whole. (Not the signal mask: the handler runs in the main
    thread whichever thread the signal reached, and a pool or a progress bar has threads.) An
    exception raised inside goes on as it is: the stop is still in STOP."""
    if not _in_main_thread():
        yield
        return
    STOP.deferring += 1
    try:
        yield
    finally:
        STOP.deferring -= 1
    if not STOP.deferring and STOP.pending:
        STOP.pending = False
        raise Interrupted(STOP.signum)


def ignore_interrupts() -> None:
    """For worker processes: Ctrl-C in a terminal reaches the whole process group, and the
    command, not each worker with a traceback of its own, decides what stops. SIGTERM, which the
    command sends to stop a worker, stops it: at once between tasks, and inside one
    (``stopped_on_sigterm``) as an interruption, so that the run closes its FMUs and removes
    their unpacked folders on the way out (killed by the signal, a worker left them in the
    temporary folder, about 1 MB per FMU)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _worker_sigterm)
    sys.unraisablehook = _unraisable_but_the_stop


def _unraisable_but_the_stop(unraisable: Any) -> None:
    """A worker's sys.unraisablehook: the SIGTERM's exception, landing in a callback Python runs
    on its own (a weakref's, a __del__), is dropped without Python's "Exception ignored in ..."
    lines, since STOP, set first, ends the run at its next step all the same; anything else is
    printed as Python prints it."""
    if isinstance(unraisable.exc_value, Interrupted) and STOP.is_set():
        return
    sys.__unraisablehook__(unraisable)


#: whether this worker process is inside a task (``stopped_on_sigterm``)
_IN_TASK = threading.Event()


def _worker_sigterm(signum, frame):
    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # one stop: the cleanup is not cut short
    if not _IN_TASK.is_set():
        os._exit(128 + signum)
    STOP.request(signum)  # an FMU turns the exception into its error: the run asks STOP
    raise Interrupted(signum)


def stopped_on_sigterm(fn: Callable[..., T], *args: Any, **kwargs: Any) -> T:
    """Run a task in a worker (``ignore_interrupts``): a SIGTERM inside it raises there, the
    task's own cleanup runs, and the worker exits with 143 before anything is sent back."""
    _IN_TASK.set()
    try:
        return fn(*args, **kwargs)
    finally:
        _IN_TASK.clear()
        if STOP.is_set():
            os._exit(128 + STOP.signum)
