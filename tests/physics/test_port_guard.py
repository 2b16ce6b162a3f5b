"""ArmWall's port_guard on the pure integrator (plant/integrator.py, port_guard_dynamics): the
guard's power law at single states, the per-step guarantee G_k = W_k - h p_k <= 0 on random
torque sequences at random and at large steps, the energy balance, and the guard off as today.

G_k is the energy a sampled port generates: the plant receives W_k = integral of tau_k . qd dt
over the step while the controller's sample accounts h p_k with p_k = tau_k . qd(t_k)."""
import math

import numpy as np
import pytest

from plant import arm, integrator
from plant.params import ArmParams, WallParams

MODEL = integrator.PlantModel(ArmParams(), WallParams())
SUBSTEP = 2.5e-4


def energy_error(model, y):
    return arm.kinetic_energy(model.arm, y[1], y[2], y[3]) - y[4] + y[5]


def run(torques, steps, y0, model=MODEL, max_substep=SUBSTEP):
    """Step the guarded plant over the sequences; per step (G_k, scale, capped, y_end, contact)."""
    y, contact, out = y0, integrator.switching_value(model, y0) > 0.0, []
    for tau, h in zip(torques, steps):
        f = integrator.port_guard_dynamics(model, y, tau[0], tau[1], h, max_substep)
        y1, contact = integrator.advance(model, y, contact, tau[0], tau[1], h, max_substep, f)
        # round-off: the accounted energy's and the work integral's own (it is summed over the run)
        scale = h * (abs(tau[0] * y[2]) + abs(tau[1] * y[3])) + abs(y[4]) + abs(y1[4])
        out.append(((y1[4] - y[4]) - h * f.accounted_power, scale, f.capped[0], y1, contact))
        y = y1
    return out


def test_power_law_at_single_states():
    """tau_eff . qd = min(tau . qd, p) while the damping is below its cap, and never above
    tau . qd: the guard only removes energy."""
    rng = np.random.default_rng(3)
    k = MODEL.coefficients
    for _ in range(500):
        y0 = (*rng.uniform(-3, 3, 2), *rng.uniform(-2, 2, 2), 0.0, 0.0)
        tau = rng.normal(0.0, 2.0, 2)
        f = integrator.port_guard_dynamics(MODEL, y0, tau[0], tau[1], 0.02, SUBSTEP)
        assert f.accounted_power == tau[0] * y0[2] + tau[1] * y0[3]
        # at the step's start the guard applies no damping: exactly today's right-hand side
        assert integrator.derivatives(k, y0, False, tau[0], tau[1], f) == integrator.derivatives(k, y0, False, tau[0], tau[1])
        y = (*y0[:2], *rng.uniform(-2, 2, 2), 0.0, 0.0)
        for contact in (False, True):
            before = f.capped[0]
            d = integrator.derivatives(k, y, contact, tau[0], tau[1], f)
            plain = tau[0] * y[2] + tau[1] * y[3]
            assert d[4] <= plain + 1e-12 * abs(plain)
            if f.capped[0] == before:
                assert d[4] == pytest.approx(min(plain, f.accounted_power), rel=1e-12, abs=1e-12)
            # the dynamics see tau_eff: the state derivative is today's one under it
            beta = (plain - d[4]) / (y[2] ** 2 + y[3] ** 2)
            eff = integrator.derivatives(k, y, contact, tau[0] - beta * y[2], tau[1] - beta * y[3])
            assert d == pytest.approx(eff, rel=1e-9, abs=1e-9)
    at_rest = (0.1, 1.0, 0.0, 0.0, 0.0, 0.0)  # beta = 0 when qd = 0
    f = integrator.port_guard_dynamics(MODEL, (0.1, 1.0, 1.0, 1.0, 0.0, 0.0), -1.0, -1.0, 0.02, SUBSTEP)
    assert integrator.derivatives(k, at_rest, False, -1.0, -1.0, f) == integrator.derivatives(k, at_rest, False, -1.0, -1.0)


@pytest.mark.parametrize("h", [0.02, 0.05, "random"])
def test_no_step_generates_energy_on_random_torques(h):
    """Seeded random torques, held over several hundred steps: every step in which the damping
    stays below its cap keeps actuator_work(t_k+1) - actuator_work(t_k) <= h p_k to round-off;
    the steps that hit the cap are those where a braking torque's accounted energy is more than
    the motion can give back (p_k < 0, the arm comes to rest within the step)."""
    rng = np.random.default_rng(11)
    n = 300
    steps = rng.uniform(1e-3, 5e-2, n) if h == "random" else [h] * n
    torques = [rng.normal(0.0, 1.0, 2) for _ in range(n)]
    out = run(torques, steps, (0.3, 1.2, 1.5, -1.0, 0.0, 0.0))
    kept = [(g, s) for g, s, capped, _, _ in out if not capped]
    assert len(kept) > n // 3  # the guarantee is exercised on most steps, not vacuously
    for g, s in kept:
        assert g <= 1e-12 * s + 1e-15
    assert sum(g for g, _ in kept) < -1e-3  # ...and the guard did remove energy
    for g, s, capped, y, _ in out:
        assert all(map(math.isfinite, y))


