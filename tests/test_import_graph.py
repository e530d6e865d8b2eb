"""The package's modules import each other without a cycle (issue 31): every import of a
``scara_fault`` module, at module level or deferred inside a function, except those
under ``if TYPE_CHECKING:`` (annotations only), forms a graph with no loop. A deferred
import that closes a loop would hide a layering error until the function runs."""

from __future__ import annotations

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "python" / "scara_fault"


def _type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING"
    )


def _module_name(path: Path) -> str:
    """``study/spec.py`` -> ``study.spec``; a package's ``__init__.py`` is the package."""
    parts = list(path.relative_to(PKG).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(path: Path, modules: set[str]) -> set[str]:
    """The package modules ``path`` imports (``scara_fault.x.y`` -> ``x.y``; ``from
    scara_fault.x import y`` -> ``x.y`` when that is a module, else ``x``)."""
    out: set[str] = set()

    def add(name: str) -> None:
        while name and name not in modules:
            name = name.rpartition(".")[0]
        if name:
            out.add(name)

    def visit(node: ast.AST) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and _type_checking(child):
                for orelse in child.orelse:
                    visit(orelse)
                continue
            if isinstance(child, ast.ImportFrom) and child.module and child.level == 0:
                if child.module == "scara_fault" or child.module.startswith("scara_fault."):
                    base = child.module.removeprefix("scara_fault").lstrip(".")
                    for a in child.names:
                        full = f"{base}.{a.name}" if base else a.name
                        add(full if full in modules else base)
            elif isinstance(child, ast.Import):
                for a in child.names:
                    if a.name.startswith("scara_fault."):
                        add(a.name.removeprefix("scara_fault."))
            visit(child)

    visit(ast.parse(path.read_text()))
    return out


def test_no_import_cycles_between_package_modules():
    files = {_module_name(p): p for p in PKG.rglob("*.py")}
    files.pop("", None)  # the package's own __init__ (it re-exports from everything)
    graph = {m: _imports(p, set(files)) - {m} for m, p in files.items()}
    assert "vector" in graph["benchmark"], "the scan found no imports (the test's premise)"
    assert "study.spec" in graph["study.runner"], "the scan missed a subpackage's imports"
    cycles = []
    state: dict[str, int] = {}
    stack: list[str] = []

    def dfs(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for n in sorted(graph[m]):
            if state.get(n) == 1:
                cycles.append(stack[stack.index(n) :] + [n])
            elif n not in state:
                dfs(n)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            dfs(m)
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c) for c in cycles)
