"""What each coupling element adds to a communication step of our master, against zoh, in one run.

    python benchmarks/coupling_cost.py [--repeats 7] [--stop 4] [--step 1e-3] [--case pic_exact] [--couplings zoh,layer]
    python benchmarks/coupling_cost.py --instructions [--stop 4] ...

Each round runs the same scenario once per coupling, in an order that rotates from round to
round (so that a slow spell of the machine does not always fall on the same coupling), in this
one process with the FMUs loaded warm; the figure per coupling is the median over the rounds of
the step loop's wall time per communication step (RunResult.wall_time / steps: the FMI calls,
the FMUs' own work and the recorder, not the FMU loading). The ratio to zoh is taken per round
and its median and spread printed: on this shared 2-core machine only side-by-side ratios mean
anything.

``--instructions`` counts instead of timing: each coupling's run is made twice in a child
process under valgrind's callgrind, to --stop and to ten steps, and the difference of the two
processes' instruction counts, over the difference of their steps, is what a communication
step executes (loading and start-up cancel). The count varies by some tens of instructions
per step (in 500 000) from one run to the next (the layer's, between machines and builds, by 0.4 %),
whatever else the machine does (with BLAS threads off: idle ones
spin, and their count once varied by 1 %), so it tells a change of a per cent that the wall
times' spread hides; it is not time (cache misses and branches are not in it), so the wall-time
ratio stays the figure the bound is about. Needs valgrind on the PATH.
"""
from __future__ import annotations

import argparse
import os
import re
import shutil
import statistics
import subprocess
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
    p.add_argument("--couplings", default=",".join(COUPLINGS),
                   help="the couplings compared, zoh always among them (default: all)")
    p.add_argument("--instructions", action="store_true",
                   help="count the instructions per step under valgrind's callgrind instead of timing")
    p.add_argument("--run-one", metavar="COUPLING", help=argparse.SUPPRESS)  # the child of --instructions
    args = p.parse_args(argv)
    chosen = ["zoh"] + [c for c in args.couplings.split(",") if c != "zoh"]
    unknown = [c for c in chosen if c not in COUPLINGS]
    if unknown:
        p.error(f"unknown coupling {unknown[0]!r}: choose from {', '.join(COUPLINGS)}")
    args.couplings = chosen
    if args.run_one:
        return run_one(args)
    if args.instructions:
        return count_instructions(args)

    fmu_dir = _fmu_dir()
    names = args.couplings
    scenarios = {c: _scenario(args, c) for c in names}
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


def _fmu_dir():
    """The folder of the built FMUs (built into the cache when missing)."""
    return next(iter(ensure_fmus().values())).parent


def _scenario(args: argparse.Namespace, coupling: str) -> Scenario:
    """The benchmarked run of ``coupling``, as the command line set it."""
    return Scenario(case=args.case, algorithm=args.algorithm, step=args.step, stop=args.stop, coupling=coupling)


def run_one(args: argparse.Namespace) -> int:
    """One run of one coupling; prints its number of steps (the child of --instructions)."""
    res = run_scenario(_scenario(args, args.run_one), _fmu_dir())
    if not res.completed:
        print(f"{args.run_one}: the run stopped ({res.error})", file=sys.stderr)
        return 1
    print(f"steps {res.steps}")
    return 0


def _counted(args: argparse.Namespace, coupling: str, stop: float) -> tuple[int, int]:
    """(instructions, steps) of one child process running ``coupling`` to ``stop``."""
    cmd = ["valgrind", "--tool=callgrind", "--callgrind-out-file=/dev/null", sys.executable, __file__,
           "--run-one", coupling, "--stop", repr(stop), "--step", repr(args.step), "--case", args.case,
           "--algorithm", args.algorithm]
    # the same instructions from one run to the next: a fixed hash seed, and no BLAS threads
    # (numpy's OpenBLAS threads spin while idle, for as long as the machine's timing makes them)
    env = {**os.environ, "PYTHONHASHSEED": "0", "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    out = subprocess.run(cmd, capture_output=True, text=True, env=env)
    collected = re.search(r"Collected : (\d+)", out.stderr)
    steps = re.search(r"^steps (\d+)$", out.stdout, re.M)
    if out.returncode != 0 or collected is None or steps is None:
        raise RuntimeError(f"{' '.join(cmd)} failed (exit {out.returncode}): {out.stderr.strip()[-400:]}")
    return int(collected.group(1)), int(steps.group(1))


def count_instructions(args: argparse.Namespace) -> int:
    if shutil.which("valgrind") is None:
        print("--instructions needs valgrind on the PATH (Debian: apt-get install valgrind)", file=sys.stderr)
        return 2
    ensure_fmus()  # built before the children start, so no child counts a build
    per_step: dict[str, float] = {}
    for c in args.couplings:
        (i_long, n_long), (i_short, n_short) = _counted(args, c, args.stop), _counted(args, c, 10 * args.step)
        per_step[c] = (i_long - i_short) / (n_long - n_short)
    print(f"{args.case}, {args.algorithm}, h = {args.step:g} s, {args.stop:g} s per run, instructions per step "
          f"(callgrind, the steps beyond the tenth)")
    print(f"{'coupling':12s} {'instr/step':>11s} {'ratio to zoh':>13s}")
    for c, n in per_step.items():
        print(f"{c:12s} {n:11.0f} {n / per_step['zoh']:13.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
