"""PassivityLayer (issue 11, item 2): the pure law of controller/passivity_layer.py and the FMU
the project's builder makes of it, driven by fmpy's FMU2Slave.

Guarantees: beta >= 0 always, so tau . qd <= tau_in . qd at every point (the layer has no
energy of its own to give); with no excess the torque passes bit for bit; generated_energy and
dissipated_energy are exactly a hand computation's on a seeded random sequence at random h; a
non-finite parameter is an fmi2Error naming it (bad inputs and out-of-range parameters: in
test_fmus.py with the other FMUs'); the three FMUs close the loop with exactly the contract's
connections, in a process where the project is not importable.
"""
import os
import random
import struct
import subprocess
import sys
import textwrap

import pytest
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave

from controller import passivity_layer as layer
from controller.passivity_layer import LAYER_PARAMETERS, LayerParams, LayerState
from isolation import BLOCKER, fmpy_loader
from orchestrator.master.simulator import FmuError, Simulator

INPUTS = ["tau_in[1]", "tau_in[2]", "qd[1]", "qd[2]", "actuator_work"]
OUTPUTS = ["tau[1]", "tau[2]", "generated_energy", "dissipated_energy"]


def bits(x: float) -> bytes:
    return struct.pack("<d", x)


def dot(a, b) -> float:
    return a[0] * b[0] + a[1] * b[1]


# ---- the pure law -------------------------------------------------------------------------------
def random_point(rng: random.Random):
    scale = 10.0 ** rng.uniform(-8, 3)
    tau_in = (rng.uniform(-1, 1) * scale, rng.uniform(-1, 1) * scale)
    qd = tuple(rng.choice([0.0, -0.0, 1e-160, rng.uniform(-1, 1) * 10.0 ** rng.uniform(-8, 2)]) for _ in range(2))
    return tau_in, qd


def test_beta_is_never_negative_and_the_layer_gives_no_energy_of_its_own():
    rng = random.Random(11)
    for _ in range(20000):
        tau_in, qd = random_point(rng)
        excess = rng.choice([0.0, -1.0, 1e-300, rng.uniform(-1, 1) * 10.0 ** rng.uniform(-12, 2)])
        h = rng.choice([0.0, 1e-6, 1e-3, rng.uniform(1e-5, 0.1)])
        ib = rng.choice([1e-6, 0.2, 1e3])
        beta = layer.damping(excess, qd, h, ib)
        assert beta >= 0.0 and (beta == 0.0) == (excess <= 0.0 or h == 0.0)
        if beta:
            assert beta <= ib / h
        state = LayerState(W0=0.0, A=-excess, D=0.0, h_ref=h)  # generated = excess, D = 0
        o = layer.outputs(LayerParams(ib), state, tau_in, qd, 0.0)
        assert o.beta == beta
        assert dot(o.tau, qd) <= dot(tau_in, qd)  # exactly, in floating point (rounding is monotone)
        after = layer.advance(state, tau_in, o.tau, qd, h if h else 1e-3)
        assert after.D >= state.D  # the layer only withholds


def test_no_excess_passes_the_torque_bit_for_bit():
    rng = random.Random(12)
    for _ in range(5000):
        tau_in, qd = random_point(rng)
        tau_in = (rng.choice([tau_in[0], -0.0]), tau_in[1])
        W = rng.uniform(-1, 1)
        A = W + rng.choice([0.0, 10.0 ** rng.uniform(-12, 1)])  # generated = W - A <= 0
        state = LayerState(W0=0.0, A=A, D=rng.uniform(0, 1), h_ref=rng.choice([0.0, 1e-3]))
        o = layer.outputs(LayerParams(), state, tau_in, qd, W)
        assert o.beta == 0.0 and list(map(bits, o.tau)) == list(map(bits, tau_in))
        assert layer.advance(state, tau_in, o.tau, qd, 1e-3).D == state.D
    # before the first step (h_ref = 0) nothing is known about the port: no damping at all
    o = layer.outputs(LayerParams(), LayerState(W0=0.0), (1.0, 2.0), (3.0, 4.0), 5.0)
    assert o.beta == 0.0 and o.tau == (1.0, 2.0) and o.generated_energy == 5.0


