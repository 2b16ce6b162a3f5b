"""The energy budget of the sampled loop (orchestrator/runs/budget.py): its parts add up to R's
change over every step, and each part is what its definition says."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from orchestrator.runs.analysis import coupling_energy, series
from orchestrator.runs.budget import PARTS, budget, budget_row, elastic_energy
from orchestrator.runs.scenario import Scenario
from plant.params import WallParams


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


# Where the loop kicks: PIC with m_hat = 1.8 m at 20 ms, Gauss-Seidel. A torque computed from a
# deep contact brakes the arm in the samples' account, the wall reverses the velocity within the
# step and the held torque drives the arm out (design.md, "Couplings and the energy budget").
KICKS = Scenario(case="pic_mass1.8", step=2e-2, stop=4.0)


def _integration_error(b) -> np.ndarray:
    return np.abs(b.parts["P"]) + 1e-12


def test_the_wall_gives_back_at_most_its_elastic_energy(run):
    """The lemma behind U: over any step the wall receives at least -1/2 ke max(d_k, 0)^2. On a
    stiff, lightly damped wall, which gives back in many steps (the default wall's damping takes
    more than its spring returns in every step)."""
    r = run(Scenario(case="pic_exact", step=1e-2, stop=4.0, plant={"ke": 2e3, "de": 5.0}))
    V = elastic_energy(WallParams.from_values(r.parameters["plant"]), r.vector("x"))
    received = np.diff(r["wall_work"])
    returning = received < 0.0
    assert returning.sum() > 100
    assert np.all(received + V[:-1] >= -_integration_error(budget(r)))
    assert np.max(-received[returning] / V[:-1][returning]) > 0.5  # and the bound is not loose


@pytest.mark.parametrize("coupling", ["zoh", "layer"])
def test_no_torque_avoids_the_unavoidable_part(run, coupling):
    """G + L >= U wherever U > 0, whatever the plant held (the controller's torque, or the layer's
    own), to the plant's integration error; and there U is a large part of what the port creates."""
    r = run(replace(KICKS, coupling=coupling))
    b = budget(r)
    row = budget_row(r, b)
    assert b.unavoidable.max() > 0.1 and row["U_sum"] > 0.25 * row["created_sum"]
    some = b.unavoidable > 0.0
    assert np.all((b.created() - b.unavoidable)[some] >= -_integration_error(b)[some])
    # what the port creates there, it creates while the controller's torque brakes the samples
    assert row["created_braking_share"] > 0.9


def test_nothing_is_unavoidable_where_the_loop_does_not_kick(run):
    """At 1 ms the controller's samples never account the plant giving back more than it holds."""
    r = run(Scenario(case="pic_exact", step=1e-3, stop=2.0))
    b = budget(r)
    assert not np.any(b.unavoidable) and budget_row(r, b)["created_sum"] > 0.0
