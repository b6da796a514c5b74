"""The folders depend one way (design.md): service/ -> plant/, viewer/ -> estimators/;
plant/ imports no other project package. Inside service/, the sub-packages depend one way
too (:data:`SERVICE_ALLOWED`), and no project module reaches itself through its imports."""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("estimators", "plant", "viewer", "service")
# what each package may import from the project (besides itself)
ALLOWED = {
    "estimators": set(),
    "plant": set(),
    "viewer": {"estimators"},
    "service": {"estimators", "plant", "viewer"},
}


def _project_imports(path: Path) -> set[str]:
    """Top-level project packages a module imports, at any depth of the file (function
    bodies included); relative imports resolve inside the module's own package."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        else:
            continue
        out |= {n.split(".")[0] for n in names if n.split(".")[0] in PACKAGES}
    return out


@pytest.mark.parametrize("package", PACKAGES)
def test_imports_point_down_only(package):
    bad = {}
    for path in sorted((ROOT / package).rglob("*.py")):
        wrong = _project_imports(path) - ALLOWED[package] - {package}
        if wrong:
            bad[str(path.relative_to(ROOT))] = sorted(wrong)
    assert not bad, f"{package}/ may import only {sorted(ALLOWED[package])}: {bad}"


def test_the_rule_sees_a_function_level_import(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("def f():\n    from service.live import messages\n    import plant.wire\n")
    assert _project_imports(f) == {"service", "plant"}


def test_no_hand_laid_code():
    hits = [
        str(p.relative_to(ROOT))
        for pkg in (*PACKAGES, "tests")
        for p in (ROOT / pkg).rglob("*.py")
        if "fmt: " + "skip" in p.read_text()
    ]
    assert not hits, f"let ruff format lay these out: {hits}"


# -- inside service/: who may import whom ------------------------------------------------
# The units of service/ (a sub-package, or a module directly in service/) and the units
# each may import (itself included): the command line on top, the commands below it,
# live, lab and bench (the running service, the study and tuner, the benchmarks) below
# those, core at the bottom. live and lab never import each other; a bench of the tuner
# calls the tuner (lab), none runs the live service's insides; options holds the
# command-line pieces several commands share. Only service/__main__ imports service.cli.
_BELOW_COMMANDS = {"core", "options", "live", "lab", "bench"}
SERVICE_ALLOWED = {
    "core": {"core"},
    "options": {"core", "options"},
    "live": {"core", "options", "live"},
    "lab": {"core", "options", "lab"},
    "bench": {"core", "options", "lab", "bench"},
    "commands": _BELOW_COMMANDS | {"commands"},
    "cli": _BELOW_COMMANDS | {"commands", "cli"},
    "__main__": _BELOW_COMMANDS | {"commands", "cli"},
    "__init__": set(),
}


@dataclass(frozen=True)
class Import:
    """One import statement's target, resolved to a project module."""

    source: str  # the importing module, dotted
    target: str  # the module it reaches: ``from pkg import name`` is ``pkg.name`` if a module
    line: int
    runtime: bool  # False under ``if TYPE_CHECKING:``: never executed


def module_name(path: Path, root: Path) -> str:
    """``service/core/x.py`` -> ``service.core.x``; a package's ``__init__.py`` -> the package."""
    parts = path.relative_to(root).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def project_modules(root: Path = ROOT, packages=PACKAGES) -> dict[str, Path]:
    """Every module of the project's packages, by dotted name."""
    return {module_name(p, root): p for pkg in packages for p in sorted((root / pkg).rglob("*.py"))}


def _type_checking_nodes(tree: ast.AST) -> set[int]:
    """``id`` of every node under an ``if TYPE_CHECKING:`` (or ``typing.TYPE_CHECKING``)."""
    out: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If):
            test = node.test
            name = test.id if isinstance(test, ast.Name) else getattr(test, "attr", None)
            if name == "TYPE_CHECKING":
                for child in node.body:
                    out |= {id(n) for n in ast.walk(child)}
    return out


def _deepest(name: str, modules: dict[str, Path]) -> str:
    """The longest prefix of a dotted ``name`` that is a module (``name`` itself if none)."""
    parts = name.split(".")
    for k in range(len(parts), 0, -1):
        if ".".join(parts[:k]) in modules:
            return ".".join(parts[:k])
    return name