def test_beta_removes_the_excess_over_the_next_step_unless_bounded():
    qd, h = (0.3, -0.4), 1e-3  # |qd|^2 = 0.25
    ib = LAYER_PARAMETERS["inertia_bound"].default
    small = layer.damping(1e-6, qd, h, ib)
    assert small * dot(qd, qd) * h == pytest.approx(1e-6, rel=1e-15)
    assert layer.damping(1.0, qd, h, ib) == ib / h  # bounded: beta h <= inertia_bound
    assert layer.damping(1e-9, (0.0, 0.0), h, ib) == ib / h  # qd = 0: the bound (and tau = tau_in)
    assert layer.damping(1e-9, (1e-170, 0.0), h, ib) == ib / h  # h |qd|^2 underflows


@pytest.mark.parametrize("value", [0.0, -0.2, float("nan"), float("inf"), 1e4])
def test_a_bad_inertia_bound_is_refused_naming_it(value):
    with pytest.raises(ValueError, match="inertia_bound"):
        LayerParams(inertia_bound=value)


# ---- the FMU ------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def layer_fmu(fmu_dir, tmp_path_factory):
    path = fmu_dir / "PassivityLayer.fmu"
    md = read_model_description(str(path))
    return md, extract(str(path), unzipdir=str(tmp_path_factory.mktemp("layer")))


def hand_run(rng: random.Random, steps: int, ib: float):
    """A random sequence of (inputs, h) and what the contract says the outputs are, computed
    here from the definitions, independently of controller/passivity_layer.py."""
    W = rng.uniform(-1, 1)
    inputs0 = [rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-1, 1), rng.uniform(-1, 1), W]
    W0, A, D, h_last, h_ref = W, 0.0, 0.0, 0.0, 0.0
    seq = []
    for k in range(steps):
        tau_in = (rng.uniform(-2, 2), rng.uniform(-2, 2))
        qd = (0.0, 0.0) if k % 37 == 5 else (rng.uniform(-1, 1), rng.uniform(-1, 1))
        # the plant's work: what the samples say plus a random generation or dissipation
        W += dot(tau_in, qd) * h_last + rng.gauss(0.0, 1e-3)
        h = rng.uniform(1e-4, 1e-2)
        gen = (W - W0) - A
        X = gen - D
        # the damper's step: the longest so far (one shorter by rounding only is itself)
        if X <= 0 or h_ref == 0:
            beta = 0.0
        elif qd[0] * qd[0] + qd[1] * qd[1] == 0.0:
            beta = ib / h_ref
        else:
            beta = min(X / (h_ref * (qd[0] * qd[0] + qd[1] * qd[1])), ib / h_ref)
        tau = tau_in if beta == 0.0 else (tau_in[0] - beta * qd[0], tau_in[1] - beta * qd[1])
        seq.append(([*tau_in, *qd, W], h, [*tau, gen, D], X))
        A += (tau[0] * qd[0] + tau[1] * qd[1]) * h
        D += ((tau_in[0] - tau[0]) * qd[0] + (tau_in[1] - tau[1]) * qd[1]) * h
        h_last, h_ref = h, (h if h >= h_ref * (1 - 1e-9) else h_ref)
    return inputs0, seq


@pytest.mark.parametrize("fast, served", [(True, 0), (False, 0), (True, 1), (False, 1)],
                         ids=["fast", "no-fast-path", "fast-inputs-now", "no-fast-path-inputs-now"])
