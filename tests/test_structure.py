"""The structure of the code, read from its own imports: no import circles within a package (a
function-local import counts too), and the library never imports an example."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = {
    "batchfield": ROOT / "src" / "batchfield",
    "vmap_slam": ROOT / "examples" / "vmap_slam",
    "shape_fields": ROOT / "examples" / "shape_fields",
    "kilo_fields": ROOT / "examples" / "kilo_fields",
}


def _module_name(path: Path, root: Path, package: str) -> str:
    parts = [package, *path.relative_to(root).with_suffix("").parts]
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph(package: str) -> dict[str, set[str]]:
    """``module → modules of the same package it imports`` (every import statement, at any
    depth). The top package's ``__init__`` is left out (it re-exports everything, so its edges
    would make every module that names it a circle); a subpackage's ``__init__`` is a module of
    the graph like any other, so an import through its re-exports is an edge to the subpackage
    and on to what it imports."""
    root = PACKAGES[package]
    files = {_module_name(p, root, package): p for p in root.rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for name, path in files.items():
        is_package = path.name == "__init__.py"
        is_top = path == root / "__init__.py"
        here = name if is_package else name.rsplit(".", 1)[0]
        deps: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            targets: list[str] = []
            if isinstance(node, ast.ImportFrom):
                base = here
                for _ in range(max(node.level - 1, 0)):
                    base = base.rsplit(".", 1)[0]
                stem = (
                    (f"{base}.{node.module}" if node.module else base)
                    if node.level
                    else node.module or ""
                )
                targets = [stem] + [f"{stem}.{a.name}" for a in node.names]
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            for t in targets:
                while t and t not in files:
                    t = t.rsplit(".", 1)[0] if "." in t else ""
                if t and t != name and t != package:
                    deps.add(t)
        if not is_top:
            graph[name] = deps
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


@pytest.mark.parametrize("package", sorted(PACKAGES))
def test_no_import_circles(package):
    graph = import_graph(package)
    assert len(graph) >= 5
    assert cycles(graph) == []


def test_the_cycle_finder_finds_a_circle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_the_library_never_imports_an_example():
    for path in PACKAGES["batchfield"].rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = (
                [a.name for a in node.names] if isinstance(node, ast.Import)
                else [node.module or ""] if isinstance(node, ast.ImportFrom) else []
            )  # fmt: skip
            for n in names:
                assert n.split(".")[0] not in ("vmap_slam", "shape_fields", "kilo_fields"), (
                    path,
                    n,
                )


def test_imports_through_a_subpackage_are_edges():
    graph = import_graph("batchfield")
    assert "batchfield.nn" in graph["batchfield.bank"]  # (from .nn import StackedModule)
    assert {"batchfield.nn.base", "batchfield.nn.compose", "batchfield.nn.mlp"} <= graph[
        "batchfield.nn"
    ]
    assert "batchfield.engine" in graph["batchfield.nn.base"]  # (from ..engine import …)
    app = import_graph("vmap_slam")
    assert "vmap_slam.data" in app["vmap_slam.sources"]
