"""Issue 11, item 4, at h = 1 ms: no coupling element changes final |f_e|, max E or the first
contact by more than 1 % against zoh at the same grid phase, worst over the study's 8 phases
(docs/design.md, "The elements measured"); and with -m slow, no element blows up at steps between
the grid's points."""
from __future__ import annotations

from typing import Callable

import pytest

from orchestrator.runs.analysis import Summary, summarize
from orchestrator.runs.coupling import COUPLINGS
from orchestrator.runs.runner import run_scenario
from orchestrator.runs.scenario import Scenario

STEP = 1e-3
PHASES = tuple(j / 8 for j in range(8))
METRICS = ("final_fe", "max_E", "first_contact")
ELEMENTS = [c for c in COUPLINGS if c != "zoh"]
CASES = ("pic_exact", "pic_mass1.8", "rpic")  # IC: its centre runs away under every coupling
ALGORITHMS = ("gauss-seidel", "jacobi")
#: measured and documented: with model error the loop keeps what it created, so the tank has no room
#: to give the spring back what it paid (docs/design.md: 2.4 % in the worst phase)
KNOWN_ABOVE = {("tank", "pic_mass1.8", "jacobi")}


@pytest.fixture(scope="module")
def summary(fmu_dir) -> Callable[[Scenario], Summary]:
    """summary(scenario): each scenario run once per module, only its summary kept (a 1 ms run's
    columns are some 4 MB)."""
    cache: dict[str, Summary] = {}

    def get(scenario: Scenario) -> Summary:
        key = repr(scenario)
        if key not in cache:
            cache[key] = summarize(run_scenario(scenario, fmu_dir))
        return cache[key]

    return get


def worst_change(summary: Callable[[Scenario], Summary], case: str, algorithm: str,
                 coupling: str) -> dict[str, float]:
    """Per metric, the largest |element - zoh| / |zoh| over the 8 phases at h = 1 ms."""
    worst = dict.fromkeys(METRICS, 0.0)
    for phase in PHASES:
        base = summary(Scenario(case=case, step=STEP, algorithm=algorithm, phase=phase))
        s = summary(Scenario(case=case, step=STEP, algorithm=algorithm, phase=phase, coupling=coupling))
        assert base.completed and s.completed, (s.error, base.error)
        for m in METRICS:
            worst[m] = max(worst[m], abs(getattr(s, m) - getattr(base, m)) / abs(getattr(base, m)))
    return worst


def test_the_layer_moves_nothing_by_1_percent_with_model_error_under_jacobi(summary):
    """The case its first default bound, inertia_bound = 0.2 kg.m2, failed: 1.002 % on the final
    force in one phase; the default 0.1 moves it by 0.19 %."""
    w = worst_change(summary, "pic_mass1.8", "jacobi", "layer")
    assert max(w.values()) < 0.01, w


def _combinations(shortfalls: set) -> list:
    """Every element, case and algorithm; the documented shortfalls of issue 11 as strict xfails."""
    shortfall = pytest.mark.xfail(strict=True, reason="documented shortfall of issue 11 (docs/design.md)")
    return [pytest.param(c, k, a, marks=[shortfall] if (c, k, a) in shortfalls else [])
            for c in ELEMENTS for k in CASES for a in ALGORITHMS]


@pytest.mark.slow
@pytest.mark.parametrize("coupling, case, algorithm", _combinations(KNOWN_ABOVE))
def test_no_element_moves_the_run_by_1_percent_at_1_ms(summary, coupling, case, algorithm):
    w = worst_change(summary, case, algorithm, coupling)
    assert max(w.values()) < 0.01, w


#: issue 11, item 4: no blow-up at any step up to 20 ms. Steps between the study grid's 12.1 and
#: 20 ms, where the loop kicks (docs/design.md, "Between the grid's points"), and max E's bounds as
#: documented there: the feeds, the guard and the layer within 0.025 J, the tank within 0.03 J, or
#: 0.25 J with model error (bounded, 12 times E0 + S0: its R_hat is not R)
BETWEEN = (1.41e-2, 1.78e-2)
#: documented: the layer blows up there (kicks it cannot stop, design.md "PassivityLayer")
LAYER_BLOWS_UP = {("layer", "pic_exact", "jacobi"), ("layer", "pic_mass1.8", "gauss-seidel"),
                  ("layer", "pic_mass1.8", "jacobi")}


def _bound(coupling: str, case: str) -> float:
    if coupling == "tank":
        return 0.25 if case == "pic_mass1.8" else 0.03
    return 0.025


@pytest.mark.slow
@pytest.mark.parametrize("coupling, case, algorithm", _combinations(LAYER_BLOWS_UP))
def test_no_element_blows_up_between_the_grid_points(summary, coupling, case, algorithm):
    bound = _bound(coupling, case)
    worst = max(summary(Scenario(case=case, step=h, algorithm=algorithm, phase=phase, coupling=coupling)).max_E
                for h in BETWEEN for phase in PHASES)
    assert worst <= bound, (worst, bound)
