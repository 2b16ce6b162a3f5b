"""controller/passivity_layer.c (through controller/layer_kernel.py's CompiledKernel) is the
PythonKernel bit for bit, and the PythonKernel is controller/passivity_layer.py's law: on random
inputs, read fresh (Gauss-Seidel), stale (Jacobi: the inputs the last step started from) or not
at all before a step, at random steps, with the damper acting, capped and idle, and with inputs
so large that an output is not finite. Compiled as the FMU build compiles it
(fmus.build.compile_shipped_library)."""
from __future__ import annotations

import ctypes
import random

import pytest

from controller import layer_kernel as kernel
from controller import passivity_layer as layer
from controller.passivity_layer import LayerParams, LayerState
from fmus.build import compile_shipped_library
from fmus.native import compile_c_library


@pytest.fixture(scope="module")
def library(tmp_path_factory):
    folder = tmp_path_factory.mktemp("layer_kernel")
    if compile_shipped_library("PassivityLayer", folder) is None:
        pytest.skip("no working C compiler: the layer computes in Python")
    return folder


def buffers():
    return ((ctypes.c_double * 5)(), kernel.new_state(), (ctypes.c_double * 4)(), (ctypes.c_int * 1)(0))


def pair(library, params: LayerParams):
    """A Python and a compiled kernel on buffers of their own, configured and started."""
    py, fast = kernel.PythonKernel(*buffers()), kernel.load(library, *buffers())
    assert fast is not None
    for k in (py, fast):
        k.configure(params)
        k.start()
    return py, fast


def same(a, b) -> bool:
    """Every buffer equal byte for byte (NaN included)."""
    return all(bytes(x) == bytes(y) for x, y in zip((a.u, a.s, a.out, a.valid), (b.u, b.s, b.out, b.valid)))


@pytest.mark.parametrize("seed", range(6))
def test_the_compiled_kernel_is_the_python_kernel_bit_for_bit(library, seed):
    rng = random.Random(seed)
    py, fast = pair(library, LayerParams(rng.choice([0.2, 1.0, 0.01])))
    counts = {"stale": 0, "damped": 0, "capped": 0, "bad": 0, "steps": 0}
    work = 0.0
    for _ in range(6000):
        op = rng.random()
        if op < 0.4:  # new inputs: a torque, a velocity (sometimes zero), a work near the samples' account
            qd = [rng.choice([0.0, rng.gauss(0, 1)]), rng.gauss(0, 1)]
            work += rng.gauss(0, 0.01)
            values = [rng.gauss(0, 5), rng.gauss(0, 5), *qd, work]
            if rng.random() < 0.3:  # as a Jacobi master leaves them: those the last step started from
                values = py.s[kernel.S_U_AT_STEP:kernel.S_U_AT_STEP + 5]
            if rng.random() < 0.002:
                values[0] = values[2] = 1e308  # beta qd overflows
            for k in (py, fast):
                k.u[:] = values
                k.valid[0] = 0
        elif op < 0.7:
            stale = py.s[kernel.S_HAVE_STEP_INPUTS] and py.u[:] == py.s[kernel.S_U_AT_STEP:kernel.S_U_AT_STEP + 5]
            r = py.refresh()
            assert fast.refresh() == r
            counts["bad"] += r
            counts["stale"] += bool(stale) and not r
            if not r and py.out[0] != py.u[0]:
                counts["damped"] += 1
                h = py.s[kernel.S_H_REF]
                beta = (py.u[0] - py.out[0]) / py.u[2] if py.u[2] else (py.u[1] - py.out[1]) / py.u[3]
                counts["capped"] += abs(beta * h - py.params.inertia_bound) < 1e-9 * py.params.inertia_bound
        else:
            h = rng.choice([1e-3, 2e-2, rng.uniform(1e-4, 5e-2)])
            r = py.step(h)
            assert fast.step(h) == r
            counts["steps"] += not r
        assert same(py, fast), counts
    assert min(counts.values()) > 0, counts  # every branch was taken


def test_the_python_kernel_applies_the_law():
    """PythonKernel over a fresh and a stale read and a step is passivity_layer.outputs and
    .advance on the same numbers (its buffers are the slave's state, nothing more)."""
    k = kernel.PythonKernel(*buffers())
    params = LayerParams(0.3)
    k.configure(params)
    k.u[:] = [1.0, -2.0, 0.5, 0.25, 0.0]
    k.start()
    state = LayerState(W0=0.0)
    for values in ([1.0, -2.0, 0.5, 0.25, 0.01], [3.0, 1.0, -0.5, 0.75, 0.05], [3.0, 1.0, -0.5, 0.75, 0.05]):
        stale = values == k.s[kernel.S_U_AT_STEP:kernel.S_U_AT_STEP + 5] and state.h_ref > 0
        k.u[:] = values
        assert k.refresh() == 0
        o = layer.outputs(params, state, (values[0], values[1]), (values[2], values[3]), values[4], stale)
        assert k.out[:] == [*o.tau, o.generated_energy, o.dissipated_energy]
        assert k.step(2e-2) == 0
        state = layer.advance(state, (values[0], values[1]), o.tau, (values[2], values[3]), 2e-2)
        assert kernel.layer_state(k.s) == state
    assert state.D > 0  # the damper acted on the way


def test_a_library_that_is_not_the_kernel_is_an_error_and_none_is_none(tmp_path):
    assert kernel.load(tmp_path, *buffers()) is None
    (tmp_path / kernel.LIBRARY).write_bytes(b"not a library")
    with pytest.raises(OSError):
        kernel.load(tmp_path, *buffers())


def test_a_library_without_the_shims_entries_is_not_the_kernel(tmp_path):
    """One built from an older passivity_layer.c (the read and the step, not the entries the
    status shim calls): an OSError, so the FMU warns and computes in Python."""
    source = kernel.SOURCE.read_text()
    cut = source.index("/* The status shim's native fast path")
    older = tmp_path / "older.c"
    older.write_text(source[:cut])
    if compile_c_library(older, tmp_path / kernel.LIBRARY, flags=kernel.FLAGS) is None:
        pytest.skip("no working C compiler")
    with pytest.raises(OSError, match="rpic_layer_native"):
        kernel.load(tmp_path, *buffers())
