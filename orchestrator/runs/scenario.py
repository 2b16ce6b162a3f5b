"""Scenarios: which case, which parameter overrides, which step, stop time and algorithm.

The default scenario is NOTES 3's: its values are the FMUs' parameter defaults (one place, the
tables of plant/params.py and controller/params.py), so a scenario only records overrides.
"""
from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Iterable, Mapping, Optional, Sequence

from controller.centre import MAX_SUBSTEP as CONTROLLER_SUBSTEP
from controller.params import CONTROLLER_PARAMETERS, ControllerParams
from controller.passivity_layer import LAYER_PARAMETERS, LayerParams
from orchestrator.errors import BadInput
from orchestrator.master.algorithms import ALGORITHMS
from orchestrator.master.limits import environment_limit
from orchestrator.runs.coupling import (COUPLING_PARAMETERS, COUPLINGS, CONTROLLER, FMU_OF, LAYER, LOOP,  # noqa: F401
                                        PLANT)
from plant.params import PLANT_PARAMETERS, Parameter, defaults, plant_settings

#: Each FMU's parameter table (plant/params.py, controller/params.py, controller/passivity_layer.py),
#: by simulator.
PARAMETERS_OF: dict[str, Mapping[str, Parameter]] = {PLANT: PLANT_PARAMETERS, CONTROLLER: CONTROLLER_PARAMETERS,
                                                     LAYER: LAYER_PARAMETERS}
#: What each FMU builds from its parameters at initialization, by simulator: the checks of values
#: together (ValueError), the same code the FMUs run.
SETTINGS_OF = {PLANT: plant_settings, CONTROLLER: ControllerParams.from_values, LAYER: LayerParams.from_values}
#: Every parameter's default, by simulator.
DEFAULTS_OF: dict[str, dict[str, float]] = {who: defaults(table) for who, table in PARAMETERS_OF.items()}

#: The paper's three cases (Section 5) and the non-passive IC baseline.
CASES: dict[str, dict[str, float]] = {
    "pic_exact": {"mode": 1, "mass_scale": 1.0},
    "pic_mass1.8": {"mode": 1, "mass_scale": 1.8},
    "rpic": {"mode": 2, "mass_scale": 1.0},
    "ic": {"mode": 0, "mass_scale": 1.0},
}
CASE_LABELS = {
    "pic_exact": "PIC, exact model",
    "pic_mass1.8": "PIC, m_hat = 1.8 m",
    "rpic": "RPIC",
    "ic": "IC (alpha = 1)",
}
PAPER_CASES = ("pic_exact", "pic_mass1.8", "rpic")


class ScenarioError(BadInput):
    """A scenario that cannot be run, with a message that says what to fix."""


#: A run may make at most this many RK4 substeps of the plant (each communication step makes
#: ceil(h / max_substep) of them, at least one): about a day of computing here, far beyond any
#: real run (the paper's 8 s at the defaults make 32 000). RPIC_MAX_SUBSTEPS changes it.
DEFAULT_MAX_SUBSTEPS = 1e9


def max_substeps() -> float:
    """The bound in force: RPIC_MAX_SUBSTEPS, default 1e9."""
    return environment_limit("RPIC_MAX_SUBSTEPS", DEFAULT_MAX_SUBSTEPS, error=ScenarioError)


def work_estimate(span: float, step: float, max_substep: float) -> tuple[float, float]:
    """(communication steps, plant RK4 substeps) of a run over ``span`` seconds; floats, so an
    absurd run gives a huge number (or inf) instead of an overflow."""
    def ceil(x: float) -> float:
        return float(math.ceil(x)) if math.isfinite(x) else x

    with_steps = span / step
    per_step = max(1.0, ceil(step / max_substep), ceil(step / CONTROLLER_SUBSTEP))
    return with_steps, with_steps * per_step


