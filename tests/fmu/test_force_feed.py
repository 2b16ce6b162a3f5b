"""The force coupling: the controller's d tau / d f_e (fe_gain) and the f_e it is taken at
(fe_ref), applied by ArmWall inside its substeps as tau + K (f_e(t) - f_ref). Its guarantee:
the plant applies Eq. (14) for the contact force of each instant, exactly, because Eq. (14) is
affine in f_e (and RPIC's torque does not depend on f_e at all)."""
import math

import numpy as np
import pytest
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave

from controller import law
from controller.impedance import force_gain, kinematics, scaled_model_estimate
from controller.params import ControllerParams
from orchestrator.master.simulator import Simulator
from orchestrator.runs import analysis
from orchestrator.runs.scenario import Scenario
from plant import integrator
from plant.params import ArmParams, WallParams

POSES = [((0.1, 1.2), (0.3, -0.2)), ((-0.4, 2.0), (-1.0, 0.5)), ((0.0, math.pi / 2), (0.0, 0.0))]


@pytest.mark.parametrize("mode,scale", [(0, 1.0), (1, 1.0), (1, 1.8), (2, 1.0)])
@pytest.mark.parametrize("q,qd", POSES)
def test_eq14_is_affine_in_fe_with_the_gain_as_slope(mode, scale, q, qd):
    cp = ControllerParams(mode=mode, mass_scale=scale, fe_feedthrough=True)
    rng = np.random.default_rng(3)
    s = (0.45, 0.52, 0.01)
    ref = tuple(rng.normal(0, 5, 2))
    o = law.evaluate(cp, q, qd, ref, s)
    K = np.array(o.fe_gain).reshape(2, 2)
    if mode == 2:
        assert not K.any()
    for _ in range(5):
        fe = tuple(rng.normal(0, 20, 2))
        tau = np.array(law.evaluate(cp, q, qd, fe, s).tau)
        np.testing.assert_allclose(tau, np.array(o.tau) + K @ (np.array(fe) - ref), rtol=1e-12, atol=1e-12)
    off = law.evaluate(ControllerParams(mode=mode, mass_scale=scale), q, qd, ref, s)
    assert off.fe_gain == (0.0, 0.0, 0.0, 0.0) and off.tau == o.tau


def test_gain_formula():
    cp = ControllerParams()
    kin = kinematics(cp.model, (0.2, 1.1), (0.1, 0.2))
    m_hat, _ = scaled_model_estimate(cp.estimate, kin.q, kin.qd)
    J, M = np.array(kin.J).reshape(2, 2), np.array(m_hat).reshape(2, 2)
    np.testing.assert_allclose(np.array(force_gain(m_hat, kin, 2.0)).reshape(2, 2),
                               M @ np.linalg.inv(J) / 2.0 - J.T, rtol=1e-13)


def test_controller_fmu_serves_the_gain_and_the_force_it_was_taken_at(fmu_dir):
    sim = Simulator(fmu_dir / "ImpedanceController.fmu", "controller")
    sim.instantiate(0.0)
    try:
        sim.set_parameters({"fe_feedthrough": 1})
        sim.enter_initialization_mode()
        sim.exit_initialization_mode()
        u = {"q[1]": 0.1, "q[2]": 1.2, "qd[1]": 0.3, "qd[2]": -0.2, "fe[1]": -3.0, "fe[2]": 0.5}
        for n, v in u.items():
            sim.inputs[sim.input_index[n]] = v
        sim.write_inputs()
        sim.read_outputs()
        out = {n: sim.outputs[i] for n, i in sim.output_index.items()}
        want = law.evaluate(ControllerParams(fe_feedthrough=True), (0.1, 1.2), (0.3, -0.2), (-3.0, 0.5),
                            (out["x_d[1]"], out["x_d[2]"], out["S"]))
        assert [out[f"fe_gain[{i}]"] for i in (1, 2, 3, 4)] == list(want.fe_gain)
        assert (out["fe_ref[1]"], out["fe_ref[2]"]) == (-3.0, 0.5)
    finally:
        sim.close()


