"""Write and read SSP 1.0 packages of the closed loop (SystemStructure.ssd plus both FMUs).

The SSD is written in the dialect libcosim's parser accepts (it matches literal prefixes, so
every element carries its ``ssd:``/``ssc:``/``ssv:`` prefix; the communication step is the OSP
annotation ``osp:FixedStepAlgorithm`` inside ``ssd:DefaultExperiment``), which is also valid
against the SSP 1.0 schema. The scenario's parameter values (its case's and its overrides)
are written; every other parameter keeps the default its FMU carries, so the package alone
describes the run. The case name and the coupling order, which SSP has no place for, travel in
an annotation of our own that other tools ignore.

Reading validates everything before anything runs: a clear :class:`SspError` names the element
at fault (the file, the SSD, the component, the parameter or the connection).
"""
from __future__ import annotations

import io
import math
import zipfile
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Mapping, Optional
from xml.etree import ElementTree as ET

from fmpy import read_model_description

from orchestrator.errors import BadInput
from orchestrator.master.simulator import check_fmu_archive, max_archive_bytes, size_refused, unsafe_entry_name
from orchestrator.runs.runner import fmu_paths
from orchestrator.runs.whole import replaced_whole
from orchestrator.runs.coupling import COUPLING_PARAMETERS, COUPLINGS, LAYER
from orchestrator.runs.scenario import CASES, CONTROLLER, FMU_OF, PLANT, Scenario, ScenarioError

SSD_NAME = "SystemStructure.ssd"
NS = {
    "ssd": "http://ssp-standard.org/SSP1/SystemStructureDescription",
    "ssc": "http://ssp-standard.org/SSP1/SystemStructureCommon",
    "ssv": "http://ssp-standard.org/SSP1/SystemStructureParameterValues",
    "osp": "http://opensimulationplatform.com/SSP/OSPAnnotations",
    "rpic": "https://github.com/rpic-cosim/ssp-annotations",
}
OSP_ANNOTATION = "com.opensimulationplatform"
RPIC_ANNOTATION = "org.rpic-cosim.scenario"
FMU_TYPE = "application/x-fmu-sharedlibrary"


def _article(word: str) -> str:
    return "an" if word[:1] in "aeiou" else "a"


class SspError(ScenarioError):
    """An SSP package that cannot be run, with a message naming the element at fault."""


@dataclass(frozen=True)
class FmuInterface:
    """What an SSP check needs of an FMU: its model identifier and its variables."""

    model_identifier: str
    causality: dict[str, str]  # variable name -> causality
    type: dict[str, str]  # variable name -> Real / Integer / Boolean / String

    @classmethod
    def read(cls, fmu: "str | Path | io.BytesIO") -> "FmuInterface":
        md = read_model_description(fmu, validate=False)
        return cls(md.coSimulation.modelIdentifier,
                   {v.name: v.causality for v in md.modelVariables},
                   {v.name: v.type for v in md.modelVariables})

    def parameters(self) -> list[str]:
        return [n for n, c in self.causality.items() if c == "parameter"]


@dataclass(frozen=True)
class SspComponent:
    """One ssd:Component: its name, its FMU inside the package, its parameter values."""

    name: str
    source: str
    fmu: FmuInterface
    parameters: dict[str, float] = field(default_factory=dict)

    @property
    def role(self) -> str:
        """plant, controller or layer, from the FMU it runs."""
        return {v: k for k, v in FMU_OF.items()}[self.fmu.model_identifier]