@dataclass(frozen=True)
class Scenario:
    """One closed-loop run: case, overrides on the FMU defaults, timing and algorithm."""

    case: str = "pic_exact"
    plant: Mapping[str, float] = field(default_factory=dict)
    controller: Mapping[str, float] = field(default_factory=dict)
    step: float = 1e-3
    stop: float = 8.0
    start: float = 0.0
    algorithm: str = "gauss-seidel"
    #: grid phase theta in [0, 1): the first communication step is theta h long (0: none)
    phase: float = 0.0
    #: how the torque reaches the plant (orchestrator/runs/coupling.py)
    coupling: str = "zoh"
    layer: Mapping[str, float] = field(default_factory=dict)  # PassivityLayer overrides (coupling layer)

    def __post_init__(self) -> None:
        if self.case not in CASES:
            raise ScenarioError(f"unknown case {self.case!r}; choose one of {', '.join(CASES)}")
        for name in ("step", "stop", "start", "phase"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):  # TOML's true is no step
                raise ScenarioError(f"{name} must be a finite number, got {v!r}")
        if not self.step > 0.0:
            raise ScenarioError(f"step must be positive, got {self.step!r}")
        if not 0.0 <= self.phase < 1.0:
            raise ScenarioError(f"phase must be in [0, 1), got {self.phase!r}")
        if not self.stop > self.start:
            raise ScenarioError(f"stop ({self.stop!r}) must be after start ({self.start!r})")
        if self.algorithm not in ALGORITHMS:
            raise ScenarioError(f"unknown algorithm {self.algorithm!r}; choose {' or '.join(ALGORITHMS)}")
        self._check_case_parameters()
        self._check_coupling()

    def _check_coupling(self) -> None:
        """A known coupling; its own parameters set by it, not by overrides. (Whether the coupling
        uses an element's parameters is the run's check, ``effective_parameters``: a study's base
        scenario holds those of every coupling it runs.)"""
        if self.coupling not in COUPLINGS:
            raise ScenarioError(f"unknown coupling {self.coupling!r}; choose one of {', '.join(COUPLINGS)}")
        for who, name in COUPLING_PARAMETERS:
            if name in getattr(self, who):
                owner = [c for c in COUPLINGS.values() if name in c.parameters.get(who, {})]
                raise ScenarioError(f"{who}.{name} is set by the coupling: choose coupling "
                                    f"{' or '.join(c.name for c in owner) or 'zoh'} (--coupling; --couplings in a "
                                    f"sweep) instead of setting it")

    def _check_case_parameters(self) -> None:
        """The case is the controller's mode: a ``mode`` override that contradicts it is refused
        (a run labelled RPIC must be one). ``mass_scale`` is a model error on top of the case: its
        value is the run's, and labels say it (``label``)."""
        if "mode" not in self.controller:
            return
        mode, want = self.controller["mode"], CASES[self.case]["mode"]
        if mode != want:
            same = [c for c, v in CASES.items() if v["mode"] == mode]
            if not same:  # not a mode at all: say what the modes are
                raise ScenarioError(f"controller.mode={mode:g} is not a mode: the modes are 0 (IC), 1 (PIC) and 2 "
                                    f"(RPIC), and the case sets it (--case)")
            raise ScenarioError(f"controller.mode={mode:g} contradicts case {self.case!r} (mode {want:g}); "
                                f"the case sets the mode: choose case {' or '.join(same)} (--case; --cases in a sweep; "
                                f"reproduce runs every case) instead of setting controller.mode")

    @property
    def label(self) -> str:
        """What the run is, from its parameters: the case's label, or, when mass_scale is not the
        case's, the mode with the model error that is actually used (e.g. "PIC, m_hat = 1.5 m");
        a coupling other than zoh in brackets ("RPIC (guard)")."""
        values = {**CASES[self.case], **self.controller}
        scale, mode = values["mass_scale"], values["mode"]
        via = "" if self.coupling == "zoh" else f" ({self.coupling})"
        if scale == CASES[self.case]["mass_scale"] or mode == 2:  # RPIC uses no estimate
            return CASE_LABELS[self.case] + via
        name = {0: "IC (alpha = 1)", 1: "PIC"}[int(mode)]
        return f"{name}, {'exact model' if scale == 1.0 else f'm_hat = {scale:g} m'}{via}"

    @property
    def simulators(self) -> tuple[str, ...]:
        """The simulators of the run's coupling, in the order the master adds them."""
        return COUPLINGS[self.coupling].simulators

    def parameters(self) -> dict[str, dict[str, float]]:
        """FMU parameters to set, by simulator: the case's and the coupling's, then the overrides."""
        own = COUPLINGS[self.coupling].parameters
        out = {PLANT: {**self.plant, **own.get(PLANT, {})},
               CONTROLLER: {**CASES[self.case], **self.controller, **own.get(CONTROLLER, {})}}
        if LAYER in self.simulators:
            out[LAYER] = {**own.get(LAYER, {}), **self.layer}
        return out

    def overrides(self) -> list[tuple[str, str]]:
        """(simulator, name) of every override, in the order given."""
        return [(who, n) for who in (PLANT, CONTROLLER, LAYER) for n in getattr(self, who)]

    def only_used(self) -> "Scenario":
        """This scenario without the overrides its coupling does not use (``uses``): what a
        study or a budget gives each of its couplings' runs from one base."""
        keep = {who: {n: v for n, v in getattr(self, who).items() if uses(self.coupling, who, n)}
                for who in (PLANT, CONTROLLER, LAYER)}
        return replace(self, **keep)

    def effective_parameters(self) -> dict[str, dict[str, float]]:
        """Every parameter's value for the run, by simulator: the defaults, then the case's and
        the overrides. Raises ScenarioError naming an unknown parameter, one the coupling does not
        use (``uses``), a value out of its range or values the FMU refuses together (its own
        settings' checks: a zero wall normal)."""
        for who in (PLANT, CONTROLLER, LAYER):
            check_names(who, getattr(self, who))
        check_use(self.overrides(), (self.coupling,))
        out = {}
        for who, values in self.parameters().items():  # the overrides' names checked above; the rest are ours
            table = PARAMETERS_OF[who]
            try:
                for name, v in values.items():
                    table[name].check(v)
                out[who] = {n: float(v) for n, v in {**DEFAULTS_OF[who], **values}.items()}
                SETTINGS_OF[who](out[who])
            except ValueError as e:
                raise ScenarioError(f"{who}.{e}") from None
        self.check_work(out[PLANT]["max_substep"])
        return out

    def check_work(self, max_substep: float) -> None:
        """Refuse up front, with the estimate, a run whose plant would make more RK4 substeps than
        the limit (``max_substeps``): a stop time and substep that would take absurdly long. Not
        in __post_init__: the limit is the run's, not that of every scenario on the way to it (the
        defaults' 8 s, before --stop and --step apply)."""
        if self.step > self.stop - self.start:  # the run would be one step of another length than asked for
            raise ScenarioError(f"step {self.step:g} s is longer than the run, {self.stop - self.start:g} s from "
                                f"{self.start:g} to {self.stop:g} s; shorten the step or lengthen the run")
        steps, substeps = work_estimate(self.stop - self.start, self.step, max_substep)
        limit = max_substeps()
        if not steps <= limit:
            raise ScenarioError(f"step {self.step!r} s from {self.start!r} to {self.stop!r} s makes {steps:.3g} "
                                f"communication steps, above the limit of {limit:.3g} steps and substeps of a run; "
                                f"lengthen the step or shorten the run (RPIC_MAX_SUBSTEPS raises the limit)")
        if not substeps <= limit:
            raise ScenarioError(f"this run would make about {substeps:.3g} RK4 substeps ({steps:.3g} communication "
                                f"steps of {self.step:g} s, substeps of at most plant.max_substep = {max_substep:g} s), "
                                f"above the limit of {limit:.3g}; shorten the run or lengthen plant.max_substep "
                                f"(RPIC_MAX_SUBSTEPS raises the limit)")

    def with_overrides(self, assignments: Mapping[str, Mapping[str, float]]) -> "Scenario":
        return replace(
            self,
            plant={**self.plant, **assignments.get(PLANT, {})},
            controller={**self.controller, **assignments.get(CONTROLLER, {})},
            layer={**self.layer, **assignments.get(LAYER, {})},
        )


