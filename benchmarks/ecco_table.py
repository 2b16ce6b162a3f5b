"""The ECCO table of docs/performance.md: libcosim's ECCO beside our fixed step, with one column
per coupling element, for the same 8 s run (PIC, exact model).

    python benchmarks/ecco_table.py [--step 1e-3] [--algorithm gauss-seidel]

Prints a markdown table: steps, peak and final |f_e|, max E (Eq. 4), the coupling energy
(actuator_work - sum tau_k . qd_k h_k, with tau_k what the plant held), and max R.
"""
from __future__ import annotations

import argparse
import sys


from fmus.build import ensure_fmus
from orchestrator.interop.libcosim import EccoSettings, run_isolated
from orchestrator.runs import analysis
from orchestrator.runs.coupling import COUPLINGS
from orchestrator.runs.runner import RunResult, run_scenario
from orchestrator.runs.scenario import Scenario


def ecco_as_result(scenario: Scenario, e) -> RunResult:
    """libcosim's recording as a RunResult, so that the same analysis reads it."""
    params = scenario.effective_parameters()
    return RunResult(scenario, e.time, dict(e.columns), params, e.completed, e.error, e.wall_time, len(e.time) - 1)


def row(label: str, r: RunResult) -> dict:
    s = analysis.summarize(r)
    ce = analysis.coupling_energy(r)
    return {"": label, "steps": f"{len(r.time) - 1}", "peak / final \\|f_e\\|": f"{s.peak_fe:.1f} / {s.final_fe:.3f} N",
            "max E (Eq. 4)": f"{s.max_E4:.5f} J", "coupling energy": f"{ce[-1]:.2g} J",
            "max R": f"{s.max_R:.2g} J", "passive": "yes" if s.passive else "no"}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--step", type=float, default=1e-3)
    p.add_argument("--algorithm", default="gauss-seidel")
    args = p.parse_args(argv)
    fmu_dir = next(iter(ensure_fmus().values())).parent
    base = Scenario()
    rows = [row("libcosim ECCO", ecco_as_result(base, run_isolated(base, fmu_dir, algorithm="ecco",
                                                                    ecco=EccoSettings())))]
    for c in COUPLINGS:
        sc = Scenario(step=args.step, algorithm=args.algorithm, coupling=c)
        rows.append(row(f"ours, {c}", run_scenario(sc, fmu_dir)))
    keys = [k for k in rows[0] if k]
    print(f"PIC, exact model, 8 s; ours: {args.algorithm}, h = {args.step:g} s\n")
    print("| | " + " | ".join(r[""] for r in rows) + " |")
    print("|---|" + "---|" * len(rows))
    for k in keys:
        print(f"| {k} | " + " | ".join(r[k] for r in rows) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