def test_bookkeeping_is_exact_on_a_random_sequence(layer_fmu, monkeypatch, fast, served):
    """The Gauss-Seidel order (inputs, then outputs); with served_torque = 1 the layer accounts
    the outputs of the inputs held at the step whatever was read: here a recorder also reads
    before each point's inputs are set, which served_torque = 0 would take for what the plant
    holds."""
    if not fast:
        monkeypatch.setenv("RPIC_FMU_FAST_PATH", "0")
    md, folder = layer_fmu
    vr = {v.name: v.valueReference for v in md.modelVariables}
    ins, outs = [vr[n] for n in INPUTS], [vr[n] for n in OUTPUTS]
    rng = random.Random(2026)
    ib = 0.05
    inputs0, seq = hand_run(rng, 400, ib)
    fmu = FMU2Slave(guid=md.guid, unzipDirectory=folder, modelIdentifier=md.coSimulation.modelIdentifier,
                    instanceName="layer-bookkeeping")
    fmu.instantiate()
    try:
        fmu.setReal([vr["inertia_bound"]], [ib])
        fmu.setInteger([vr["served_torque"]], [served])
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        fmu.setReal(ins, inputs0)
        fmu.exitInitializationMode()
        assert fmu.getReal(outs) == inputs0[:2] + [0.0, 0.0]  # W0 is the actuator_work held now
        t, regimes = 0.0, set()
        for u, h, expected, X in seq:
            if served:
                fmu.getReal(outs)  # a recorder's read of what the last step left
            fmu.setReal(ins, u)
            got = fmu.getReal(outs)
            assert got == expected, (t, got, expected)
            assert fmu.getReal(outs[::-1]) == expected[::-1]  # any order, read again: the same
            assert dot(got[:2], u[2:4]) <= dot(u[:2], u[2:4])
            if X <= 0:
                assert list(map(bits, got[:2])) == list(map(bits, u[:2]))
            regimes.add("none" if X <= 0 else "bounded" if got[0] != u[0] and X > ib * dot(u[2:4], u[2:4]) else "removed")
            fmu.doStep(currentCommunicationPoint=t, communicationStepSize=h)  # raises unless fmi2OK
            t += h
        assert regimes == {"none", "bounded", "removed"}
        fmu.terminate()
    finally:
        fmu.freeInstance()


def test_stepping_without_new_inputs_advances_the_sums(layer_fmu):
    """The layer is stateless between steps but for its sums: steps with the inputs held."""
    md, folder = layer_fmu
    vr = {v.name: v.valueReference for v in md.modelVariables}
    fmu = FMU2Slave(guid=md.guid, unzipDirectory=folder, modelIdentifier=md.coSimulation.modelIdentifier,
                    instanceName="layer-held")
    fmu.instantiate()
    try:
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        fmu.exitInitializationMode()
        fmu.setReal([vr[n] for n in INPUTS], [1.0, -1.0, -0.5, 0.25, 0.0])  # tau_in . qd = -0.75 W
        for k in range(4):  # inputs never set again: each read pairs W with the sums of its step's start
            fmu.doStep(currentCommunicationPoint=k * 1e-3, communicationStepSize=1e-3)
        tau1, tau2, gen, D = fmu.getReal([vr[n] for n in OUTPUTS])
        assert gen > 1.5e-3 and D > 0 and dot((tau1, tau2), (-0.5, 0.25)) < -0.75
        fmu.terminate()
    finally:
        fmu.freeInstance()


@pytest.mark.parametrize("fast", [True, False], ids=["fast", "no-fast-path"])
def test_a_short_step_does_not_lift_the_bound_over_the_steps_after_it(layer_fmu, monkeypatch, fast):
    """The damper's step was the last one: after a legal step of 1 ns (a master landing on an
    event) a 1 mJ excess gave tau[1] = -5e6 N.m for a torque in of 1, held over the 5 ms steps
    that follow, and blew the loop up (an outside battery, 2026-12-21). It is the longest step
    so far, so beta h stays within inertia_bound for every step no longer than one before; a
    step shorter by rounding only (a grid t0 + k h) is the step it is, as before."""
    if not fast:
        monkeypatch.setenv("RPIC_FMU_FAST_PATH", "0")
    md, folder = layer_fmu
    vr = {v.name: v.valueReference for v in md.modelVariables}
    ins, outs = [vr[n] for n in INPUTS], [vr[n] for n in OUTPUTS]
    fmu = FMU2Slave(guid=md.guid, unzipDirectory=folder, modelIdentifier=md.coSimulation.modelIdentifier,
                    instanceName="layer-short-step")
    fmu.instantiate()
    ib, h = LAYER_PARAMETERS["inertia_bound"].default, 5e-3
    try:
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        fmu.exitInitializationMode()
        t = 0.0

        def steps_then_beta(*dts: float) -> float:
            nonlocal t
            for dt in dts:
                fmu.setReal(ins, [1.0, 0.0, 0.2, 0.0, 0.2 * t])  # about the samples' work: no excess to speak of
                fmu.getReal(outs)
                fmu.doStep(currentCommunicationPoint=t, communicationStepSize=dt)
                t += dt
            fmu.setReal(ins, [1.0, 0.0, 0.2, 0.0, 0.2 * t + 1e-2])  # 10 mJ the samples do not account
            return (1.0 - fmu.getReal(outs)[0]) / 0.2

        assert steps_then_beta(h, h, 1e-9, 1e-12) == pytest.approx(ib / h, rel=1e-14)  # the bound at 5 ms
        rounded = h * (1 - 1e-12)
        assert steps_then_beta(rounded) == pytest.approx(ib / rounded, rel=1e-14)  # the grid's step, rounded
        fmu.terminate()
    finally:
        fmu.freeInstance()


