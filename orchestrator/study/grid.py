"""A step-size study: which steps, phases, cases, algorithms and parameter axes, and the runs
they make.

A study is a grid: every communication step x every grid phase x every case x every algorithm x
every combination of the extra parameter axes (``controller.gamma=20,50,100``) and couplings
(``--couplings zoh,guard``: an axis named ``coupling`` whose values are coupling names). Each (case,
algorithm, combination) is a *group*: its runs differ only in the step and the phase, and one
reference run at a finer step (default: a quarter of the smallest, phase 0) is the truth that the
group's errors are measured against.

The phase theta = j/K (j = 0..K-1) shifts the communication grid against the trajectory (the
first step is theta h long): at one h the impact falls at K places within a step, and a verdict
at h is the worst of them.

Everything is validated here, before any run starts: a bad study names the bad value.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Iterable, Optional, Sequence

from orchestrator.master.algorithms import ALGORITHMS
from orchestrator.runs.coupling import COUPLINGS, LAYER
from orchestrator.runs.scenario import (
    CASES,
    CONTROLLER,
    FMU_OF,
    PLANT,
    Scenario,
    ScenarioError,
    check_use as check_parameter_use,
    parse_assignment,
    read_toml,
    uses,
)

#: The default grid: 13 steps log-spaced from 1e-4 s to 2e-2 s (3 significant digits).
DEFAULT_STEP_RANGE = (1e-4, 2e-2, 13)
#: The reference run's step is the smallest step divided by this.
REFERENCE_DIVISOR = 4
#: Bisection rounds of ``--refine`` when no number is given.
DEFAULT_REFINE_ROUNDS = 4
#: Grid phases per step (theta = j/K) when none are given.
DEFAULT_PHASES = 8
#: Steps of each verification pass in [h/2, h] (h: the answer being verified) when none are given.
DEFAULT_VERIFY_STEPS = 16

ROLE_GRID, ROLE_REFERENCE, ROLE_REFINE, ROLE_VERIFY = "grid", "reference", "refine", "verify"
#: The axis of the couplings (its values are names, not numbers).
COUPLING_AXIS = "coupling"


def axis_text(name: str, value: "float | str", short: bool = False) -> str:
    """An axis value in words: "controller.gamma=20" ("gamma=20" when ``short``), "coupling=guard"."""
    if name == COUPLING_AXIS:
        return f"{name}={value}"
    return f"{name.split('.', 1)[1] if short else name}={value:g}"


class StudyError(ScenarioError):
    """A study that cannot be run, with a message that names the bad value."""


def check_use(names: Sequence[str], couplings: Sequence[str], option: str = "--couplings") -> None:
    """An element's parameters (``layer.NAME``, ``controller.tank_allowance`` among ``names``) only
    in a study one of whose ``couplings`` uses them: elsewhere they would change nothing (``rpic
    run`` refuses them likewise; scenario.uses)."""
    check_members(tuple(couplings), COUPLINGS, "coupling")  # an unknown one is what to say first
    split = [tuple(n.split(".", 1)) for n in names if n.split(".", 1)[0] in FMU_OF]
    check_parameter_use(split, couplings, option, StudyError)


def axes_of(coupling: str, axes: Sequence[tuple[str, float]]) -> tuple[tuple[str, float], ...]:
    """The grid axes a run of ``coupling`` has: not those of parameters it does not use (the
    layer's without the layer)."""
    return tuple((n, v) for n, v in axes if n == COUPLING_AXIS or uses(coupling, *n.split(".", 1)))


def round_sig(x: float, digits: int = 3) -> float:
    """x rounded to ``digits`` significant digits (steps that read well and hash stably)."""
    return float(f"{x:.{digits - 1}e}")


def log_steps(lo: float, hi: float, count: int) -> tuple[float, ...]:
    """``count`` steps log-spaced from lo to hi inclusive, rounded to 3 significant digits."""
    if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 < lo < hi):
        raise StudyError(f"log-spaced steps need 0 < min < max, got min={lo!r}, max={hi!r}")
    if count < 2:
        raise StudyError(f"log-spaced steps need a count of at least 2, got {count!r}")
    r = (hi / lo) ** (1.0 / (count - 1))
    return tuple(round_sig(lo * r**i) for i in range(count))


