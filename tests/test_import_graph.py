"""The package's import graph, read from the source with :mod:`ast` (imports inside functions and
``TYPE_CHECKING`` blocks count): layers depend one way and no modules import each other in a cycle
(:func:`test_no_import_cycles`).

An edge ``a -> b`` means module ``a`` names module ``b`` in an import statement (``from p import x``
names ``p.x`` when that is a module, else ``p``). Importing ``p.x`` also runs ``p/__init__.py``;
that implicit edge is left out, so a package whose ``__init__`` re-exports its own modules is not a cycle.
"""

from __future__ import annotations

import ast
import dataclasses
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "selfgeom"


@dataclasses.dataclass(frozen=True)
class Edge:
    source: str
    target: str
    where: str
    """``path:line`` of the import statement."""


def _modules(root: Path) -> dict[str, Path]:
    out = {}
    for path in sorted(root.rglob("*.py")):
        parts = list(path.relative_to(root.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = path
    return out


def _import_edges(modules: dict[str, Path]) -> list[Edge]:
    def known(name: str) -> str | None:
        """``name`` or the closest enclosing package that is one of ``modules``."""
        while name and name not in modules:
            name = name.rpartition(".")[0]
        return name or None

    edges = []
    for module, path in modules.items():
        package = module if path.name == "__init__.py" else module.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
            if isinstance(node, ast.Import):
                targets = [known(a.name) for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                    source = f"{base}.{node.module}" if node.module else base
                else:
                    source = node.module or ""
                targets = [known(f"{source}.{a.name}") for a in node.names]
            else:
                continue
            where = f"{path.relative_to(PACKAGE.parent)}:{node.lineno}"
            edges += [Edge(module, t, where) for t in dict.fromkeys(targets) if t is not None and t != module]
    return edges


@pytest.fixture(scope="module")
def graph() -> tuple[dict[str, Path], list[Edge]]:
    modules = _modules(PACKAGE)
    return modules, _import_edges(modules)


def _in(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


def _violations(edges: list[Edge], source_package: str, target_package: str) -> list[str]:
    return [
        f"{e.where}: {e.source} imports {e.target}"
        for e in edges
        if _in(e.source, source_package) and _in(e.target, target_package)
    ]


@pytest.mark.parametrize(
    ("importer", "imported"),
    [
        ("selfgeom.report", "selfgeom.stages"),
        ("selfgeom.cli", "selfgeom.stages"),
        ("selfgeom.artifacts", "selfgeom.stages"),
        ("selfgeom.models", "selfgeom.cli"),
    ],
)
def test_layers_do_not_reach_up_or_sideways(graph, importer: str, imported: str) -> None:
    """Report, CLI and the artifacts layer read stage outputs through :mod:`selfgeom.artifacts`;
    the models layer knows nothing of the CLI."""
    _, edges = graph
    assert _violations(edges, importer, imported) == []


def test_no_stage_imports_another_stage(graph) -> None:
    """A stage reads its upstreams' outputs through :mod:`selfgeom.artifacts`, never through their modules."""
    from selfgeom.pipeline.stages import specs

    stage_modules = {s.module for s in specs()}
    assert len(stage_modules) == len(specs())
    _, edges = graph
    found = [f"{e.where}: {e.source} imports {e.target}" for e in edges
             if e.source in stage_modules and e.target in stage_modules]  # fmt: skip
    assert found == []


def _cycles(edges: list[Edge]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    succ: dict[str, list[str]] = {}
    for e in edges:
        succ.setdefault(e.source, []).append(e.target)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in succ.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while not component or component[-1] != v:
                component.append(stack.pop())
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(succ):
        if v not in index:
            visit(v)
    return found


def test_no_import_cycles(graph) -> None:
    """No modules import each other, directly or through others (function-level and
    ``TYPE_CHECKING`` imports included)."""
    _, edges = graph
    cycles = _cycles(edges)
    where = [f"{e.where}: {e.source} -> {e.target}" for c in cycles for e in edges if {e.source, e.target} <= set(c)]
    assert cycles == [], where


def test_the_cycle_finder_finds_cycles() -> None:
    def e(a: str, b: str) -> Edge:
        return Edge(a, b, "-")

    assert _cycles([e("a", "b"), e("b", "c")]) == []
    found = _cycles([e("a", "b"), e("b", "c"), e("c", "a"), e("c", "d"), e("d", "d2"), e("d2", "d")])
    assert sorted(found) == [["a", "b", "c"], ["d", "d2"]]


def test_the_graph_sees_the_imports_it_must(graph) -> None:
    """The parser finds top-level, function-level and ``TYPE_CHECKING`` imports (so the tests above
    cannot pass by seeing nothing)."""
    modules, edges = graph
    assert len(modules) > 100
    pairs = {(e.source, e.target) for e in edges}
    assert ("selfgeom.stages.filter", "selfgeom.artifacts.filter") in pairs  # top level
    assert ("selfgeom.report.html", "selfgeom.artifacts.adapt") in pairs  # inside a method
    assert ("selfgeom.models.base", "selfgeom.models.loading") in pairs  # TYPE_CHECKING and in functions
    assert ("selfgeom.__main__", "selfgeom.cli") in pairs  # names a package
