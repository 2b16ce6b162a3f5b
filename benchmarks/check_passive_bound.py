"""An independent check of a study's largest passive steps: a plain fmpy master, written apart
from the project's master (no Execution, no Program, no C step loop, no TimeGrid), drives the
FMUs at the reported answer and at steps drawn at random below it, at the phases theta = j/K,
and says whether every run is passive.

    python benchmarks/check_passive_bound.py STUDY_OUT [--draws 6] [--phases 8] [--seed 1]
        [--workers 2] [--stop 8]

STUDY_OUT is the ``--out`` folder of a finished ``rpic sweep``: its ``convergence.csv`` gives the
answers (groups without a finite answer are skipped). Steps are drawn uniformly over
[answer/2, answer) (two thirds) and log-uniformly over [answer/10, answer/2) (a third), from
--seed; the answer itself is run too. The master
follows NOTES 4 and issue 10's grid phase: t_0 = 0, the first step theta h long, then steps of h,
the last one landing on the stop time; Gauss-Seidel (plant outputs -> controller inputs -> tau ->
plant input -> step both) or Jacobi (read every output, then set every input, then step both).
The verdict is the project's own (orchestrator/runs/analysis.py: run completed, max R <= 0.05
(E0 + S0), min S > 0) on what this master recorded.
"""
from __future__ import annotations

import argparse
import csv
import math
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np


def simulate(case: str, algorithm: str, h: float, theta: float, stop: float, fmu_dir: str) -> dict:
    """One closed-loop run on fmpy's FMU2Slave; returns the project's verdict on it."""
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave

    from orchestrator.runs import analysis
    from orchestrator.runs.runner import RunResult
    from orchestrator.runs.scenario import Scenario

    scenario = Scenario(case=case, algorithm=algorithm, step=h, stop=stop, phase=theta)
    params = scenario.effective_parameters()
    fmus = {}
    for who, name in (("plant", "ArmWall"), ("controller", "ImpedanceController")):
        path = str(Path(fmu_dir) / f"{name}.fmu")
        md = read_model_description(path)
        slave = FMU2Slave(guid=md.guid, unzipDirectory=extract(path), modelIdentifier=md.coSimulation.modelIdentifier,
                          instanceName=who)
        vr = {v.name: v.valueReference for v in md.modelVariables}
        kinds = {v.name: v.type for v in md.modelVariables}
        outs = [v.name for v in md.modelVariables if v.causality == "output"]
        fmus[who] = (slave, vr, kinds, outs)
    plant, cont = fmus["plant"], fmus["controller"]
    sensed = [f"{v}[{i}]" for v in ("q", "qd", "fe") for i in (1, 2)]
    torques = ["tau[1]", "tau[2]"]

    def get(f, names):
        return f[0].getReal([f[1][n] for n in names])

    def put(f, names, values):
        f[0].setReal([f[1][n] for n in names], list(values))

    # the communication points, from an integer counter: 0, theta h, theta h + h, ..., stop
    first = theta * h
    points = [0.0]
    k = 0
    while True:
        t = (first if theta > 0 else h) + k * h
        k += 1
        if t >= stop - 1e-9 * h:
            points.append(stop)
            break
        points.append(t)
    rows, completed, error = [], True, None
    t0 = time.perf_counter()
    try:
        for who, f in fmus.items():
            f[0].instantiate()
            f[0].setupExperiment(startTime=0.0, stopTime=stop)
            for n, v in params[who].items():
                if f[2][n] == "Integer":
                    f[0].setInteger([f[1][n]], [int(v)])
                elif f[2][n] == "Boolean":
                    f[0].setBoolean([f[1][n]], [bool(v)])
                else:
                    f[0].setReal([f[1][n]], [float(v)])
            f[0].enterInitializationMode()
        put(cont, sensed, get(plant, sensed))
        put(plant, torques, get(cont, torques))
        for f in fmus.values():
            f[0].exitInitializationMode()
        p_vr = [plant[1][n] for n in plant[3]]
        c_vr = [cont[1][n] for n in cont[3]]
        p_sensed = [plant[3].index(n) for n in sensed]
        c_tau = [cont[3].index(n) for n in torques]
        c_in = [cont[1][n] for n in sensed]
        p_in = [plant[1][n] for n in torques]
        for i, t in enumerate(points):
            y = plant[0].getReal(p_vr)
            if algorithm == "gauss-seidel":  # plant outputs -> controller inputs -> tau -> plant
                cont[0].setReal(c_in, [y[j] for j in p_sensed])
                u = cont[0].getReal(c_vr)
                plant[0].setReal(p_in, [u[j] for j in c_tau])
            else:  # Jacobi: every output read before any input is set
                u = cont[0].getReal(c_vr)
                cont[0].setReal(c_in, [y[j] for j in p_sensed])
                plant[0].setReal(p_in, [u[j] for j in c_tau])
            rows.append((t, y, u))
            if i + 1 == len(points):
                break
            dt = points[i + 1] - t
            for f in (plant, cont):
                f[0].doStep(currentCommunicationPoint=t, communicationStepSize=dt)  # raises on an error
    except Exception as e:  # an FMU that fails: the run did not complete
        completed, error = False, f"{type(e).__name__}: {e}"
    finally:
        for f in fmus.values():
            try:
                f[0].terminate()
                f[0].freeInstance()
            except Exception:  # noqa: BLE001 - freeing after a failure
                pass
    wall = time.perf_counter() - t0
    columns = {}
    for j, n in enumerate(plant[3]):
        columns[n] = np.array([r[1][j] for r in rows])
    for j, n in enumerate(cont[3]):
        columns[n] = np.array([r[2][j] for r in rows])
    result = RunResult(scenario, np.array([r[0] for r in rows]), columns, params, completed, error, wall,
                       max(0, len(rows) - 1))
    s = analysis.summarize(result)
    return {"case": case, "algorithm": algorithm, "step": h, "phase": theta, "passive": bool(s.passive),
            "max_R": s.max_R, "tolerance": analysis.R_TOLERANCE_FRACTION * s.E0_plus_S0, "min_S": s.min_S,
            "completed": completed, "error": error or "", "wall": wall}