def parse_steps(text: str) -> tuple[float, ...]:
    """'1e-4,2e-4,5e-4' (a list) or '1e-4:2e-2:13' (min:max:count, log-spaced)."""
    text = text.strip()
    if not text:
        raise StudyError("--steps is empty; give a list (1e-4,2e-4,5e-4) or min:max:count (1e-4:2e-2:13)")
    if ":" in text:
        parts = text.split(":")
        if len(parts) != 3:
            raise StudyError(f"--steps {text!r}: expected min:max:count, e.g. 1e-4:2e-2:13")
        try:
            lo, hi, n = float(parts[0]), float(parts[1]), int(parts[2])
        except ValueError:
            raise StudyError(f"--steps {text!r}: expected min:max:count with numbers, e.g. 1e-4:2e-2:13") from None
        return log_steps(lo, hi, n)
    return tuple(_number(p, "--steps") for p in text.split(","))


def _number(text: str, what: str) -> float:
    try:
        return float(text.strip())
    except ValueError:
        raise StudyError(f"{what}: {text.strip()!r} is not a number") from None


def parse_axis(text: str) -> tuple[str, tuple[float, ...]]:
    """'controller.gamma=20,50,100' -> ('controller.gamma', (20.0, 50.0, 100.0))."""
    name, sep, values = text.partition("=")
    if not sep:
        raise StudyError(f"--grid {text!r} is not of the form plant.NAME=V1,V2 or controller.NAME=V1,V2")
    who, pname, _ = parse_assignment(f"{name.strip()}=0")  # checks the NAME form
    if not values.strip():
        raise StudyError(f"--grid {text!r}: the axis {who}.{pname} has no values (empty grid)")
    return f"{who}.{pname}", tuple(_number(v, f"--grid {who}.{pname}") for v in values.split(","))


def parse_list(text: str, what: str) -> tuple[str, ...]:
    """'a,b' -> ('a', 'b'); an empty item ('a,', 'a,,b') is refused, not dropped: it is a typo."""
    if not text.strip():
        raise StudyError(f"{what} is empty")
    items = tuple(s.strip() for s in text.split(","))
    if "" in items:
        raise StudyError(f"{what} {text!r} has an empty item; write A,B")
    return items


@dataclass(frozen=True)
class RunSpec:
    """One run of a study: its scenario, why it is run and which group it belongs to."""

    scenario: Scenario
    role: str
    axes: tuple[tuple[str, float], ...]  # the extra axes' values of its group

    @property
    def step(self) -> float:
        return self.scenario.step

    @property
    def phase(self) -> float:
        return self.scenario.phase

    @property
    def group(self) -> tuple:
        return group_of(self.scenario.case, self.scenario.algorithm, self.axes)


def group_of(case: str, algorithm: str, axes: Iterable[tuple[str, float]]) -> tuple:
    return (case, algorithm, tuple(axes))


