"""A run that writes its CSV as it goes: ``rpic run`` and ``rpic run --ssp``.

The recorder streams its rows in blocks (orchestrator/master/observers.py); each block is
analysed on its own against the run's first point (analysis.Accumulator) and appended to the
CSV with its analysis columns, so memory stays flat however long the run, a long run can be
watched as it goes, and a killed one keeps what was written. The CSV and the summary are the
same, number for number, as those of the in-memory path (RunResult.write_csv, analysis.summarize).
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional, TextIO

from orchestrator.errors import EnvironmentProblem
from orchestrator.runs import analysis
from orchestrator.runs.runner import STREAM_BLOCK, RunResult, csv_header, run_scenario, write_csv_rows
from orchestrator.runs.scenario import Scenario


class CsvStream:
    """The sink of a streamed run: analyses each chunk, appends it to the CSV, sums it up."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.summary = analysis.Accumulator()
        self._fh: Optional[TextIO] = None

    def __call__(self, chunk: RunResult) -> None:
        s = self.summary.series(chunk)
        cols = {"t": chunk.time, **chunk.columns, **s.columns()}
        try:
            if self._fh is None:  # opened with the first rows: a run refused up front writes nothing
                self.path.parent.mkdir(parents=True, exist_ok=True)
                self._fh = self.path.open("w", newline="")
                self._fh.write(csv_header(cols))
            write_csv_rows(self._fh, cols)
            self._fh.flush()
        except OSError as e:
            raise EnvironmentProblem(f"cannot write the results to {str(self.path)!r} ({e.strerror or e}); "
                                     f"choose a writable --out with room for the CSV") from None
        self.summary.add(chunk, s)

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None


def run_to_csv(scenario: Scenario, fmu_dir: Path, path: Path, progress: bool = False,
               block: int = STREAM_BLOCK) -> tuple[RunResult, analysis.Summary]:
    """Run the scenario, writing its CSV (outputs and analysis columns) as it goes; returns how
    it ended (a RunResult without trajectory) and its summary."""
    stream = CsvStream(path)
    try:
        result = run_scenario(scenario, fmu_dir, progress=progress, sink=stream, block=block)
    finally:
        stream.close()
    return result, stream.summary.summary(result)