def test_a_non_finite_inertia_bound_is_fmi2error_naming_it(fmu_dir):
    sim = Simulator(fmu_dir / "PassivityLayer.fmu", "layer")
    sim.instantiate(0.0)
    try:
        with pytest.raises(FmuError) as e:
            sim.set_parameters({"inertia_bound": float("nan")})
        assert e.value.status == 3 and "inertia_bound" in str(e.value)
        with pytest.raises(FmuError) as e:  # and the instance refuses to go on
            sim.enter_initialization_mode()
            sim.exit_initialization_mode()
            sim.do_step(0.0, 1e-3)
        assert e.value.status == 3 and "inertia_bound" in str(e.value)
    finally:
        sim.close()


def test_the_studys_bundle_carries_the_layer(fmu_dir):
    from orchestrator.study.task import FmuBundle

    names = [n for n, _ in FmuBundle.from_dir(fmu_dir).files]
    assert names == ["ArmWall.fmu", "ImpedanceController.fmu", "PassivityLayer.fmu"]


def test_the_three_fmus_close_the_loop_self_contained(fmu_dir, tmp_path):
    """Plant, controller and layer with the contract's connections and defaults, Gauss-Seidel at
    h = 1 ms, with plain fmpy in a process where the project is not importable: the layer keeps
    what the plant got within what the controller's samples account (W - W0 - sum tau_in . qd h),
    which the loop without it exceeds by 0.6 mJ over 4 s."""
    script = tmp_path / "loop.py"
    script.write_text(BLOCKER + fmpy_loader(fmu_dir, "controller") + textwrap.dedent("""
        p, pv = load("ArmWall"); c, cv = load("ImpedanceController"); l, lv = load("PassivityLayer")
        meas = ["q[1]", "q[2]", "qd[1]", "qd[2]", "fe[1]", "fe[2]", "actuator_work"]
        lin = [lv[n] for n in ("tau_in[1]", "tau_in[2]", "qd[1]", "qd[2]", "actuator_work")]
        def exchange():
            y = p.getReal([pv[n] for n in meas])
            c.setReal([cv[n] for n in meas[:6]], y[:6])
            tau_in = c.getReal([cv["tau[1]"], cv["tau[2]"]])
            l.setReal(lin, [tau_in[0], tau_in[1], y[2], y[3], y[6]])
            p.setReal([pv["tau[1]"], pv["tau[2]"]], l.getReal([lv["tau[1]"], lv["tau[2]"]]))
            return y, tau_in
        exchange()
        for f in (p, c, l):
            f.exitInitializationMode()
        h, sum_in = 1e-3, 0.0
        for k in range(4000):
            y, tau_in = exchange()
            sum_in += (tau_in[0] * y[2] + tau_in[1] * y[3]) * h
            for f in (p, c, l):
                f.doStep(k * h, h)
        y, _ = exchange()  # the layer's inputs at the stop time
        W, x1 = y[6], p.getReal([pv["x[1]"]])[0]
        gen, D = l.getReal([lv["generated_energy"], lv["dissipated_energy"]])
        print(W - sum_in, gen - D, D, x1)
        for f in (p, c, l):
            f.terminate()
    """))
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    out = subprocess.run([sys.executable, "-I", str(script)], capture_output=True, text=True, env=env,
                         cwd=tmp_path, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr
    excess, observed, D, x1 = map(float, out.stdout.split()[-4:])
    assert observed == pytest.approx(excess, rel=1e-9, abs=1e-12)  # the observer sees what the plant got
    assert abs(excess) < 1e-5 and D > 1e-4 and 0.5 < x1 < 0.56


@pytest.mark.parametrize("served_torque", [0, 2], ids=["last-read", "inputs-before"])
def test_bookkeeping_under_the_jacobi_order_pairs_work_and_samples_of_the_same_steps(layer_fmu, served_torque):
    """A Jacobi master reads every output before it sets any input: the layer then sees the
    actuator_work of the last step's start, and the plant holds the torque read before the new
    inputs came. The observer pairs that work with the sums of that start, and a step accounts
    the torque served with the velocity the step starts from (hand computation). With
    served_torque = 2 it accounts that torque whatever was read: here a recorder also reads after
    the inputs are set, which served_torque = 0 would take for what the plant holds."""
    md, folder = layer_fmu
    vr = {v.name: v.valueReference for v in md.modelVariables}
    ins, outs = [vr[n] for n in INPUTS], [vr[n] for n in OUTPUTS]
    rng = random.Random(77)
    ib = 0.05
    fmu = FMU2Slave(guid=md.guid, unzipDirectory=folder, modelIdentifier=md.coSimulation.modelIdentifier,
                    instanceName="layer-jacobi")
    fmu.instantiate()
    try:
        fmu.setReal([vr["inertia_bound"]], [ib])
        fmu.setInteger([vr["served_torque"]], [served_torque])
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        u = [rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-1, 1), rng.uniform(-1, 1), 0.3]
        fmu.setReal(ins, u)
        fmu.exitInitializationMode()
        W0, A, D, A_prev, D_prev, h_last, h_ref, t = u[4], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
        fmu.getReal(outs)  # at t0 the inputs were set before the read: tau = tau_in
        served, served_from = u[:2], u[:2]
        regimes = set()
        for k in range(300):
            h = rng.uniform(1e-4, 1e-2)
            if k:  # the read of a Jacobi point: inputs still those of the last step's start
                gen = (u[4] - W0) - A_prev
                X = gen - D_prev
                qq = u[2] * u[2] + u[3] * u[3]
                beta = 0.0 if X <= 0 or h_ref == 0 else (ib / h_ref if qq == 0 else min(X / (h_ref * qq), ib / h_ref))
                tau = u[:2] if beta == 0 else [u[0] - beta * u[2], u[1] - beta * u[3]]
                assert fmu.getReal(outs) == [*tau, gen, D_prev], k
                served, served_from = tau, u[:2]
                regimes.add(beta > 0)
            # then the new inputs: the plant's work grew by what it got, plus a random generation
            W = u[4] + dot(served, u[2:4]) * (h_last or 0.0) + rng.gauss(0.0, 1e-3)
            u = [rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-1, 1), rng.uniform(-1, 1), W]
            fmu.setReal(ins, u)
            if served_torque:
                fmu.getReal(outs)  # a recorder's read of the outputs for the new inputs
            fmu.doStep(currentCommunicationPoint=t, communicationStepSize=h)
            A_prev, D_prev = A, D
            A += (served[0] * u[2] + served[1] * u[3]) * h
            D += ((served_from[0] - served[0]) * u[2] + (served_from[1] - served[1]) * u[3]) * h
            h_last, h_ref, t = h, (h if h >= h_ref * (1 - 1e-9) else h_ref), t + h
        assert regimes == {True, False}
        fmu.terminate()
    finally:
        fmu.freeInstance()


