"""Observers: what watches an execution. The algorithm never knows who is watching.

As in libcosim, an observer hears a handful of events: a simulator was added, variables were
connected, the simulation was initialized, a step completed, and (here) the simulation ended.
Each reads what it needs from the execution's simulators (their last-read ``outputs``), so
watching costs no FMI call.
"""
from __future__ import annotations

import ctypes
import math
import sys
from typing import TYPE_CHECKING, Callable, Mapping, Optional, TextIO

import numpy as np

if TYPE_CHECKING:
    from orchestrator.master.execution import Connection, Execution
    from orchestrator.master.simulator import Simulator


class Observer:
    """Base class: every event is a no-op; override the ones you need."""

    def simulator_added(self, execution: "Execution", simulator: "Simulator") -> None:
        pass

    def variables_connected(self, execution: "Execution", connection: "Connection") -> None:
        pass

    def simulation_initialized(self, execution: "Execution") -> None:
        pass

    def step_complete(self, execution: "Execution") -> None:
        pass

    def simulation_ended(self, execution: "Execution", error: Optional[BaseException]) -> None:
        pass


#: What a streaming recorder hands over each time its block is full, and at the end: the times
#: and, by simulator, the (rows, outputs) values of the rows recorded since the last time. Views
#: of the recorder's buffer: use or copy them before returning.
Sink = Callable[[np.ndarray, Mapping[str, np.ndarray]], None]


class TimeSeriesRecorder(Observer):
    """Records every output of every simulator at every communication point.

    In memory by default: rows are preallocated in blocks (a run that stops halfway keeps
    everything it recorded) and filled with one memory copy per simulator from its output
    buffer: no FMI call, no Python loop. (A memoryview slice assignment: a third of what
    ctypes.memmove costs per call.)

    With a ``sink`` it streams instead: each time its one block is full, and when the simulation
    ends (on every path), the rows go to the sink and the block is reused, so memory stays flat
    however long the run (``total_rows`` counts them all; ``rows`` only those still held).
    """

    def __init__(self, block: int = 8192, sink: Optional[Sink] = None):
        self._block = block
        self._sink = sink
        self.flushed = 0  # rows handed to the sink
        self._sources: dict[str, ctypes.Array] = {}
        self._data: dict[str, np.ndarray] = {}
        self._time = np.empty(block)
        self._rows_alloc = block
        self._copies: list[tuple[memoryview, int, memoryview]] = []  # (rows as bytes, row bytes, source)
        self._plan()
        self.rows = 0

    def simulator_added(self, execution, simulator) -> None:
        self._sources[simulator.name] = simulator.outputs
        self._data[simulator.name] = np.empty((self._rows_alloc, len(simulator.output_names)))
        self._plan()

    def _plan(self) -> None:
        self._times = memoryview(self._time)  # item assignment at half numpy's cost
        self._copies = [(memoryview(d).cast("B"), d.strides[0], memoryview(self._sources[n]).cast("B"))
                        for n, d in self._data.items()]

    def _record(self, execution) -> None:
        k = self.rows
        if k == self._rows_alloc and self._sink is not None:
            self.flush()
            k = 0
        elif k == self._rows_alloc:
            grow = max(self._block, k)
            self._time = np.concatenate([self._time, np.empty(grow)])
            for n, d in self._data.items():
                self._data[n] = np.concatenate([d, np.empty((grow, d.shape[1]))])
            self._rows_alloc += grow
            self._plan()
        self._times[k] = execution.time
        for rows, stride, src in self._copies:
            rows[k * stride:(k + 1) * stride] = src
        self.rows = k + 1

    simulation_initialized = _record
    step_complete = _record

    def flush(self) -> None:
        """Hand the rows held to the sink (streaming only) and start the block again."""
        rows, self.rows = self.rows, 0  # not handed twice, even when the sink fails
        if self._sink is None or not rows:
            self.rows = rows if self._sink is None else 0
            return
        self.flushed += rows
        self._sink(self._time[:rows], {n: d[:rows] for n, d in self._data.items()})

    def simulation_ended(self, execution, error) -> None:
        if self._sink is not None:
            self.flush()

    @property
    def total_rows(self) -> int:
        """Every row recorded, those already handed to the sink included."""
        return self.flushed + self.rows

    @property
    def time(self) -> np.ndarray:
        return self._time[: self.rows]

    def series(self, simulator: str) -> np.ndarray:
        """(rows, outputs) array of one simulator, in the order of its ``output_names``."""
        return self._data[simulator][: self.rows]


class ProgressBar(Observer):
    """A progress bar of simulated time (tqdm, on stderr), shown once a run has taken longer than
    ``after`` seconds; redrawn every 256 steps at most, so it costs the loop nothing measurable."""

    def __init__(self, label: str = "", after: float = 2.0, stream: TextIO = sys.stderr):
        self.label, self.after, self.stream = label, after, stream
        self._bar = None
        self._shown = 0.0

    def simulation_initialized(self, execution) -> None:
        from tqdm import tqdm

        span = execution.stop_time - execution.start_time
        self._bar = tqdm(total=span if math.isfinite(span) else None, desc=self.label, unit="s", delay=self.after,
                         file=self.stream, dynamic_ncols=True, bar_format="{l_bar}{bar}| t = {n:.3f} s [{remaining}]")
        self._shown = execution.start_time

    def step_complete(self, execution) -> None:
        if execution.step_index & 255 or self._bar is None:
            return
        self._bar.update(execution.time - self._shown)
        self._shown = execution.time

    def simulation_ended(self, execution, error) -> None:
        if self._bar is not None:
            self._bar.update(execution.time - self._shown)
            self._bar.close()
            self._bar = None
