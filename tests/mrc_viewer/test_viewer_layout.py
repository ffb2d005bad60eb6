"""The layout of mrc_viewer: record/ writes Rerun, app/ is Gradio, no import cycle.

The import graph is built from the source (every ``import``, at the top of a module or
inside a function), so a cycle hidden by a function-local import fails here too.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[2] / "mrc_viewer"
MAX_LINES = 600

# The app's session logic: plain Python that never imports its view, its streams or Gradio.
SESSION_LOGIC = ("session", "registry", "uploads", "loading", "editing", "cursor", "summary",
                 "outputs")


def _module(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> set[str]:
    """Every module ``path`` imports (names imported from a module count as the module,
    or as its submodule when there is one)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    here = _module(path)
    package = here if path.name == "__init__.py" else here.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join([*package.split(".")[:len(package.split(".")) - node.level + 1],
                                 *([base] if base else [])])
            out.add(base)
            out.update(f"{base}.{a.name}" for a in node.names)
    return out


def _graph() -> dict[str, set[str]]:
    files = {_module(p): p for p in PACKAGE.rglob("*.py")}
    return {m: {i for i in _imports(p) if i in files and i != m} for m, p in files.items()}


def test_no_file_is_over_the_limit() -> None:
    long = {str(p.relative_to(PACKAGE)): n for p in PACKAGE.rglob("*.py")
            if (n := len(p.read_text(encoding="utf-8").splitlines())) > MAX_LINES}
    assert not long, f"over {MAX_LINES} lines: {long}"


def test_the_import_graph_has_no_cycle_even_inside_functions() -> None:
    graph = _graph()
    # a package imports its own submodules lazily (__getattr__): not a dependency back
    graph = {m: {i for i in deps if not i.startswith(f"{m}.")} for m, deps in graph.items()}
    state: dict[str, int] = {}
    cycles: list[list[str]] = []

    def visit(node: str, trail: list[str]) -> None:
        state[node] = 1
        for dep in sorted(graph.get(node, ())):
            if state.get(dep) == 1:
                cycles.append([*trail[trail.index(dep):], dep] if dep in trail else [node, dep])
            elif dep not in state:
                visit(dep, [*trail, dep])
        state[node] = 2

    for module in sorted(graph):
        if module not in state:
            visit(module, [module])
    assert not cycles, f"import cycles: {cycles}"


@pytest.mark.parametrize("name", SESSION_LOGIC)
def test_the_session_logic_never_imports_its_view(name: str) -> None:
    deps = _imports(PACKAGE / "app" / f"{name}.py")
    forbidden = {d for d in deps if d.split(".")[0] in ("gradio", "gradio_rerun", "rerun")
                 or d.startswith(("mrc_viewer.app.view", "mrc_viewer.app.live",
                                  "mrc_viewer.app.controller", "mrc_viewer.app.layout",
                                  "mrc_viewer.app.updates", "mrc_viewer.record.preview",
                                  "mrc_viewer.record.sinks"))}
    assert not forbidden, f"mrc_viewer.app.{name} imports {sorted(forbidden)}"


def test_record_knows_nothing_of_the_app() -> None:
    for path in (PACKAGE / "record").glob("*.py"):
        deps = _imports(path)
        bad = {d for d in deps if d.startswith("mrc_viewer.app") or d.split(".")[0]
               in ("gradio", "gradio_rerun")}
        assert not bad, f"{path.name} imports {sorted(bad)}"


def test_no_private_name_crosses_a_module() -> None:
    crossing = []
    for path in PACKAGE.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("mrc"):
                crossing += [f"{path.relative_to(PACKAGE)}: {node.module}.{a.name}"
                             for a in node.names if a.name.startswith("_")
                             and not a.name.startswith("__")
                             and (node.module, a.name) != ("mrc_viewer", "_privacy")]
    assert not crossing, crossing


def test_exports_and_display_load_no_rerun() -> None:
    import subprocess
    import sys

    code = ("import sys, mrc_viewer.display, mrc_viewer.exports; "
            "print(sorted(m for m in ('rerun', 'gradio') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr
