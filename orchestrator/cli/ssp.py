"""``rpic export-ssp`` and ``rpic run --ssp``: one SSP file describes the loop for every tool.

``register(subparsers)`` adds the export-ssp command and a ``--ssp`` option to the existing
``run`` command (when ``--ssp`` is given, the run takes its FMUs, parameters, connections, step
and stop time from the package; ``--case``, ``--step``, ``--stop``, ``--algorithm`` and
``--set`` still override them).
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

from orchestrator.runs.scenario import CASES, ScenarioError, parse_assignments


def cmd_export_ssp(args: argparse.Namespace) -> int:
    from orchestrator.cli.main import _fmu_dir, _scenario_from
    from orchestrator.interop.ssp import write_ssp

    scenario = _scenario_from(args)
    path = write_ssp(scenario, _fmu_dir(args), Path(args.out))
    print(f"wrote {path}: case {scenario.case}, h = {scenario.step:g} s, stop = {scenario.stop:g} s, "
          f"{scenario.algorithm} (libcosim: CosimExecution.from_ssp_file({str(path)!r}))")
    return 0


def cmd_run_ssp(args: argparse.Namespace) -> int:
    """rpic run --ssp FILE: the package's system, run by our master; same output as rpic run."""
    from orchestrator.runs import analysis
    from orchestrator.cli.main import EXIT_RUN_STOPPED
    from orchestrator.runs.report import table
    from orchestrator.runs.runner import run_scenario
    from orchestrator.interop.ssp import read_ssp

    if args.scenario or args.fmu_dir:
        raise ScenarioError("--ssp takes the scenario and the FMUs from the package: "
                            "drop --scenario and --fmu-dir")
    system = read_ssp(Path(args.ssp))
    scenario = system.scenario(case=args.case, step=args.step, stop=args.stop, algorithm=args.algorithm)
    scenario = scenario.with_overrides(parse_assignments(args.set or []))
    with tempfile.TemporaryDirectory(prefix="rpic_ssp_") as tmp:
        result = run_scenario(scenario, system.extract_fmus(Path(tmp)), progress=True)
    s = analysis.series(result)
    out = Path(args.out)
    csv_path = result.write_csv(out / f"{scenario.case}.csv", extra=s.columns())
    print(table([analysis.summarize(result, s)]))
    print(f"wrote {csv_path} ({len(result.time)} rows, {result.wall_time:.2f} s wall time) from {args.ssp}")
    if not result.completed:
        print(f"rpic: run {result.error}; the CSV keeps everything recorded until then", file=sys.stderr)
        return EXIT_RUN_STOPPED
    return 0


def register(subparsers: "argparse._SubParsersAction") -> None:
    """Add export-ssp, and --ssp to the run command if there is one."""
    from orchestrator.cli.main import _positive

    e = subparsers.add_parser("export-ssp", help="write the loop as an SSP 1.0 package (SSD + both FMUs)")
    e.add_argument("--out", default="loop.ssp", help="the .ssp file to write (default: %(default)s)")
    e.add_argument("--case", choices=list(CASES), help="pic_exact (default), pic_mass1.8, rpic or ic")
    e.add_argument("--step", type=_positive("--step"), help="communication step h in s (default 1e-3)")
    e.add_argument("--stop", type=_positive("--stop"), help="stop time in s (default 8)")
    e.add_argument("--algorithm", choices=["gauss-seidel", "jacobi"],
                   help="coupling order our master uses for this file (default gauss-seidel)")
    e.add_argument("--set", action="append", metavar="WHO.NAME=VALUE",
                   help="override an FMU parameter, e.g. controller.gamma=50 or plant.wall_point[1]=0.57")
    e.add_argument("--scenario", metavar="FILE.toml", help="scenario file (case, step, stop, algorithm, [plant], [controller])")
    e.add_argument("--fmu-dir", help="use or build the FMUs in this folder (default: a cache per source version)")
    e.set_defaults(func=cmd_export_ssp)

    run = subparsers.choices.get("run")
    if run is None:
        return
    run.add_argument("--ssp", metavar="FILE.ssp",
                     help="run the system of an SSP package (its FMUs, parameters, connections, step and stop)")
    plain = run.get_default("func")

    def dispatch(args: argparse.Namespace) -> int:
        return cmd_run_ssp(args) if args.ssp else plain(args)

    run.set_defaults(func=dispatch)
