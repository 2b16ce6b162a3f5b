"""rpic: FMUs, runs, the paper's figures, SSP export and step-size studies from the command line.

Every failure ends with one line on stderr that says what to fix, and a non-zero exit code.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Optional, Sequence

from orchestrator.runs.scenario import CASES, Scenario, ScenarioError, load_toml, parse_assignments
from orchestrator.master.simulator import FmuError

EXIT_BAD_INPUT = 2
EXIT_RUN_STOPPED = 3


class OneLineParser(argparse.ArgumentParser):
    """argparse that reports a usage error in one line (what to fix), not the whole usage."""

    def error(self, message: str):
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _fmu_dir(args: argparse.Namespace) -> Path:
    from fmus.build import ensure_fmus

    paths = ensure_fmus(Path(args.fmu_dir) if args.fmu_dir else None)
    return next(iter(paths.values())).parent


def _positive(name: str):
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {text!r}") from None
        if not v > 0.0 or v != v or v == float("inf"):
            raise argparse.ArgumentTypeError(f"{name} must be a finite positive number, got {text!r}")
        return v

    return parse


def _scenario_from(args: argparse.Namespace) -> Scenario:
    base = load_toml(Path(args.scenario)) if getattr(args, "scenario", None) else Scenario()
    fields = {k: getattr(args, k) for k in ("case", "step", "stop", "algorithm") if getattr(args, k, None) is not None}
    scenario = Scenario(case=fields.get("case", base.case), plant=base.plant, controller=base.controller,
                        step=fields.get("step", base.step), stop=fields.get("stop", base.stop),
                        start=base.start, algorithm=fields.get("algorithm", base.algorithm))
    return scenario.with_overrides(parse_assignments(getattr(args, "set", None) or []))


# -- commands -------------------------------------------------------------------------------------
def cmd_build_fmus(args: argparse.Namespace) -> int:
    from fmus.build import build_fmus

    for name, path in build_fmus(Path(args.out)).items():
        print(f"{name}: {path}")
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from orchestrator.runs import analysis
    from orchestrator.runs.report import table
    from orchestrator.runs.runner import run_scenario

    scenario = _scenario_from(args)
    result = run_scenario(scenario, _fmu_dir(args), progress=True)
    s = analysis.series(result)
    summary = analysis.summarize(result, s)
    out = Path(args.out)
    csv_path = result.write_csv(out / f"{scenario.case}.csv", extra=s.columns())
    print(table([summary]))
    print(f"wrote {csv_path} ({len(result.time)} rows, {result.wall_time:.2f} s wall time)")
    if not result.completed:
        print(f"rpic: run {result.error}; the CSV keeps everything recorded until then", file=sys.stderr)
        return EXIT_RUN_STOPPED
    return 0


def cmd_reproduce(args: argparse.Namespace) -> int:
    from orchestrator.runs.report import table
    from orchestrator.runs.reproduce import reproduce

    out = Path(args.out)
    outcomes = reproduce(out, _fmu_dir(args), base=_scenario_from(args), workers=args.workers)
    print(table([o.summary for o in outcomes]))
    print(f"wrote {len(outcomes)} CSVs, {len(outcomes) + 1} figures and summary.csv/summary.md to {out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog="rpic", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND", parser_class=OneLineParser)

    b = sub.add_parser("build-fmus", help="write ArmWall.fmu and ImpedanceController.fmu")
    b.add_argument("--out", default="fmus-build", help="folder for the FMUs (default: %(default)s)")
    b.set_defaults(func=cmd_build_fmus)

    def common(q: argparse.ArgumentParser, out_default: str) -> None:
        q.add_argument("--step", type=_positive("--step"), help="communication step h in s (default 1e-3)")
        q.add_argument("--stop", type=_positive("--stop"), help="stop time in s (default 8)")
        q.add_argument("--algorithm", choices=["gauss-seidel", "jacobi"], help="coupling order (default gauss-seidel)")
        q.add_argument("--set", action="append", metavar="WHO.NAME=VALUE",
                       help="override an FMU parameter, e.g. controller.gamma=50 or plant.wall_point[1]=0.57")
        q.add_argument("--scenario", metavar="FILE.toml", help="scenario file (case, step, stop, algorithm, [plant], [controller])")
        q.add_argument("--out", default=out_default, help="output folder (default: %(default)s)")
        q.add_argument("--fmu-dir", help="use or build the FMUs in this folder (default: a cache per source version)")

    r = sub.add_parser("run", help="run one case with any FMU parameter set")
    r.add_argument("--case", choices=list(CASES), help="pic_exact (default), pic_mass1.8, rpic or ic")
    common(r, "results/run")
    r.set_defaults(func=cmd_run)

    rep = sub.add_parser("reproduce", help="the paper's Section 5: three cases and IC, CSVs, figures, table")
    common(rep, "results/reproduce")
    rep.add_argument("--workers", type=int, default=None, help="worker processes (default: one per core)")
    rep.set_defaults(func=cmd_reproduce)

    from orchestrator.cli.ssp import register as register_ssp  # export-ssp, run --ssp

    register_ssp(sub)
    from orchestrator.cli.sweep import register as register_sweep  # sweep

    register_sweep(sub)
    return p


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except (ScenarioError, FmuError, ValueError, KeyError, FileNotFoundError, OSError) as e:
        msg = e.args[0] if isinstance(e, KeyError) and e.args else e
        print(f"rpic: error: {msg}", file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
