"""ImpedanceController's coupling tank (controller/tank.py): the controller's storage (the
impedance's spring, then S) pays for the energy the loop created beyond the allowance, as the
controller can tell it from its inputs and the plant's actuator_work."""
from __future__ import annotations

import numpy as np
import pytest

from controller import tank
from controller.impedance import kinematics
from controller.params import ControllerParams
from orchestrator.master.simulator import FmuError, Simulator
from orchestrator.runs import analysis
from orchestrator.runs.scenario import Scenario
from plant import arm


def open_controller(fmu_dir, **params):
    sim = Simulator(fmu_dir / "ImpedanceController.fmu", "controller")
    sim.instantiate(0.0)
    sim.set_parameters(params)
    sim.enter_initialization_mode()
    sim.exit_initialization_mode()
    return sim


def _set(sim, values):
    for n, v in values.items():
        sim.inputs[sim.input_index[n]] = v
    sim.write_inputs()
    sim.read_outputs()
    return {n: sim.outputs[i] for n, i in sim.output_index.items()}


def _random_inputs(rng, w):
    q = (rng.uniform(-0.5, 0.5), rng.uniform(0.6, 2.4))  # away from the singular poses
    return {"q[1]": q[0], "q[2]": q[1], "qd[1]": rng.normal(0, 0.5), "qd[2]": rng.normal(0, 0.5),
            "fe[1]": rng.normal(0, 2.0), "fe[2]": rng.normal(0, 2.0), "actuator_work": w}


@pytest.mark.parametrize("mode,scale", [(1, 1.0), (1, 1.8), (2, 1.0)])
def test_balance_after_payment_is_never_above_the_allowance_on_random_inputs(fmu_dir, mode, scale):
    """At every point, E + S - (E0 + S0) + (W - W0) - (KE_hat - KE_hat0) <= a (E0 + S0) from the
    outputs and inputs alone, for any sequence of inputs at any steps, while the tank holds
    anything; S never goes below 0 (the order of payment: test_the_spring_pays_first_...)."""
    rng = np.random.default_rng(20261214 + mode)
    cp = ControllerParams(mode=mode, mass_scale=scale, coupling_tank=True)
    est = cp.model if mode == 2 else cp.estimate
    sim = open_controller(fmu_dir, mode=mode, mass_scale=scale, coupling_tank=1)
    try:
        t, w = 0.0, 0.0
        first = _set(sim, _random_inputs(rng, w))
        u0 = {n: sim.inputs[sim.input_index[n]] for n in sim.input_index}
        ke = lambda u: arm.kinetic_energy(est, u["q[2]"], u["qd[1]"], u["qd[2]"])  # noqa: E731
        energy = lambda o, u: (o["E"] if mode == 1 else  # noqa: E731
                               ke(u) + o["E"] - 0.5 * cp.md * (kinematics(cp.model, (u["q[1]"], u["q[2]"]),
                                                                         (u["qd[1]"], u["qd[2]"])).xdot[0] ** 2
                                                                + kinematics(cp.model, (u["q[1]"], u["q[2]"]),
                                                                             (u["qd[1]"], u["qd[2]"])).xdot[1] ** 2))
        e0s0 = energy(first, u0) + first["S"]
        origin = e0s0 - ke(u0)
        S_before, paid = first["S"], 0
        for _ in range(300):
            h = float(rng.uniform(1e-4, 3e-2))
            sim.do_step(t, h)
            t += h
            w += float(rng.normal(0.0, 2e-3))  # any work the plant may report
            u = _random_inputs(rng, w)
            o = _set(sim, u)
            R_hat = energy(o, u) + o["S"] - origin + (w - u0["actuator_work"]) - ke(u)
            assert o["S"] >= 0.0 and o["S"] <= S_before + 1e-15 + h * 1e3  # pays at most what it holds
            if o["S"] > 0.0:  # the tank had enough: nothing created beyond the allowance is left unpaid
                assert R_hat <= cp.tank_allowance * e0s0 + 1e-12 * max(1.0, abs(w)), R_hat
            paid = max(paid, int(o["S"] < S_before))
            S_before = o["S"]
        assert paid
    finally:
        sim.close()