@dataclass(frozen=True)
class Study:
    """The grid of a step-size study, validated on construction."""

    steps: tuple[float, ...] = field(default_factory=lambda: log_steps(*DEFAULT_STEP_RANGE))
    cases: tuple[str, ...] = tuple(CASES)
    algorithms: tuple[str, ...] = tuple(ALGORITHMS)
    grid: tuple[tuple[str, tuple[float, ...]], ...] = ()
    base: Scenario = field(default_factory=Scenario)  # plant/controller overrides, stop, start
    reference_step: Optional[float] = None  # default: min(steps) / REFERENCE_DIVISOR
    refine: int = 0  # bisection rounds for the largest passive step
    phases: int = DEFAULT_PHASES  # K: every step is run at the grid phases theta = j/K
    verify: int = DEFAULT_VERIFY_STEPS  # steps per verification pass over [h/2, h]; 0: no verification
    #: the couplings compared; only zoh (the default): no coupling axis, the study of before
    couplings: tuple[str, ...] = ("zoh",)

    def __post_init__(self) -> None:
        object.__setattr__(self, "steps", tuple(float(h) for h in self.steps))
        object.__setattr__(self, "grid", tuple((n, tuple(float(v) for v in vs)) for n, vs in self.grid))
        validate_steps(self.steps, self.base.stop - self.base.start)
        check_members(self.cases, CASES, "case")
        check_members(self.algorithms, ALGORITHMS, "algorithm")
        check_members(self.couplings, COUPLINGS, "coupling")
        seen = set()
        for name, values in self.grid:
            who, _, pname = name.partition(".")
            if who not in FMU_OF or not pname:
                raise StudyError(f"grid axis {name!r} must be plant.NAME, controller.NAME or layer.NAME")
            if name in seen:
                raise StudyError(f"grid axis {name!r} is given twice")
            seen.add(name)
            if not values:
                raise StudyError(f"grid axis {name!r} has no values (empty grid)")
            bad = [v for v in values if not math.isfinite(v)]
            if bad:
                raise StudyError(f"grid axis {name!r}: {bad[0]!r} is not a finite number")
            if len(set(values)) != len(values):
                raise StudyError(f"grid axis {name!r} repeats a value: {list(values)}")
        overridden = {f"{who}.{n}" for who in FMU_OF for n in getattr(self.base, who, {})}
        both = [n for n, _ in self.grid if n in overridden]
        if both:  # the axis would replace the override in every run: one of them is a mistake
            raise StudyError(f"{both[0]} is both set for every run (--set, or the study file's table) and a grid "
                             f"axis; give it one way")
        check_use([f"{who}.{n}" for who, n in self.base.overrides()] + [n for n, _ in self.grid],
                  self.couplings if self.couplings != ("zoh",) else (self.base.coupling,))  # no axis: the base's
        ref = self.ref_step
        if not (math.isfinite(ref) and 0.0 < ref < self.steps[0]):
            raise StudyError(f"reference step {ref!r} must be positive and below the smallest step {self.steps[0]!r}")
        if isinstance(self.refine, bool) or not isinstance(self.refine, int) or self.refine < 0:
            raise StudyError(f"refine must be a whole number of bisection rounds >= 0, got {self.refine!r}")
        if isinstance(self.phases, bool) or not isinstance(self.phases, int) or self.phases < 1:
            raise StudyError(f"phases must be a whole number of grid phases >= 1, got {self.phases!r}")
        if isinstance(self.verify, bool) or not isinstance(self.verify, int) or self.verify < 0:
            raise StudyError(f"verify must be a whole number of steps >= 0, got {self.verify!r}")

    @property
    def ref_step(self) -> float:
        return float(self.reference_step) if self.reference_step is not None else self.steps[0] / REFERENCE_DIVISOR

    def phase_values(self) -> tuple[float, ...]:
        """The grid phases theta = j/K, j = 0..K-1."""
        return tuple(j / self.phases for j in range(self.phases))

    def verify_phase_values(self) -> tuple[float, ...]:
        """The verification pass's phases: j/(2K), twice as dense, the grid's phases among them."""
        return tuple(j / (2 * self.phases) for j in range(2 * self.phases))

    def combinations(self) -> list[tuple[tuple[str, float], ...]]:
        """Every combination of the extra axes (one empty combination when there are none)."""
        names = [n for n, _ in self.grid]
        combos = [tuple(zip(names, vals)) for vals in itertools.product(*(v for _, v in self.grid))]
        if self.couplings == ("zoh",):
            return combos
        out: list[tuple[tuple[str, float], ...]] = []
        for c in self.couplings:  # a coupling without the layer has no layer axes: one group, not one per value
            for combo in combos:
                group = ((COUPLING_AXIS, c),) + axes_of(c, combo)
                if group not in out:
                    out.append(group)
        return out

    def scenario(self, case: str, algorithm: str, step: float, axes: Sequence[tuple[str, float]],
                 phase: float = 0.0) -> Scenario:
        over: dict[str, dict[str, float]] = {PLANT: dict(self.base.plant), CONTROLLER: dict(self.base.controller),
                                             LAYER: dict(self.base.layer)}
        coupling = self.base.coupling
        for name, value in axes:
            if name == COUPLING_AXIS:
                coupling = value
                continue
            who, _, pname = name.partition(".")
            over[who][pname] = value
        # an element's parameters go to the groups whose coupling uses them (an axis over them is
        # one of those groups', and the other couplings of the study run without them)
        return Scenario(case=case, plant=over[PLANT], controller=over[CONTROLLER], step=step,
                        stop=self.base.stop, start=self.base.start, algorithm=algorithm, phase=phase,
                        coupling=coupling, layer=over[LAYER]).only_used()

    def groups(self) -> list[tuple]:
        return [group_of(c, a, ax) for c in self.cases for a in self.algorithms for ax in self.combinations()]

    def reference(self, group: tuple) -> RunSpec:
        """The group's truth: its case and parameters at the reference step, with the torque held
        (zoh) whatever the group's coupling: every element vanishes as h shrinks, so all couplings
        are measured against the same continuous-time limit (and share its run)."""
        case, algorithm, axes = group
        truth = replace(self.scenario(case, algorithm, self.ref_step, axes), coupling="zoh").only_used()
        return RunSpec(truth, ROLE_REFERENCE, axes)

    def at_step(self, group: tuple, step: float, role: str, phases: Optional[Sequence[float]] = None) -> list[RunSpec]:
        """The runs of ``group`` at ``step``, one per phase (default: the grid phases)."""
        case, algorithm, axes = group
        return [RunSpec(self.scenario(case, algorithm, step, axes, theta), role, axes)
                for theta in (self.phase_values() if phases is None else phases)]

    def runs(self) -> list[RunSpec]:
        """The grid runs (every step at every phase) and one reference run per group."""
        out = []
        for group in self.groups():
            out.append(self.reference(group))
            for h in self.steps:
                out += self.at_step(group, h, ROLE_GRID)
        return out


