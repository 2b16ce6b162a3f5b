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
from orchestrator.interrupt import interrupted, signals_deferred
from orchestrator.runs import analysis
from orchestrator.runs.runner import STREAM_BLOCK, RunResult, csv_header, run_scenario, write_csv_rows
from orchestrator.runs.scenario import Scenario


class CsvStream:
    """The sink of a streamed run: analyses each chunk, appends it to the CSV, sums it up."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.summary = analysis.Accumulator()
        self._fh: Optional[TextIO] = None
        self.rows, self.end = 0, float("nan")  # rows written, the time of the last

    def __call__(self, chunk: RunResult) -> None:
        # a block is analysed and written whole, even when the user interrupts meanwhile: the
        # recorder has handed it over and will not hand it again
        with signals_deferred():
            self._write(chunk)

    def _write(self, chunk: RunResult) -> None:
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
            kept = self._cut_to_whole_rows()
            raise EnvironmentProblem(f"cannot write the results to {str(self.path)!r} ({e.strerror or e}); "
                                     f"choose a writable --out with room for the CSV{kept}") from None
        self.rows += len(chunk.time)
        if len(chunk.time):
            self.end = float(chunk.time[-1])
        self.summary.add(chunk, s)

    def _cut_to_whole_rows(self) -> str:
        """After a failed write (a full disk): the CSV cut back to its last whole row, so that it
        reads as a table; what it keeps, in words ("" when it cannot say)."""
        if self._fh is None:
            return ""
        try:
            self._fh.close()
        except OSError:
            pass  # what the buffer held is lost with the write that failed
        self._fh = None
        try:
            with self.path.open("r+b") as fh:
                size = fh.seek(0, 2)
                tail = b""
                while size and b"\n" not in tail:  # the last newline, read back in pieces
                    step = min(size, 1 << 16)
                    fh.seek(size - step)
                    tail = fh.read(step) + tail
                    size -= step
                cut = size + tail.rfind(b"\n") + 1 if b"\n" in tail else 0
                fh.truncate(cut)
                fh.seek(max(0, cut - 4096))
                lines = fh.read(cut - max(0, cut - 4096)).splitlines()
            last = lines[-1].split(b",")[0].decode() if lines else ""
            float(last)  # the header's "t" when no row is whole
            return f"; it keeps the rows written, to t = {float(last):.6g} s"
        except (OSError, ValueError):
            return ""

    def kept(self) -> str:
        """What the CSV holds, in words."""
        if not self.rows:  # the file is opened with the first rows: an earlier one is untouched
            return (f"nothing was recorded yet, {str(self.path)!r} not written"
                    + (", the file there as it was" if self._fh is None and self.path.exists() else ""))
        return f"{str(self.path)!r} keeps the {self.rows} rows recorded, to t = {self.end:.6g} s"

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
    except KeyboardInterrupt:  # the recorder handed its rows to the stream on the way out
        raise interrupted(stream.kept()) from None
    finally:
        stream.close()
    return result, stream.summary.summary(result)
