"""``rpic export-ssp`` and ``rpic run --ssp``: one SSP file describes the loop for every tool.

With ``--ssp`` a run takes its FMUs, parameters, connections, step and stop time from the
package; ``--case``, ``--step``, ``--stop``, ``--algorithm`` and ``--set`` still override them.
"""
from __future__ import annotations

import argparse
from dataclasses import replace
import tempfile
from pathlib import Path

from orchestrator.cli.shared import add_scenario_options, file_identity, fmu_dir, named, run_and_report, \
    scenario_from, writing
from orchestrator.interrupt import interrupted
from orchestrator.runs.scenario import ScenarioError, first_unused, parse_assignments, what_uses


def cmd_export_ssp(args: argparse.Namespace) -> int:
    from orchestrator.interop.ssp import write_ssp

    scenario = scenario_from(args)
    if scenario.phase:  # SSP's DefaultExperiment has a start and a step, no phase of the grid
        raise ScenarioError(f"a package has no grid phase, and the scenario file's is {scenario.phase!r}: drop it "
                            f"from the file and give it to the run instead (rpic run --ssp FILE --phase THETA)")
    fmus = fmu_dir(args)
    out = Path(args.out)
    with writing(out):
        before = file_identity(out)
        try:
            path = write_ssp(scenario, fmus, out)
        except KeyboardInterrupt:  # the package is renamed in whole: say whether it was, as seen
            now = file_identity(out)
            raise interrupted(f"{str(out)!r} written" if now not in (before, None) else
                              f"{str(out)!r} not written" + (", the file there as it was" if now else "")) from None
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
    if args.coupling and args.coupling != system.coupling:  # its connections are the package's
        raise ScenarioError(f"{args.ssp} is coupled by {system.coupling!r}, and --coupling does not change a "
                            f"package's connections: drop --coupling, or export the package again with "
                            f"--coupling {args.coupling}")
    scenario = system.scenario(case=args.case, step=args.step, stop=args.stop, algorithm=args.algorithm)
    if args.phase is not None:  # the master's grid, not the package's: ours to set
        scenario = replace(scenario, phase=args.phase)
    overrides = parse_assignments(args.set or [])
    scenario = scenario.with_overrides(overrides)
    unused = first_unused(scenario.overrides(), (system.coupling,))
    if unused is not None:  # the remedy is another package, not --coupling: see above
        what, owners = what_uses(*unused)
        raise ScenarioError(f"{what}, and {args.ssp} is coupled by {system.coupling!r}: export the package again "
                            f"with --coupling {' or '.join(owners)}")
    with tempfile.TemporaryDirectory(prefix="rpic_ssp_") as tmp:
        # the FMUs in a private folder (0700), removed on every path
        return run_and_report(scenario, system.extract_fmus(Path(tmp)), Path(args.out), f" from {args.ssp}")


def register(sub: "argparse._SubParsersAction") -> None:
    e = sub.add_parser("export-ssp", help="write the loop as an SSP 1.0 package (the SSD and the FMUs of its coupling)")
    e.add_argument("--out", type=named("--out"), default="loop.ssp", help="the .ssp file to write (default: %(default)s)")
    add_scenario_options(e, algorithm_help="coupling order our master uses for this file (default gauss-seidel)",
                         file_phase=False)
    e.set_defaults(func=cmd_export_ssp)