def validate_steps(steps: Sequence[float], span: float) -> None:
    """Steps must be finite, positive, strictly increasing and shorter than the run."""
    if not steps:
        raise StudyError("the step list is empty (empty grid)")
    for h in steps:
        if not math.isfinite(h) or h <= 0.0:
            raise StudyError(f"every step must be a finite positive number of seconds, got {h!r} in {list(steps)}")
    for a, b in zip(steps, steps[1:]):
        if not b > a:
            raise StudyError(f"steps must be sorted in strictly increasing order: {b!r} follows {a!r} in {list(steps)}")
    if steps[-1] >= span:
        raise StudyError(f"the largest step {steps[-1]!r} s is not shorter than the run ({span!r} s)")


def check_members(items: Sequence[str], known: Iterable[str], what: str) -> None:
    known = list(known)
    if not items:
        raise StudyError(f"no {what} given (empty grid)")
    for it in items:
        if it not in known:
            raise StudyError(f"unknown {what} {it!r}; choose from {', '.join(known)}")
    if len(set(items)) != len(items):
        raise StudyError(f"{'an' if what[0] in 'aeiou' else 'a'} {what} is given twice: {list(items)}")


def check_parameters(study: Study) -> None:
    """Raise StudyError naming a parameter the FMUs do not have or a value they would refuse, in
    any group's runs (its grid runs and its reference differ only in step and phase): costs no run."""
    for group in study.groups():
        for spec in (study.reference(group), *study.at_step(group, study.steps[0], ROLE_GRID, (0.0,))):
            try:
                spec.scenario.effective_parameters()
            except ScenarioError as e:
                raise StudyError(str(e)) from None


# -- the study file -----------------------------------------------------------------------------
#: a study file's keys, in the order its help lists them; the tables last
STUDY_KEYS = ("steps", "cases", "algorithms", "couplings", "stop", "start", "reference_step", "refine", "phases", "verify",
              "grid", PLANT, CONTROLLER, LAYER)
STUDY_TABLES = ("grid", PLANT, CONTROLLER, LAYER)


