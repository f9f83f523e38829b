"""The house rules (docs/LAYOUT.md): what may import what, and no import circles.

Read from the source with ``ast``, imports inside functions included, so that a lazy import cannot hide
a circle or a layer broken upwards.
"""

from __future__ import annotations

import ast
import itertools
from pathlib import Path

import pytest

from tests.conftest import REPO

PACKAGES = ("app", "index_builder", "research")


def _module_name(path: Path) -> str:
    rel = path.relative_to(REPO).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def _graph() -> dict[str, set[str]]:
    """Each project module -> the project modules it imports (a ``from a import b`` counts as ``a.b`` where
    that is a module, else ``a``)."""
    files = {_module_name(p): p for pkg in PACKAGES for p in (REPO / pkg).rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for mod, path in files.items():
        deps: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                targets = [f"{node.module}.{a.name}" for a in node.names] + [node.module]
            else:
                continue
            for t in targets:
                while t and t not in files:
                    t = t.rpartition(".")[0]
                if t and t != mod:
                    deps.add(t)
        graph[mod] = deps
    return graph


GRAPH = _graph()


def _imports(prefix: str) -> set[tuple[str, str]]:
    return {(m, d) for m, ds in GRAPH.items() if m == prefix or m.startswith(prefix + ".") for d in ds}


def _external(prefix: str, names: tuple[str, ...]) -> list[tuple[str, str]]:
    """(module, external import) where a module under ``prefix`` imports one of ``names`` (anywhere in it)."""
    found = []
    for pkg in PACKAGES:
        for p in (REPO / pkg).rglob("*.py"):
            mod = _module_name(p)
            if not (mod == prefix or mod.startswith(prefix + ".")):
                continue
            for node in ast.walk(ast.parse(p.read_text())):
                top = []
                if isinstance(node, ast.Import):
                    top = [a.name.split(".")[0] for a in node.names]
                elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                    top = [node.module.split(".")[0]]
                found += [(mod, t) for t in top if t in names]
    return found


def test_the_graph_is_read() -> None:
    assert "app.engine" in GRAPH["app.api.routes.segment"] or "app.engine" in GRAPH["app.api.routes.common"]
    assert "app.core.methods" in GRAPH["app.engine"]
    assert "app.core.fusion" in GRAPH["index_builder.rows"]


def test_no_import_circles() -> None:
    seen: dict[str, int] = {}  # 1: on the path, 2: done
    circles: list[list[str]] = []

    def visit(m: str, path: list[str]) -> None:
        seen[m] = 1
        for d in sorted(GRAPH.get(m, ())):
            if seen.get(d) == 1:
                circles.append([*path[path.index(d) :], d])
            elif d not in seen:
                visit(d, [*path, d])
        seen[m] = 2

    for m in sorted(GRAPH):
        if m not in seen:
            visit(m, [m])
    # a package's __init__ importing its own modules is not a circle through them
    real = [
        c for c in circles if not any(a.startswith(b + ".") or b.startswith(a + ".") for a, b in itertools.pairwise(c))
    ]
    assert real == [], "import circles: " + "; ".join(" -> ".join(c) for c in real)


@pytest.mark.parametrize(
    ("layer", "forbidden"),
    [
        ("app.core", ("app.engine", "app.api", "app.store", "app.models", "app.settings", "app.evaluation")),
        ("app.store", ("app.api", "app.engine", "app.main")),
        ("app.models", ("app.api", "app.engine", "app.main")),
        ("app.engine", ("app.api", "app.main", "app.settings", "app.evaluation")),
        ("app.settings", ("app.engine", "app.api", "app.models", "app.store")),
        ("index_builder", ("app.api", "app.main", "app.evaluation")),
        ("app.evaluation", ("app.api", "app.main", "index_builder")),
        ("app", ("research",)),
        ("index_builder", ("research",)),
    ],
)
def test_no_layer_imports_above_itself(layer: str, forbidden: tuple[str, ...]) -> None:
    bad = [(m, d) for m, d in _imports(layer) if any(d == f or d.startswith(f + ".") for f in forbidden)]
    assert bad == []


def test_the_core_is_pure() -> None:
    assert _external("app.core", ("torch", "fastapi", "starlette", "faiss", "PIL", "os", "pathlib")) == []
    assert _external("app.store", ("fastapi", "starlette")) == []
    assert _external("app.models", ("fastapi", "starlette")) == []