@dataclass(frozen=True)
class SspSystem:
    """A validated SSP package of the closed loop."""

    path: Path
    components: dict[str, SspComponent]  # by role (plant, controller, layer)
    connections: list[tuple[str, str, str, str]]  # by role, like a coupling's connections
    coupling: str  # the coupling whose simulators and connections these are
    start: float
    stop: Optional[float]
    step: Optional[float]
    case: Optional[str]
    algorithm: Optional[str]

    def scenario(self, **overrides) -> Scenario:
        """The Scenario this package describes; keyword arguments (step, stop, case,
        algorithm) replace the package's values."""
        step = overrides.get("step") or self.step
        stop = overrides.get("stop") or self.stop
        if step is None:
            raise SspError(f"{self.path}: ssd:DefaultExperiment has no osp:FixedStepAlgorithm baseStepSize "
                           f"(the communication step); give one with --step")
        if stop is None:
            raise SspError(f"{self.path}: ssd:DefaultExperiment has no stopTime; give one with --stop")
        # the coupling's own parameters are the coupling's, not overrides (Scenario refuses those)
        own = lambda who: {k: v for k, v in self.components[who].parameters.items()  # noqa: E731
                           if (who, k) not in COUPLING_PARAMETERS}
        controller = own(CONTROLLER)
        if overrides.get("case"):  # an explicit case sets the mode and mass_scale the package had
            for name in CASES[overrides["case"]]:
                controller.pop(name, None)
        case = overrides.get("case") or self.case or _infer_case(controller)
        plant = own(PLANT)
        layer = dict(self.components[LAYER].parameters) if LAYER in self.components else {}
        return Scenario(case=case, plant=plant, controller=dict(controller), layer=layer,
                        step=float(step), stop=float(stop), start=self.start,
                        algorithm=overrides.get("algorithm") or self.algorithm or "gauss-seidel",
                        coupling=self.coupling)

    def extract_fmus(self, dest: Path) -> Path:
        """Write the package's FMUs into dest as ArmWall.fmu, ImpedanceController.fmu (and
        PassivityLayer.fmu): the names the master expects; returns dest."""
        dest = Path(dest)
        dest.mkdir(parents=True, exist_ok=True)
        with zipfile.ZipFile(self.path) as z:
            for role, comp in self.components.items():
                (dest / f"{FMU_OF[role]}.fmu").write_bytes(_read_member(z, comp.source, f"{self.path}: {comp.source}"))
        return dest


def _infer_case(controller: Mapping[str, float]) -> str:
    for name, values in CASES.items():
        if all(controller.get(k) == v for k, v in values.items()):
            return name
    mode = controller.get("mode", CASES["pic_exact"]["mode"])  # no exact match: the case of its mode
    return next((name for name, values in CASES.items() if values["mode"] == mode), "pic_exact")


# -- writing ----------------------------------------------------------------------------------
def _num(value: float) -> str:
    """A literal that reads back as the same double (boost and Python both parse it)."""
    return repr(float(value))


def parameter_values(scenario: Scenario, fmus: Mapping[str, FmuInterface]) -> dict[str, dict[str, float]]:
    """The parameters the scenario sets (its case's and its overrides), by role; an unknown
    name raises ScenarioError naming it. The others keep the FMU's own defaults: writing the
    modelDescription's start values instead would round some of them (pi/2 has 16 digits
    there), and the run would no longer be bit for bit the scenario's."""
    scenario.effective_parameters()  # refuses unknown names and values out of range
    return {role: {k: float(v) for k, v in values.items()} for role, values in scenario.parameters().items()}


