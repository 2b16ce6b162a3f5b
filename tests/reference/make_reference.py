"""Rebuild the reference trajectories of this folder from first principles.

An independent continuous-time model of the closed loop of NOTES section 3 (its parameters are
read from scenario.json next to this file):

- the plant: the planar 2-link arm of Eq. (1), M(q) qdd + C(q, qd) qd = tau + J^T f_e, with
  M and C as written out in NOTES section 1 (I_i about the centre of mass, no gravity);
- the wall: unilateral Kelvin-Voigt, d = (p - x) . n, f_e = n max(0, ke d + de d_dot) with
  d_dot = -xdot . n while in contact, zero otherwise;
- the controller in continuous time (no sampling, no hold): Eq. (14) with M_hat, C_hat the arm
  model with m_hat = s m, I_hat = s I (PIC) or M_hat = J^T Md J, C_hat = J^T Md Jdot (RPIC),
  the centre x_d' = alpha V (Eq. 8), z = V^T Kd (x - x_d) (Eq. 9), the storage
  S' = xdot^T Dd xdot + alpha z (Eq. 10) and alpha of Eq. (12); x_d(0) = x(0), S(0) = S0;
- the two work integrals wall_work = int -xdot . f_e dt and actuator_work = int tau . qd dt
  ride along as states.

The state (q, qd, x_d, S, wall_work, actuator_work) is integrated by scipy's DOP853 at
rtol 1e-11 (atol 1e-14). The wall force jumps at contact onset and has a kink at release, so
each contact mode is integrated as its own smooth segment: the zero of the switching function
min(d, ke d + de d_dot) is located as a terminal event and the integration restarts from it in
the other mode. Samples are taken from the dense output on the grid t_k = k dt.

It deliberately imports nothing from the project (plant/, controller/, orchestrator/): it is
the yardstick the project is measured against, so it must not share its mistakes.

    python tests/reference/make_reference.py --out DIR [--case pic_exact ...] [--stop 8]
        [--sample 0.001] [--summary FILE]

writes DIR/<case>.csv with the columns of the FMU contract (and, with --summary, the summary
figures that scenario.json records).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.integrate import solve_ivp

HERE = Path(__file__).resolve().parent
RTOL, ATOL = 1e-11, 1e-14

COLUMNS = ["t", "q[1]", "q[2]", "qd[1]", "qd[2]", "x[1]", "x[2]", "xdot[1]", "xdot[2]", "fe[1]", "fe[2]",
           "x_d[1]", "x_d[2]", "S", "E", "E17", "kinetic_energy", "wall_work", "actuator_work"]


@dataclass(frozen=True)
class Arm:
    m1: float
    m2: float
    I1: float
    I2: float
    l1: float
    l2: float
    L1: float
    L2: float

    def scaled(self, s: float) -> "Arm":
        return Arm(s * self.m1, s * self.m2, s * self.I1, s * self.I2, self.l1, self.l2, self.L1, self.L2)


# --- the arm (NOTES 1), 2x2 matrices as nested tuples ((a11, a12), (a21, a22)) -----------------

def inertia(a: Arm, q2: float):
    c2 = math.cos(q2)
    m11 = a.m1 * a.l1 ** 2 + a.I1 + a.m2 * (a.L1 ** 2 + a.l2 ** 2 + 2.0 * a.L1 * a.l2 * c2) + a.I2
    m12 = a.m2 * (a.l2 ** 2 + a.L1 * a.l2 * c2) + a.I2
    m22 = a.m2 * a.l2 ** 2 + a.I2
    return ((m11, m12), (m12, m22))


def coriolis(a: Arm, q2: float, w1: float, w2: float):
    h = -a.m2 * a.L1 * a.l2 * math.sin(q2)
    return ((h * w2, h * (w1 + w2)), (-h * w1, 0.0))


def position(a: Arm, q1: float, q2: float):
    return (a.L1 * math.cos(q1) + a.L2 * math.cos(q1 + q2), a.L1 * math.sin(q1) + a.L2 * math.sin(q1 + q2))


def jac(a: Arm, q1: float, q2: float):
    s1, c1, s12, c12 = math.sin(q1), math.cos(q1), math.sin(q1 + q2), math.cos(q1 + q2)
    return ((-a.L1 * s1 - a.L2 * s12, -a.L2 * s12), (a.L1 * c1 + a.L2 * c12, a.L2 * c12))


def jac_rate(a: Arm, q1: float, q2: float, w1: float, w2: float):
    s1, c1, s12, c12 = math.sin(q1), math.cos(q1), math.sin(q1 + q2), math.cos(q1 + q2)
    w12 = w1 + w2
    return ((-a.L1 * c1 * w1 - a.L2 * c12 * w12, -a.L2 * c12 * w12),
            (-a.L1 * s1 * w1 - a.L2 * s12 * w12, -a.L2 * s12 * w12))


def mv(A, v):
    return (A[0][0] * v[0] + A[0][1] * v[1], A[1][0] * v[0] + A[1][1] * v[1])


def mtv(A, v):
    return (A[0][0] * v[0] + A[1][0] * v[1], A[0][1] * v[0] + A[1][1] * v[1])


def mtm(A, B):
    """A^T B."""
    return tuple(tuple(A[0][i] * B[0][j] + A[1][i] * B[1][j] for j in range(2)) for i in range(2))


def solve(A, b):
    det = A[0][0] * A[1][1] - A[0][1] * A[1][0]
    return ((A[1][1] * b[0] - A[0][1] * b[1]) / det, (A[0][0] * b[1] - A[1][0] * b[0]) / det)


# --- the loop ------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Loop:
    arm: Arm
    ke: float
    de: float
    point: tuple
    normal: tuple  # unit
    mode: int  # 0 IC, 1 PIC, 2 RPIC
    mass_scale: float
    md: float
    dd: float
    kd: float
    S0: float
    gamma: float
    c: float
    V: tuple

    def wall_terms(self, x, xdot):
        """(d, ke d + de d_dot): penetration and the unclamped Kelvin-Voigt force magnitude."""
        n = self.normal
        d = (self.point[0] - x[0]) * n[0] + (self.point[1] - x[1]) * n[1]
        return d, self.ke * d - self.de * (xdot[0] * n[0] + xdot[1] * n[1])

    def switching(self, y) -> float:
        a = self.arm
        x = position(a, y[0], y[1])
        xdot = mv(jac(a, y[0], y[1]), (y[2], y[3]))
        return min(*self.wall_terms(x, xdot))

    def evaluate(self, y, contact: bool):
        """Everything at state y in the given contact mode: a dict of named quantities."""
        a = self.arm
        q, w = (y[0], y[1]), (y[2], y[3])
        xd, S = (y[4], y[5]), y[6]
        J = jac(a, *q)
        Jd = jac_rate(a, *q, *w)
        x = position(a, *q)
        xdot = mv(J, w)
        if contact:
            fn = self.wall_terms(x, xdot)[1]  # the held mode's law, extended smoothly up to the event
        else:
            fn = 0.0
        fe = (self.normal[0] * fn, self.normal[1] * fn)
        # controller, Eq. (14)
        if self.mode == 2:
            JtJ, JtJd = mtm(J, J), mtm(J, Jd)
            Mh = tuple(tuple(self.md * v for v in row) for row in JtJ)
            Ch = tuple(tuple(self.md * v for v in row) for row in JtJd)
        else:
            est = a.scaled(self.mass_scale)
            Mh, Ch = inertia(est, q[1]), coriolis(est, q[1], *w)
        e = (x[0] - xd[0], x[1] - xd[1])
        jdw = mv(Jd, w)
        acc = tuple((-self.dd * xdot[i] - self.kd * e[i] + fe[i]) / self.md - jdw[i] for i in range(2))
        u = solve(J, acc)
        mu, cw, jtf = mv(Mh, u), mv(Ch, w), mtv(J, fe)
        tau = (mu[0] + cw[0] - jtf[0], mu[1] + cw[1] - jtf[1])
        # valve, Eqs. (8)-(12)
        P = self.dd * (xdot[0] ** 2 + xdot[1] ** 2)
        z = self.kd * (self.V[0] * e[0] + self.V[1] * e[1])
        if self.mode == 0:
            alpha = 1.0
        else:  # Eq. (12): (1 - e^-cz)/(1 + e^-cz) = tanh(cz/2), written so it cannot overflow
            alpha = (self.gamma * S + P) * (1.0 + math.tanh(0.5 * self.c * z))
        # plant, Eq. (1)
        M = inertia(a, q[1])
        Cw = mv(coriolis(a, q[1], *w), w)
        jtf = mtv(J, fe)
        qdd = solve(M, (tau[0] + jtf[0] - Cw[0], tau[1] + jtf[1] - Cw[1]))
        ke = 0.5 * (w[0] * (M[0][0] * w[0] + M[0][1] * w[1]) + w[1] * (M[1][0] * w[0] + M[1][1] * w[1]))
        return dict(q=q, qd=w, x=x, xdot=xdot, fe=fe, fn=fn, tau=tau, qdd=qdd, alpha=alpha, z=z, P=P,
                    xd=xd, S=S, kinetic=ke)

    def rhs(self, t, y, contact):
        v = self.evaluate(y, contact)
        w, fe, xdot, tau = v["qd"], v["fe"], v["xdot"], v["tau"]
        return [w[0], w[1], v["qdd"][0], v["qdd"][1], v["alpha"] * self.V[0], v["alpha"] * self.V[1],
                v["P"] + v["alpha"] * v["z"], -(xdot[0] * fe[0] + xdot[1] * fe[1]),
                tau[0] * w[0] + tau[1] * w[1]]

    def row(self, t, y, contact):
        v = self.evaluate(y, contact)
        fn = max(0.0, v["fn"]) if contact else 0.0
        fe = (self.normal[0] * fn, self.normal[1] * fn)
        e2 = (v["x"][0] - y[4]) ** 2 + (v["x"][1] - y[5]) ** 2
        E4 = 0.5 * self.md * (v["xdot"][0] ** 2 + v["xdot"][1] ** 2) + 0.5 * self.kd * e2
        E17 = v["kinetic"] + 0.5 * self.kd * e2
        return [t, y[0], y[1], y[2], y[3], *v["x"], *v["xdot"], *fe, y[4], y[5], y[6], E4, E17, v["kinetic"],
                y[7], y[8]]


def loop_of(scenario: dict, case: str) -> tuple[Loop, list]:
    p, cc, cs = scenario["plant"], scenario["controller_common"], scenario["cases"][case]
    if int(cc["valve"]) != 0:
        raise SystemExit("only the valve of Eq. (12) (valve = 0) is modelled here")
    arm = Arm(*(float(p[k]) for k in ("m1", "m2", "I1", "I2", "l1", "l2", "L1", "L2")))
    n = np.asarray(p["wall_normal"], float)
    n = n / np.hypot(*n)
    loop = Loop(arm, float(p["ke"]), float(p["de"]), tuple(map(float, p["wall_point"])), (float(n[0]), float(n[1])),
                int(cs["mode"]), float(cs["mass_scale"]), float(cc["md"]), float(cc["dd"]), float(cc["kd"]),
                float(cc["S0"]), float(cc["gamma"]), float(cc["c"]), tuple(map(float, cc["V"])))
    q0, qd0 = p["q0"], p["qd0"]
    x0 = position(arm, q0[0], q0[1])
    return loop, [q0[0], q0[1], qd0[0], qd0[1], x0[0], x0[1], loop.S0, 0.0, 0.0]


def simulate(loop: Loop, y0: list, stop: float, sample: float) -> np.ndarray:
    """Rows of COLUMNS at t_k = k sample, k = 0 .. round(stop / sample)."""
    n = int(round(stop / sample))
    grid = np.array([k * sample for k in range(n + 1)])
    grid[-1] = stop
    rows = []
    t, y = 0.0, np.asarray(y0, float)
    contact = loop.switching(y) > 0.0
    k = 0
    while True:
        def event(_t, yy, _contact):
            return loop.switching(yy)

        event.terminal = True
        event.direction = -1.0 if contact else 1.0  # contact ends falling through zero, begins rising
        sol = solve_ivp(loop.rhs, (t, stop), y, method="DOP853", rtol=RTOL, atol=ATOL, events=event,
                        dense_output=True, args=(contact,))
        if sol.status < 0:
            raise RuntimeError(f"integration failed at t = {sol.t[-1]}: {sol.message}")
        t_end = sol.t[-1]
        while k <= n and grid[k] <= t_end:
            rows.append(loop.row(grid[k], sol.sol(grid[k]), contact))
            k += 1
        if sol.status != 1:
            break
        t, y = float(sol.t_events[0][0]), np.asarray(sol.y_events[0][0], float)
        contact = not contact
    return np.array(rows)


def summary(loop: Loop, data: np.ndarray) -> dict:
    c = {name: data[:, i] for i, name in enumerate(COLUMNS)}
    fe = np.hypot(c["fe[1]"], c["fe[2]"])
    touching = np.flatnonzero(fe > 0.0)
    E = c["E17"] if loop.mode == 2 else c["E"]
    R = E + c["S"] - (E[0] + c["S"][0]) + c["wall_work"]
    return {
        "first_contact_s": float(c["t"][touching[0]]) if len(touching) else None,
        "peak_fe_N_on_1ms_grid": float(fe.max()),
        "final_fe_N": float(fe[-1]),
        "max_E_J": float(c["E"].max()),
        "max_E17_J": float(c["E17"].max()),
        "max_R_J": float(R.max()),
        "min_S_J": float(c["S"].min()),
        "max_wall_work_J": float(c["wall_work"].max()),
    }


def write_csv(path: Path, data: np.ndarray) -> None:
    with open(path, "w", newline="") as fh:
        fh.write(",".join(COLUMNS) + "\n")
        np.savetxt(fh, data, delimiter=",", fmt="%.12g")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, required=True, help="folder for <case>.csv")
    ap.add_argument("--case", action="append", help="case of scenario.json (repeatable; default: all)")
    ap.add_argument("--scenario", type=Path, default=HERE / "scenario.json", help="parameters (default: next to this file)")
    ap.add_argument("--stop", type=float, default=8.0, help="s (default 8)")
    ap.add_argument("--sample", type=float, default=5e-3,
                    help="sampling interval in s (default 0.005, this folder's grid; 0.001 gives the 1 ms originals)")
    ap.add_argument("--summary", type=Path, help="write the summary figures of each case to this JSON file")
    args = ap.parse_args(argv)
    scenario = json.loads(args.scenario.read_text())
    cases = args.case or list(scenario["cases"])
    unknown = [c for c in cases if c not in scenario["cases"]]
    if unknown:
        ap.error(f"unknown case(s) {unknown}; scenario has {list(scenario['cases'])}")
    args.out.mkdir(parents=True, exist_ok=True)
    summaries = {}
    for case in cases:
        loop, y0 = loop_of(scenario, case)
        data = simulate(loop, y0, args.stop, args.sample)
        write_csv(args.out / f"{case}.csv", data)
        summaries[case] = summary(loop, data)
        print(f"{case}: {len(data)} rows -> {args.out / (case + '.csv')}", file=sys.stderr)
    if args.summary:
        args.summary.write_text(json.dumps(summaries, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
