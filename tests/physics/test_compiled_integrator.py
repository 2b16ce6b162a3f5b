"""plant/integrator.c (through plant/compiled.py) is plant/integrator.py's advance_folded bit for
bit: on random states, torques, force and motion feeds, guards and steps, through contact onsets
and releases and guard caps, in single steps and along runs whose differences would compound.
Compiled as the FMU build compiles it (fmus.build.compile_shipped_library)."""
from __future__ import annotations

import math
import random

import pytest

from fmus.build import compile_shipped_library
from plant import compiled, integrator
from plant.params import ArmParams, WallParams

SUBSTEP = 2.5e-4
# the Table 1 arm and an asymmetric one against a tilted wall (no symmetry can hide a swapped index)
MODELS = [integrator.PlantModel(ArmParams(), WallParams()),
          integrator.PlantModel(ArmParams(m1=1.3, m2=0.7, l1=0.4, l2=0.3, I1=0.02, I2=0.01),
                                WallParams(point=(0.62, 0.1), normal=(-math.cos(0.3), -math.sin(0.3))))]


@pytest.fixture(scope="module")
def fast(tmp_path_factory) -> compiled.CompiledAdvance:
    folder = tmp_path_factory.mktemp("plant_integrator")
    if compile_shipped_library("ArmWall", folder) is None:
        pytest.skip("no working C compiler: the FMUs integrate in Python")
    loaded = compiled.load(folder)
    assert loaded is not None
    return loaded


def random_case(rng: random.Random, model: integrator.PlantModel):
    """A state near the wall, a torque, feeds or none, a step and a guard or none."""
    y = (0.0 + rng.uniform(-0.4, 0.4), math.pi / 2 + rng.uniform(-0.6, 0.6), rng.uniform(-3, 3), rng.uniform(-3, 3),
         rng.uniform(-1, 1), rng.uniform(-1, 1))
    tau = (rng.uniform(-30, 30), rng.uniform(-30, 30))
    feed = tuple(rng.uniform(-1, 1) for _ in range(4)) + (rng.uniform(-20, 20), rng.uniform(-20, 20)) \
        if rng.random() < 0.5 else None
    motion = tuple(rng.uniform(-200, 200) for _ in range(8)) + tuple(rng.uniform(-1, 1) for _ in range(4)) \
        if rng.random() < 0.5 else None
    h = rng.choice([1e-3, 2e-3, 5e-3, 2e-2, rng.uniform(1e-5, 2e-2)])
    guard = rng.random() < 0.5
    return y, tau, feed, motion, h, guard


def both(fast, model, y, contact, tau, feed, motion, h, guard, max_substep=SUBSTEP):
    """(state, contact, capped) from the Python integrator and from the compiled one."""
    fed = integrator.fold(tau[0], tau[1], feed, motion, model.wall.normal)
    out = []
    for advance in (integrator.advance_folded, fast):
        g = integrator.port_guard_dynamics(model, y, tau[0], tau[1], h, max_substep) if guard else None
        try:
            y1, c1 = advance(model, y, contact, fed, h, max_substep, g)
        except ValueError:  # Python's sin of an infinite runaway angle; C's is NaN (the slave fails either way)
            y1, c1 = (math.nan,) * 6, None
        out.append((y1, c1, None if g is None else g.capped[0]))
    return out


def same(a, b) -> bool:
    """The two results equal, a NaN matching a NaN (a runaway state, as the slave reports it)."""
    (ya, ca, ga), (yb, cb, gb) = a, b
    if ca is None:  # Python raised on the way to a non-finite state
        return not all(map(math.isfinite, yb))
    return ca == cb and ga == gb and all(u == v or (u != u and v != v) for u, v in zip(ya, yb, strict=True))


def test_single_steps_are_the_python_integrators_bit_for_bit(fast):
    rng = random.Random(20261220)
    switched = capped = blew_up = 0
    for i in range(3000):
        model = MODELS[i % 2]
        y, tau, feed, motion, h, guard = random_case(rng, model)
        contact = integrator.switching_value(model, y) > 0.0
        py, c = both(fast, model, y, contact, tau, feed, motion, h, guard)
        assert same(py, c), (i, y, tau, feed, motion, h, guard)
        assert type(c[0]) is tuple and type(c[1]) is bool
        blew_up += not all(map(math.isfinite, py[0]))
        switched += py[1] != contact
        capped += bool(py[2])
    # the cases reached the switch location and the guard's cap, and mostly stayed finite
    assert switched > 50 and capped > 50 and blew_up < 300, (switched, capped, blew_up)


def test_runs_stay_the_python_integrators_bit_for_bit(fast):
    """Each integrator steps from its own state for 3000 steps: no difference, however small,
    could hide by compounding."""
    rng = random.Random(7)
    for model in MODELS:
        y = (0.0, math.pi / 2, 0.0, 0.0, 0.0, 0.0)
        states = [y, y]
        contact = [False, False]
        switches = 0
        for k in range(3000):
            tau = (rng.uniform(-15, 25), rng.uniform(-15, 25))
            feed = (0.1, -0.2, 0.05, 0.3, 1.0, -2.0) if k % 3 else None
            motion = (-50.0, 5.0, 3.0, -40.0, -4.0, 0.5, 0.2, -3.0) + states[0][:4] if k % 2 else None
            h = rng.choice([1e-3, 5e-3])
            fed = integrator.fold(tau[0], tau[1], feed, motion, model.wall.normal)
            guard = k % 5 == 0
            for j, advance in enumerate((integrator.advance_folded, fast)):
                g = integrator.port_guard_dynamics(model, states[j], tau[0], tau[1], h, SUBSTEP) if guard else None
                states[j], c = advance(model, states[j], contact[j], fed, h, SUBSTEP, g)
                switches += j == 0 and c != contact[0]
                contact[j] = c
            assert states[0] == states[1] and contact[0] == contact[1], k
        assert switches > 10


def test_substep_count_and_non_finite_states_as_in_python(fast):
    model = MODELS[0]
    y = (0.1, 1.4, 0.5, -0.5, 0.0, 0.0)
    for h, max_substep in ((1e-3, 1e-3), (1e-3, 3e-4), (1e-3 * (1 + 1e-12), 2.5e-4), (2e-2, 1.0)):
        py, c = both(fast, model, y, False, (1.0, 2.0), None, None, h, False, max_substep)
        assert same(py, c), (h, max_substep)
    # a NaN torque: both integrate to NaN (the slave reports it), neither raises
    (py_y, _, _), (c_y, _, _) = both(fast, model, y, False, (math.nan, 0.0), None, None, 1e-3, False)
    assert all(math.isnan(v) for v in py_y[2:4]) and all(math.isnan(v) for v in c_y[2:4])


def test_a_library_that_is_not_one_is_an_error_and_none_is_none(tmp_path):
    assert compiled.load(tmp_path) is None
    (tmp_path / compiled.LIBRARY).write_bytes(b"not an ELF file")
    with pytest.raises(OSError):
        compiled.load(tmp_path)
