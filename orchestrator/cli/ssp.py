"""``rpic export-ssp`` and ``rpic run --ssp``: one SSP file describes the loop for every tool.

With ``--ssp`` a run takes its FMUs, parameters, connections, step and stop time from the
package; ``--case``, ``--step``, ``--stop``, ``--algorithm`` and ``--set`` still override them.
"""
from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from orchestrator.cli.shared import add_scenario_options, claimed, fmu_dir, run_and_report, scenario_from, writing
from orchestrator.runs.scenario import ScenarioError, parse_assignments


def cmd_export_ssp(args: argparse.Namespace) -> int:
    from orchestrator.interop.ssp import write_ssp

    scenario, fmus = scenario_from(args), fmu_dir(args)
    with writing(Path(args.out)):
        path = write_ssp(scenario, fmus, Path(args.out))
    print(f"wrote {path}: case {scenario.case}, h = {scenario.step:g} s, stop = {scenario.stop:g} s, "
          f"{scenario.algorithm} (libcosim: CosimExecution.from_ssp_file({str(path)!r}))")
    return 0


def cmd_run_ssp(args: argparse.Namespace) -> int:
    """rpic run --ssp FILE: the package's system, run by our master; same output as rpic run."""
    from orchestrator.interop.ssp import read_ssp

    if args.scenario or args.fmu_dir:
        raise ScenarioError("--ssp takes the scenario and the FMUs from the package: "
                            "drop --scenario and --fmu-dir")
    system = read_ssp(Path(args.ssp))
    scenario = system.scenario(case=args.case, step=args.step, stop=args.stop, algorithm=args.algorithm)
    scenario = scenario.with_overrides(parse_assignments(args.set or []))
    with tempfile.TemporaryDirectory(prefix="rpic_ssp_") as tmp, claimed(Path(args.out), "run"):
        # the FMUs in a private folder (0700), removed on every path
        return run_and_report(scenario, system.extract_fmus(Path(tmp)), Path(args.out), f" from {args.ssp}")


def register(sub: "argparse._SubParsersAction") -> None:
    e = sub.add_parser("export-ssp", help="write the loop as an SSP 1.0 package (SSD + both FMUs)")
    e.add_argument("--out", default="loop.ssp", help="the .ssp file to write (default: %(default)s)")
    add_scenario_options(e, algorithm_help="coupling order our master uses for this file (default gauss-seidel)")
    e.set_defaults(func=cmd_export_ssp)
