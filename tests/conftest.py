"""Shared fixtures: the FMUs of these sources once per session, and closed-loop runs cached by
scenario; the independent continuous-time reference (tests/reference)."""
from __future__ import annotations

import csv
import shutil
from pathlib import Path

import numpy as np
import pytest

from fmus.build import FMU_FILES, cached_fmus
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
    """The FMUs `rpic` itself uses: the verified cache entry of these sources (built there on a
    cache miss, as on a fresh clone; the mutation check's copies of unchanged FMU sources hit it),
    copied so that no test can touch the cache. The build's own output is tested in test_cli."""
    out = tmp_path_factory.mktemp("fmus")
    entry = cached_fmus()
    for name in FMU_FILES:
        shutil.copyfile(entry / name, out / name)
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
