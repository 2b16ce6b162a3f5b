"""Co-simulation algorithms: the order of get, set and step at each communication point.

An algorithm only decides that order, as a plan: a list of (call, simulator name) pairs, READ
a simulator's outputs, WRITE its inputs (from its sources' last-read outputs), STEP it. The
execution owns the simulators and the connections and makes the calls (orchestrator/master/program.py);
the observers are told by the execution, never by the algorithm.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from orchestrator.master.execution import Execution

READ, WRITE, STEP = "read", "write", "step"
Plan = list[tuple[str, str]]


class Algorithm:
    """Settle the values at the current communication point, then step every simulator."""

    name = "abstract"

    def exchange_plan(self, ex: "Execution") -> Plan:
        """The reads and writes that settle the values at a communication point (also during
        initialization), made once the simulators and connections are final."""
        raise NotImplementedError

    def step_plan(self, ex: "Execution") -> Plan:
        """The steps from one communication point to the next: every simulator, in order."""
        return [(STEP, sim.name) for sim in ex.simulators]


class GaussSeidel(Algorithm):
    """Outputs are read in the simulators' order; each simulator's inputs are written from the
    newest outputs as soon as all its sources have been read at this point, the rest just
    before the step. For plant -> controller: q(t_k) -> controller -> tau(t_k) -> plant."""

    name = "gauss-seidel"

    def exchange_plan(self, ex: "Execution") -> Plan:
        calls: Plan = []
        late, seen = [], set()
        for sim in ex.simulators:
            if ex.sources[sim.name] <= seen:
                if ex.sources[sim.name]:
                    calls.append((WRITE, sim.name))
            else:
                late.append(sim.name)
            calls.append((READ, sim.name))
            seen.add(sim.name)
        return calls + [(WRITE, name) for name in late]


class Jacobi(Algorithm):
    """Read every output, then write every input, then step: each input lags its source by the
    direct feedthrough of one step (libcosim's fixed-step algorithm does the same)."""

    name = "jacobi"

    def exchange_plan(self, ex: "Execution") -> Plan:
        return [(READ, sim.name) for sim in ex.simulators] + [
            (WRITE, sim.name) for sim in ex.simulators if ex.sources[sim.name]]


ALGORITHMS: dict[str, type[Algorithm]] = {a.name: a for a in (GaussSeidel, Jacobi)}


def algorithm_named(name: str) -> Algorithm:
    """The algorithm called ``name``; ValueError listing the known names otherwise."""
    try:
        return ALGORITHMS[name]()
    except KeyError:
        raise ValueError(f"unknown algorithm {name!r}; choose one of {', '.join(ALGORITHMS)}") from None
