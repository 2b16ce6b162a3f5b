"""Run one scenario through the master and keep what it recorded, even when it fails halfway."""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from orchestrator.master.algorithms import algorithm_named
from orchestrator.master.execution import Execution
from orchestrator.master.observers import Observer, ProgressBar, TimeSeriesRecorder
from orchestrator.runs.scenario import CONTROLLER, FMU_OF, LOOP, PLANT, Scenario, ScenarioError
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

    @property
    def stopped_at(self) -> float:
        return float(self.time[-1]) if len(self.time) else float("nan")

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
        names = list(cols)
        data = np.column_stack([np.asarray(cols[n], dtype=float) for n in names]) if len(self.time) else \
            np.empty((0, len(names)))
        with path.open("w", newline="") as fh:
            fh.write(",".join(names) + "\n")
            np.savetxt(fh, data, delimiter=",", fmt="%.12g")
        return path


def fmu_paths(fmu_dir: Path) -> dict[str, Path]:
    """The loop's FMU files in ``fmu_dir``, by simulator; FileNotFoundError when one is missing."""
    paths = {who: Path(fmu_dir) / f"{name}.fmu" for who, name in FMU_OF.items()}
    for p in paths.values():
        if not p.is_file():
            raise FileNotFoundError(f"no {p.name} in {fmu_dir} (rpic build-fmus --out DIR writes them)")
    return paths


def run_scenario(scenario: Scenario, fmu_dir: Path, progress: bool = False,
                 observers: Sequence[Observer] = ()) -> RunResult:
    """Couple ArmWall and ImpedanceController at a fixed step and record every output.

    An FMU error after initialization ends the run early: the result keeps everything recorded
    up to the last communication point and says at what time and why it stopped. Errors before
    the first step (bad parameters) are raised.
    """
    params = scenario.effective_parameters()  # bad names and values are refused before any FMU is loaded
    sims = {who: Simulator(p, who) for who, p in fmu_paths(fmu_dir).items()}
    ex = Execution(scenario.step, scenario.start, algorithm_named(scenario.algorithm), scenario.phase)
    recorder = TimeSeriesRecorder(block=min(1 << 16, ex.steps_to(scenario.stop) + 1))
    ex.add_observer(recorder)
    if progress:
        ex.add_observer(ProgressBar(label=scenario.case))
    for obs in observers:
        ex.add_observer(obs)
    error: Optional[str] = None
    last = LogEntry(0, "", "")
    t0 = time.perf_counter()
    with ex:
        for who in (PLANT, CONTROLLER):
            ex.add_simulator(sims[who])
        for conn in LOOP:
            ex.connect(*conn)
        try:
            ex.initialize(scenario.parameters(), stop_time=scenario.stop)
        except FmuError as e:
            raise ScenarioError(f"initialization failed: {e}") from None
        try:
            ex.run()
        except FmuError as e:
            error = f"stopped at t = {ex.time:.6g} s: {e}"
            last = e.entries[-1] if e.entries else LogEntry(e.status, "", f"{e.function} returned {e.status}")
    wall = time.perf_counter() - t0
    columns = {}
    for who in (PLANT, CONTROLLER):
        data = recorder.series(who)
        for i, name in enumerate(sims[who].output_names):
            columns[name] = data[:, i].copy()
    # steps whose end point was settled and recorded (a failure may strike while settling one)
    steps = max(0, recorder.rows - 1)
    return RunResult(scenario, recorder.time.copy(), columns, params, error is None, error, wall, steps,
                     last.message, last.category)
