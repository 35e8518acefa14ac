"""The package's floors: every import inside ``ctjax`` (module level or inside a function) goes to
the same floor or one below, and the module import graph has no cycle (docs/architecture.md)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "ctjax"

# bottom to top; ``ctjax/__init__.py`` and ``__main__.py`` sit above every floor
FLOORS = ("_base", "_linalg", "_geometry", "_stages", "_solve", "_pipelines", "_methods", "_research", "_scale",
          "_model", "_rigs", "_demo", "_cli")
TOP = len(FLOORS)


def module_name(path: Path) -> str:
    rel = path.relative_to(PKG.parent).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def floor_of(module: str) -> int:
    parts = module.split(".")
    if len(parts) == 1 or parts[1] in ("__main__",):
        return TOP
    if parts[1] not in FLOORS:
        raise AssertionError(f"{module}: not inside a floor package {FLOORS}")
    return FLOORS.index(parts[1])


def imports_of(path: Path, module: str) -> set[str]:
    """Every ctjax module ``module`` imports, resolved to a module (not a name inside one)."""
    tree = ast.parse(path.read_text(), str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    known = {module_name(p) for p in PKG.rglob("*.py")}
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.split(".")[0] == "ctjax"}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.split(".")[0] != "ctjax":
                continue
            for alias in node.names:  # ``from .x import y``: y may be a module itself
                sub = f"{target}.{alias.name}"
                found.add(sub if sub in known else target)
    return {m for m in found if m != module}


def graph() -> dict[str, set[str]]:
    return {module_name(p): imports_of(p, module_name(p)) for p in sorted(PKG.rglob("*.py"))}


def test_every_module_sits_on_a_floor():
    for mod in graph():
        floor_of(mod)  # raises for a module outside the floors


def test_imports_run_downward_only():
    upward = [(m, t) for m, ts in graph().items() for t in ts if floor_of(t) > floor_of(m)]
    assert not upward, "upward imports (importer -> imported): " + ", ".join(f"{m} -> {t}" for m, t in upward)


def test_no_import_cycle():
    g = graph()
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for t in sorted(g.get(m, ())):
            if state.get(t) == 1:
                pytest.fail("import cycle: " + " -> ".join(stack[stack.index(t):] + [t]))
            if t not in state:
                visit(t)
        stack.pop()
        state[m] = 2

    for m in sorted(g):
        if m not in state:
            visit(m)


def test_the_checker_sees_function_level_and_relative_imports(tmp_path):
    # the test's own resolver, on a module that imports upward inside a function
    src = PKG / "_base" / "validate.py"
    found = imports_of(src, "ctjax._base.validate")
    assert "ctjax._base.errors" in found
    fake = tmp_path / "fake.py"
    fake.write_text("def f():\n    from .._cli.main import main\n")
    tree_imports = set()
    for node in ast.walk(ast.parse(fake.read_text())):
        if isinstance(node, ast.ImportFrom):
            tree_imports.add((node.level, node.module))
    assert (2, "_cli.main") in tree_imports
    assert floor_of("ctjax._cli.main") > floor_of("ctjax._base.validate")