def system_structure(scenario: Scenario, fmus: Mapping[str, FmuInterface],
                     parameters: Mapping[str, Mapping[str, float]]) -> str:
    """The text of SystemStructure.ssd for the scenario."""
    ssd, ssc, ssv = (f"{{{NS[p]}}}" for p in ("ssd", "ssc", "ssv"))
    for prefix, uri in NS.items():
        ET.register_namespace(prefix, uri)
    root = ET.Element(ssd + "SystemStructureDescription", version="1.0", name="rpic-loop")
    system = ET.SubElement(root, ssd + "System", name="loop",
                           description=f"2-link arm on a Kelvin-Voigt wall with the {scenario.case} controller")
    elements = ET.SubElement(system, ssd + "Elements")
    for role in scenario.simulators:
        fmu = fmus[role]
        comp = ET.SubElement(elements, ssd + "Component", name=role, source=f"resources/{FMU_OF[role]}.fmu",
                             type=FMU_TYPE)
        connectors = ET.SubElement(comp, ssd + "Connectors")
        for name, causality in fmu.causality.items():
            if causality in ("input", "output") and fmu.type[name] == "Real":
                ET.SubElement(ET.SubElement(connectors, ssd + "Connector", name=name, kind=causality), ssc + "Real")
        if not parameters[role]:
            continue
        binding = ET.SubElement(ET.SubElement(comp, ssd + "ParameterBindings"), ssd + "ParameterBinding")
        pset = ET.SubElement(ET.SubElement(binding, ssd + "ParameterValues"), ssv + "ParameterSet",
                             version="1.0", name=f"{role}-{scenario.case}")
        params = ET.SubElement(pset, ssv + "Parameters")
        for name, value in parameters[role].items():
            p = ET.SubElement(params, ssv + "Parameter", name=name)
            if fmu.type[name] == "Integer":
                ET.SubElement(p, ssv + "Integer", value=str(int(value)))
            else:
                ET.SubElement(p, ssv + "Real", value=_num(value))
    connections = ET.SubElement(system, ssd + "Connections")
    for src, out, dst, inp in COUPLINGS[scenario.coupling].connections:
        ET.SubElement(connections, ssd + "Connection", startElement=src, startConnector=out,
                      endElement=dst, endConnector=inp)
    exp = ET.SubElement(root, ssd + "DefaultExperiment", startTime=_num(scenario.start), stopTime=_num(scenario.stop))
    annotations = ET.SubElement(exp, ssd + "Annotations")
    osp = ET.SubElement(annotations, ssc + "Annotation", type=OSP_ANNOTATION)
    ET.SubElement(ET.SubElement(osp, f"{{{NS['osp']}}}Algorithm"), f"{{{NS['osp']}}}FixedStepAlgorithm",
                  baseStepSize=_num(scenario.step))
    ours = ET.SubElement(annotations, ssc + "Annotation", type=RPIC_ANNOTATION)
    ET.SubElement(ours, f"{{{NS['rpic']}}}Scenario", case=scenario.case, algorithm=scenario.algorithm,
                  coupling=scenario.coupling)
    ET.indent(root)
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def write_ssp(scenario: Scenario, fmu_dir: Path, out: Path) -> Path:
    """Write an SSP 1.0 package of the scenario: SystemStructure.ssd and the FMUs of its coupling
    under resources/. ``out`` must end in .ssp (libcosim loads only that suffix as a package)."""
    out = Path(out)
    if out.suffix != ".ssp":
        raise ScenarioError(f"--out {str(out)!r}: an SSP package must end in .ssp")
    paths = fmu_paths(fmu_dir, scenario.simulators)
    fmus = {role: FmuInterface.read(str(p)) for role, p in paths.items()}
    values = parameter_values(scenario, fmus)
    text = system_structure(scenario, fmus, values)
    out.parent.mkdir(parents=True, exist_ok=True)
    # two exports to one --out each write a whole package: the last one stays
    with replaced_whole(out) as fh, zipfile.ZipFile(fh, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr(SSD_NAME, text)
        for role, p in paths.items():
            z.write(p, f"resources/{p.name}")
    return out


# -- reading ----------------------------------------------------------------------------------
def _q(prefix: str, tag: str) -> str:
    return f"{{{NS[prefix]}}}{tag}"


def _float(text: Optional[str], what: str) -> float:
    try:
        v = float(text)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise SspError(f"{what}: {text!r} is not a number") from None
    if not math.isfinite(v):
        raise SspError(f"{what}: {text!r} is not finite")
    return v


def _member(z: zipfile.ZipFile, source: str) -> Optional[str]:
    """The archive member a component's source names (relative to the SSD at the root)."""
    if "://" in source or source.startswith("/"):
        return None
    parts = []
    for part in PurePosixPath(source).parts:
        if part == "..":
            if not parts:
                return None
            parts.pop()
        elif part != ".":
            parts.append(part)
    name = "/".join(parts)
    return name if name in z.namelist() else None


def _read_member(z: zipfile.ZipFile, member: str, what: str) -> bytes:
    """A member's bytes, its size checked against the limit before anything is read."""
    info = z.getinfo(member)
    limit = max_archive_bytes()
    if info.file_size > limit:
        raise size_refused(what, info.file_size, limit)
    try:
        return z.read(info)
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as e:  # damaged member (bad CRC, truncated)
        raise SspError(f"{what} cannot be read from the package ({e})") from None


def _xml(z: zipfile.ZipFile, member: str, what: str) -> ET.Element:
    try:
        return ET.fromstring(_read_member(z, member, what))
    except ET.ParseError as e:
        raise SspError(f"{what} is not well-formed XML: {e}") from None


def _parameter_set(pset: ET.Element, where: str) -> dict[str, float]:
    values = {}
    for p in pset.iterfind(f"{_q('ssv', 'Parameters')}/{_q('ssv', 'Parameter')}"):
        name = p.get("name")
        if not name:
            raise SspError(f"{where}: an ssv:Parameter has no name")
        typed = next((c for c in p if c.tag in {_q("ssv", t) for t in ("Real", "Integer", "Boolean")}), None)
        if typed is None:
            raise SspError(f"{where}: parameter {name!r} has no ssv:Real, ssv:Integer or ssv:Boolean value")
        raw = typed.get("value")
        if typed.tag == _q("ssv", "Boolean"):
            values[name] = 1.0 if raw == "true" else 0.0
        else:
            values[name] = _float(raw, f"{where}: parameter {name!r}")
    return values


def _component(z: zipfile.ZipFile, el: ET.Element, path: Path) -> SspComponent:
    name, source = el.get("name"), el.get("source")
    if not name or not source:
        raise SspError(f"{path}: an ssd:Component lacks its name or source attribute")
    where = f"{path}: component {name!r}"
    member = _member(z, source)
    if member is None:
        raise SspError(f"{where}: its source {source!r} is not in the package")
    data = io.BytesIO(_read_member(z, member, f"{where}: {source!r}"))
    try:
        check_fmu_archive(data, f"{where}: {source!r}")
    except BadInput as e:
        raise SspError(str(e)) from None
    try:
        fmu = FmuInterface.read(data)
    except Exception as e:  # noqa: BLE001 - any unreadable FMU is the same user error
        raise SspError(f"{where}: {source!r} is not a readable FMU ({e})") from None
    if fmu.model_identifier not in FMU_OF.values():
        raise SspError(f"{where}: {source!r} is {fmu.model_identifier}, not one of {', '.join(FMU_OF.values())}")
    for conn in el.iterfind(f"{_q('ssd', 'Connectors')}/{_q('ssd', 'Connector')}"):
        if conn.get("name") not in fmu.causality:
            raise SspError(f"{where}: connector {conn.get('name')!r} is not a variable of {source!r}")
    params: dict[str, float] = {}
    for b in el.iterfind(f"{_q('ssd', 'ParameterBindings')}/{_q('ssd', 'ParameterBinding')}"):
        if b.get("source"):
            ssv_member = _member(z, b.get("source"))
            if ssv_member is None:
                raise SspError(f"{where}: parameter file {b.get('source')!r} is not in the package")
            pset = _xml(z, ssv_member, f"{where}: parameter file {b.get('source')!r}")
        else:
            pset = b.find(f"{_q('ssd', 'ParameterValues')}/{_q('ssv', 'ParameterSet')}")
        if pset is not None and pset.tag == _q("ssv", "ParameterSet"):
            params.update(_parameter_set(pset, where))
    bad = [n for n in params if fmu.causality.get(n) != "parameter"]
    if bad:
        raise SspError(f"{where}: {source!r} has no parameter {', '.join(repr(b) for b in bad)}")
    return SspComponent(name, member, fmu, params)


def read_ssp(path: Path) -> SspSystem:
    """Read and validate an .ssp package; raises SspError naming the element at fault."""
    path = Path(path)
    if not path.is_file():
        raise SspError(f"{path}: no such SSP file")
    if not zipfile.is_zipfile(path):
        raise SspError(f"{path}: not an SSP package (an .ssp is a zip archive)")
    with zipfile.ZipFile(path) as z:
        bad = [n for n in z.namelist() if unsafe_entry_name(n)]
        if bad:
            raise SspError(f"{path}: the package has an unsafe entry name {bad[0]!r} (absolute, with a drive, a "
                           f"backslash or '..')")
        if SSD_NAME not in z.namelist():
            raise SspError(f"{path}: the package has no {SSD_NAME} at its root")
        root = _xml(z, SSD_NAME, f"{path}: {SSD_NAME}")
        if root.tag != _q("ssd", "SystemStructureDescription"):
            raise SspError(f"{path}: {SSD_NAME}'s root is {root.tag}, not an SSP 1.0 ssd:SystemStructureDescription")
        system = root.find(_q("ssd", "System"))
        if system is None:
            raise SspError(f"{path}: {SSD_NAME} has no ssd:System")
        by_name: dict[str, SspComponent] = {}
        for el in system.iterfind(f"{_q('ssd', 'Elements')}/{_q('ssd', 'Component')}"):
            comp = _component(z, el, path)
            if comp.name in by_name:
                raise SspError(f"{path}: two components are named {comp.name!r}; names must be unique")
            by_name[comp.name] = comp
    roles: dict[str, SspComponent] = {}
    for comp in by_name.values():
        if comp.role in roles:
            raise SspError(f"{path}: components {roles[comp.role].name!r} and {comp.name!r} both run "
                           f"{FMU_OF[comp.role]}.fmu; the loop has one of each")
        roles[comp.role] = comp
    missing = [FMU_OF[r] for r in (PLANT, CONTROLLER) if r not in roles]
    if missing:
        raise SspError(f"{path}: no component runs {' or '.join(m + '.fmu' for m in missing)}")
    connections = []
    for c in system.iterfind(f"{_q('ssd', 'Connections')}/{_q('ssd', 'Connection')}"):
        ends = [c.get(a) for a in ("startElement", "startConnector", "endElement", "endConnector")]
        label = f"{path}: connection {ends[0]}.{ends[1]} -> {ends[2]}.{ends[3]}"
        resolved = []
        for element, connector, want in ((ends[0], ends[1], "output"), (ends[2], ends[3], "input")):
            comp = by_name.get(element or "")
            if comp is None:
                raise SspError(f"{label}: no component named {element!r}")
            causality = comp.fmu.causality.get(connector or "")
            if causality is None:
                raise SspError(f"{label}: {comp.fmu.model_identifier}.fmu (component {element!r}) "
                               f"has no variable {connector!r}")
            if causality != want:
                raise SspError(f"{label}: {element}.{connector} is {_article(causality)} {causality}, not "
                               f"{_article(want)} {want}")
            resolved += [comp.role, connector]
        connections.append(tuple(resolved))
    coupling = _coupling_of(roles, path)
    want = COUPLINGS[coupling].connections
    missing_c = [c for c in want if c not in connections]
    extra_c = [c for c in connections if c not in want]
    if missing_c or extra_c:
        fmt = lambda cs: ", ".join(f"{a}.{b} -> {c}.{d}" for a, b, c, d in cs)  # noqa: E731
        raise SspError(f"{path}: this master runs the {len(want)} connections of the rpic loop with coupling "
                       f"{coupling}; "
                       + (f"missing: {fmt(missing_c)}" if missing_c else "")
                       + ("; " if missing_c and extra_c else "") + (f"extra: {fmt(extra_c)}" if extra_c else ""))
    start, stop, step, case, algorithm = 0.0, None, None, None, None
    exp = root.find(_q("ssd", "DefaultExperiment"))
    if exp is not None:
        start = _float(exp.get("startTime", "0"), f"{path}: ssd:DefaultExperiment startTime")
        if exp.get("stopTime") is not None:
            stop = _float(exp.get("stopTime"), f"{path}: ssd:DefaultExperiment stopTime")
        for a in exp.iterfind(f"{_q('ssd', 'Annotations')}/{_q('ssc', 'Annotation')}"):
            fixed = a.find(f"{_q('osp', 'Algorithm')}/{_q('osp', 'FixedStepAlgorithm')}")
            if a.get("type") == OSP_ANNOTATION and fixed is not None:
                step = _float(fixed.get("baseStepSize"), f"{path}: osp:FixedStepAlgorithm baseStepSize")
            ours = a.find(_q("rpic", "Scenario"))
            if a.get("type") == RPIC_ANNOTATION and ours is not None:
                case, algorithm = ours.get("case"), ours.get("algorithm")
    return SspSystem(path, roles, connections, coupling, start, stop, step, case, algorithm)


def _coupling_of(roles: Mapping[str, SspComponent], path: Path) -> str:
    """The coupling a package's components make: the one whose simulators and parameter values
    they are (PassivityLayer present: layer; ArmWall's port_guard = 1: guard; else zoh)."""
    for c in COUPLINGS.values():
        if set(c.simulators) != set(roles):
            continue
        own = {(who, k): v for who, vals in c.parameters.items() for k, v in vals.items()}
        given = {(who, k): roles[who].parameters.get(k, 0.0) for who, k in COUPLING_PARAMETERS if who in roles}
        if all(given.get(key, 0.0) == own.get(key, 0.0) for key in set(own) | set(given)):
            return c.name
    settings = ", ".join(f"{who}.{k} = {roles[who].parameters[k]:g}" for who, k in sorted(COUPLING_PARAMETERS)
                         if who in roles and k in roles[who].parameters)
    raise SspError(f"{path}: components {', '.join(FMU_OF[r] for r in roles)}{' with ' + settings if settings else ''} "
                   f"make none of the couplings {', '.join(COUPLINGS)}")
