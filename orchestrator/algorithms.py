"""Co-simulation algorithms: the order of get, set and step at each communication point.

An algorithm only decides that order; the execution owns the simulators and the connections
and the observers are told by the execution, never by the algorithm.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from orchestrator.execution import Execution


class Algorithm:
    """Settle the values at the current communication point, then step every simulator.

    An algorithm turns the execution's simulators and connections into a plan, a flat list of
    calls (read outputs, pull and write inputs), made once and replayed at every point.
    """

    name = "abstract"

    def __init__(self) -> None:
        self._plan: list = []

    def plan(self, ex: "Execution") -> list:
        raise NotImplementedError

    def setup(self, ex: "Execution") -> None:
        """Called by the execution once its simulators and connections are final."""
        self._plan = self.plan(ex)

    def exchange(self, ex: "Execution") -> None:
        for call in self._plan:
            call()

    def step(self, ex: "Execution", t: float, h: float) -> None:
        for sim in ex.simulators:
            sim.do_step(t, h)


class GaussSeidel(Algorithm):
    """Outputs are read in the simulators' order; each simulator's inputs are written from the
    newest outputs as soon as all its sources have been read at this point, the rest just
    before the step. For plant -> controller: q(t_k) -> controller -> tau(t_k) -> plant."""

    name = "gauss-seidel"

    def plan(self, ex: "Execution") -> list:
        calls, late, seen = [], [], set()
        for sim in ex.simulators:
            if ex.sources[sim.name] <= seen:
                if ex.sources[sim.name]:
                    calls.append(ex.sender(sim))
            else:
                late.append(sim)
            calls.append(sim.read_outputs)
            seen.add(sim.name)
        return calls + [ex.sender(sim) for sim in late]


class Jacobi(Algorithm):
    """Read every output, then write every input, then step: each input lags its source by the
    direct feedthrough of one step (libcosim's fixed-step algorithm does the same)."""

    name = "jacobi"

    def plan(self, ex: "Execution") -> list:
        return [sim.read_outputs for sim in ex.simulators] + [
            ex.sender(sim) for sim in ex.simulators if ex.sources[sim.name]]


ALGORITHMS: dict[str, type[Algorithm]] = {a.name: a for a in (GaussSeidel, Jacobi)}


def algorithm_named(name: str) -> Algorithm:
    """The algorithm called ``name``; ValueError listing the known names otherwise."""
    try:
        return ALGORITHMS[name]()
    except KeyError:
        raise ValueError(f"unknown algorithm {name!r}; choose one of {', '.join(ALGORITHMS)}") from None
