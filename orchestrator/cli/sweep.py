"""``rpic sweep``: a step-size study on Dask (a local cluster, or an existing one)."""
from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

from orchestrator.cli.shared import FMU_DIR_HELP, SET_HELP, claimed, fmu_dir, named, naming_the_file, positive, whole, \
    writing
from orchestrator.errors import BadInput
from orchestrator.interrupt import Interrupted, interrupted
from orchestrator.runs.coupling import COUPLINGS
from orchestrator.runs.scenario import CASES, Scenario, parse_assignments
from orchestrator.study.grid import DEFAULT_PHASES, DEFAULT_REFINE_ROUNDS, DEFAULT_VERIFY_STEPS, REFERENCE_DIVISOR, Study, \
    STUDY_KEYS, STUDY_TABLES, StudyError, check_parameters, load_study, parse_axis, parse_list, parse_steps


def study_from(args: argparse.Namespace) -> Study:
    """The study file (if any), then the command line's options on top of it."""
    couplings = parse_list(args.couplings, "--couplings") if args.couplings is not None else None
    kw = load_study(Path(args.study), couplings) if args.study else {}
    base: Scenario = kw.pop("base", Scenario())
    if args.stop is not None:
        base = replace(base, stop=args.stop)
    if args.cases is not None:
        kw["cases"] = parse_list(args.cases, "--cases")
    if couplings is not None:
        kw["couplings"] = couplings
    cases = kw.get("cases", tuple(CASES))
    # --set is checked against a case the study runs (its first; Study checks them all), not the default's
    base = replace(base, case=cases[0]) if cases and cases[0] in CASES else base
    # over the file's tables; an element's parameters go to the groups whose coupling uses them (Study)
    base = base.with_overrides(parse_assignments(args.set or []))
    if args.steps is not None:
        kw["steps"] = parse_steps(args.steps)
    if args.algorithms is not None:
        kw["algorithms"] = parse_list(args.algorithms, "--algorithms")
    if args.grid:
        axes = dict(kw.get("grid", ()))
        given = [parse_axis(a) for a in args.grid]
        twice = [n for i, (n, _) in enumerate(given) if n in (m for m, _ in given[:i])]
        if twice:  # one --grid per axis, its values in one list
            raise StudyError(f"--grid {twice[0]} is given twice; give its values once: --grid {twice[0]}=A,B,...")
        axes.update(given)
        kw["grid"] = tuple(axes.items())
    if args.reference_step is not None:
        kw["reference_step"] = args.reference_step
    if args.refine is not None:
        kw["refine"] = args.refine
    if args.phases is not None:
        kw["phases"] = args.phases
    if args.verify is not None:
        kw["verify"] = args.verify
    with naming_the_file("study file", args.study, lambda: study_file_alone(args), StudyError):
        return Study(base=base, **kw)


def study_file_alone(args: argparse.Namespace) -> Study:
    """The study of the file's values alone (with the command line's couplings, which its [layer]
    is checked against): what ``naming_the_file`` compares a refusal with."""
    couplings = parse_list(args.couplings, "--couplings") if args.couplings is not None else None
    return Study(**load_study(Path(args.study), couplings))


def interruptible(command):
    """Ctrl-C or SIGTERM during a sweep (orchestrator.interrupt): what is running is cancelled and
    the cluster closed on the way out of its context (further signals are ignored meanwhile, so
    the cleanup cannot be cut short); then one line says how many runs are stored. Every stored
    run is whole (each is renamed into place), so a rerun continues where this one stopped."""
    import functools

    @functools.wraps(command)
    def run(args: argparse.Namespace) -> int:
        try:
            return command(args)
        except KeyboardInterrupt as e:
            if isinstance(e, Interrupted) and e.kept:  # the study said what it kept: every run and its outputs
                raise
            runs = Path(args.out) / "runs"
            stored = len(list(runs.glob("[!.]*.npz"))) if runs.is_dir() else 0
            raise interrupted(f"{stored} runs stored; rerun to continue") from None

    return run


CONNECT_TIMEOUT = 10.0  # s