def _started_layer(layer_fmu, name: str, served: int, inputs0: list):
    """A layer instance with ``served_torque = served`` through initialization with ``inputs0``:
    (the FMU2Slave, the value references of INPUTS, of OUTPUTS)."""
    md, folder = layer_fmu
    vr = {v.name: v.valueReference for v in md.modelVariables}
    ins, outs = [vr[n] for n in INPUTS], [vr[n] for n in OUTPUTS]
    fmu = FMU2Slave(guid=md.guid, unzipDirectory=folder, modelIdentifier=md.coSimulation.modelIdentifier,
                    instanceName=name)
    fmu.instantiate()
    try:
        fmu.setInteger([vr["served_torque"]], [served])
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        fmu.setReal(ins, inputs0)
        fmu.exitInitializationMode()
    except BaseException:
        fmu.freeInstance()
        raise
    return fmu, ins, outs


def _layer_trajectory(layer_fmu, served: int, order: str, recorder: bool) -> list:
    """What a master forwards from the layer over 200 random points read in ``order``, with or
    without a recorder that also reads the outputs after the step and after the inputs are set."""
    fmu, ins, outs = _started_layer(layer_fmu, "layer-reads", served, [1.0, 0.5, 0.2, -0.1, 0.0])
    try:
        rng, t, W, forwarded = random.Random(7), 0.0, 0.0, []
        for k in range(200):
            W += rng.uniform(-1e-3, 1e-2)  # the plant received more than the samples account, or less
            u = [rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-2, 2), rng.uniform(-2, 2), W]
            if order == "jacobi":
                forwarded.append(fmu.getReal(outs))
            fmu.setReal(ins, u)
            if order == "gauss-seidel":
                forwarded.append(fmu.getReal(outs))
            if recorder:
                fmu.getReal(outs)
            h = rng.choice([1e-3, 5e-3, 2e-2])
            fmu.doStep(currentCommunicationPoint=t, communicationStepSize=h)
            t += h
            if recorder:
                fmu.getReal(outs)
        fmu.terminate()
        return forwarded
    finally:
        fmu.freeInstance()


