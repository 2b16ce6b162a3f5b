"""Speed-up of a study on 2 local Dask workers over the same study run serially in one process,
and the per-run overhead of the engine. Both from one invocation; per-run figures are medians.

    python benchmarks/sweep_speedup.py [--runs 8] [--stop 12] [--workers 2] [--repeats 3]

The study: ``--runs`` closed-loop runs of the default scenario (cases and algorithms alternate,
steps 2e-4 s and 2.5e-4 s), each at least 2 s of work. Both sides run the very task of
``rpic sweep`` (FMU bytes in, record and trajectory out), without the store.

- speed-up = serial wall time / Dask wall time (cluster start-up not included; printed apart),
  per round; the median of the rounds and every round's figure (the spread) are printed
- every side starts warm (task.warm_up: FMUs written, modules imported, the FMUs' code loaded),
  as the processes of a long sweep are
- workers' idle time per run = (workers x wall time - the runs' task times) / runs, for Dask
  and for the plain processes: what the engine costs between runs (scheduling, moving the task
  and its result; the FMU bytes reach each worker once, apart) and the wait at the end for the
  other worker's last run (the same imbalance on both sides: the same order of runs)
- FMU load of a run = task duration - step loop (run_scenario) - analysis: writing the FMU
  bytes (once per machine), unzipping and reading the model descriptions
- the same runs on a ProcessPoolExecutor of as many processes, handed out in the order the
  Dask executor submits them (longest first): what the machine itself allows with the same
  imbalance of runs over processes (on a shared or oversubscribed machine two processes do not
  get two cores' worth)
"""
from __future__ import annotations

import argparse
import itertools
import os
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from fmus.build import ensure_fmus
from orchestrator.runs.scenario import Scenario
from orchestrator.study.executors import DaskExecutor, InProcessExecutor, dask_client, longest_first
from orchestrator.study.task import FmuBundle, execute_run, run_key, warm_up


