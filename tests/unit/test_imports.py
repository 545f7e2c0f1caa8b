"""The import graph of nlos_core, calibration, rig and model, read with ast (nothing is imported): no cycle, and
the layering: nlos_core at the bottom, calibration and model on it, rig on all three.

Every ``import`` and ``from ... import`` counts, function-level ones included, relative ones resolved.
``import a.b.c`` depends on the module a.b.c; ``from a.b import c`` on the module a.b.c when c is a submodule, and
on a.b otherwise: a package's ``__init__`` is a node only for names imported from the package itself, so an
``__init__`` re-exporting its own submodules (rig/capture/__init__.py) is not a cycle by itself.
"""

from __future__ import annotations

import ast
import itertools
from collections.abc import Iterator
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
PACKAGES = ("nlos_core", "calibration", "rig", "model")
FORBIDDEN = {"nlos_core": {"calibration", "rig", "model"},  # package -> what it must never import
             "calibration": {"rig"},
             "model": {"rig", "calibration"}}
# Cycles found in today's code, as the import that closes them: (module, module it imports). A listed edge is left
# out of test_no_other_import_cycle and keeps test_no_import_cycle an expected failure; delete it once fixed.
KNOWN_CYCLE_EDGES: set[tuple[str, str]] = set()
"""Edges of cycles known and not yet removed (none: model.pacnet's build_model shim, the last one, is gone)."""

Graph = dict[str, dict[str, int]]  # module -> {module it imports: line of the first such import}


def module_files() -> dict[str, Path]:
    """-> {dotted module name: file} for every module of the four packages (a package as its __init__.py)."""
    out: dict[str, Path] = {}
    for pkg in PACKAGES:
        for path in sorted((REPO / pkg).rglob("*.py")):
            parts = list(path.relative_to(REPO).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


MODULES = module_files()


def absolute(module: str, is_package: bool, level: int, target: str | None) -> str:
    """The module that ``from <level dots><target> import ...`` names, written inside ``module``."""
    if level == 0:
        return target or ""
    package = module.split(".") if is_package else module.split(".")[:-1]
    if level > 1:
        package = package[:-(level - 1)]
    return ".".join([*package, *([target] if target else [])])


def ours(name: str) -> str | None:
    """The longest leading part of ``name`` that is one of our modules; None for anything outside the packages."""
    parts = name.split(".")
    if parts[0] not in PACKAGES:
        return None
    while parts:
        if ".".join(parts) in MODULES:
            return ".".join(parts)
        parts.pop()
    return None


def imports_of(module: str) -> Iterator[tuple[str, int]]:
    """-> (module depended on, line) for every import statement of ``module``, wherever it stands."""
    path = MODULES[module]
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                dep = ours(alias.name)
                if dep:
                    yield dep, node.lineno
        elif isinstance(node, ast.ImportFrom):
            base = absolute(module, path.name == "__init__.py", node.level, node.module)
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                dep = sub if sub in MODULES else ours(base)
                if dep:
                    yield dep, node.lineno


def import_graph() -> Graph:
    graph: Graph = {m: {} for m in MODULES}
    for module in MODULES:
        for dep, line in imports_of(module):
            if dep != module:
                graph[module].setdefault(dep, line)
    return graph


GRAPH = import_graph()


def strongly_connected(graph: Graph) -> list[list[str]]:
    """-> the groups of modules that import each other, directly or through others (Tarjan's algorithm)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    groups: list[list[str]] = []
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = len(index)
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph[child]))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                group = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    group.append(member)
                    if member == node:
                        break
                if len(group) > 1:
                    groups.append(sorted(group))
    return groups


def a_cycle(graph: Graph, group: list[str]) -> list[str]:
    """-> one cycle through the first module of ``group``: [a, b, ..., a] (breadth-first, so a shortest one)."""
    start = group[0]
    came_from: dict[str, str] = {}
    frontier = [start]
    while frontier:
        nxt = []
        for node in frontier:
            for child in sorted(graph[node]):
                if child not in group:
                    continue
                if child == start:
                    path = [node]
                    while path[-1] != start:
                        path.append(came_from[path[-1]])
                    return [*reversed(path), start]
                if child not in came_from:
                    came_from[child] = node
                    nxt.append(child)
        frontier = nxt
    raise AssertionError(f"no cycle through {start}")


def report(graph: Graph) -> str:
    """-> one line per group of modules that import each other, with one of their cycles and its import lines."""
    lines = []
    for group in strongly_connected(graph):
        cycle = a_cycle(graph, group)
        steps = [f"{a} (line {graph[a][b]})" for a, b in itertools.pairwise(cycle)]
        lines.append(f"{', '.join(group)} import each other, e.g. {' -> '.join([*steps, cycle[-1]])}")
    return "\n".join(lines)


def without(graph: Graph, edges: set[tuple[str, str]]) -> Graph:
    return {m: {d: line for d, line in deps.items() if (m, d) not in edges} for m, deps in graph.items()}


def test_every_module_is_read_and_imports_resolve() -> None:
    assert {m.split(".")[0] for m in MODULES} == set(PACKAGES)
    assert {"rig.capture", "rig.capture.camera", "rig.pipeline", "nlos_core.errors", "model.train"} <= set(MODULES)
    # rig/capture/__init__.py re-exports its submodules' names: edges to the submodules, none back.
    assert "rig.capture.camera" in GRAPH["rig.capture"]
    assert "rig.capture" not in GRAPH["rig.capture.camera"]
    assert any(dep.startswith("nlos_core.") for dep in GRAPH["rig.pipeline.stages"])
    edges = {(m, d) for m, deps in GRAPH.items() for d in deps}
    assert KNOWN_CYCLE_EDGES.issubset(edges)  # still there: otherwise delete them above


def test_the_resolution_rules() -> None:
    assert absolute("rig.capture", True, 1, "camera") == "rig.capture.camera"
    assert absolute("rig.capture.camera", False, 1, None) == "rig.capture"
    assert absolute("rig.capture.camera", False, 2, "media") == "rig.media"
    assert ours("rig.capture.camera.Camera") == "rig.capture.camera" and ours("numpy.linalg") is None
    three = {"a": {"b": 1}, "b": {"c": 2}, "c": {"a": 3}, "d": {"a": 4}}
    assert strongly_connected(three) == [["a", "b", "c"]] and a_cycle(three, ["a", "b", "c"]) == ["a", "b", "c", "a"]
    assert strongly_connected(without(three, {("c", "a")})) == []
    assert "a (line 1) -> b (line 2) -> c (line 3) -> a" in report(three)


def test_no_import_cycle() -> None:
    found = report(GRAPH)
    assert not found, f"import cycle:\n{found}"


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_layering(package: str) -> None:
    wrong = [f"{m} imports {dep} (line {line})" for m, deps in GRAPH.items() if m.split(".")[0] == package
             for dep, line in deps.items() if dep.split(".")[0] in FORBIDDEN[package]]
    assert wrong == [], "\n".join(wrong)
