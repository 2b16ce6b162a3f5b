"""The layers depend only downwards, and nothing imports in a circle.

Read from the source with ast (every import, also those inside functions, since a lazy import
is a dependency all the same): plant <- controller <- fmus <- orchestrator, and inside
orchestrator {errors, interrupt} <- master <- runs <- {study, interop} <- cli (the master uses
no interrupt: a run's interruption is the runner's business). The master uses nothing of
fmus but fmus.native (to compile its optional C step loop), never the FMU builder.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
#: Each layer and the layers below it that it may import. ``rpic_fmi`` is fmus/rpic_fmi.py as
#: the slaves import it inside an FMU (a top-level module of the FMU's resources).
LAYERS = {
    "plant": set(),
    "controller": {"plant"},
    "fmus.native": set(),  # compiling C and the user's cache: for the FMUs' shim and the master's loop
    "fmus": {"controller", "plant", "rpic_fmi", "fmus.native"},
    "orchestrator": set(),  # the package's __init__: only a docstring
    "orchestrator.errors": set(),
    "orchestrator.interrupt": set(),  # the signals of the command line: what the runner and the pools ask
    "orchestrator.master": {"orchestrator.errors", "fmus.native"},
    "orchestrator.runs": {"orchestrator.errors", "orchestrator.interrupt", "orchestrator.master", "controller", "plant",
                          "fmus"},
    "orchestrator.study": {"orchestrator.errors", "orchestrator.interrupt", "orchestrator.master", "orchestrator.runs",
                           "controller", "plant", "fmus", "fmus.native"},  # the cache, for the FMU bundle a worker writes
    "orchestrator.interop": {"orchestrator.errors", "orchestrator.master", "orchestrator.runs", "controller", "plant",
                             "fmus"},
    "orchestrator.cli": {"orchestrator.errors", "orchestrator.interrupt", "orchestrator.master", "orchestrator.runs",
                         "orchestrator.study", "orchestrator.interop", "controller", "plant", "fmus"},
}
PROJECT = ("plant", "controller", "fmus", "orchestrator", "rpic_fmi")


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def layer_of(module: str) -> str | None:
    best = None
    for layer in LAYERS:
        if (module == layer or module.startswith(layer + ".")) and (best is None or len(layer) > len(best)):
            best = layer
    if best is None and module == "rpic_fmi":
        return "rpic_fmi"
    return best


def _type_checking_only(tree: ast.AST) -> set[int]:
    """ids of the import nodes inside ``if TYPE_CHECKING:`` blocks (never run)."""
    skip = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and getattr(node.test, "id", getattr(node.test, "attr", "")) == "TYPE_CHECKING":
            skip.update(id(n) for n in ast.walk(node))
    return skip


def imports(path: Path, at_run_time: bool = False) -> set[str]:
    """The project modules that ``path`` imports anywhere in the file (``at_run_time``: leaving
    out those only a type checker reads)."""
    tree = ast.parse(path.read_text(), str(path))
    package = module_name(path).rsplit(".", 1)[0] if path.name != "__init__.py" else module_name(path)
    skip = _type_checking_only(tree) if at_run_time else set()
    found = set()
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            found.add(mod)
            found.update(f"{mod}.{a.name}" for a in node.names)  # "from pkg import module"
    return {m for m in found if m.split(".")[0] in PROJECT}


def sources() -> list[Path]:
    return sorted(p for pkg in ("plant", "controller", "fmus", "orchestrator") for p in (ROOT / pkg).rglob("*.py"))


def known_modules() -> set[str]:
    return {module_name(p) for p in sources()} | {"rpic_fmi"}


@pytest.mark.parametrize("path", sources(), ids=lambda p: str(p.relative_to(ROOT)))
def test_imports_point_down(path):
    here = layer_of(module_name(path))
    assert here is not None, f"{path} belongs to no layer: add it to LAYERS"
    modules = known_modules()
    for imported in imports(path):
        if imported not in modules and not any(m.startswith(imported + ".") for m in modules):
            continue  # "from pkg import name" where name is not a module
        there = layer_of(imported)
        assert there == here or there in LAYERS[here], (
            f"{module_name(path)} ({here}) imports {imported} ({there}), a layer above or beside it")


def test_no_import_circles_at_run_time():
    modules = known_modules()
    graph = {module_name(p): {m for m in imports(p, at_run_time=True) if m in modules and m != module_name(p)}
             for p in sources()}
    # a package's __init__ importing its own submodule is not a circle of the code's logic
    graph = {m: {d for d in deps if not d.startswith(m + ".")} for m, deps in graph.items()}
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for d in sorted(graph.get(m, ())):
            if state.get(d) == 1:
                cycle = stack[stack.index(d):] + [d]
                pytest.fail("import circle: " + " -> ".join(cycle))
            if d not in state:
                visit(d)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)


def test_the_check_sees_a_violation(tmp_path, monkeypatch):
    """The layering test can fail: a master module importing the runs layer is caught."""
    fake = ROOT / "orchestrator" / "master" / "algorithms.py"
    tree_imports = imports(fake) | {"orchestrator.runs.scenario"}
    here = layer_of(module_name(fake))
    bad = [m for m in tree_imports if layer_of(m) not in LAYERS[here] | {here}]
    assert bad == ["orchestrator.runs.scenario"]
