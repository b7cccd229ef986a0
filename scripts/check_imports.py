"""The layout's rules on the import graph of the packages (ast):

* no import circle, between modules or between packages;
* no import across a wall (FORBIDDEN): msgs, the contract, imports nothing of pipeline, node or
  replay; the scan path (pipeline.method.scan) and the object path (pipeline.method.objects) do
  not import each other, and what both use (pipeline.method.common) imports neither.

Every import counts, also one inside a function (a circle that only works because an import is
deferred is still a circle), and so do the module names of pipeline.app.cli's COMMAND_MODULES.
Packages: msgs, node, replay, each subpackage (or top module) of pipeline, and each subpackage
of pipeline.method.

    python scripts/check_imports.py [-v]    # exit 1 and print the circles and crossings if there are any
"""

from __future__ import annotations

import ast
import sys
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("msgs", "node", "pipeline", "replay")
# importer package -> the packages it must not import (a package covers its sub-packages)
FORBIDDEN = {
    "msgs": ("pipeline", "node", "replay"),
    "pipeline.method.scan": ("pipeline.method.objects",),
    "pipeline.method.objects": ("pipeline.method.scan",),
    "pipeline.method.common": ("pipeline.method.scan", "pipeline.method.objects"),
}


def modules(root: Path = ROOT) -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for p in sorted((root / pkg).rglob("*.py")):
            name = ".".join(p.relative_to(root).with_suffix("").parts)
            out[name.removesuffix(".__init__")] = p
    return out


def import_graph(mods: dict[str, Path]) -> dict[str, set[str]]:
    """module -> the package modules it imports."""

    def resolve(name: str) -> str | None:
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, set[str]] = defaultdict(set)
    for m, p in mods.items():
        tree = ast.parse(p.read_text(), str(p))
        here = m if p.name == "__init__.py" else m.rpartition(".")[0]
        for node in ast.walk(tree):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    pkg = here
                    for _ in range(node.level - 1):
                        pkg = pkg.rpartition(".")[0]
                    base = f"{pkg}.{base}" if base else pkg
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in mods else base for a in node.names]
            elif isinstance(node, ast.Assign) and any(
                isinstance(t, ast.Name) and t.id == "COMMAND_MODULES" for t in node.targets
            ):
                targets = [c.value for c in ast.walk(node.value) if isinstance(c, ast.Constant)]
            for t in targets:
                r = resolve(t) if isinstance(t, str) else None
                if r and r != m:
                    graph[m].add(r)
    return graph


def package_of(module: str) -> str:
    parts = module.split(".")
    if parts[:2] == ["pipeline", "method"] and len(parts) > 2:
        return ".".join(parts[:3])
    return ".".join(parts[:2]) if parts[0] == "pipeline" and len(parts) > 1 else parts[0]


def within(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


def crossings(graph: dict[str, set[str]], forbidden: dict[str, tuple[str, ...]] = FORBIDDEN) -> list[str]:
    """'importer -> imported' for each import across a wall of `forbidden`."""
    return [
        f"{m} -> {t}"
        for m in sorted(graph)
        for t in sorted(graph[m])
        for src, walls in forbidden.items()
        if within(m, src) and any(within(t, w) for w in walls)
    ]


def circles(graph: dict[str, set[str]], nodes) -> list[list[str]]:
    """Strongly connected components of more than one node (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    sys.setrecursionlimit(10000)
    for v in sorted(nodes):
        if v not in index:
            visit(v)
    return out


def check(verbose: bool = False) -> list[list[str]]:
    """The import circles (each a sorted list of modules or packages); [] when there are none."""
    return _check(verbose)[0]


def check_walls() -> list[str]:
    """The imports across a wall of FORBIDDEN; [] when there are none."""
    return crossings(import_graph(modules()))


def _check(verbose: bool = False) -> tuple[list[list[str]], list[str]]:
    mods = modules()
    graph = import_graph(mods)
    pgraph: dict[str, set[str]] = defaultdict(set)
    for m, targets in graph.items():
        for t in targets:
            if package_of(m) != package_of(t):
                pgraph[package_of(m)].add(package_of(t))
    found = circles(graph, mods) + circles(pgraph, {package_of(m) for m in mods})
    if verbose:
        print(f"{len(mods)} modules, {sum(map(len, graph.values()))} imports")
        for p in sorted(pgraph):
            print(f"  {p} -> {', '.join(sorted(pgraph[p]))}")
    return found, crossings(graph)


if __name__ == "__main__":
    found, crossed = _check(verbose="-v" in sys.argv)
    for c in found:
        print("import circle:", " <-> ".join(c))
    for c in crossed:
        print("import across a wall:", c)
    print("no import circle" if not found else f"{len(found)} import circle(s)")
    print("no import across a wall" if not crossed else f"{len(crossed)} import(s) across a wall")
    sys.exit(1 if found or crossed else 0)
