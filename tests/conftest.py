"""Shared fixtures: the FMUs built once per session, and closed-loop runs cached by scenario;
the independent continuous-time reference (tests/reference)."""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from fmus.build import build_fmus
from orchestrator.runs.runner import RunResult, run_scenario
from orchestrator.runs.scenario import Scenario

REFERENCE_DIR = Path(__file__).resolve().parent / "reference"


def read_reference(case: str) -> dict[str, np.ndarray]:
    """A case's continuous-time reference trajectory (every 5 ms), column by column."""
    with open(REFERENCE_DIR / f"{case}.csv") as fh:
        rows = list(csv.reader(fh))
    head, data = rows[0], np.array(rows[1:], dtype=float)
    return {n: data[:, i] for i, n in enumerate(head)}


@pytest.fixture(scope="session")
def fmu_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("fmus")
    build_fmus(out)
    return out


@pytest.fixture(scope="session")
def run(fmu_dir):
    """run(scenario) -> RunResult, each distinct scenario simulated once per session."""
    cache: dict = {}

    def get(scenario: Scenario) -> RunResult:
        key = repr(scenario)
        if key not in cache:
            cache[key] = run_scenario(scenario, fmu_dir)
        return cache[key]

    return get