def uses(coupling: str, who: str, name: str) -> bool:
    """Whether a run of ``coupling`` uses parameter ``who.name``: an FMU's only when the coupling
    has that FMU (the layer's), and one that needs a switch (the table's ``needs``: tank_allowance,
    coupling_tank = 1) only when the coupling sets it. A name no table has counts as used (check_names
    and check_use refuse it)."""
    c = COUPLINGS[coupling]
    if who not in c.simulators:
        return False
    p = PARAMETERS_OF[who].get(name)
    if p is None or p.needs is None:
        return True
    switch, value = p.needs
    return c.parameters.get(who, {}).get(switch, DEFAULTS_OF[who][switch]) == value


def what_uses(who: str, name: str) -> tuple[str, list[str]]:
    """("who.name is <what it belongs to>", the couplings that use it), for a refusal of a
    parameter the run's coupling does not use."""
    p = PARAMETERS_OF[who][name]
    owners = [c for c in COUPLINGS if uses(c, who, name)]
    what = (f"a parameter of {FMU_OF[who]}.fmu" if p.needs is None else
            f"used only with {who}.{p.needs[0]} = {p.needs[1]}, which coupling {' or '.join(owners)} sets")
    return f"{who}.{name} is {what}", owners


def first_unused(names: Sequence[tuple[str, str]], couplings: Sequence[str],
                 error: type[ScenarioError] = ScenarioError) -> Optional[tuple[str, str]]:
    """The first (simulator, name) of ``names`` that no run of ``couplings`` uses (it would change
    nothing), None when each is used; ``error`` for a name no table has (check_names' refusal:
    a typo is what to say, whichever coupling runs)."""
    for who, name in names:
        if name not in PARAMETERS_OF[who]:
            try:
                check_names(who, [name])
            except ScenarioError as e:
                raise error(str(e)) from None
        if not any(uses(c, who, name) for c in couplings):
            return who, name
    return None