@interruptible
def cmd_sweep(args: argparse.Namespace) -> int:
    from orchestrator.study.executors import DaskExecutor, InProcessExecutor, dask_client
    from orchestrator.study.pipeline import run_study
    from orchestrator.study.report import summary_text

    given = [o for o, v in (("--scheduler", args.scheduler), ("--workers", args.workers),
                            ("--connect-timeout", args.connect_timeout)) if v is not None]
    if args.in_process and given:
        raise BadInput(f"--in-process runs without Dask; it cannot be combined with {' or '.join(given)}")
    if args.connect_timeout is not None and args.scheduler is None:  # a local cluster is not connected to
        raise BadInput("--connect-timeout is how long to wait for --scheduler; without --scheduler the sweep "
                       "starts a local cluster: drop --connect-timeout or give --scheduler")
    study = study_from(args)  # every bad value is refused here, before any run
    fmus = fmu_dir(args)
    with naming_the_file("study file", args.study, lambda: check_parameters(study_file_alone(args)), StudyError):
        check_parameters(study)
    out = Path(args.out)
    with writing(out), claimed(out, "sweep"):
        if args.in_process:
            outcome = run_study(study, fmus, out, InProcessExecutor())
        else:
            with dask_client(args.scheduler, args.workers, timeout=args.connect_timeout or CONNECT_TIMEOUT) as client:
                print(f"rpic sweep: Dask scheduler {client.scheduler.address}, "
                      f"{len(client.scheduler_info()['workers'])} worker(s)", file=sys.stderr)
                outcome = run_study(study, fmus, out, DaskExecutor(client))
    print(summary_text(outcome))
    print(f"\n{len(outcome.rows)} runs ({outcome.computed} computed now, {len(outcome.rows) - outcome.computed} "
          f"from {out / 'runs'}); wrote {', '.join(sorted(outcome.outputs))} to {out}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``sweep`` to the ``rpic`` command line."""
    s = subparsers.add_parser(
        "sweep", help="step-size study: steps x cases x algorithms x parameter axes, on Dask",
        description="Run a step-size study on Dask: every step x case x algorithm x --grid combination, "
                    "at every grid phase, with a reference run per group, the largest passive step verified; rerunning "
                    "the same study computes only what is missing.")
    keys = ", ".join(f"[{k}]" if k in STUDY_TABLES else k for k in STUDY_KEYS)
    s.add_argument("--study", metavar="FILE.toml", type=named("--study"),
                   help=f"study file ({keys}); options below override it")
    s.add_argument("--steps", metavar="H1,H2,...|MIN:MAX:N",
                   help="communication steps in s, ascending, or MIN:MAX:N log-spaced (default 1e-4:2e-2:13)")
    s.add_argument("--cases", metavar="A,B", help="cases (default: pic_exact,pic_mass1.8,rpic,ic)")
    s.add_argument("--algorithms", metavar="A,B", help="coupling orders (default: gauss-seidel,jacobi)")
    s.add_argument("--couplings", metavar="A,B",
                   help="couplings compared, an axis of the study: " + ", ".join(COUPLINGS) + " (default: zoh only)")
    s.add_argument("--grid", action="append", metavar="WHO.NAME=V1,V2",
                   help="a further axis over an FMU parameter, e.g. controller.gamma=20,50,100 (repeatable)")
    s.add_argument("--set", action="append", metavar="WHO.NAME=VALUE", help=SET_HELP + " (in every run)")
    s.add_argument("--stop", type=positive("--stop"), help="stop time in s (default 8)")
    s.add_argument("--reference-step", type=positive("--reference-step"),
                   help=f"step of each group's reference run (default: the smallest step / {REFERENCE_DIVISOR}; "
                        f"summary.md estimates the reference's own error)")
    s.add_argument("--refine", type=whole("--refine", 0), nargs="?", const=DEFAULT_REFINE_ROUNDS, default=None, metavar="ROUNDS",
                   help=f"bisect the largest passive step between the grid steps that bracket it "
                        f"(default {DEFAULT_REFINE_ROUNDS} rounds)")
    s.add_argument("--phases", type=whole("--phases", 1), metavar="K",
                   help=f"run every step at the grid phases theta = j/K, j = 0..K-1 (the first step theta h "
                        f"long) and judge it by its worst phase (default {DEFAULT_PHASES})")
    s.add_argument("--verify", type=whole("--verify", 0), metavar="N",
                   help=f"steps of each verification pass over [h/2, h) of the largest passive step h (and, on "
                        f"the first pass, N/4 over [h/8, h/2) down to the smallest step), at the K phases, h itself "
                        f"at 2K; 0: no verification (default {DEFAULT_VERIFY_STEPS})")
    s.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="use this existing Dask cluster")
    s.add_argument("--workers", type=whole("--workers", 1), help="local cluster: worker processes (default: one per core)")
    s.add_argument("--connect-timeout", type=positive("--connect-timeout"), default=None,
                   help=f"seconds to wait for --scheduler to answer (default {CONNECT_TIMEOUT:g})")
    s.add_argument("--in-process", action="store_true", help="no Dask: run serially in this process")
    s.add_argument("--out", type=named("--out"), default="results/sweep", help="output folder (default: %(default)s); runs are kept "
                                                          "in OUT/runs and reused by a rerun")
    s.add_argument("--fmu-dir", type=named("--fmu-dir"), help=FMU_DIR_HELP)
    s.set_defaults(func=cmd_sweep)
    return s
