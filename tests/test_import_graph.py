"""The import graph of ``companion`` and ``sitl``, collapsed to packages, has no cycle.

Read from the source with ``ast`` (so lazy imports inside functions and ``TYPE_CHECKING`` imports
count: a cycle hidden in a function body is still two packages that cannot be understood, tested or
shipped apart). A node is a subpackage (``companion.control``, ``companion.io``, ...) or a
module directly in a top-level package (``companion.config``, ``sitl.cli``, ...).
"""

from __future__ import annotations

import ast
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TOP_LEVEL = ("companion", "sitl")


@dataclass(frozen=True)
class ImportEdge:
    """One import statement of ``module`` (at ``line``) naming ``target``, both modules of ours."""

    module: str
    line: int
    target: str


def our_modules(root: Path = ROOT) -> dict[str, Path]:
    """Every module of the top-level packages: dotted name → source file."""
    modules: dict[str, Path] = {}
    for top in TOP_LEVEL:
        for path in sorted((root / top).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            modules[".".join(parts)] = path
    return modules


def _resolve(name: str, modules: Mapping[str, Path]) -> str:
    """The module of ours that ``name`` (a module or a name in one) stands for; "" for another's."""
    while name and name not in modules:
        name = name.rpartition(".")[0]
    return name


def _targets(node: ast.Import | ast.ImportFrom, package: str, modules: Mapping[str, Path]) -> set[str]:
    if isinstance(node, ast.Import):
        return {_resolve(alias.name, modules) for alias in node.names} - {""}
    if node.level:
        base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
        module = ".".join([*base, *([node.module] if node.module else [])])
    else:
        module = node.module or ""
    # ``from companion import config`` imports the module companion.config; ``from companion.config
    # import X`` imports companion.config, whatever X is
    return {
        _resolve(f"{module}.{alias.name}", modules) or _resolve(module, modules) for alias in node.names
    } - {""}


def import_edges(modules: Mapping[str, Path]) -> list[ImportEdge]:
    """Every import between our modules, wherever it stands in the file."""
    edges = []
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import | ast.ImportFrom):
                edges += [
                    ImportEdge(name, node.lineno, t)
                    for t in sorted(_targets(node, package, modules))
                    if t != name
                ]
    return edges


def node_of(module: str) -> str:
    """The graph's node for a module: its subpackage, or itself when directly in a top-level package."""
    return ".".join(module.split(".")[:2])


def package_graph(edges: list[ImportEdge]) -> dict[tuple[str, str], list[ImportEdge]]:
    """Edges between distinct nodes, each with the imports that make it."""
    graph: dict[tuple[str, str], list[ImportEdge]] = {}
    for e in edges:
        a, b = node_of(e.module), node_of(e.target)
        if a != b:
            graph.setdefault((a, b), []).append(e)
    return graph


def cycles(graph: Mapping[tuple[str, str], list[ImportEdge]]) -> list[list[str]]:
    """The strongly connected components of more than one node (Tarjan), each sorted."""
    successors: dict[str, list[str]] = {}
    for a, b in graph:
        successors.setdefault(a, []).append(b)
        successors.setdefault(b, [])
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in successors[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(successors):
        if v not in index:
            visit(v)
    return found


def describe(component: list[str], graph: Mapping[tuple[str, str], list[ImportEdge]]) -> str:
    """A cycle and the imports that close it, one line per edge."""
    lines = [" ↔ ".join(component)]
    for a in component:
        for b in component:
            for e in graph.get((a, b), [])[:3]:
                lines.append(f"  {a} → {b}: {e.module} line {e.line} imports {e.target}")
    return "\n".join(lines)


def test_that_the_packages_import_each_other_without_a_cycle() -> None:
    graph = package_graph(import_edges(our_modules()))
    found = cycles(graph)
    assert not found, "import cycles between packages:\n" + "\n".join(describe(c, graph) for c in found)


def test_that_companion_imports_nothing_from_sitl() -> None:
    offending = [
        f"{e.module} line {e.line} imports {e.target}"
        for e in import_edges(our_modules())
        if e.module.split(".")[0] == "companion" and e.target.split(".")[0] == "sitl"
    ]
    assert not offending, "\n".join(offending)


def _write(root: Path, files: Mapping[str, str]) -> None:
    for rel, text in files.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)


def test_that_a_cycle_through_a_lazy_relative_import_is_found_and_named(tmp_path: Path) -> None:
    _write(
        tmp_path,
        {
            "companion/__init__.py": "",
            "companion/config.py": "from companion.control.law import Law\n",
            "companion/control/__init__.py": "",
            "companion/control/law.py": "def f():\n    from ..config import Section\n",
            "companion/control/guard.py": "from . import law\n",
            "sitl/__init__.py": "",
            "sitl/cli.py": "import companion.config\n",
        },
    )
    graph = package_graph(import_edges(our_modules(tmp_path)))
    found = cycles(graph)
    assert found == [["companion.config", "companion.control"]]
    assert "companion.control.law line 2 imports companion.config" in describe(found[0], graph)


@pytest.mark.parametrize(
    ("source", "target"),
    [
        ("from companion import config\n", "companion.config"),
        ("from companion.record import read_log\n", "companion.record"),
        ("import companion.record.schemas as rs\n", "companion.record.schemas"),
    ],
)
def test_that_an_import_resolves_to_the_module_it_names(tmp_path: Path, source: str, target: str) -> None:
    _write(
        tmp_path,
        {
            "companion/__init__.py": "",
            "companion/config.py": "",
            "companion/record/__init__.py": "",
            "companion/record/schemas.py": "",
            "sitl/__init__.py": "",
            "sitl/cli.py": source,
        },
    )
    assert [e.target for e in import_edges(our_modules(tmp_path)) if e.module == "sitl.cli"] == [target]
