"""Shared fixtures: the FMUs built once per session, and closed-loop runs cached by scenario."""
from __future__ import annotations

from pathlib import Path

import pytest

from fmus.build import build_fmus
from orchestrator.runs.runner import RunResult, run_scenario
from orchestrator.runs.scenario import Scenario

REFERENCE_DIR = Path(__file__).resolve().parent / "reference"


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
