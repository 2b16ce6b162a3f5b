"""What a study gives: per group (case, algorithm, axes) its rows, orders and largest passive
step, and the whole table of runs."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from orchestrator.study import convergence as cv
from orchestrator.study.grid import Study


@dataclass
class GroupResult:
    """One (case, algorithm, axes) group: its rows by step and phase, its steps' statistics over
    phases, fitted orders (worst and median over phases) and largest passive step."""

    group: tuple
    rows: list[dict]  # grid, refine and verify runs, ascending (step, phase); not the reference
    reference: dict
    fits: dict[str, cv.OrderFit]  # from the worst error over phases at each grid step
    passive: cv.PassiveStep
    median_fits: dict[str, cv.OrderFit] = field(default_factory=dict)  # from the median over phases
    steps: list[cv.StepStats] = field(default_factory=list)  # per step, over its phases
    #: the reference run's own error per x error measure, estimated (cv.reference_estimates) from
    #: the group of the reference's coupling that shares this reference
    reference_errors: dict[str, cv.ReferenceEstimate] = field(default_factory=dict)

    @property
    def case(self) -> str:
        return self.group[0]

    @property
    def algorithm(self) -> str:
        return self.group[1]

    @property
    def axes(self) -> tuple:
        return self.group[2]


@dataclass
class StudyOutcome:
    study: Study
    rows: list[dict]  # every run, one flat dict each
    groups: list[GroupResult]
    computed: int  # runs computed by this call (the rest came from the store)
    failed: int  # of those, how many did not end well
    outputs: dict[str, Path] = field(default_factory=dict)
