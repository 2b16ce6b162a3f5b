"""What the command groups share: the one-line parser, option parsers, the scenario options,
the FMUs, and how a finished run is reported."""
from __future__ import annotations

import argparse
import contextlib
import math
import os
import re
import sys
from pathlib import Path
from typing import Callable, Iterator, Mapping, Optional, Sequence

from orchestrator.errors import EXIT_BAD_INPUT, BadInput, EnvironmentProblem
from orchestrator.master.algorithms import ALGORITHMS
from orchestrator.runs.coupling import COUPLINGS
from orchestrator.runs.scenario import CASES, Scenario, ScenarioError, check_runs, load_toml, parse_assignments

CASE_HELP = "pic_exact (default), pic_mass1.8, rpic or ic"
SET_HELP = ("override an FMU parameter, e.g. controller.gamma=50, plant.wall_point[1]=0.57 or (with "
            "the layer among the couplings) layer.inertia_bound=0.1")
COUPLING_HELP = ("how the torque reaches the plant: " + "; ".join(f"{c.name}: {c.description}" for c in COUPLINGS.values())
                 + " (default zoh)")
FMU_DIR_HELP = "use or build the FMUs in this folder (default: a cache per source version)"


class _Once(argparse._StoreAction):
    """An option that takes a value, given once (or twice the same): argparse keeps the last of two without a
    word (`--out a --out b` wrote only to b; `--scenario A --scenario B` dropped A), which is a
    typo or a script's mistake, refused as --set and --grid given twice are."""

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        given = namespace.__dict__.setdefault("_rpic_given", {})
        if self.dest in given and self._meaning(given[self.dest]) != self._meaning(values):
            parser.error(f"{option_string} is given twice ({given[self.dest]!r}, then {values!r}); give it once")
        given[self.dest] = values
        super().__call__(parser, namespace, values, option_string)

    def _meaning(self, value: object) -> object:
        """What a value says, so that the same setting twice is one, as in --set, however written:
        a path as the same path (``out`` and ``out/``), a list as the same items and numbers
        (``1e-3,2e-3`` and ``0.001, 0.002``; ``1e-3:2e-2:7``)."""
        if not isinstance(value, str):
            return value  # a number: its type made it one already
        if getattr(self.type, "path", False):
            return os.path.normpath(value)
        items = []
        for item in re.split(r"([,:])", value):
            try:
                items.append(float(item))
            except ValueError:
                items.append(item.strip())
        return tuple(items)


class OneLineParser(argparse.ArgumentParser):
    """argparse that reports a usage error in one line (what to fix), not the whole usage."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.register("action", None, _Once)  # every option that stores a value (the subcommands' too)
        self.register("action", "store", _Once)
        # Python 3.11's argparse takes -1e-3 for an option (its pattern knows no exponent), so
        # `--step -1e-3` said "expected one argument" instead of naming the value; this is the
        # pattern argparse itself uses from Python 3.13 on (no option of rpic starts with a digit)
        self._negative_number_matcher = re.compile(r"-\.?\d")

    def error(self, message: str):
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message} (see {self.prog} --help)\n")

    def parse_args(self, args=None, namespace=None):  # type: ignore[override]
        """As argparse, but an argument no option takes is reported by the command's own parser,
        which points at the command's help, not at `rpic --help`."""
        ns, extras = self.parse_known_args(args, namespace)
        if extras:
            commands = [a for a in self._actions if isinstance(a, argparse._SubParsersAction)]
            owner = commands[0].choices.get(getattr(ns, "command", None), self) if commands else self
            owner.error(f"unrecognized arguments: {' '.join(extras)}")
        return ns


def _number(name: str, accept: Callable[[float], bool], what: str) -> Callable[[str], float]:
    """An argparse type: a number that ``accept`` takes, refused in one line naming ``name``."""

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {text!r}") from None
        if not accept(v):
            raise argparse.ArgumentTypeError(f"{name} must be {what}, got {text!r}")
        return v

    return parse


