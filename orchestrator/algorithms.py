"""Co-simulation algorithms: the order of get, set and step at each communication point.

An algorithm only decides that order; the execution owns the simulators and the connections
and the observers are told by the execution, never by the algorithm.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from orchestrator.execution import Execution


class Algorithm:
    """Settle the values at the current communication point, then step every simulator."""

    name = "abstract"

    def exchange(self, ex: "Execution") -> None:
        raise NotImplementedError

    def step(self, ex: "Execution", t: float, h: float) -> None:
        for sim in ex.simulators:
            sim.do_step(t, h)


class GaussSeidel(Algorithm):
    """Outputs are read in the simulators' order; each simulator's inputs are written from the
    newest outputs as soon as all its sources have been read at this point, the rest just
    before the step. For plant -> controller: q(t_k) -> controller -> tau(t_k) -> plant."""

    name = "gauss-seidel"

    def exchange(self, ex: "Execution") -> None:
        late = []
        seen: set[str] = set()
        for sim in ex.simulators:
            if ex.sources[sim.name] <= seen:
                ex.pull_inputs(sim)
                sim.write_inputs()
            else:
                late.append(sim)
            sim.read_outputs()
            seen.add(sim.name)
        for sim in late:
            ex.pull_inputs(sim)
            sim.write_inputs()


class Jacobi(Algorithm):
    """Read every output, then write every input, then step: each input lags its source by the
    direct feedthrough of one step (libcosim's fixed-step algorithm does the same)."""

    name = "jacobi"

    def exchange(self, ex: "Execution") -> None:
        for sim in ex.simulators:
            sim.read_outputs()
        for sim in ex.simulators:
            if ex.sources[sim.name]:
                ex.pull_inputs(sim)
                sim.write_inputs()


ALGORITHMS: dict[str, type[Algorithm]] = {a.name: a for a in (GaussSeidel, Jacobi)}


def algorithm_named(name: str) -> Algorithm:
    """The algorithm called ``name``; ValueError listing the known names otherwise."""
    try:
        return ALGORITHMS[name]()
    except KeyError:
        raise ValueError(f"unknown algorithm {name!r}; choose one of {', '.join(ALGORITHMS)}") from None
