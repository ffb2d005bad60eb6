"""The layering of the packages, read from their source with ``ast`` (nothing imported).

Every import of an ``mrc``/``mrc_viewer`` module counts, also one inside a function (a lazy
import hides a cycle from the interpreter, not from the design); only imports under
``if TYPE_CHECKING:`` are left out (they never run). A cycle fails the test and is printed
as ``a -> b -> ... -> a`` with the line of each edge.
"""

from __future__ import annotations

import ast
import itertools
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("mrc", "mrc_viewer")
#: Most lines a module of these packages may have (issue 30).
MAX_LINES = {"mrc/engine": 600, "mrc_viewer": 600}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _imports(tree: ast.AST, module: str, is_package: bool) -> list[tuple[str, int]]:
    """(imported name, line) of every import outside ``if TYPE_CHECKING:`` blocks.

    ``from a.b import c`` yields ``a.b.c`` (a submodule, or a name; resolved later).
    """
    found: list[tuple[str, int]] = []

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            for child in node.orelse:
                visit(child)
            return
        if isinstance(node, ast.Import):
            found.extend((alias.name, node.lineno) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".")
                if not is_package:
                    base = base[:-1]
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            found.append((target, node.lineno))
            found.extend((f"{target}.{alias.name}", node.lineno) for alias in node.names)
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(tree)
    return found


def _sources() -> dict[str, Path]:
    return {
        _module_name(p): p
        for pkg in PACKAGES
        for p in sorted((ROOT / pkg).rglob("*.py"))
    }


def import_graph() -> dict[str, dict[str, int]]:
    """``{module: {imported module: line}}`` over the packages' own modules."""
    sources = _sources()
    graph: dict[str, dict[str, int]] = {}
    for name, path in sources.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        edges: dict[str, int] = {}
        for target, line in _imports(tree, name, path.name == "__init__.py"):
            # the longest prefix that is one of our modules (a.b.c may be a name in a.b)
            parts = target.split(".")
            while parts and ".".join(parts) not in sources:
                parts.pop()
            hit = ".".join(parts)
            if hit and hit != name:
                edges.setdefault(hit, line)
        graph[name] = edges
    return graph


def find_cycles(graph: dict[str, dict[str, int]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), each as one
    cycle through it, sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components: list[list[str]] = []
    counter = 0

    def connect(v: str) -> None:  # recursion depth is bounded by the module count
        nonlocal counter
        index[v] = low[v] = counter
        counter += 1
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, {}):
            if w not in index:
                connect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                components.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            connect(v)
    return [_cycle_in(graph, comp) for comp in sorted(components)]


def _cycle_in(graph: dict[str, dict[str, int]], comp: list[str]) -> list[str]:
    """One cycle inside a strongly connected component, from its first module back to it."""
    members = set(comp)
    start = comp[0]
    paths = {start: [start]}
    frontier = [start]
    while frontier:  # breadth first: the shortest way back to the start
        nxt = []
        for v in frontier:
            for w in sorted(graph[v]):
                if w == start:
                    return [*paths[v], start]
                if w in members and w not in paths:
                    paths[w] = [*paths[v], w]
                    nxt.append(w)
        frontier = nxt
    return comp  # pragma: no cover - a component always has a cycle


def _show(graph: dict[str, dict[str, int]], cycle: list[str]) -> str:
    hops = [f"{a} (line {graph[a][b]})" for a, b in itertools.pairwise(cycle)]
    return " -> ".join([*hops, cycle[-1]])


def test_the_graph_sees_function_local_imports(tmp_path) -> None:
    code = (
        "from typing import TYPE_CHECKING\n"
        "if TYPE_CHECKING:\n    from mrc.b import x\n"
        "def f():\n    from mrc.c import y\n"
        "from . import d\n"
    )
    found = {t for t, _ in _imports(ast.parse(code), "mrc.a", False)}
    assert "mrc.c.y" in found and "mrc.d" in found
    assert not any(t.startswith("mrc.b") for t in found)
    assert find_cycles({"a": {"b": 1}, "b": {"c": 2}, "c": {"a": 3}, "d": {"a": 4}}) == [
        ["a", "b", "c", "a"]
    ]


@pytest.mark.parametrize("package", PACKAGES)
def test_no_import_cycle(package: str) -> None:
    graph = import_graph()
    cycles = [c for c in find_cycles(graph) if c[0].split(".")[0] == package]
    assert not cycles, "import cycles (function-local imports count):\n" + "\n".join(
        _show(graph, c) for c in cycles
    )


@pytest.mark.parametrize("folder", sorted(MAX_LINES))
def test_no_module_over_the_line_limit(folder: str) -> None:
    limit = MAX_LINES[folder]
    sizes = {
        str(p.relative_to(ROOT)): len(p.read_text(encoding="utf-8").splitlines())
        for p in sorted((ROOT / folder).rglob("*.py"))
    }
    over = {path: n for path, n in sizes.items() if n > limit}
    assert not over, f"modules over {limit} lines: {over}"
