"""Our master against libcosim on the same closed loop: same FMUs, h = 1 ms, 10 s, in one run.

Both record every output of both FMUs at every communication point (ours: TimeSeriesRecorder;
libcosim: a time-series observer on every real output and input). Wall time counts from the
creation of the execution (instantiation and initialization included) to the recorded arrays.
libcosim runs in a child process (a libcosim crash must not take the benchmark with it) and
times itself there. Prints the medians over the repeats and the ratio ours / libcosim.

    python benchmarks/vs_libcosim.py [--repeats 5] [--stop 10] [--step 1e-3]
"""
from __future__ import annotations

import argparse
import statistics
import sys

from fmus.build import ensure_fmus
from orchestrator.interop.libcosim import run_isolated
from orchestrator.runs.runner import run_scenario
from orchestrator.runs.scenario import Scenario


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--stop", type=float, default=10.0)
    p.add_argument("--step", type=float, default=1e-3)
    a = p.parse_args(argv)
    fmu_dir = next(iter(ensure_fmus().values())).parent
    steps = round(a.stop / a.step)
    times: dict[str, list[float]] = {"ours, jacobi": [], "ours, gauss-seidel": [], "libcosim, fixed-step": []}
    for _ in range(a.repeats):  # interleaved, so drifts of the machine hit all three alike
        for algorithm in ("jacobi", "gauss-seidel"):
            r = run_scenario(Scenario(step=a.step, stop=a.stop, algorithm=algorithm), fmu_dir)
            assert r.completed, r.error
            times[f"ours, {algorithm}"].append(r.wall_time)
        lc = run_isolated(Scenario(step=a.step, stop=a.stop), fmu_dir)
        assert lc.completed, lc.error
        times["libcosim, fixed-step"].append(lc.wall_time)
    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"pic_exact, h = {a.step:g} s, stop = {a.stop:g} s ({steps} steps), median of {a.repeats}")
    for k, v in med.items():
        print(f"  {k:22s} {v:7.3f} s  {1e6 * v / steps:7.1f} us/step  (min {min(times[k]):.3f} s)")
    ratio = med["ours, jacobi"] / med["libcosim, fixed-step"]
    print(f"ratio ours (jacobi) / libcosim = {ratio:.2f}  "
          f"(gauss-seidel: {med['ours, gauss-seidel'] / med['libcosim, fixed-step']:.2f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