def scenarios(n: int, stop: float) -> list[Scenario]:
    combos = itertools.cycle(itertools.product(("pic_exact", "rpic"), ("gauss-seidel", "jacobi"), (2e-4, 2.5e-4)))
    return [Scenario(case=c, algorithm=a, step=h, stop=stop) for c, a, h in itertools.islice(combos, n)]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=8)
    p.add_argument("--stop", type=float, default=12.0)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--repeats", type=int, default=3, help="rounds of serial, plain processes and Dask (default 3)")
    args = p.parse_args(argv)

    load_before = os.getloadavg()[0]
    fmu_dir = next(iter(ensure_fmus().values())).parent
    bundle = FmuBundle.from_dir(fmu_dir)
    warm_up(bundle)  # every side starts warm: FMUs written, modules imported, the FMUs' code loaded
    jobs = [(run_key(s, bundle.digest), s) for s in scenarios(args.runs, args.stop)]

    rounds = []  # (t_serial, t_pool, t_dask, t_start) per repeat, each side alone on the machine
    idle_pool: list[float] = []
    idle_dask: list[float] = []
    for _ in range(args.repeats):
        serial: dict = {}
        t = time.perf_counter()
        InProcessExecutor().map(jobs, bundle, lambda k, o: serial.__setitem__(k, o.record))
        t_serial = time.perf_counter() - t

        # what the machine gives two plain processes, without Dask: the ceiling for the engine
        with ProcessPoolExecutor(args.workers) as pool:
            list(pool.map(warm_up, [bundle] * args.workers))  # start the processes
            t = time.perf_counter()
            pooled = [o.record for o in pool.map(execute_run, [s for _, s in longest_first(jobs)],
                                                 [bundle] * len(jobs))]
            t_pool = time.perf_counter() - t

        t = time.perf_counter()
        with dask_client(workers=args.workers) as client:
            t_start = time.perf_counter() - t
            ex = DaskExecutor(client)
            ex.warm_up(bundle)  # as warm as the other sides (a worker process starts cold), as in a long sweep
            dask: dict = {}
            t = time.perf_counter()
            ex.map(jobs, bundle, lambda k, o: dask.__setitem__(k, o.record))
            t_dask = time.perf_counter() - t
        rounds.append((t_serial, t_pool, t_dask, t_start))
        # the workers' time not spent in a run, per run: waiting for the next run, and at the end
        # for the other worker's last run (the same imbalance on both sides)
        idle_pool.append((args.workers * t_pool - sum(r["task_time"] for r in pooled)) / len(jobs))
        idle_dask.append((args.workers * t_dask - sum(r["task_time"] for r in dask.values())) / len(jobs))
        print(f"round {len(rounds)}: serial {t_serial:.2f} s, plain processes {t_pool:.2f} s, Dask {t_dask:.2f} s: "
              f"speed-up {t_serial / t_dask:.2f} x (plain processes {t_serial / t_pool:.2f} x)", flush=True)
    t_serial, t_pool, t_dask, t_start = (statistics.median(r[i] for r in rounds) for i in range(4))
    speedups = sorted(r[0] / r[2] for r in rounds)
    ceilings = sorted(r[0] / r[1] for r in rounds)
    # what Dask gets of what the machine gave plain processes in the same round (less sensitive
    # to other jobs on the machine than either speed-up alone)
    shares = sorted(r[1] / r[2] for r in rounds)

    bad = [k for k, r in {**serial, **dask}.items() if r.get("status") != "ok"]
    if bad:
        print(f"runs that did not end well: {bad}", file=sys.stderr)
        return 1
    same = all(serial[k]["max_R"] == dask[k]["max_R"] and serial[k]["steps"] == dask[k]["steps"] for k in serial)
    task = [r["task_time"] for r in serial.values()]
    loop = [r["wall_time"] for r in serial.values()]
    fmu_load = [r["task_time"] - r["wall_time"] - r["analysis_time"] for r in dask.values()]
    med = statistics.median
    print(f"study: {len(jobs)} runs of {args.stop:g} s (steps 2e-4 / 2.5e-4 s), median task {med(task):.2f} s "
          f"(step loop {med(loop):.2f} s, analysis {med(r['analysis_time'] for r in serial.values()):.2f} s)")
    print(f"medians of {args.repeats} rounds (serial, plain processes, Dask, one after the other in each):")
    print(f"serial, one process:         {t_serial:7.2f} s")
    print(f"Dask, {args.workers} local workers:      {t_dask:7.2f} s   (cluster start-up {t_start:.2f} s, not included)")
    print(f"speed-up:                    {statistics.median(speedups):7.2f} x   (rounds: "
          f"{', '.join(f'{v:.2f}' for v in speedups)}; same numbers both ways: {same})")
    print(f"same runs, {args.workers} plain processes:  {t_pool:7.2f} s   ({statistics.median(ceilings):.2f} x, rounds: "
          f"{', '.join(f'{v:.2f}' for v in ceilings)}: what this machine allows without Dask)")
    print(f"plain processes' / Dask's:   {statistics.median(shares):7.2f}     (time, rounds: "
          f"{', '.join(f'{v:.2f}' for v in shares)}: 1.00 = no engine cost)")
    print(f"a task on a worker takes     {med(r['task_time'] for r in dask.values()) / med(task):7.2f} x  its serial "
          f"time (1.00 on an idle machine); load average {load_before:.2f} before, {os.getloadavg()[0]:.2f} after, "
          f"{os.cpu_count()} cores")
    print(f"workers' idle time per run:  {med(idle_dask):7.3f} s   Dask, {med(idle_pool):.3f} s plain processes "
          f"(medians of the rounds; Dask's rounds {', '.join(f'{v:.3f}' for v in idle_dask)}): between runs "
          f"(scheduling, task and result transfer) and at the end (imbalance, alike on both sides)")
    print(f"FMU load per run:            {med(fmu_load):7.3f} s   median: write, unzip, read model descriptions")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    sys.exit(main())