def test_tank_off_ignores_actuator_work_bit_for_bit(fmu_dir):
    rng = np.random.default_rng(7)
    a, b = open_controller(fmu_dir), open_controller(fmu_dir)
    try:
        t = 0.0
        for _ in range(100):
            u = _random_inputs(rng, 0.0)
            oa = _set(a, u)
            ob = _set(b, {**u, "actuator_work": float(rng.normal(0, 10.0))})
            assert oa == ob
            h = float(rng.uniform(1e-4, 1e-2))
            a.do_step(t, h)
            b.do_step(t, h)
            t += h
    finally:
        a.close()
        b.close()


@pytest.mark.parametrize("mode,scale", [(0, 1.8), (1, 1.0), (1, 1.8), (2, 1.0)])
def test_the_estimate_the_slave_shares_gives_the_same_doubles(mode, scale):
    """The slave computes M_hat once (law.model_estimate) for the tank's KE_hat and the law: the
    balance and every output are what each computes on its own, bit for bit."""
    from controller import law
    rng = np.random.default_rng(5 + mode)
    cp = ControllerParams(mode=mode, mass_scale=scale, coupling_tank=True)
    for _ in range(200):
        u = _random_inputs(rng, float(rng.normal(0, 0.01)))
        kin = kinematics(cp.model, (u["q[1]"], u["q[2]"]), (u["qd[1]"], u["qd[2]"]))
        s = (kin.x[0] + rng.normal(0, 0.05), kin.x[1] + rng.normal(0, 0.05), abs(rng.normal(0, 0.01)))
        o = tank.origin(cp, kin, (s[0], s[1]), s[2], 0.0)
        est = law.model_estimate(cp, kin)
        assert (est is None) == (mode == 2)
        assert (tank.created_energy(cp, kin, (s[0], s[1]), s[2], u["actuator_work"], o, est and est[0])
                == tank.created_energy(cp, kin, (s[0], s[1]), s[2], u["actuator_work"], o))
        fe = (u["fe[1]"], u["fe[2]"])
        assert law.evaluate_motion(cp, kin, fe, s, est) == law.evaluate_motion(cp, kin, fe, s)


def test_an_actuator_work_that_overflows_the_balance_is_fmi2error_naming_it(fmu_dir):
    """Finite inputs whose balance is not (W - W0 overflows): the read is fmi2Error with a message
    naming actuator_work and its value, and the instance refuses to step on."""
    sim = open_controller(fmu_dir, coupling_tank=1)
    try:
        _set(sim, {"actuator_work": -1.7e308})  # W0, fixed by the first step
        sim.do_step(0.0, 1e-3)
        with pytest.raises(FmuError) as e:
            _set(sim, {"actuator_work": 1.7e308})
        assert e.value.status == 3 and "actuator_work = 1.7e+308 J makes the balance non-finite" in str(e.value)
        with pytest.raises(FmuError) as e:
            sim.do_step(1e-3, 1e-3)
        assert e.value.status == 3
    finally:
        sim.close()


# coupling_tank = 2 or -1 at initialization: tests/fmu/test_fmus.py, with every bad parameter


def test_pure_payment():
    assert tank.paid(0.02, -1.0) == 0.02 and tank.paid(0.02, 0.005) == pytest.approx(0.015)
    assert tank.paid(0.02, 0.5) == 0.0


def test_the_spring_pays_first_then_S_and_nothing_within_the_allowance():
    cp = ControllerParams(kd=25.0, tank_allowance=0.04)
    o = tank.TankOrigin(energy=0.02, work=0.0, kinetic=0.0)
    x, s = (0.6, 0.1), (0.5, 0.1, 0.01)  # spring 1/2 25 0.1^2 = 0.125 J
    assert tank.pay(cp, x, s, 0.04 * 0.02, o) == (s, 0.0)  # within the allowance: nothing paid
    assert tank.pay(cp, x, s, float("nan"), o) == (s, 0.0)
    (xd0, xd1, S), owed = tank.pay(cp, x, s, 0.0008 + 0.1, o)  # 0.1 J of the spring's 0.125 J
    assert S == 0.01 and xd1 == 0.1 and 0.5 * 25.0 * (0.6 - xd0) ** 2 == pytest.approx(0.025)
    assert 0.5 < xd0 < 0.6 and owed == pytest.approx(0.1)  # towards x, along x - x_d; the tank owes it
    after, owed = tank.pay(cp, x, s, 0.0008 + 0.125 + 0.004, o, 0.001)
    assert after == pytest.approx((0.6, 0.1, 0.006)) and owed == pytest.approx(0.001 + 0.129)
    after, owed = tank.pay(cp, x, s, 1.0, o)
    assert after == (0.6, 0.1, 0.0) and owed == pytest.approx(0.125 + 0.01)  # all of it, never below 0


