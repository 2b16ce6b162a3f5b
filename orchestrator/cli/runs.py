"""``rpic build-fmus``, ``rpic run`` (also ``--ssp``) and ``rpic reproduce``."""
from __future__ import annotations

import argparse
from pathlib import Path

from orchestrator.cli.shared import add_scenario_options, claimed, file_identity, fmu_dir, named, positive, \
    run_and_report, scenario_from, whole, writing
from orchestrator.errors import BadInput
from orchestrator.interrupt import interrupted
from orchestrator.runs.coupling import COUPLINGS
from orchestrator.runs.scenario import CASES


def cmd_build_fmus(args: argparse.Namespace) -> int:
    from fmus.build import SLAVES, build_fmus

    out = Path(args.out)
    with writing(out), claimed(out, "build-fmus"):  # not into another command's results
        before = {n: file_identity(out / f"{n}.fmu") for n in SLAVES}
        try:
            built = build_fmus(out)
        except KeyboardInterrupt:  # each FMU is renamed in whole: say which are new, as seen
            new = [f"{n}.fmu" for n in SLAVES if file_identity(out / f"{n}.fmu") not in (before[n], None)]
            raise interrupted(f"{len(new)} of {len(SLAVES)} FMUs built into {str(out)!r}"
                              + (f" ({', '.join(new)})" if new else "") + "; the rest as they were") from None
    for name, path in built.items():
        print(f"{name}: {path}")
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    if args.ssp:
        from orchestrator.cli.ssp import cmd_run_ssp

        return cmd_run_ssp(args)
    scenario, fmus = scenario_from(args), fmu_dir(args)
    return run_and_report(scenario, fmus, Path(args.out))


def cmd_reproduce(args: argparse.Namespace) -> int:
    from orchestrator.runs.report import table
    from orchestrator.runs.reproduce import reproduce

    out = Path(args.out)
    base, fmus = scenario_from(args, {"case": "reproduce runs every case"}), fmu_dir(args)
    with writing(out), claimed(out, "reproduce"):
        outcomes = reproduce(out, fmus, base=base, workers=args.workers)
    print(table([o.summary for o in outcomes]))
    print(f"wrote {len(outcomes)} CSVs, {len(outcomes) + 1} figures and summary.csv/summary.md to {out}")
    return 0


def cmd_budget(args: argparse.Namespace) -> int:
    from orchestrator.runs.budget_report import DEFAULT_CASES, DEFAULT_STEPS, run_budget
    from orchestrator.master.algorithms import ALGORITHMS
    from orchestrator.study.grid import check_members, parse_list, parse_steps

    cases = parse_list(args.cases, "--cases") if args.cases is not None else DEFAULT_CASES
    algorithms = parse_list(args.algorithms, "--algorithms") if args.algorithms is not None else tuple(ALGORITHMS)
    couplings = parse_list(args.couplings, "--couplings") if args.couplings is not None else None
    check_members(cases, CASES, "case")
    check_members(algorithms, ALGORITHMS, "algorithm")
    if couplings:
        check_members(couplings, COUPLINGS, "coupling")
    if couplings and args.coupling:
        raise BadInput(f"--coupling {args.coupling} and --couplings {args.couplings}: give one of them")
    replaced = {"case": "budget runs --cases", "step": "budget runs --steps", "algorithm": "budget runs --algorithms",
                **({"coupling": "budget runs --couplings"} if couplings else {})}
    base = scenario_from(args, replaced, couplings, case=cases[0])  # an element's parameters need one of couplings
    out, fmus, couplings = Path(args.out), fmu_dir(args), couplings or (base.coupling,)
    steps = parse_steps(args.steps) if args.steps is not None else DEFAULT_STEPS
    if len(set(steps)) != len(steps):  # the table has one row per step: a repeat is a typo, not two runs
        raise BadInput(f"--steps {args.steps}: a step is given twice")
    with writing(out), claimed(out, "budget"):
        rows = run_budget(out, fmus, base, cases, algorithms, couplings, steps, args.trace_step, args.workers)
    print(f"wrote budget.csv ({len(rows)} runs), budget.png and trace.png to {out}")
    return 0


def register(sub: "argparse._SubParsersAction") -> None:
    b = sub.add_parser("build-fmus", help="write ArmWall.fmu, ImpedanceController.fmu and PassivityLayer.fmu")
    b.add_argument("--out", type=named("--out"), default="fmus-build", help="folder for the FMUs (default: %(default)s)")
    b.set_defaults(func=cmd_build_fmus)

    r = sub.add_parser("run", help="run one case with any FMU parameter set")
    add_scenario_options(r, phase=True)
    r.add_argument("--out", type=named("--out"), default="results/run", help="output folder (default: %(default)s)")
    r.add_argument("--ssp", metavar="FILE.ssp", type=named("--ssp"),
                   help="run the system of an SSP package (its FMUs, parameters, connections, step and stop)")
    r.set_defaults(func=cmd_run)

    rep = sub.add_parser("reproduce", help="the paper's Section 5: three cases and IC, CSVs, figures, table")
    add_scenario_options(rep, case=False, phase=True)
    rep.add_argument("--out", type=named("--out"), default="results/reproduce", help="output folder (default: %(default)s)")
    rep.add_argument("--workers", type=whole("--workers", 1), default=None,
                     help="worker processes (default: one per core)")
    rep.set_defaults(func=cmd_reproduce)

    bud = sub.add_parser("budget", help="the energy budget of the sampled loop: where R comes from, per step")
    add_scenario_options(bud, case=False, coupling=True, phase=True, step=False, algorithm=False)
    bud.add_argument("--cases", metavar="A,B", help="cases (default: pic_exact,pic_mass1.8,rpic)")
    bud.add_argument("--algorithms", metavar="A,B", help="coupling orders (default: gauss-seidel,jacobi)")
    bud.add_argument("--couplings", metavar="A,B", help="couplings (default: --coupling, zoh)")
    bud.add_argument("--steps", metavar="H1,H2,...", help="communication steps in s (default 1e-3,2e-3,5e-3,1e-2,2e-2)")
    bud.add_argument("--trace-step", type=positive("--trace-step"), default=5e-3,
                     help="the step of trace.png, the parts over time (default %(default)s s)")
    bud.add_argument("--out", type=named("--out"), default="results/budget", help="output folder (default: %(default)s)")
    bud.add_argument("--workers", type=whole("--workers", 1), default=None,
                     help="worker processes (default: one per core)")
    bud.set_defaults(func=cmd_budget)
