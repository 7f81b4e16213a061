"""The import graph of ``dextele`` and ``dextele_plugins`` has no cycle.

The graph is read from the source (no module is imported): an edge ``a -> b`` for every ``import b`` /
``from b import x`` in ``a``, at module level or inside a function, absolute or relative; ``from p import m``
where ``p.m`` is a module is an edge to ``p.m``. An edge names the module imported, not the packages above
it (their ``__init__`` runs too, but counting that would make every package that imports its own
submodules a cycle).

Module-level imports must form no cycle anywhere, and neither may any import made by a module of
:data:`STRICT_LAZY`; a lazy (function-level) import elsewhere may still close a cycle, listed by
:func:`lazy_cycles` for the issue that removes them.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: source folder -> the package name it is imported as
PACKAGES = {ROOT / "dextele": "dextele", ROOT / "plugins": "dextele_plugins"}
#: packages whose function-level imports are held to the same rule as module-level ones
STRICT_LAZY = ("dextele.robot",)


def module_files() -> dict[str, Path]:
    """Module name -> source file, for every ``.py`` file of the packages (``__init__`` as the package)."""
    out = {}
    for folder, package in PACKAGES.items():
        for path in sorted(folder.rglob("*.py")):
            parts = path.relative_to(folder).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join((package,) + parts)] = path
    return out


def _imports(tree: ast.Module) -> list[tuple[ast.Import | ast.ImportFrom, bool]]:
    """Every import statement of a module with whether it runs at import time (not inside a function)."""
    out = []

    def visit(node: ast.AST, lazy: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.Import, ast.ImportFrom)):
                out.append((child, lazy))
            visit(child, lazy or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)))

    visit(tree, False)
    return out


def import_graph() -> dict[str, dict[str, bool]]:
    """``graph[a][b]``: ``a`` imports ``b``; the value says whether only lazily (inside functions)."""
    files = module_files()
    graph: dict[str, dict[str, bool]] = {name: {} for name in files}
    for name, path in files.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        for node, lazy in _imports(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            else:
                base = node.module or ""
                if node.level:
                    anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join(anchor + ([base] if base else []))
                targets = [f"{base}.{alias.name}" if f"{base}.{alias.name}" in files else base
                           for alias in node.names]
            for target in targets:
                if target in files and target != name:
                    graph[name][target] = graph[name].get(target, True) and lazy
    return graph


def cycles(graph: dict[str, dict[str, bool]]) -> list[list[str]]:
    """One shortest cycle ``[a, b, ..., a]`` through each strongly connected group of modules."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    groups: list[list[str]] = []

    def connect(v: str) -> None:  # Tarjan's algorithm
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in graph[v]:
            if w not in index:
                connect(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while True:
                w = stack.pop()
                group.append(w)
                if w == v:
                    break
            if len(group) > 1:
                groups.append(sorted(group))

    for v in sorted(graph):
        if v not in index:
            connect(v)
    out = []
    for group in groups:
        start, members = group[0], set(group)
        came_from: dict[str, str] = {}
        frontier = [start]
        while start not in came_from:  # breadth first, so the cycle printed is a shortest one
            step = []
            for v in frontier:
                for w in sorted(graph[v]):
                    if w in members and w not in came_from:
                        came_from[w] = v
                        step.append(w)
            frontier = step
        path, v = [start], came_from[start]
        while v != start:
            path.append(v)
            v = came_from[v]
        out.append([start] + path[1:][::-1] + [start])
    return sorted(out)


def strict_graph(graph: dict[str, dict[str, bool]]) -> dict[str, dict[str, bool]]:
    """The edges that must form no cycle: module-level imports, and every import of a :data:`STRICT_LAZY` module."""
    def strict(a: str) -> bool:
        return any(a == p or a.startswith(p + ".") for p in STRICT_LAZY)

    return {a: {b: lazy for b, lazy in edges.items() if not lazy or strict(a)} for a, edges in graph.items()}


def lazy_cycles() -> list[list[str]]:
    """Cycles closed only by lazy imports outside :data:`STRICT_LAZY`."""
    return cycles(import_graph())


def _show(found: list[list[str]]) -> str:
    return "; ".join(" -> ".join(c) for c in found)


def test_graph_reads_every_kind_of_import():
    graph = import_graph()
    assert "dextele.robot.kinematics" in graph["dextele.robot.parts.preview"]  # absolute, module level
    assert "dextele.errors" in graph["dextele.robot"]  # inside load_robot
    assert "dextele.plugins" in graph["dextele.cli"]
    assert graph["dextele_plugins.robots"], "dextele_plugins imports not read"
    assert all(not b.startswith(("numpy", "torch")) for edges in graph.values() for b in edges)


def test_cycle_finder_finds_a_cycle_and_prints_it():
    graph = {"a": {"b": False}, "b": {"c": True}, "c": {"a": False, "d": False}, "d": {}}
    assert cycles(graph) == [["a", "b", "c", "a"]]
    assert cycles(strict_graph(graph)) == []
    assert _show(cycles(graph)) == "a -> b -> c -> a"


@pytest.mark.parametrize("source, expected, lazy", [
    ("from . import x", "p.x", False), ("from .x import y", "p.x", False), ("from .. import q", "q", False),
    ("def f():\n    from .x import y", "p.x", True), ("import top.p.x as z", "p.x", False),
    ("from top.p import x", "p.x", False), ("class C:\n    def f(self):\n        from top import q", "q", True),
])
def test_relative_and_lazy_imports_resolve(tmp_path, monkeypatch, source, expected, lazy):
    (tmp_path / "p").mkdir()
    (tmp_path / "p" / "__init__.py").write_text("")
    (tmp_path / "p" / "x.py").write_text("")
    (tmp_path / "p" / "m.py").write_text(source)
    (tmp_path / "q.py").write_text("")
    monkeypatch.setitem(globals(), "PACKAGES", {tmp_path: "top"})
    assert import_graph()["top.p.m"] == {f"top.{expected}": lazy}


def test_no_import_cycle():
    found = cycles(strict_graph(import_graph()))
    assert not found, f"import cycles: {_show(found)}"
