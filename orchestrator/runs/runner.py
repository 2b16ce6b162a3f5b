"""Run one scenario through the master and keep what it recorded, even when it fails halfway."""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping, Optional, Sequence, TextIO

import numpy as np

from orchestrator.interrupt import STOP, interrupted
from orchestrator.master.algorithms import algorithm_named
from orchestrator.master.execution import Execution
from orchestrator.master.observers import Observer, ProgressBar, TimeSeriesRecorder
from orchestrator.runs.coupling import COUPLINGS, FMU_OF, column_name
from orchestrator.runs.scenario import Scenario, ScenarioError
from orchestrator.master.simulator import FmuError, LogEntry, Simulator


@dataclass
class RunResult:
    """The recorded trajectories of one run and how it ended."""

    scenario: Scenario
    time: np.ndarray
    columns: dict[str, np.ndarray]
    parameters: dict[str, dict[str, float]]  # every parameter value in force, by simulator
    completed: bool
    error: Optional[str]
    wall_time: float
    steps: int  # communication steps completed and recorded
    #: why a run stopped early: the last message the failing FMU logged, and its log category
    reason: str = ""
    reason_category: str = ""
    #: a streamed run (``run_scenario(sink=...)``) keeps no trajectory: how many rows went to the
    #: sink, and the time of the last one
    streamed_rows: int = 0
    end_time: float = float("nan")

    @property
    def stopped_at(self) -> float:
        return float(self.time[-1]) if len(self.time) else self.end_time

    @property
    def rows(self) -> int:
        """Rows recorded: held here, or streamed."""
        return len(self.time) or self.streamed_rows

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]

    def vector(self, prefix: str) -> np.ndarray:
        """(n, 2) array of prefix[1], prefix[2]."""
        return np.column_stack([self.columns[f"{prefix}[1]"], self.columns[f"{prefix}[2]"]])

    def write_csv(self, path: Path, extra: Optional[dict[str, np.ndarray]] = None) -> Path:
        """One row per communication point; columns use the FMU contract's names."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        cols = {"t": self.time, **self.columns, **(extra or {})}
        with path.open("w", newline="") as fh:
            fh.write(csv_header(cols))
            write_csv_rows(fh, cols)
        return path


def csv_header(cols: Mapping[str, np.ndarray]) -> str:
    return ",".join(cols) + "\n"


def write_csv_rows(fh: TextIO, cols: Mapping[str, np.ndarray]) -> None:
    """The rows of ``cols`` (name -> values), as RunResult.write_csv writes them."""
    n = len(next(iter(cols.values())))
    data = np.column_stack([np.asarray(v, dtype=float) for v in cols.values()]) if n else np.empty((0, len(cols)))
    np.savetxt(fh, data, delimiter=",", fmt="%.12g")


def fmu_paths(fmu_dir: Path, simulators: Sequence[str] = tuple(FMU_OF)) -> dict[str, Path]:
    """The FMU files of ``simulators`` (default: every one a coupling may use) in ``fmu_dir``, by
    simulator; FileNotFoundError when one is missing."""
    paths = {who: Path(fmu_dir) / f"{FMU_OF[who]}.fmu" for who in simulators}
    for p in paths.values():
        if not p.is_file():
            raise FileNotFoundError(f"no {p.name} in {fmu_dir} (rpic build-fmus --out DIR writes them)")
    return paths


#: Rows a streamed run holds at most (about 20 MB).
STREAM_BLOCK = 1 << 16


def run_scenario(scenario: Scenario, fmu_dir: Path, progress: bool = False,
                 observers: Sequence[Observer] = (), sink: Optional[Callable[["RunResult"], None]] = None,
                 block: int = STREAM_BLOCK) -> RunResult:
    """Couple ArmWall and ImpedanceController (and the coupling's own FMU, if it has one) at a
    fixed step and record every output.

    An FMU error after initialization ends the run early: the result keeps everything recorded
    up to the last communication point and says at what time and why it stopped. Errors before
    the first step (bad parameters) are raised, and leave nothing behind (no unpacked FMU).

    With ``sink`` the run streams: every ``block`` rows, and at the end, the rows recorded since
    go to ``sink`` as a RunResult of their own (a chunk), and the result keeps no trajectory
    (``streamed_rows``, ``end_time``): memory stays flat however long the run.
    """
    params = scenario.effective_parameters()  # bad names and values are refused before any FMU is loaded
    roles = scenario.simulators
    paths = fmu_paths(fmu_dir, roles)
    sims: dict[str, Simulator] = {}
    try:
        for who in roles:
            sims[who] = Simulator(paths[who], who)
    except BaseException:  # nothing unpacked is left behind by an early failure
        for sim in sims.values():
            sim.close()
        raise
    ex = Execution(scenario.step, scenario.start, algorithm_named(scenario.algorithm), scenario.phase)
    chunks = None if sink is None else _Chunks(scenario, params, {w: s.output_names for w, s in sims.items()}, sink)
    size = min(block if sink is not None else 1 << 16, ex.steps_to(scenario.stop) + 1)
    recorder = TimeSeriesRecorder(block=size, sink=chunks)
    ex.add_observer(recorder)
    ex.add_observer(_StopWhenAsked())
    if progress:
        ex.add_observer(ProgressBar(label=scenario.case))
    for obs in observers:
        ex.add_observer(obs)
    error: Optional[str] = None
    last = LogEntry(0, "", "")
    t0 = time.perf_counter()
    with ex:  # every FMU unpacked is closed and its folder removed on every path
        for who in roles:
            ex.add_simulator(sims[who])
        for conn in COUPLINGS[scenario.coupling].connections:
            ex.connect(*conn)
        try:
            ex.initialize(scenario.parameters(), stop_time=scenario.stop)
        except FmuError as e:
            if STOP.is_set():  # the FMU turned the user's interruption into its error
                raise interrupted() from None
            raise ScenarioError(f"initialization failed: {e}") from None
        try:
            ex.run()
        except FmuError as e:
            if STOP.is_set():
                raise interrupted() from None
            error = f"stopped at t = {ex.time:.6g} s: {e}"
            last = e.entries[-1] if e.entries else LogEntry(e.status, "", f"{e.function} returned {e.status}")
    wall = time.perf_counter() - t0
    columns = {}
    for who in roles:
        data = recorder.series(who)
        for i, name in enumerate(sims[who].output_names):
            columns[column_name(who, name)] = data[:, i].copy()
    # steps whose end point was settled and recorded (a failure may strike while settling one)
    steps = max(0, recorder.total_rows - 1)
    return RunResult(scenario, recorder.time.copy(), columns, params, error is None, error, wall, steps,
                     last.message, last.category, chunks.rows if chunks else 0,
                     chunks.end if chunks else float("nan"))


class _StopWhenAsked(Observer):
    """Ends the run at the step after a stop was requested (STOP), however the signal's own
    exception fared. Raised inside an FMU it becomes the FMU's error, which the run then reads
    as the stop; but one that lands in a callback Python runs on its own (a weakref's, a
    finalizer) is dropped (a worker's unraisablehook: interrupt.ignore_interrupts), and without
    this observer the run went on to its end: a worker then outlived its 5 s to stop, was killed,
    and left its FMUs unpacked (the interrupt tests, under load)."""

    def step_complete(self, execution: Execution) -> None:
        if STOP.is_set():
            raise interrupted()


class _Chunks:
    """The recorder's sink of a streamed run: each block of rows as a RunResult of its own."""

    def __init__(self, scenario: Scenario, params: dict, names: Mapping[str, list[str]],
                 sink: Callable[[RunResult], None]):
        self.scenario, self.params, self.names, self.sink = scenario, params, names, sink
        self.rows, self.end = 0, float("nan")

    def __call__(self, t: np.ndarray, data: Mapping[str, np.ndarray]) -> None:
        columns = {column_name(who, name): data[who][:, i] for who in self.names
                   for i, name in enumerate(self.names[who])}
        self.rows += len(t)
        self.end = float(t[-1])
        self.sink(RunResult(self.scenario, t, columns, self.params, True, None, 0.0, 0))
