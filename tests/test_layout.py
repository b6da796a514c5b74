"""The folders depend one way (design.md): service/ -> plant/, viewer/ -> estimators/;
plant/ imports no other project package."""

from __future__ import annotations

import ast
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