def _simulate(job):
    return simulate(*job)


def draws(answer: float, count: int, rng: np.random.Generator) -> list[float]:
    """``count`` steps below ``answer``: two thirds uniform over [answer/2, answer), where the
    answer is closest to failing, a third log-uniform over [answer/10, answer/2), rounded to 5
    significant digits."""
    upper = [answer * (0.5 + 0.5 * rng.random()) for _ in range(count - count // 3)]
    lower = [answer * math.exp(math.log(0.1) + (math.log(0.5) - math.log(0.1)) * rng.random())
             for _ in range(count // 3)]
    return sorted(float(f"{h:.4e}") for h in upper + lower)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("study_out", type=Path)
    p.add_argument("--draws", type=int, default=6, help="random steps below each answer (default 6)")
    p.add_argument("--phases", type=int, default=8, help="phases theta = j/K at every step (default 8)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--stop", type=float, default=8.0)
    p.add_argument("--fmu-dir", help="the FMUs (default: the project's build cache)")
    args = p.parse_args(argv)

    from fmus.build import ensure_fmus

    fmu_dir = args.fmu_dir or str(next(iter(ensure_fmus().values())).parent)
    rng = np.random.default_rng(args.seed)
    jobs = []
    with (args.study_out / "convergence.csv").open() as fh:
        for row in csv.DictReader(fh):
            answer = float(row["largest_passive_step"])
            if not math.isfinite(answer):
                continue
            for h in [answer] + draws(answer, args.draws, rng):
                jobs += [(row["case"], row["algorithm"], h, j / args.phases, args.stop, fmu_dir)
                         for j in range(args.phases)]
    t = time.perf_counter()
    with ProcessPoolExecutor(args.workers) as pool:
        results = list(pool.map(_simulate, jobs, chunksize=1))
    bad = [r for r in results if not r["passive"]]
    by = {}
    for r in results:
        by.setdefault((r["case"], r["algorithm"]), []).append(r)
    for (case, algorithm), rs in by.items():
        steps = sorted({r["step"] for r in rs})
        worst = max(rs, key=lambda r: r["max_R"] if math.isfinite(r["max_R"]) else math.inf)
        print(f"{case:12s} {algorithm:12s} answer {max(steps):.4g} s: {len(steps)} steps x {args.phases} phases, "
              f"{sum(r['passive'] for r in rs)}/{len(rs)} passive; worst max R {worst['max_R']:.3e} J "
              f"(tolerance {worst['tolerance']:.3e}) at h = {worst['step']:.4g} s, theta = {worst['phase']:g}")
    for r in bad:
        print(f"NOT PASSIVE: {r['case']} {r['algorithm']} h = {r['step']:.5g} s theta = {r['phase']:g}: "
              f"max R {r['max_R']:.3e} J, min S {r['min_S']:.3g} J {r['error']}")
    print(f"{len(results)} runs on {args.workers} processes in {time.perf_counter() - t:.0f} s; "
          f"{'every one passive' if not bad else f'{len(bad)} NOT passive'}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    sys.exit(main())
