"""The package's import drawing: no cycles (between modules, or between top-level parts such as
vidar.data and vidar.sim), and no library module importing a command or the CLI.

Every import statement counts, those inside functions and under TYPE_CHECKING too: a lazy import
hides a cycle from Python but not from a reader.
"""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "vidar"
ABOVE_THE_LIBRARY = ("vidar.commands", "vidar.cli", "vidar.__main__")


def module_name(path: Path, package: Path) -> str:
    parts = list(path.relative_to(package.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph(package: Path = PACKAGE) -> dict[str, set[str]]:
    """{module: the vidar modules it imports}, from every import statement of every module."""
    modules = {module_name(p, package): p for p in package.rglob("*.py")}

    def resolve(name: str) -> str | None:
        while name and name not in modules:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, set[str]] = {name: set() for name in modules}
    for name, path in modules.items():
        here = name if path.name == "__init__.py" else name.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = here.split(".")[: len(here.split(".")) - node.level + 1]
                    base = ".".join(anchor + ([node.module] if node.module else []))
                targets = [f"{base}.{alias.name}" for alias in node.names]  # `from pkg import module` names a module
            for target in targets:
                found = resolve(target)
                if found and found != name and found.startswith("vidar"):
                    graph[name].add(found)
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one member (Tarjan's algorithm)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for other in graph.get(node, ()):
            if other not in index:
                visit(other)
                low[node] = min(low[node], low[other])
            elif other in on_stack:
                low[node] = min(low[node], index[other])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return found


def part(module: str) -> str:
    """The top-level part a module belongs to: vidar.data.hdf5 -> vidar.data, vidar.runs -> vidar.runs."""
    return ".".join(module.split(".")[:2])


def parts_graph(graph: dict[str, set[str]]) -> dict[str, set[str]]:
    parts: dict[str, set[str]] = defaultdict(set)
    for module, targets in graph.items():
        parts[part(module)] |= {part(t) for t in targets if part(t) != part(module)}
    return dict(parts)


def explain(graph: dict[str, set[str]], component: list[str], group=lambda m: m) -> str:
    members = set(component)
    return "; ".join(sorted(f"{m} imports {t}" for m, targets in graph.items() for t in targets
                            if group(m) in members and group(t) in members and group(m) != group(t)))


def test_no_module_imports_another_that_imports_it_back():
    graph = import_graph()
    assert len(graph) > 50  # the walk found the package
    found = cycles(graph)
    assert not found, "import cycles between modules: " + " | ".join(explain(graph, c) for c in found)


def test_no_two_parts_of_the_package_import_each_other():
    graph = import_graph()
    found = cycles(parts_graph(graph))
    assert not found, "import cycles between parts: " + " | ".join(explain(graph, c, part) for c in found)


def test_library_code_never_imports_a_command_or_the_cli():
    upward = sorted(f"{m} imports {t}" for m, targets in import_graph().items() if not m.startswith(ABOVE_THE_LIBRARY)
                    for t in targets if t.startswith(ABOVE_THE_LIBRARY))
    assert not upward, "library code reaching up: " + "; ".join(upward)


def test_the_walk_sees_lazy_imports_and_would_report_a_cycle(tmp_path):
    """The checks themselves, on a small package with a cycle hidden inside a function."""
    package = tmp_path / "vidar"
    (package / "data").mkdir(parents=True)
    (package / "__init__.py").write_text("")
    (package / "data" / "__init__.py").write_text("")
    (package / "data" / "sources.py").write_text("def make():\n    from vidar.sim import collect\n")
    (package / "sim.py").write_text("from vidar.data.sources import make\n")
    (package / "runs.py").write_text("from .commands import train\n")
    (package / "commands.py").write_text("")
    graph = import_graph(package)
    assert graph["vidar.data.sources"] == {"vidar.sim"} and graph["vidar.runs"] == {"vidar.commands"}
    assert cycles(graph) == [["vidar.data.sources", "vidar.sim"]]
    assert cycles(parts_graph(graph)) == [["vidar.data", "vidar.sim"]]