@pytest.fixture(scope="module")
def armwall(fmu_dir, tmp_path_factory):
    path = str(fmu_dir / "ArmWall.fmu")
    md = read_model_description(path)
    return md, extract(path, unzipdir=str(tmp_path_factory.mktemp("armwall_feed")))


OUT = ["q[1]", "q[2]", "qd[1]", "qd[2]", "qdd[1]", "qdd[2]", "actuator_work", "wall_work", "fe[1]", "fe[2]"]
FEED = [f"fe_gain[{i}]" for i in (1, 2, 3, 4)] + ["fe_ref[1]", "fe_ref[2]"]


MOTION = [f"{v}_gain[{i}]" for v in ("q", "qd") for i in (1, 2, 3, 4)] + [f"{v}_ref[{i}]" for v in ("q", "qd")
                                                                            for i in (1, 2)]


@pytest.mark.parametrize("with_motion", [False, True], ids=["force", "force+motion"])
def test_plant_applies_the_fed_torque_inside_its_substeps_on_random_sequences(armwall, with_motion):
    """Random torques, gains and references at random steps, the arm driven into the wall: the
    FMU's state, work integrals and qdd are the pure integrator's with that Feed (and Motion),
    bit for bit; and the acceleration at each step's end is the one under tau + K (f_e(t) - f_ref)
    (+ Kq (q - q_ref) + Kqd (qd - qd_ref))."""
    md, folder = armwall
    vr = {v.name: v.valueReference for v in md.modelVariables}
    rng = np.random.default_rng(11 + with_motion)
    fmu = FMU2Slave(guid=md.guid, unzipDirectory=folder, modelIdentifier=md.coSimulation.modelIdentifier,
                    instanceName="feed")
    fmu.instantiate()
    model = integrator.PlantModel(ArmParams(), WallParams())
    y, t, touched = (0.0, math.pi / 2, 0.0, 0.0, 0.0, 0.0), 0.0, 0
    contact = integrator.switching_value(model, y) > 0.0
    names = [vr["tau[1]"], vr["tau[2]"]] + [vr[n] for n in FEED + (MOTION if with_motion else [])]
    try:
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        fmu.exitInitializationMode()
        for k in range(200):
            tau = (float(rng.normal(2.0, 1.0)), float(rng.normal(-1.0, 1.0)))  # pushes towards the wall
            feed = integrator.Feed(*map(float, rng.normal(0, 0.3, 4)), *map(float, rng.normal(0, 5, 2)))
            motion = (integrator.Motion(*map(float, rng.normal(0, 0.5, 8)), *(v + float(rng.normal(0, 0.05))
                                                                            for v in y[:4]))
                      if with_motion else None)
            h = float(rng.uniform(1e-3, 3e-2))
            fmu.setReal(names, [*tau, *feed, *(motion or ())])
            fmu.doStep(currentCommunicationPoint=t, communicationStepSize=h)
            t += h
            y, contact = integrator.advance(model, y, contact, tau[0], tau[1], h, 2.5e-4, None, feed, motion)
            base1, base2, kf, km = integrator.fold(tau[0], tau[1], feed, motion, model.wall.normal)
            d = integrator.derivatives(model.coefficients, y, contact, base1, base2, None, kf, km)
            got = dict(zip(OUT, fmu.getReal([vr[n] for n in OUT])))
            assert [got[n] for n in ("q[1]", "q[2]", "qd[1]", "qd[2]")] == list(y[:4]), k
            assert (got["actuator_work"], got["wall_work"], got["qdd[1]"], got["qdd[2]"]) == (y[4], y[5], d[2], d[3])
            df = np.array([got["fe[1]"] - feed.r1, got["fe[2]"] - feed.r2])
            eff = np.array(tau) + np.array(feed[:4]).reshape(2, 2) @ df
            if motion:
                eff += np.array(motion[:4]).reshape(2, 2) @ (np.array(y[:2]) - motion[8:10])
                eff += np.array(motion[4:8]).reshape(2, 2) @ (np.array(y[2:4]) - motion[10:12])
            plain = integrator.derivatives(model.coefficients, y, contact, float(eff[0]), float(eff[1]))
            assert plain[2:4] == pytest.approx(d[2:4], rel=1e-9, abs=1e-9)
            touched += contact
            if abs(y[2]) + abs(y[3]) > 50:  # keep the arm in a sane range
                break
        assert touched > 10
        fmu.terminate()
    finally:
        fmu.freeInstance()


