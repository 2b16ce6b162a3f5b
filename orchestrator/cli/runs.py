"""``rpic build-fmus``, ``rpic run`` (also ``--ssp``) and ``rpic reproduce``."""
from __future__ import annotations

import argparse
from pathlib import Path

from orchestrator.cli.shared import add_scenario_options, fmu_dir, fraction, run_and_report, scenario_from, \
    whole, writing


def cmd_build_fmus(args: argparse.Namespace) -> int:
    from fmus.build import build_fmus

    with writing(Path(args.out)):
        built = build_fmus(Path(args.out))
    for name, path in built.items():
        print(f"{name}: {path}")
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    if args.ssp:
        from orchestrator.cli.ssp import cmd_run_ssp

        return cmd_run_ssp(args)
    scenario = scenario_from(args)
    return run_and_report(scenario, fmu_dir(args), Path(args.out))


def cmd_reproduce(args: argparse.Namespace) -> int:
    from orchestrator.runs.report import table
    from orchestrator.runs.reproduce import reproduce

    out = Path(args.out)
    base, fmus = scenario_from(args), fmu_dir(args)
    with writing(out):
        outcomes = reproduce(out, fmus, base=base, workers=args.workers)
    print(table([o.summary for o in outcomes]))
    print(f"wrote {len(outcomes)} CSVs, {len(outcomes) + 1} figures and summary.csv/summary.md to {out}")
    return 0


def register(sub: "argparse._SubParsersAction") -> None:
    b = sub.add_parser("build-fmus", help="write ArmWall.fmu, ImpedanceController.fmu and PassivityLayer.fmu")
    b.add_argument("--out", default="fmus-build", help="folder for the FMUs (default: %(default)s)")
    b.set_defaults(func=cmd_build_fmus)

    r = sub.add_parser("run", help="run one case with any FMU parameter set")
    add_scenario_options(r)
    r.add_argument("--phase", type=fraction("--phase"), metavar="THETA",
                   help="grid phase in [0, 1): the first communication step is THETA*h long (default 0)")
    r.add_argument("--out", default="results/run", help="output folder (default: %(default)s)")
    r.add_argument("--ssp", metavar="FILE.ssp",
                   help="run the system of an SSP package (its FMUs, parameters, connections, step and stop)")
    r.set_defaults(func=cmd_run)

    rep = sub.add_parser("reproduce", help="the paper's Section 5: three cases and IC, CSVs, figures, table")
    add_scenario_options(rep, case=False)
    rep.add_argument("--out", default="results/reproduce", help="output folder (default: %(default)s)")
    rep.add_argument("--workers", type=whole("--workers", 1), default=None,
                     help="worker processes (default: one per core)")
    rep.set_defaults(func=cmd_reproduce)