def module_imports(name: str, modules: dict[str, Path], packages=PACKAGES) -> list[Import]:
    """The project imports of module ``name``, at any depth of its file (function bodies
    included). A relative import resolves against the module's package (``from ..live
    import x`` in ``service/lab/`` is ``service.live``, or ``service.live.x`` when that
    is a module)."""
    path = modules[name]
    tree = ast.parse(path.read_text(), str(path))
    guarded = _type_checking_nodes(tree)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [_deepest(a.name, modules) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                up = package.split(".")
                up = up[: len(up) - (node.level - 1)]
                base = ".".join([*up, *([node.module] if node.module else [])])
            else:
                base = node.module or ""
            targets = []
            for a in node.names:
                sub = f"{base}.{a.name}"
                targets.append(sub if sub in modules else _deepest(base, modules))
        else:
            continue
        for t in dict.fromkeys(targets):  # (one per target: ``from m import a, b``)
            if t.split(".")[0] in packages and t != name:
                out.append(Import(name, t, node.lineno, id(node) not in guarded))
    return out


def service_unit(module: str) -> str:
    """The unit of a ``service`` module: its sub-package or its module in service/."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def service_violations(root: Path = ROOT) -> list[str]:
    """``file:line: unit imports target`` for every import inside service/ against
    :data:`SERVICE_ALLOWED`, type-only ones included (a unit the table does not know is
    one too)."""
    modules = project_modules(root)
    bad = []
    for name in sorted(m for m in modules if m.split(".")[0] == "service"):
        unit = service_unit(name)
        if unit not in SERVICE_ALLOWED:
            bad.append(f"{name}: service/{unit} has no row in SERVICE_ALLOWED")
            continue
        for imp in module_imports(name, modules):
            if imp.target.split(".")[0] != "service" or imp.target == "service":
                continue
            if service_unit(imp.target) not in SERVICE_ALLOWED[unit]:
                where = modules[name].relative_to(root)
                bad.append(f"{where}:{imp.line}: service/{unit} imports {imp.target}")
    return bad


def test_service_sub_packages_depend_one_way():
    bad = service_violations()
    assert not bad, "\n".join(["imports against SERVICE_ALLOWED:", *bad])


def test_the_sub_package_rule_resolves_relative_imports(tmp_path):
    for rel, text in {
        "service/__init__.py": "",
        "service/cli.py": "",
        "service/core/__init__.py": "",
        "service/core/x.py": "def f():\n    from .. import cli\n",
        "service/live/__init__.py": "",
        "service/live/y.py": "from ..core import x\nfrom . import y2\n",
        "service/live/y2.py": "",
        "service/lab/__init__.py": "",
        "service/lab/z.py": "from ..live import y\nfrom service.core.x import f\n",
    }.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(text)
    modules = project_modules(tmp_path, ("service",))
    assert {i.target for i in module_imports("service.lab.z", modules)} == {
        "service.live.y",
        "service.core.x",
    }
    assert [i.target for i in module_imports("service.live.y", modules)] == [
        "service.core.x",
        "service.live.y2",
    ]
    assert service_violations(tmp_path) == [
        "service/core/x.py:2: service/core imports service.cli",
        "service/lab/z.py:1: service/lab imports service.live.y",
    ]


# -- no cycles --------------------------------------------------------------------------
def import_graph(root: Path = ROOT, packages=PACKAGES) -> dict[str, set[str]]:
    """Module -> the project modules it imports when it runs (any depth; not the
    ``TYPE_CHECKING`` ones)."""
    modules = project_modules(root, packages)
    return {
        name: {i.target for i in module_imports(name, modules, packages) if i.runtime}
        for name in modules
    }


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The import cycles of ``graph``: each group of modules that reach one another (a
    strongly connected component of more than one module, Tarjan), as one cycle through
    its first module in name order, e.g. ``[a, b, c]`` for a -> b -> c -> a."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    groups: list[set[str]] = []

    def visit(v: str) -> None:  # (recursion depth: the longest import chain)
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                group.add(w)
                if w == v:
                    break
            if len(group) > 1:
                groups.append(group)

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(_cycle_through(sorted(g)[0], g, graph) for g in groups)


def _cycle_through(start: str, group: set[str], graph: dict[str, set[str]]) -> list[str]:
    """A shortest path ``start -> ... -> start`` inside ``group`` (breadth first)."""
    came_from = {start: ""}
    frontier = [start]
    while frontier:
        nxt = []
        for v in frontier:
            for w in sorted(graph.get(v, set()) & group):
                if w == start:
                    path = [v]
                    while came_from[path[-1]]:
                        path.append(came_from[path[-1]])
                    return path[::-1]
                if w not in came_from:
                    came_from[w] = v
                    nxt.append(w)
        frontier = nxt
    raise AssertionError(f"{start} is in a cycle it does not close")


def test_no_import_cycles():
    found = cycles(import_graph())
    assert not found, "import cycles:\n" + "\n".join(" -> ".join([*c, c[0]]) for c in found)


def test_the_cycle_finder_sees_a_cycle_at_any_depth(tmp_path):
    for rel, text in {
        "pkg/__init__.py": "from .a import thing\nfrom .d import other\n",
        "pkg/a.py": "from pkg import b\nthing = 1\n",  # b: a module, not a name of pkg
        "pkg/b.py": "def f():\n    from .sub.c import g\n",  # only when f runs
        "pkg/sub/__init__.py": "",
        "pkg/sub/c.py": "import pkg.a\n",
        "pkg/d.py": "from pkg import thing\nother = 2\n",  # a name of pkg: the package
        "pkg/e.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from . import f\n",
        "pkg/f.py": "from . import e\n",  # e -> f only for a type checker: no cycle
    }.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(text)
    graph = import_graph(tmp_path, ("pkg",))
    assert graph["pkg.a"] == {"pkg.b"} and graph["pkg.d"] == {"pkg"} and graph["pkg.e"] == set()
    assert cycles(graph) == [["pkg", "pkg.d"], ["pkg.a", "pkg.b", "pkg.sub.c"]]
    assert cycles({"x": {"y"}, "y": {"z"}, "z": set()}) == []