def test_what_the_tank_paid_it_gives_back_into_the_spring_up_to_the_allowance():
    cp = ControllerParams(kd=25.0, tank_allowance=0.04)
    o = tank.TankOrigin(energy=0.02, work=0.0, kinetic=0.0)  # the allowance: 0.0008 J
    x, s = (0.6, 0.1), (0.5, 0.1, 0.01)  # spring 0.125 J
    spring = lambda st: 0.5 * 25.0 * ((x[0] - st[0]) ** 2 + (x[1] - st[1]) ** 2)  # noqa: E731
    assert tank.pay(cp, x, s, 0.0, o, 0.0) == (s, 0.0)  # below the allowance, nothing owed: nothing
    back, owed = tank.pay(cp, x, s, 0.0003, o, 0.002)  # room for 0.0005 J of the 0.002 J owed
    assert owed == pytest.approx(0.0015) and spring(back) == pytest.approx(0.125 + 0.0005)
    assert back[0] < 0.5 and back[1] == 0.1 and back[2] == 0.01  # away from x, along x - x_d; S as it was
    back, owed = tank.pay(cp, x, s, 0.0003, o, 0.0002)  # all it owes
    assert owed == 0.0 and spring(back) == pytest.approx(0.125 + 0.0002)
    assert tank.pay(cp, x, (0.6, 0.1, 0.01), 0.0, o, 0.002) == ((0.6, 0.1, 0.01), 0.002)  # no spring to fill
    assert tank.pay(cp, x, s, float("nan"), o, 0.002) == (s, 0.002)


def test_the_tank_neither_makes_nor_loses_energy_it_only_moves_it():
    """On random balances: what the storage (spring + S) loses the tank owes, what the tank gives
    back the storage gains, owed never goes below 0, and the balance after a give-back is at
    most the allowance."""
    rng = np.random.default_rng(11)
    cp = ControllerParams(kd=25.0, tank_allowance=0.04)
    o = tank.TankOrigin(energy=0.02, work=0.0, kinetic=0.0)
    allowance = 0.04 * 0.02
    s, owed, gave_back, paid = (0.5, 0.1, 0.01), 0.0, 0, 0
    for _ in range(2000):
        x = (0.6 + rng.normal(0, 0.02), 0.1 + rng.normal(0, 0.02))
        created = allowance + rng.normal(0, 0.003)
        storage = lambda st: 0.5 * cp.kd * ((x[0] - st[0]) ** 2 + (x[1] - st[1]) ** 2) + st[2]  # noqa: E731
        after, owed_after = tank.pay(cp, x, s, created, o, owed)
        assert owed_after >= 0.0 and after[2] >= 0.0
        assert storage(after) - storage(s) == pytest.approx(owed - owed_after, abs=1e-15)
        if owed_after < owed:
            gave_back += 1
            assert created + (storage(after) - storage(s)) <= allowance * (1 + 1e-12)
        paid += owed_after > owed
        s, owed = after, owed_after
    assert gave_back > 100 and paid > 100