def test_served_torque_says_which_output_the_plant_holds_and_then_no_read_matters(layer_fmu):
    """served_torque = 0 follows the master's reads: right for a master that forwards what it read
    last, but a Jacobi master's recorder that reads again after the inputs are set changes the
    account. 1 (Gauss-Seidel) and 2 (Jacobi) give what 0 gives under that order, bit for bit,
    and no read changes them."""
    for order, served in (("gauss-seidel", 1), ("jacobi", 2)):
        plain = _layer_trajectory(layer_fmu, 0, order, recorder=False)
        assert len({tuple(r[:2]) for r in plain}) > 100 and any(r[3] > 0 for r in plain)  # the damper acted
        assert _layer_trajectory(layer_fmu, served, order, recorder=False) == plain, order
        assert _layer_trajectory(layer_fmu, served, order, recorder=True) == plain, order
    assert _layer_trajectory(layer_fmu, 0, "jacobi", recorder=True) != _layer_trajectory(layer_fmu, 0, "jacobi", False)


def _dissipated(layer_fmu, served: int, qds: list) -> list[float]:
    """dissipated_energy after each of the steps at the velocities ``qds`` (the controller's torque
    0, the plant's work always more than the samples account: the damper acts at every point)."""
    fmu, ins, outs = _started_layer(layer_fmu, "layer-dissipated", served, [0.0, 0.0, *qds[0], 0.0])
    try:
        D, W = [], 0.0
        for k, qd in enumerate(qds):
            W += 1e-3
            fmu.setReal(ins, [0.0, 0.0, *qd, W])
            fmu.doStep(currentCommunicationPoint=k * 1e-3, communicationStepSize=1e-3)
            D.append(fmu.getReal(outs)[3])
        fmu.terminate()
        return D
    finally:
        fmu.freeInstance()


def test_with_gauss_seidel_the_layer_only_dissipates_under_jacobi_a_reversal_gives_back(layer_fmu):
    """The damping -beta qd acts against the velocity it is computed from. With Gauss-Seidel that
    is the velocity the step starts from: D never decreases, at reversals too. Under Jacobi the
    plant holds it from a velocity a step newer: at a reversal D falls, by beta qd_k-1 . qd_k h."""
    rng = random.Random(11)
    qds = [(rng.choice([-1, 1]) * rng.uniform(0.1, 2), rng.uniform(-2, 2)) for _ in range(300)]
    gs = _dissipated(layer_fmu, 1, qds)
    assert all(b >= a for a, b in zip(gs, gs[1:])) and gs[-1] > 0
    jacobi = _dissipated(layer_fmu, 2, qds)
    falls = [k for k in range(1, len(jacobi)) if jacobi[k] < jacobi[k - 1]]
    reversals = {k for k in range(1, len(qds)) if dot(qds[k - 1], qds[k]) < 0}
    assert falls and set(falls) <= reversals | {k + 1 for k in reversals}, (falls, sorted(reversals))