def positive(name: str) -> Callable[[str], float]:
    """A finite positive number (--step, --stop, ...)."""
    return _number(name, lambda v: 0.0 < v < math.inf, "a finite positive number")


def fraction(name: str) -> Callable[[str], float]:
    """A number in [0, 1) (--phase)."""
    return _number(name, lambda v: 0.0 <= v < 1.0, "in [0, 1)")


def whole(name: str, minimum: int) -> Callable[[str], int]:
    """An argparse type: a whole number >= ``minimum``, refused in one line naming ``name``."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a whole number, got {text!r}") from None
        if v < minimum:
            raise argparse.ArgumentTypeError(f"{name} must be at least {minimum}, got {text!r}")
        return v

    return parse


def named(name: str) -> Callable[[str], str]:
    """An argparse type: a path that is not empty. An empty one (an unset shell variable) would
    be the current folder, which the command would then claim."""

    def parse(text: str) -> str:
        if not text.strip():
            raise argparse.ArgumentTypeError(f"{name} is empty: give a path")
        return text

    parse.path = True  # type: ignore[attr-defined]  # _Once compares paths as paths
    return parse


def add_scenario_options(q: argparse.ArgumentParser, *, case: bool = True, coupling: bool = True,
                         phase: bool = False, step: bool = True, algorithm: bool = True,
                         algorithm_help: str = "coupling order (default gauss-seidel)", file_phase: bool = True) -> None:
    """--case, --step, --stop, --algorithm, --phase (when asked for), --coupling, --set, --scenario
    and --fmu-dir (a command with --steps or --algorithms of its own leaves out the singular)."""
    if case:
        q.add_argument("--case", choices=list(CASES), help=CASE_HELP)
    if step:
        q.add_argument("--step", type=positive("--step"), help="communication step h in s (default 1e-3)")
    q.add_argument("--stop", type=positive("--stop"), help="stop time in s (default 8)")
    if algorithm:
        q.add_argument("--algorithm", choices=list(ALGORITHMS), help=algorithm_help)
    if phase:
        q.add_argument("--phase", type=fraction("--phase"), metavar="THETA",
                       help="grid phase in [0, 1): the first communication step is THETA*h long (default 0)")
    if coupling:
        q.add_argument("--coupling", choices=list(COUPLINGS), help=COUPLING_HELP)
    q.add_argument("--set", action="append", metavar="WHO.NAME=VALUE", help=SET_HELP)
    # the file's keys this command takes: one it runs a list of (--cases, --steps) or cannot hold is refused there
    keys = [k for k, on in (("case", case), ("step", step), ("stop", True), ("start", True), ("algorithm", algorithm),
                            ("phase", file_phase), ("coupling", True)) if on]
    q.add_argument("--scenario", metavar="FILE.toml", type=named("--scenario"),
                   help=f"scenario file ({', '.join(keys)}, [plant], [controller], [layer])")
    q.add_argument("--fmu-dir", type=named("--fmu-dir"), help=FMU_DIR_HELP)


def fmu_dir(args: argparse.Namespace) -> Path:
    """The folder of the FMUs, built there (or in the cache) when missing."""
    from fmus.build import FMU_FILES, NotAnFmu, ensure_fmus, given_folder

    from orchestrator.master.simulator import TooLarge, max_archive_bytes, read_fmu_description

    folder = given_folder(Path(args.fmu_dir) if getattr(args, "fmu_dir", None) else None)  # None: the cache
    said = _marker(folder) if folder is not None else []
    if said and said[0] != "build-fmus" and not all((folder / n).is_file() for n in FMU_FILES):
        raise BadInput(f"{str(folder)!r} holds the results of rpic {said[0]} and not the FMUs, which would be built "
                       f"among them; give --fmu-dir (or RPIC_FMU_DIR) a folder of FMUs, or a new one")
    if folder is not None and folder.exists() and not folder.is_dir():  # as --out FILE is said (exit 4)
        raise EnvironmentProblem(f"cannot build the FMUs in {str(folder)!r} (a file, not a folder); give --fmu-dir "
                                 f"or RPIC_FMU_DIR a folder")
    try:
        paths = ensure_fmus(folder)
    except NotAnFmu as e:
        raise BadInput(str(e)) from None
    except OSError as e:
        raise EnvironmentProblem(f"cannot build the FMUs ({e}); give --fmu-dir or RPIC_FMU_DIR a writable "
                                 f"folder") from None
    max_archive_bytes()  # a bad RPIC_MAX_ARCHIVE_BYTES is said as it is, not as an FMU to rebuild
    for name, path in paths.items():  # before any run: a broken FMU is refused, never run into errors
        try:
            read_fmu_description(path, str(path), name, whole=True)
        except TooLarge:  # rebuilding cannot help: the limit is what to change
            raise
        except BadInput as e:
            raise BadInput(f"{e}; rebuild it: rpic build-fmus --out {str(path.parent)!r}") from None
    return next(iter(paths.values())).parent


def scenario_from(args: argparse.Namespace, unused: Mapping[str, str] = {}, couplings: Optional[Sequence[str]] = None,
                  **carriers: str) -> Scenario:
    """The scenario file (if any), then --case, --step, --stop, --algorithm and --set on top.
    ``carriers`` (case, coupling) stand in for options the command does not have, so that --set is
    checked against a case it will run (a command of many cases: its first); ``couplings``: those
    of a command that runs many (budget's --couplings), which an element's parameter needs one of;
    ``unused``: the scenario file's keys the command takes elsewhere (load_toml refuses them)."""
    fields = {k: getattr(args, k) for k in ("case", "step", "stop", "algorithm", "phase", "coupling")
              if getattr(args, k, None) is not None}
    assignments = parse_assignments(getattr(args, "set", None) or [])
    if not getattr(args, "scenario", None):
        scenario = Scenario(**{**carriers, **fields}).with_overrides(assignments)
        check_runs(scenario, couplings, values=False)  # its values: the run checks them before any FMU loads
        return scenario
    path = Path(args.scenario)
    with naming_the_file("scenario file", path, lambda: check_runs(load_toml(path, unused, under=carriers), couplings)):
        # the file's values with the options on top, checked as the runs will check them
        scenario = load_toml(path, unused, under=carriers, over=fields).with_overrides(assignments)
        check_runs(scenario, couplings)
    return scenario


@contextlib.contextmanager
def naming_the_file(what: str, path: "Path | str | None", alone: Callable[[], object],
                    error: type[ScenarioError] = ScenarioError) -> Iterator[None]:
    """Context: a refusal inside that ``alone`` (the file's values alone, checked the same way)
    gives as well is said of the file, ``what`` at ``path``: the file is what to fix. A refusal
    of the command line's values, or of them together with the file's, goes on as it is."""
    try:
        yield
    except ScenarioError as e:
        if path and not str(e).startswith(what):  # not yet said of the file
            try:
                alone()
            except ScenarioError as refusal:
                if str(refusal) == str(e):
                    raise error(f"{what} {str(path)!r}: {e}") from None
        raise


#: the file in an output folder that says which command's results it holds (and locks it)
MARKER = ".rpic"


def file_identity(path: Path) -> tuple[int, int] | None:
    """The file's device and inode: a rename puts another file under the name."""
    try:
        st = path.stat()
    except FileNotFoundError:
        return None
    return st.st_dev, st.st_ino


@contextlib.contextmanager
def claimed(out: Path, command: str) -> Iterator[None]:
    """Context: the output folder ``out`` is ``rpic command``'s while it runs. A second command
    writing there at the same time would interleave its rows with this one's, and another
    command's results there would sit beside this one's as if of one run: both are refused in
    one line. The folder keeps a marker (MARKER: the command, and its process while it runs,
    locked with flock); a command that wrote nothing (a run refused at initialization) leaves the
    folder as it found it, or none."""
    import fcntl

    out = Path(out)
    created = not out.exists()
    try:
        before = set() if created else {p.name for p in out.iterdir()}  # a file there: NotADirectoryError
        out.mkdir(parents=True, exist_ok=True)
        folder = os.open(out, os.O_RDONLY | os.O_DIRECTORY)  # the lock: the folder itself, not a file in it
    except OSError as e:
        raise _unwritable(out, e) from None
    try:
        said = _marker(out)
        try:
            fcntl.flock(folder, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = f"rpic {said[0]}, process {said[1]}" if len(said) > 1 else "another rpic command"
            raise EnvironmentProblem(f"{str(out)!r} is being written by {holder}; wait until it ends or choose "
                                     f"another --out") from None
        if said and said[0] != command:
            raise BadInput(f"{str(out)!r} holds the results of rpic {said[0]}; choose another --out for rpic "
                           f"{command} (or remove that folder)")
        try:
            (out / MARKER).unlink(missing_ok=True)  # not written through: a link there is not followed
            with (out / MARKER).open("x") as fh:
                fh.write(f"{command} {os.getpid()}\n")
        except OSError as e:
            raise _unwritable(out, e) from None
        yield
    finally:
        os.close(folder)  # and the lock with it
        if {p.name for p in out.iterdir()} - before == {MARKER}:  # it wrote nothing: the folder as it was
            (out / MARKER).unlink(missing_ok=True)
            if created:
                out.rmdir()


def _unwritable(out: Path, e: OSError) -> EnvironmentProblem:
    return EnvironmentProblem(f"cannot write the results to {str(out)!r} ({e.strerror or e}); choose a writable --out")


def _marker(out: Path) -> list[str]:
    """What the marker says: [command, process], or [] when there is none or it is not one of
    ours (empty, unreadable, not text, naming no command)."""
    try:
        said = (out / MARKER).read_text(encoding="utf-8", errors="replace").split()
    except (OSError, ValueError):
        return []
    return said if said and said[0] in COMMANDS_WITH_FOLDERS else []


#: the commands that claim their --out folder
COMMANDS_WITH_FOLDERS = ("run", "reproduce", "budget", "sweep", "build-fmus")


@contextlib.contextmanager
def writing(out: Path) -> Iterator[None]:
    """Context: an OSError while writing under ``out`` is the environment's, said as such."""
    try:
        yield
    except OSError as e:
        raise EnvironmentProblem(f"cannot write the results to {str(out)!r} ({e}); choose a writable "
                                 f"--out") from None


def run_and_report(scenario: Scenario, fmus: Path, out: Path, source: str = "") -> int:
    """Run a scenario writing its CSV as it goes into ``out``, claimed for ``rpic run``, print
    its table row; 3 when it stopped early or when the plant's integration is not resolved (its
    energy balance is off)."""
    from orchestrator.errors import EXIT_RUN_FAILED
    # imported before the folder is claimed: half a second, in which a signal's line could
    # not say what the folder holds (an outside battery)
    from orchestrator.runs.report import table
    from orchestrator.runs.stream import run_to_csv

    csv_path = Path(out) / f"{scenario.case}.csv"
    with claimed(Path(out), "run"):
        result, summary = run_to_csv(scenario, fmus, csv_path, progress=True)
    print(table([summary]))
    print(f"wrote {csv_path} ({result.rows} rows, {result.wall_time:.2f} s wall time){source}")
    if not result.completed:
        print(f"rpic: run {result.error}; the CSV keeps everything recorded until then", file=sys.stderr)
        return EXIT_RUN_FAILED
    if not summary.plant_resolved:
        print(f"rpic: run completed, but {summary.plant_verdict()} (now "
              f"{result.parameters['plant']['max_substep']:g} s)", file=sys.stderr)
        return EXIT_RUN_FAILED
    return 0
