"""The execution: owns the FMU instances and their connections, keeps time, and makes the calls
the algorithm planned (as a Program, orchestrator/master/program.py).

Time comes from the run's TimeGrid (orchestrator/master/timegrid.py): t_k from an integer step
counter, never t += h, with an optional grid phase; the last step lands on the stop time.
"""
from __future__ import annotations

import math
from ctypes import addressof
from dataclasses import dataclass, replace
from typing import Mapping, NamedTuple, Optional

from orchestrator.errors import BadInput
from orchestrator.master.algorithms import Algorithm, GaussSeidel
from orchestrator.master.observers import Observer
from orchestrator.master.program import Program
from orchestrator.master.simulator import Simulator
from orchestrator.master.step_kernel import load_kernel
from orchestrator.master.timegrid import TimeGrid


@dataclass(frozen=True)
class Connection:
    """An output of one simulator feeding an input of another."""

    source: str
    output: str
    target: str
    input: str


class Execution:
    """Simulators, connections and observers, stepped by an algorithm at a fixed step."""

    def __init__(self, step_size: float, start_time: float = 0.0, algorithm: Optional[Algorithm] = None,
                 phase: float = 0.0):
        self.grid = TimeGrid(float(start_time), float(step_size), float(phase))
        self.step_size = self.grid.step
        self.start_time = self.grid.start
        self.algorithm = algorithm or GaussSeidel()
        self.simulators: list[Simulator] = []
        self.by_name: dict[str, Simulator] = {}
        self.sources: dict[str, set[str]] = {}
        self._transfers: dict[str, list] = {}
        self._moves: dict[str, list[Copy]] = {}
        self._program: Optional[Program] = None
        self.observers: list[Observer] = []
        self.step_index = 0
        self.time = self.start_time

    @property
    def stop_time(self) -> float:
        return self.grid.stop

    # -- building ---------------------------------------------------------------------------
    def add_observer(self, observer: Observer) -> None:
        self.observers.append(observer)
        for sim in self.simulators:
            observer.simulator_added(self, sim)

    def add_simulator(self, sim: Simulator) -> None:
        if sim.name in self.by_name:
            raise ValueError(f"a simulator named {sim.name!r} was already added")
        self.simulators.append(sim)
        self.by_name[sim.name] = sim
        self.sources[sim.name] = set()
        self._transfers[sim.name] = []
        self._moves[sim.name] = []
        for obs in self.observers:
            obs.simulator_added(self, sim)

    def connect(self, source: str, output: str, target: str, input: str) -> Connection:
        """Connect ``source.output`` to ``target.input``; names are checked against the FMUs."""
        src, dst = self.by_name.get(source), self.by_name.get(target)
        if src is None or dst is None:
            raise KeyError(f"no simulator named {source if src is None else target!r}")
        if output not in src.output_index:  # an FMU that is not the one the loop was made for
            raise MissingVariable(f"{source} ({src.fmu_path}) has no output {output!r}")
        if input not in dst.input_index:
            raise MissingVariable(f"{target} ({dst.fmu_path}) has no input {input!r}")
        conn = Connection(source, output, target, input)
        self.sources[target].add(source)
        self._transfers[target].append((src.outputs, src.output_index[output], dst.input_index[input]))
        self._moves[target] = _coalesce(self._transfers[target], dst.inputs)
        for obs in self.observers:
            obs.variables_connected(self, conn)
        return conn

    def input_copies(self, sim: Simulator) -> list["Copy"]:
        """The memory copies that bring ``sim``'s inputs from its sources' last-read outputs
        (none for inputs that alias their source); final once initialization has begun."""
        return list(self._moves[sim.name])

    # -- running ----------------------------------------------------------------------------
    def initialize(self, parameters: Mapping[str, Mapping[str, float]], stop_time: Optional[float] = None) -> None:
        """Instantiate every simulator and run the initialization protocol (NOTES 4).

        Parameters are set by name, then in initialization mode every connection is resolved
        in the algorithm's order (so the controller sees the plant's initial outputs and
        starts from x_d(0) = FK(q(0))), then initialization ends and the values at t0 are
        settled and observed.
        """
        if stop_time is not None:
            self.grid = replace(self.grid, stop=float(stop_time))
        unknown = set(parameters) - set(self.by_name)
        if unknown:
            raise KeyError(f"parameters given for unknown simulator(s) {sorted(unknown)}")
        for sim in self.simulators:
            sim.instantiate(self.start_time, None if math.isinf(self.stop_time) else self.stop_time)
            sim.set_parameters(dict(parameters.get(sim.name, {})))
        for sim in self.simulators:
            sim.enter_initialization_mode()
        self._alias_whole_blocks()
        program = self._program = Program(self, self.algorithm.step_plan(self), self.algorithm.exchange_plan(self),
                                          load_kernel())
        program.exchange(self.start_time)
        for sim in self.simulators:
            sim.exit_initialization_mode()
        program.exchange(self.start_time)
        self.step_index = 0
        self.time = self.start_time
        for obs in self.observers:
            obs.simulation_initialized(self)

    def _alias_whole_blocks(self) -> None:
        """A simulator all of whose inputs come, in order, from one run of another's outputs
        sends them from that memory directly (the controller's q, qd, fe are the plant's first
        six outputs): nothing is left to copy for it."""
        for sim in self.simulators:
            transfers = sorted(self._transfers[sim.name], key=lambda t: t[2])
            if len(transfers) != len(sim.inputs) or not transfers:
                continue
            outputs, first, _ = transfers[0]
            if all(o is outputs and i == first + j and jj == j for j, (o, i, jj) in enumerate(transfers)):
                sim.feed_inputs_from(outputs, first)
                self._moves[sim.name] = []

    def step(self) -> None:
        """Advance by one communication step and settle the values at the new point."""
        t, k = self.time, self.step_index + 1
        t_next = self.grid.point(k)
        self._program.step(t, t_next - t)
        self.step_index, self.time = k, t_next
        for obs in self.observers:
            obs.step_complete(self)

    def steps_to(self, stop_time: float) -> int:
        """Number of communication steps from t0 to stop_time (the last one may be shorter)."""
        return replace(self.grid, stop=float(stop_time)).steps

    def run(self) -> None:
        """Step until the stop time; observers hear simulation_ended on every path."""
        n = self.grid.steps
        error: Optional[BaseException] = None
        try:
            while self.step_index < n:
                self.step()
        except BaseException as e:
            error = e
            raise
        finally:
            for obs in self.observers:
                obs.simulation_ended(self, error)

    def close(self) -> None:
        """Terminate and free every instance (called on every path, errors included): each one,
        though closing another raised (an interruption landing in it); then the first of those
        goes on."""
        raised: BaseException | None = None
        for sim in self.simulators:
            try:
                sim.close()
            except BaseException as e:  # noqa: BLE001 - raised below, once every instance is closed
                raised = raised or e
        if raised is not None:
            raise raised

    def __enter__(self) -> "Execution":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class MissingVariable(BadInput, KeyError):
    """A connection names a variable its FMU does not have: the FMU given is not the one the
    loop was made for (bad input, and a KeyError of the execution's names)."""

    def __str__(self) -> str:  # KeyError's would quote the message
        return str(self.args[0])


class Copy(NamedTuple):
    """One block of inputs brought from a run of consecutive outputs of one source."""

    dst: memoryview
    src: memoryview
    dst_address: int
    src_address: int
    size: int  # bytes


def _coalesce(transfers: list, inputs) -> list[Copy]:
    """The copies for the transfers into ``inputs``: runs of consecutive outputs feeding
    consecutive inputs become one copy."""
    blocks: list[list] = []
    for outputs, i, j in sorted(transfers, key=lambda t: t[2]):
        last = blocks[-1] if blocks else None
        if last and last[0] is outputs and last[1] + last[3] == i and last[2] + last[3] == j:
            last[3] += 1
        else:
            blocks.append([outputs, i, j, 1])
    item = memoryview(inputs).itemsize
    dst = memoryview(inputs).cast("B")
    return [Copy(dst[j * item:(j + n) * item], memoryview(out).cast("B")[i * item:(i + n) * item],
                 addressof(inputs) + j * item, addressof(out) + i * item, n * item)
            for out, i, j, n in blocks]
