"""Layers import only downwards: every module's imports, function-level ones included.

The table below is the one place that says where a package sits: a package may import
packages of lower layers only (never its own layer, never a higher one), so the packages
cannot form a cycle. A new package gets a line here when it is added.
"""

from __future__ import annotations

import ast
import functools
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PKG = REPO / "logosp"

#: Package (or top-level module) of ``logosp`` -> layer. Lower layers never import higher ones.
LAYERS = {
    "exceptions": 0,
    "utils": 1,  # may raise logosp.exceptions
    "data": 2, "superpoints": 2, "grouping": 2, "models": 2,
    "config": 3,
    "features": 4, "evaluation": 4, "viewer": 4,
    "training": 5,
    "distributed": 6,
    "pipeline": 7,
    "cli": 8,
    # Test support (writers of published layouts): nothing shipped imports it.
    "testing": 9,
    "__main__": 10,
}
#: Where Ray may be imported (every algorithm runs without a cluster).
RAY_PACKAGES = {"distributed", "cli"}


def _package(path: Path) -> str:
    rel = path.relative_to(PKG)
    return rel.parts[0] if len(rel.parts) > 1 else rel.stem


def _imports(path: Path, root: Path = REPO):
    """``(line, imported module, imported names)`` of every import in ``path``, anywhere in
    the file (module level, functions, ``if TYPE_CHECKING`` blocks), relative ones resolved
    against the file's package under ``root``."""
    tree = ast.parse(path.read_text(), filename=str(path))
    here = list(path.relative_to(root).parts[:-1])
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield node.lineno, a.name, []
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = here[:len(here) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            yield node.lineno, mod, [a.name for a in node.names]


@functools.lru_cache(maxsize=None)
def _modules():
    return tuple(sorted(p for p in PKG.rglob("*.py") if "__pycache__" not in p.parts))


@functools.lru_cache(maxsize=None)
def _edges():
    """``{(importer package, imported package): [file:line, ...]}`` over all of logosp."""
    edges = {}
    for path in _modules():
        src = _package(path)
        for line, mod, _ in _imports(path):
            parts = mod.split(".")
            if parts[0] != "logosp" or len(parts) < 2:
                continue
            dst = parts[1]
            if dst != src:
                edges.setdefault((src, dst), []).append(f"{path.relative_to(REPO)}:{line}")
    return edges


def test_every_package_has_a_layer():
    found = {_package(p) for p in _modules()} - {"__init__"}
    missing = sorted(found - set(LAYERS))
    assert not missing, (f"packages without a layer in tests/test_layers.py: {missing}; add "
                         "each to LAYERS where it belongs")


def test_imports_only_go_down():
    bad = []
    for (src, dst), where in sorted(_edges().items()):
        if src in LAYERS and dst in LAYERS and LAYERS[dst] >= LAYERS[src]:
            kind = "its own layer" if LAYERS[dst] == LAYERS[src] else "a higher layer"
            bad += [f"{w}: logosp.{src} (layer {LAYERS[src]}) imports logosp.{dst} ({kind}, "
                    f"layer {LAYERS[dst]})" for w in where]
    assert not bad, "upward imports:\n" + "\n".join(bad)


def test_no_package_cycle():
    graph = {}
    for (src, dst) in _edges():
        graph.setdefault(src, set()).add(dst)
    state, stack = {}, []

    def visit(node):
        state[node] = "open"
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == "open":
                cycle = stack[stack.index(nxt):] + [nxt]
                where = _edges()[(node, nxt)][0]
                pytest.fail(f"package cycle {' -> '.join(cycle)} (closing import at {where})")
            if nxt not in state:
                visit(nxt)
        stack.pop()
        state[node] = "done"

    for node in sorted(graph):
        if node not in state:
            visit(node)


def test_no_private_name_imported_across_packages():
    """``from logosp.x.y import _name`` (or from a ``_module`` of another package) only
    inside package ``x``; jobs and benchmarks use public names only."""
    bad = []
    files = list(_modules()) + sorted((REPO / "jobs").glob("*.py")) + sorted(
        (REPO / "benchmarks").glob("*.py"))
    for path in files:
        src = _package(path) if PKG in path.parents else None
        for line, mod, names in _imports(path):
            parts = mod.split(".")
            if parts[0] != "logosp" or len(parts) < 2 or parts[1] == src:
                continue
            private = [n for n in names if n.startswith("_") and not n.startswith("__")]
            private += [p for p in parts[2:] if p.startswith("_") and not p.startswith("__")]
            if private:
                bad.append(f"{path.relative_to(REPO)}:{line}: {mod} {private}")
    assert not bad, "private names imported across packages:\n" + "\n".join(bad)


def test_ray_only_in_its_glue():
    bad = []
    for path in _modules():
        if _package(path) in RAY_PACKAGES:
            continue
        for line, mod, _ in _imports(path):
            if mod == "ray" or mod.startswith("ray."):
                bad.append(f"{path.relative_to(REPO)}:{line}: imports {mod}")
    assert not bad, "Ray imported outside distributed/ and cli/:\n" + "\n".join(bad)


def test_the_checker_sees_function_level_and_relative_imports(tmp_path):
    # Imports inside functions and relative ones must be reported, or a hidden cycle passes.
    pkg = tmp_path / "logosp" / "evaluation"
    pkg.mkdir(parents=True)
    (pkg / "m.py").write_text("import numpy\n\ndef f():\n    from logosp.training import fit\n"
                              "    from ..pipeline import demo\n    from . import metrics\n")
    found = [(line, mod) for line, mod, _ in _imports(pkg / "m.py", root=tmp_path)]
    assert found == [(1, "numpy"), (4, "logosp.training"), (5, "logosp.pipeline"),
                     (6, "logosp.evaluation")]
