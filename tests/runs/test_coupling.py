"""Couplings (orchestrator/runs/coupling.py) in the master: zoh is the loop of before, bit for bit;
each element is parameters and connections; a coupling's own parameters cannot be set by hand."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from orchestrator.runs.coupling import COUPLINGS
from orchestrator.runs.scenario import Scenario, ScenarioError, parse_assignments
from orchestrator.study.task import run_key


def test_zoh_is_the_loop_of_before_bit_for_bit(run):
    a, b = run(Scenario(stop=1.0)), run(Scenario(stop=1.0, coupling="zoh"))
    assert a.columns.keys() == b.columns.keys()
    for n in a.columns:
        np.testing.assert_array_equal(a[n], b[n], err_msg=n)
    # the keys of runs stored before couplings existed (computed with the code of then)
    assert run_key(Scenario(), "digest") == "a6c6f7f7d562f4486f2470e2"
    assert run_key(Scenario(case="rpic", algorithm="jacobi", step=2e-3, phase=0.25), "digest") == "43026c14827512bf4d64ca87"


@pytest.mark.parametrize("coupling", list(COUPLINGS))
def test_every_coupling_runs_the_default_scenario_and_is_labelled(run, coupling):
    r = run(Scenario(stop=1.0, step=5e-3, coupling=coupling))
    assert r.completed, r.error
    assert (coupling == "zoh") == (r.scenario.label == "PIC, exact model")
    assert r.parameters.keys() == set(COUPLINGS[coupling].simulators)
    for who, values in COUPLINGS[coupling].parameters.items():
        for name, v in values.items():
            assert r.parameters[who][name] == v


def test_unknown_coupling_and_hand_set_coupling_parameters_are_refused():
    with pytest.raises(ScenarioError, match="unknown coupling 'foh'"):
        Scenario(coupling="foh")
    with pytest.raises(ScenarioError, match="coupling_tank is set by the coupling: choose coupling tank"):
        Scenario(controller={"coupling_tank": 1})
    with pytest.raises(ScenarioError, match="layer.inertia_bound .* add --coupling layer"):
        Scenario().with_overrides(parse_assignments(["layer.inertia_bound=0.1"])).effective_parameters()


@pytest.mark.parametrize("setting, users", [("layer.inertia_bound=0.1", ["layer"]),
                                            ("controller.tank_allowance=0.02", ["tank"])])
def test_an_elements_parameter_is_refused_by_every_run_whose_coupling_does_not_use_it(setting, users):
    """A value that would change nothing is refused where the run's values are checked, naming
    the couplings that use it; a run of one of those takes it; a study's base may hold it, and
    only_used gives each coupling's runs what they use."""
    given = Scenario().with_overrides(parse_assignments([setting]))
    who, name = setting.split("=")[0].split(".")
    for coupling in COUPLINGS:
        sc = replace(given, coupling=coupling)
        if coupling in users:
            assert sc.effective_parameters()[who][name] == float(setting.split("=")[1])
            assert sc.only_used() == sc
        else:
            with pytest.raises(ScenarioError) as e:
                sc.effective_parameters()
            assert f"{who}.{name} is " in str(e.value) and f"coupling {coupling!r} does not use it" in str(e.value)
            assert str(e.value).endswith(f"add --coupling {' or '.join(users)}"), e.value
            assert name not in getattr(sc.only_used(), who)
            sc.only_used().effective_parameters()


@pytest.mark.parametrize("algorithm, served", [("gauss-seidel", 1), ("jacobi", 2)])
def test_our_master_forwards_what_it_reads_last_so_the_layers_served_torque_agrees(run, algorithm, served):
    """The layer's served_torque = 0 accounts the output a master read last; ours forwards exactly
    that, so naming the order outright (1: Gauss-Seidel, 2: Jacobi) gives the same run bit for bit,
    and naming the other order does not."""
    base = Scenario(stop=1.0, step=1e-2, coupling="layer", algorithm=algorithm)
    plain = run(base)
    named = run(base.with_overrides(parse_assignments([f"layer.served_torque={served}"])))
    other = run(base.with_overrides(parse_assignments([f"layer.served_torque={3 - served}"])))
    assert plain.completed and named.completed and other.completed
    assert np.abs(plain["layer.generated_energy"]).max() > 0  # the observer saw something to account
    for n in plain.columns:
        np.testing.assert_array_equal(plain[n], named[n], err_msg=n)
    assert not np.array_equal(plain["layer.generated_energy"], other["layer.generated_energy"])