def check_use(names: Sequence[tuple[str, str]], couplings: Sequence[str], option: str = "--coupling",
              error: type[ScenarioError] = ScenarioError) -> None:
    """Refuse what ``first_unused`` finds. ``option`` is the command's (--coupling for one
    coupling, --couplings), and the message names the couplings that use it."""
    unused = first_unused(names, couplings, error)
    if unused is None:
        return
    what, owners = what_uses(*unused)
    if option == "--coupling":
        raise error(f"{what}; coupling {couplings[0]!r} does not use it: add --coupling {' or '.join(owners)}")
    raise error(f"{what}; no coupling run here ({', '.join(couplings)}) uses it: add {' or '.join(owners)} to "
                f"{option}")


def check_runs(scenario: Scenario, couplings: Optional[Sequence[str]] = None, values: bool = True) -> None:
    """What a command that runs ``scenario`` under each of ``couplings`` (None: its own, and the
    option --coupling) refuses before any run: a parameter none of them uses, then (``values``)
    each run's values, as the run checks them (``effective_parameters``)."""
    check_use(scenario.overrides(), couplings or (scenario.coupling,), "--couplings" if couplings else "--coupling")
    for c in (couplings or (scenario.coupling,)) if values else ():
        replace(scenario, coupling=c).only_used().effective_parameters()


def check_names(who: str, names: Iterable[str]) -> None:
    """Raise ScenarioError naming every name that is not a parameter of ``who``'s FMU."""
    known = PARAMETERS_OF[who]
    unknown = [n for n in names if n not in known]
    if unknown:
        raise ScenarioError(f"{who} ({FMU_OF[who]}.fmu) has no parameter {', '.join(repr(u) for u in unknown)}; "
                            f"known: {', '.join(known)}")


_ASSIGNMENT = re.compile(r"^\s*(plant|controller|layer)\.([A-Za-z_][A-Za-z0-9_]*(?:\[[0-9]+\])?)\s*=\s*(.+?)\s*$")


