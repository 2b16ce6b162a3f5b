"""Eq. (16) point by point along a closed-loop run, against the true dynamics.

Eq. (15) says that under Eq. (14) the arm obeys Md xdd + Dd xdot + Kd (x - x_d) = f_e + f_m, so
f_m = Md xdd + Dd xdot + Kd (x - x_d) - f_e with xdd = J qdd + Jdot qd of the true arm: a
definition of f_m that needs neither M_hat nor the inverse of anything, only the plant's
acceleration. Which acceleration matters:

- ArmWall's output qdd at t_k is the acceleration at the end of the step [t_(k-1), t_k] under
  the torque held during it, tau_(k-1) (at t0: under the torque set when initialization ended,
  tau_0);
- analysis.series evaluates Eq. (16) at t_k with the right-limit acceleration under tau_k, the
  torque the controller computed from the state at t_k (Gauss-Seidel), for which Eq. (15) holds
  exactly.

Eq. (1) is linear in tau, so the plant's recorded qdd moves to the torque tau_k by adding
M^-1 (tau_k - tau_(k-1)); with that, the residual of Eq. (3) must be the analysis's f_m at every
point. The cases have M_hat != M and C_hat != C (m_hat = 1.8 m), so the (C - C_hat) qd term of
Eq. (16) is in play (a sign error in it moves f_m by up to 5e-3 N here). M, C, J and Jdot come
from tests/independent.py; they are finite-difference accurate (C to about 1e-9 relative), so
f_m agrees to about 3e-9 N and the test asks for 1e-7 N.
"""
import numpy as np
import pytest

import independent as ref
from orchestrator.runs import analysis
from orchestrator.runs.scenario import Scenario
from plant.params import ArmParams

TOL = 1e-7  # N

ARM_NAMES = ("m1", "m2", "I1", "I2", "l1", "l2", "L1", "L2")
ASYM = {k: getattr(ref.ARMS["asymmetric"], k) for k in ARM_NAMES}


def oblique_scenario():
    """The asymmetric arm (plant and controller model alike) from q0 = (0, pi/2), an oblique
    wall 3 cm ahead of it with n = (-0.8, -0.6), m_hat = 1.8 m."""
    x0 = ref.end_effector(ref.ARMS["asymmetric"], (0.0, np.pi / 2))
    n = np.array([-0.8, -0.6])
    p = x0 - 0.03 * n
    plant = {**ASYM, "wall_point[1]": float(p[0]), "wall_point[2]": float(p[1]),
             "wall_normal[1]": -0.8, "wall_normal[2]": -0.6}
    return Scenario(case="pic_mass1.8", plant=plant, controller=dict(ASYM), stop=1.5)


SCENARIOS = {"table1-axis": Scenario(case="pic_mass1.8", stop=1.5), "asymmetric-oblique": oblique_scenario()}
each_scenario = pytest.mark.parametrize("name", list(SCENARIOS))


def truth(r):
    """Per point: M, C, J, Jdot of the true arm at the recorded state (independent references)."""
    p = ArmParams(**{k: r.parameters["plant"][k] for k in ARM_NAMES})
    q, qd = r.vector("q"), r.vector("qd")
    return p, [(ref.mass_matrix(p, q[k]), ref.coriolis_matrix(p, q[k], qd[k]), ref.jacobian(p, q[k]),
                ref.jacobian_dot(p, q[k], qd[k])) for k in range(len(r.time))]


@pytest.fixture(scope="module")
def recorded(run):
    out = {}
    for name, sc in SCENARIOS.items():
        r = run(sc)
        assert r.completed and np.hypot(*r.vector("fe").T).max() > 5.0  # through an impact
        out[name] = (r, *truth(r))
    return out


def held_torque(r):
    """tau_(k-1), the torque held over the step that ends at t_k (tau_0 at t0)."""
    tau = r.vector("tau")
    return np.vstack([tau[:1], tau[:-1]])


@each_scenario
def test_the_plants_qdd_is_the_acceleration_under_the_torque_of_the_last_step(recorded, name):
    r, _, mats = recorded[name]
    qd, qdd, fe, held = r.vector("qd"), r.vector("qdd"), r.vector("fe"), held_torque(r)
    tau = r.vector("tau")
    shift = 0.0
    for k, (M, C, J, _) in enumerate(mats):
        want = np.linalg.solve(M, held[k] + J.T @ fe[k] - C @ qd[k])
        np.testing.assert_allclose(qdd[k], want, rtol=0, atol=1e-7 * (1 + np.abs(want).max()))
        shift = max(shift, np.abs(np.linalg.solve(M, tau[k] - held[k])).max())
    assert shift > 1e-2  # and not the one under tau_k: the distinction is visible


@each_scenario
def test_f_m_is_the_residual_of_eq3_point_by_point(recorded, name):
    r, p, mats = recorded[name]
    c = r.parameters["controller"]
    md, dd, kd = c["md"], c["dd"], c["kd"]
    assert all(c[k] == r.parameters["plant"][k] for k in ARM_NAMES)  # the controller's model is the arm
    f_m = analysis.series(r).f_m
    qd, qdd, fe, tau, held = r.vector("qd"), r.vector("qdd"), r.vector("fe"), r.vector("tau"), held_torque(r)
    x, xdot, x_d = r.vector("x"), r.vector("xdot"), r.vector("x_d")
    estimate = p.scaled(c["mass_scale"])
    coriolis_part = 0.0
    for k, (M, C, J, Jd) in enumerate(mats):
        qdd_k = qdd[k] + np.linalg.solve(M, tau[k] - held[k])  # the plant's qdd, moved to tau_k
        xdd = J @ qdd_k + Jd @ qd[k]
        residual = md * xdd + dd * xdot[k] + kd * (x[k] - x_d[k]) - fe[k]
        assert np.abs(f_m[k] - residual).max() <= TOL, f"t = {r.time[k]}: {f_m[k]} != {residual}"
        Mh = ref.mass_matrix(estimate, r.vector("q")[k])
        Ch = ref.coriolis_matrix(estimate, r.vector("q")[k], qd[k])
        coriolis_part = max(coriolis_part, np.abs(md * J @ np.linalg.solve(Mh, (C - Ch) @ qd[k])).max())
    assert np.abs(f_m).max() > 1.0  # the model error is at work
    assert coriolis_part > 10 * TOL  # and its (C - C_hat) qd term is far above the tolerance


@each_scenario
def test_the_plants_work_ledger_closes(recorded, name):
    """KE - KE0 = actuator_work - wall_work through the impact, on the oblique wall too (where a
    wrong velocity component in the wall's power would show)."""
    r = recorded[name][0]
    ke = r["kinetic_energy"]
    assert np.abs(ke - ke[0] - r["actuator_work"] + r["wall_work"]).max() < 1e-9
    assert r["wall_work"].max() > 1e-3