def load_study(path: Path, couplings: Optional[Sequence[str]] = None) -> dict:
    """Read a TOML study file into keyword arguments of :class:`Study` (validated when the
    Study is made). Keys: steps (a list, or {min, max, count}), cases, algorithms, couplings, stop, start,
    reference_step, refine, phases, verify, [grid] (NAME = [values]), [plant], [controller] and
    [layer] (base overrides). ``couplings``: the command line's, which replace the file's, so
    that the tables are checked against the couplings the study runs (an element's parameters need
    a coupling that uses them).
    """
    data = read_toml(path, "study file", set(STUDY_KEYS), StudyError)
    where = f"study file {str(Path(path))!r}"
    out: dict = {}
    if "steps" in data:
        s = data["steps"]
        if isinstance(s, dict):
            missing = {"min", "max", "count"} - set(s)
            if missing:
                raise StudyError(f"{where}: steps = {{min, max, count}} lacks {sorted(missing)}")
            extra = set(s) - {"min", "max", "count"}
            if extra:  # a misspelt key would be a study of other steps than meant
                raise StudyError(f"{where}: steps = {{min, max, count}} has no key {sorted(extra)[0]!r}")
            count = _num(s["count"], where, "steps.count")
            if count != int(count):
                raise StudyError(f"{where}: steps.count must be a whole number of steps, got {s['count']!r}")
            out["steps"] = log_steps(_num(s["min"], where, "steps.min"), _num(s["max"], where, "steps.max"),
                                     int(count))
        elif isinstance(s, list):
            out["steps"] = tuple(_num(v, where, "steps") for v in s)
        else:
            raise StudyError(f"{where}: steps must be a list of seconds or {{min, max, count}}, got {s!r}")
    for key in ("cases", "algorithms", "couplings"):
        if key in data:
            v = data[key]
            if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
                raise StudyError(f"{where}: {key} must be a list of names, got {v!r}")
            out[key] = tuple(v)
    grid = data.get("grid", {})
    if not isinstance(grid, dict):
        raise StudyError(f"{where}: [grid] must be a table of \"plant.NAME\" = [values]")
    axes = []
    for name, values in grid.items():
        if not isinstance(values, list):
            values = [values]
        axes.append((name, tuple(_num(v, where, f"grid {name}") for v in values)))
    out["grid"] = tuple(axes)
    base = {}
    for who in (PLANT, CONTROLLER, LAYER):
        table = data.get(who, {})
        if not isinstance(table, dict):
            raise StudyError(f"{where}: [{who}] must be a table of NAME = number")
        base[who] = {k: _num(v, where, f"{who}.{k}") for k, v in table.items()}
    timing = {k: _num(data[k], where, k) for k in ("stop", "start") if k in data}
    first = (out.get("cases") or ("",))[0]  # [controller] is checked against a case the study runs
    try:  # every value here is the file's (the couplings aside, which the tables are checked against)
        out["base"] = Scenario(plant=base[PLANT], controller=base[CONTROLLER], layer=base[LAYER], **timing,
                               **({"case": first} if first in CASES else {}))
        check_use([f"{who}.{n}" for who, n in out["base"].overrides()], couplings or out.get("couplings") or ("zoh",))
    except ScenarioError as e:  # a StudyError too
        raise StudyError(f"{where}: {e}") from None
    if "reference_step" in data:
        out["reference_step"] = _num(data["reference_step"], where, "reference_step")
    if "refine" in data:
        r = data["refine"]
        if isinstance(r, bool):
            r = DEFAULT_REFINE_ROUNDS if r else 0
        if not isinstance(r, int):
            raise StudyError(f"{where}: refine must be true/false or a number of rounds, got {r!r}")
        out["refine"] = r
    for key in ("phases", "verify"):
        if key in data:
            v = data[key]
            if isinstance(v, bool) or not isinstance(v, int):
                raise StudyError(f"{where}: {key} must be a whole number, got {v!r}")
            out[key] = v
    return out


def _num(v: object, where: str, what: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise StudyError(f"{where}: {what} = {v!r} is not a number")
    return float(v)