def test_every_step_keeps_the_guarantee_when_the_torque_drives_the_motion():
    """Torques along the motion (p_k > 0, the arm kept away from rest): the cap is never hit and
    not a single step generates energy, through contact with the wall too, at 20 and 50 ms."""
    rng = np.random.default_rng(5)
    for h in (0.02, 0.05):
        y, contact, worst, touched = (0.0, math.pi / 2, -0.5, -0.5, 0.0, 0.0), False, -math.inf, False
        for _ in range(300):
            w = math.hypot(y[2], y[3])
            a, b = rng.uniform(0.05, 0.5), rng.normal(0.0, 0.3)
            tau = (a * y[2] / w - b * y[3] / w, a * y[3] / w + b * y[2] / w)
            f = integrator.port_guard_dynamics(MODEL, y, tau[0], tau[1], h, SUBSTEP)
            y1, contact = integrator.advance(MODEL, y, contact, tau[0], tau[1], h, SUBSTEP, f)
            assert f.capped[0] == 0
            g = (y1[4] - y[4]) - h * f.accounted_power
            assert g <= 1e-12 * (h * abs(f.accounted_power) + abs(y[4]) + abs(y1[4]))
            worst, touched, y = max(worst, g), touched or contact, y1
        assert touched and y[5] > 0.0  # the wall took energy: contact was part of the test


@pytest.mark.parametrize("h", [0.02, 0.05])
def test_energy_balance_stays_at_integration_error(h):
    """KE - KE(0) - actuator_work + wall_work: the effective torque is what the dynamics see,
    so the balance is integration error, and it shrinks with the substep."""
    rng = np.random.default_rng(7)
    torques = [rng.normal(0.0, 1.0, 2) for _ in range(200)]
    errors = []
    for ms in (SUBSTEP, SUBSTEP / 4):
        out = run(torques, [h] * len(torques), (0.3, 1.2, 1.5, -1.0, 0.0, 0.0), max_substep=ms)
        e0 = energy_error(MODEL, (0.3, 1.2, 1.5, -1.0, 0.0, 0.0))
        errors.append(max(abs(energy_error(MODEL, y) - e0) for _, _, _, y, _ in out))
    ke = max(arm.kinetic_energy(MODEL.arm, y[1], y[2], y[3]) for _, _, _, y, _ in out)
    assert errors[0] < 1e-5 * ke and errors[1] <= max(errors[0], 1e-11), errors


def test_contact_switches_follow_the_guarded_flow():
    """The located onset and release use the guarded right-hand side: a coarse substep agrees
    with a fine one (a switch located on the unguarded flow would not)."""
    def approach(max_substep):
        y, c = (0.0, math.pi / 2, 0.0, 0.0, 0.0, 0.0), False
        y = (0.0, math.pi / 2, -0.3, -0.6, 0.0, 0.0)
        for k in range(200):
            tau = (0.2, -0.4) if k < 120 else (-0.4, 0.6)
            f = integrator.port_guard_dynamics(MODEL, y, tau[0], tau[1], 5e-3, max_substep)
            y, c = integrator.advance(MODEL, y, c, tau[0], tau[1], 5e-3, max_substep, f)
        return y, c
    (coarse, _), (fine, _) = approach(1e-3), approach(1e-5)
    assert abs(fine[5]) > 1e-4  # the wall did work: contact happened
    assert max(abs(a - b) for a, b in zip(coarse, fine)) < 1e-5


def test_guard_off_is_todays_integrator():
    """advance's right-hand side defaults to derivatives: passing it explicitly is the same run."""
    rng = np.random.default_rng(2)
    y, c = (0.0, math.pi / 2, 0.0, 0.0, 0.0, 0.0), False
    y2, c2 = y, c
    for _ in range(100):
        tau = rng.normal(0.0, 1.0, 2)
        y, c = integrator.advance(MODEL, y, c, tau[0], tau[1], 0.02, SUBSTEP)
        y2, c2 = integrator.advance(MODEL, y2, c2, tau[0], tau[1], 0.02, SUBSTEP, None)
        assert y == y2 and c == c2
