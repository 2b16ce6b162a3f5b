"""The energy budget of the sampled loop (orchestrator/runs/budget.py): its parts add up to R's
change over every step, and each part is what its definition says."""
from __future__ import annotations

import numpy as np
import pytest

from orchestrator.runs.analysis import coupling_energy, series
from orchestrator.runs.budget import PARTS, budget, budget_row
from orchestrator.runs.scenario import Scenario


@pytest.mark.parametrize("case", ["pic_exact", "pic_mass1.8", "rpic"])
@pytest.mark.parametrize("algorithm", ["gauss-seidel", "jacobi"])
def test_parts_add_up_to_R_over_every_step(run, case, algorithm):
    r = run(Scenario(case=case, algorithm=algorithm, step=5e-3, stop=2.0, phase=0.3))
    b = budget(r)
    scale = max(1e-3, float(np.nanmax(np.abs(b.R))))
    assert np.nanmax(np.abs(b.residual())) < 1e-12 * scale * len(b.R)
    total = sum(b.cumulative(p)[-1] for p in PARTS)
    assert total == pytest.approx(b.R[-1] - b.R[0], abs=1e-12)


def test_port_part_is_the_coupling_energy_and_zoh_has_no_element_part(run):
    r = run(Scenario(case="pic_exact", step=5e-3, stop=2.0))
    b = budget(r)
    np.testing.assert_allclose(b.cumulative("G"), coupling_energy(r), atol=1e-13)
    assert not np.any(b.parts["L"])


def test_controller_part_is_its_integration_error_and_shrinks_with_h(run):
    """C is what the held inputs make of the centre's ODE: O(h) over a run, so halving h about
    halves it (the default scenario, free motion and contact alike)."""
    c = [budget(run(Scenario(case="pic_exact", step=h, stop=2.0))).cumulative("C")[-1] for h in (4e-3, 2e-3)]
    assert c[0] < 0.0 and 1.6 < c[0] / c[1] < 2.5


def test_held_torque_part_vanishes_with_h_for_the_exact_model(run):
    """H is the held torque against the dynamics PIC assumes: at the impact it is most of max R
    at 5 ms with Gauss-Seidel, and it falls as h falls."""
    rows = [budget_row(r, budget(r)) for r in (run(Scenario(case="pic_exact", step=h, stop=2.0)) for h in (5e-3, 1e-3))]
    assert rows[0]["H_at_max_R"] > 0.5 * rows[0]["max_R"] > 0.0
    assert abs(rows[1]["H_at_max_R"]) < 0.5 * rows[0]["H_at_max_R"]


def test_plant_part_is_its_energy_balance(run):
    r = run(Scenario(case="rpic", step=2e-3, stop=2.0))
    b = budget(r)
    np.testing.assert_allclose(b.cumulative("P"), series(r).plant_energy_error - series(r).plant_energy_error[0],
                               atol=1e-14)