def test_zero_gains_are_bit_for_bit_no_feed(run):
    a = run(Scenario(stop=1.5, step=5e-3))
    b = run(Scenario(stop=1.5, step=5e-3, case="rpic", coupling="force"))  # RPIC's gain is 0
    c = run(Scenario(stop=1.5, step=5e-3, case="rpic"))
    for n in c.columns:
        np.testing.assert_array_equal(b[n], c[n], err_msg=n)
    assert a.completed


@pytest.mark.parametrize("algorithm,step", [("gauss-seidel", 2e-2), ("jacobi", 5e-3)])
def test_force_coupling_keeps_pic_passive_at_every_grid_phase(run, algorithm, step):
    """PIC, exact model, 8 s at the 8 grid phases: passive with the force coupling at 20 ms with
    Gauss-Seidel and 5 ms with Jacobi (whose one-step-old q and qd the feed does not correct),
    where plain coupling is not (the impact's held force feedback)."""
    for j in range(8):
        r = run(Scenario(step=step, phase=j / 8, algorithm=algorithm, coupling="force"))
        s = analysis.summarize(r)
        assert s.passive, (j, s.max_R, s.min_S)
    plain = [analysis.summarize(run(Scenario(step=step, phase=j / 8, algorithm=algorithm))) for j in range(8)]
    assert not any(s.passive for s in plain)


# -- the impedance coupling: the force feed and the law's first-order response to the motion ---
@pytest.mark.parametrize("mode", [1, 2])
def test_motion_gains_are_the_laws_derivatives_at_rest_at_the_centre(mode):
    """At qd = 0 with x = x_d and no contact force, the terms the gains leave out (Coriolis, Jdot,
    the pose dependence of M_hat and J) vanish: the gains are d tau / d q and d tau / d qd."""
    cp = ControllerParams(mode=mode, motion_feedthrough=True)
    q, qd = (0.2, 1.3), (0.0, 0.0)
    x = kinematics(cp.model, q, qd).x
    s = (x[0], x[1], 0.01)
    o = law.evaluate(cp, q, qd, (0.0, 0.0), s)
    fd = np.zeros((2, 4))
    for j in range(4):
        u = np.array([*q, *qd])
        du = np.zeros(4)
        du[j] = 1e-6
        tp = law.evaluate(cp, tuple((u + du)[:2]), tuple((u + du)[2:]), (0.0, 0.0), s).tau
        tm = law.evaluate(cp, tuple((u - du)[:2]), tuple((u - du)[2:]), (0.0, 0.0), s).tau
        fd[:, j] = (np.array(tp) - np.array(tm)) / 2e-6
    g = np.array(o.motion_gain)
    np.testing.assert_allclose(g[:4].reshape(2, 2), fd[:, :2], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(g[4:].reshape(2, 2), fd[:, 2:], rtol=1e-6, atol=1e-6)
    assert law.evaluate(ControllerParams(mode=mode), q, qd, (0.0, 0.0), s).motion_gain == (0.0,) * 8


@pytest.mark.parametrize("algorithm", ["gauss-seidel", "jacobi"])
@pytest.mark.parametrize("case", ["pic_exact", "rpic"])
def test_impedance_coupling_keeps_the_loop_passive_at_20_ms_at_every_grid_phase(run, algorithm, case):
    for j in range(8):
        s = analysis.summarize(run(Scenario(case=case, step=2e-2, phase=j / 8, algorithm=algorithm,
                                            coupling="impedance")))
        assert s.passive, (j, s.max_R, s.min_S)
