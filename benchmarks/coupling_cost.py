"""What each coupling element adds to a communication step of our master, against zoh, in one run.

    python benchmarks/coupling_cost.py [--repeats 7] [--stop 4] [--step 1e-3] [--case pic_exact]

Each round runs the same scenario once per coupling, in an order that rotates from round to
round (so that a slow spell of the machine does not always fall on the same coupling), in this
one process with the FMUs loaded warm; the figure per coupling is the median over the rounds of
the step loop's wall time per communication step (RunResult.wall_time / steps: the FMI calls,
the FMUs' own work and the recorder, not the FMU loading). The ratio to zoh is taken per round
and its median and spread printed: on this shared 2-core machine only side-by-side ratios mean
anything.
"""
from __future__ import annotations

import argparse
import statistics
import sys
from dataclasses import replace

from fmus.build import ensure_fmus
from orchestrator.runs.coupling import COUPLINGS
from orchestrator.runs.runner import run_scenario
from orchestrator.runs.scenario import Scenario


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--stop", type=float, default=4.0)
    p.add_argument("--step", type=float, default=1e-3)
    p.add_argument("--case", default="pic_exact")
    p.add_argument("--algorithm", default="gauss-seidel")
    args = p.parse_args(argv)

    fmu_dir = next(iter(ensure_fmus().values())).parent
    names = list(COUPLINGS)
    scenarios = {c: Scenario(case=args.case, algorithm=args.algorithm, step=args.step, stop=args.stop, coupling=c)
                 for c in names}
    for sc in scenarios.values():  # warm: modules imported, FMUs unpacked once, the step loop compiled
        run_scenario(replace(sc, stop=10 * args.step), fmu_dir)
    per_step: dict[str, list[float]] = {c: [] for c in names}
    for r in range(args.repeats):
        order = names[r % len(names):] + names[:r % len(names)]
        for c in order:
            res = run_scenario(scenarios[c], fmu_dir)
            if not res.completed:
                print(f"{c}: the run stopped ({res.error}); no figure", file=sys.stderr)
                return 1
            per_step[c].append(res.wall_time / res.steps)
    base = per_step["zoh"]
    print(f"{args.case}, {args.algorithm}, h = {args.step:g} s, {args.stop:g} s per run, {args.repeats} rounds")
    print(f"{'coupling':12s} {'us/step':>8s} {'ratio to zoh':>13s}   ratio per round")
    for c in names:
        ratios = [a / b for a, b in zip(per_step[c], base)]
        print(f"{c:12s} {1e6 * statistics.median(per_step[c]):8.1f} {statistics.median(ratios):13.3f}   "
              + " ".join(f"{x:.3f}" for x in ratios))
    return 0


if __name__ == "__main__":
    sys.exit(main())