def parse_assignment(text: str) -> tuple[str, str, float]:
    """'controller.gamma=50' -> ('controller', 'gamma', 50.0)."""
    m = _ASSIGNMENT.match(text)
    if not m:
        raise ScenarioError(
            f"--set {text!r} is not of the form plant.NAME=VALUE, controller.NAME=VALUE or layer.NAME=VALUE "
            f"(e.g. controller.gamma=50 or plant.wall_point[1]=0.57)"
        )
    who, name, raw = m.groups()
    try:
        value = float(raw)
    except ValueError:
        raise ScenarioError(f"--set {text!r}: {raw!r} is not a number") from None
    return who, name, value


def parse_assignments(texts: Sequence[str]) -> dict[str, dict[str, float]]:
    out: dict[str, dict[str, float]] = {PLANT: {}, CONTROLLER: {}, LAYER: {}}
    for t in texts:
        who, name, value = parse_assignment(t)
        if name in out[who] and out[who][name] != value:  # which one was meant: the last silently won
            raise ScenarioError(f"{who}.{name} is set twice, to {out[who][name]:g} and {value:g}; set it once")
        out[who][name] = value
    return out


def read_toml(path: Path, what: str, known: set[str], error: type[ScenarioError] = ScenarioError,
              taken: Optional[set[str]] = None) -> dict:
    """The top-level table of a TOML file (``what``: "scenario file", "study file", ...), with
    a missing file, bad TOML or an unknown key reported as ``error`` naming the file, and the
    keys the command takes (``taken``, default: all it knows) as what to write instead."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise error(f"{what} {str(path)!r} does not exist") from None
    except OSError as e:  # a folder, a file this user may not read: the path given is to fix
        raise error(f"{what} {str(path)!r} cannot be read: {e.strerror or e}") from None
    except UnicodeDecodeError as e:
        raise error(f"{what} {str(path)!r} is not a text (UTF-8) file: {e.reason} at byte {e.start}") from None
    except tomllib.TOMLDecodeError as e:
        raise error(f"{what} {str(path)!r} is not valid TOML: {e}") from None
    extra = set(data) - known
    if extra:
        raise error(f"{what} {str(path)!r}: unknown key(s) {sorted(extra)}; known: {sorted(known if taken is None else taken)}")
    return data


def load_toml(path: Path, unused: Mapping[str, str] = {}, under: Mapping[str, object] = {},
              over: Mapping[str, object] = {}) -> Scenario:
    """A scenario file: top-level case, step, stop, start, algorithm, phase, coupling; tables
    [plant], [controller], [layer]. ``unused``: keys the command reading it takes elsewhere, with
    where (a key it would drop is refused, not ignored). ``under`` and ``over``: top-level values
    below the file's and above them (the command line's), applied before the Scenario is made, so
    that its tables are checked against the case and coupling the run has."""
    top = ("case", "step", "stop", "start", "algorithm", "phase", "coupling")
    known = {*top, PLANT, CONTROLLER, LAYER}  # the keys this command replaces are known, and refused below
    data = read_toml(path, "scenario file", known, taken=known - set(unused))
    for key, instead in unused.items():
        if key in data:
            raise ScenarioError(f"scenario file {str(path)!r}: {key} = {data[key]!r} would not be used ({instead}); "
                                f"drop it from the file")
    tables = {}
    for who in (PLANT, CONTROLLER, LAYER):
        table = data.get(who, {})
        if not isinstance(table, dict):
            raise ScenarioError(f"scenario file {str(path)!r}: [{who}] must be a table of NAME = number")
        for k, v in table.items():
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ScenarioError(f"scenario file {str(path)!r}: {who}.{k} = {v!r} is not a number")
        tables[who] = {k: float(v) for k, v in table.items()}
    mine = {k: data[k] for k in top if k in data and k not in over}  # the file's values the run takes
    return Scenario(plant=tables[PLANT], controller=tables[CONTROLLER], layer=tables[LAYER], **{**under, **mine, **over})