@pytest.mark.parametrize("case", ["pic_exact", "rpic"])
@pytest.mark.parametrize("step,phase", [(2e-3, 0.0), (7.3e-3, 0.4), (2e-2, 0.85)])
def test_closed_loop_R_stays_within_the_allowance_with_gauss_seidel(run, case, step, phase):
    """With the exact model and Gauss-Seidel, the controller's balance is R itself (to the plant's
    integration error): R <= a (E0 + S0) at every communication point where the tank still holds
    energy, at any step, and S never empties here (the spring pays first)."""
    r = run(Scenario(case=case, coupling="tank", step=step, phase=phase, stop=3.0))
    s = analysis.series(r)
    assert r.completed and np.all(r["S"] >= 0.0)
    holding = r["S"] > 0.0
    assert holding[:10].all()
    bound = 0.04 * (s.E[0] + r["S"][0])
    assert holding.all() and np.nanmax(s.R) <= bound + 1e-9
    if case == "pic_exact" and step > 5e-3:  # plain coupling creates 1.4 mJ and more here: the tank pays
        assert np.nanmax(s.R) == pytest.approx(bound, rel=1e-6)


@pytest.mark.parametrize("step,phase", [(7.3e-3, 0.4), (2e-2, 0.85)])
def test_tank_debt_is_what_the_tank_owes(run, step, phase):
    """The output tank_debt: 0 with the tank off; with it, never negative, and positive only
    where the balance sits at the allowance (a tank that owes has paid down to it or given back
    up to it: with the exact model and Gauss-Seidel R_hat is R, so R is the allowance there);
    it falls where the tank gives back."""
    zoh = run(Scenario(case="pic_exact", step=step, phase=phase, stop=3.0))
    assert not np.any(zoh["tank_debt"])
    r = run(Scenario(case="pic_exact", coupling="tank", step=step, phase=phase, stop=3.0))
    s, debt = analysis.series(r), r["tank_debt"]
    bound = 0.04 * (s.E[0] + r["S"][0])
    assert r.completed and np.all(debt >= 0.0) and debt.max() > 1e-3
    owing = debt > 0.0
    assert np.abs(s.R[owing] - bound).max() < 1e-9
    assert np.any(np.diff(debt) < 0.0)


@pytest.mark.parametrize("case,algorithm,bound", [("pic_exact", "jacobi", 0.05), ("pic_mass1.8", "jacobi", 0.3),
                                                  ("pic_mass1.8", "gauss-seidel", 0.15)])
def test_no_blow_up_at_20_ms_where_plain_coupling_blows_up(run, case, algorithm, bound):
    """Paying from the spring keeps the loop bounded at 20 ms even where R_hat is not R (model
    error) or a step late (Jacobi): max E stays within ``bound`` J (E0 + S0 = 0.02 J), where zoh
    reaches joules in the same run."""
    def max_E(coupling):
        r = run(Scenario(case=case, algorithm=algorithm, coupling=coupling, step=2e-2, phase=0.375))
        return r.completed, float(np.nanmax(analysis.series(r).E))

    completed, tank_E = max_E("tank")
    assert completed and tank_E < bound, tank_E
    assert max_E("zoh")[1] > 1.0


@pytest.mark.parametrize("phase", [0.0, 0.5])
def test_at_1_ms_with_jacobi_what_the_tank_paid_at_the_impact_it_gives_back(run, phase):
    """Under Jacobi at 1 ms the impact creates energy the tank pays from the spring (x_d moves),
    and the loop dissipates more than that afterwards: the tank gives it back, so the final
    force is plain coupling's within 1 % (it was 1.2 % lower in phase 0 and 2.2 % in the worst
    phase while the tank kept what it paid)."""
    z, t = (run(Scenario(case="pic_exact", algorithm="jacobi", step=1e-3, phase=phase, coupling=c))
            for c in ("zoh", "tank"))
    assert z.completed and t.completed
    moved = np.max(np.abs(t["x_d[1]"] - z["x_d[1]"]))
    assert moved > 1e-5  # the tank paid: the centre left plain coupling's path
    # and gave back: all of it in phase 0, two thirds in phase 1/2, where it still owes 0.25 mJ at 8 s
    assert t["tank_debt"].max() > 1e-5 and t["tank_debt"][-1] < 0.5 * t["tank_debt"].max()
    final = lambda r: float(np.hypot(r["fe[1]"][-1], r["fe[2]"][-1]))  # noqa: E731
    assert final(t) == pytest.approx(final(z), rel=0.01)
