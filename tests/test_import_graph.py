"""No import cycles among the project's packages (pipeline, model, fusion, tiling, configs).

Two modules that import each other are one idea split wrongly (STYLE.md). The graph is read
from the source with ``ast``: imports at module level and inside functions (a function-level
import only hides a cycle until the function runs), relative imports, and the packages that
importing ``a.b.c`` initialises first (``a`` and ``a.b``, their ``__init__``) unless the
importing module lies inside them (they are then already being imported). Imports by name at
run time (``importlib.import_module``) are not seen.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("pipeline", "model", "fusion", "tiling", "configs")


def module_files(root: Path, packages: tuple[str, ...]) -> dict[str, Path]:
    """Dotted module name -> source file, for every ``.py`` under ``packages`` (a package is
    named by its ``__init__.py``)."""
    files = {}
    for package in packages:
        for path in sorted((root / package).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            files[".".join(parts)] = path
    return files


def _ancestors(name: str) -> list[str]:
    parts = name.split(".")
    return [".".join(parts[:k]) for k in range(1, len(parts))]


def _imported_names(node: ast.Import | ast.ImportFrom, module: str, is_package: bool
                    ) -> list[str]:
    """Dotted names ``node`` may import: ``import a.b`` gives a.b, ``from a import b`` gives
    a.b (a module, or a name in a, which ``_known`` resolves to a)."""
    if isinstance(node, ast.Import):
        return [alias.name for alias in node.names]
    base = node.module or ""
    if node.level:
        package = module if is_package else module.rpartition(".")[0]
        for _ in range(node.level - 1):
            package = package.rpartition(".")[0]
        base = f"{package}.{base}" if base else package
    return [f"{base}.{alias.name}" for alias in node.names]


def _known(name: str, modules: dict[str, Path]) -> str | None:
    """The longest prefix of ``name`` that is one of ``modules`` (None: outside them)."""
    while name and name not in modules:
        name = name.rpartition(".")[0]
    return name or None


def import_graph(modules: dict[str, Path]) -> dict[str, dict[str, int]]:
    """Module -> {module it imports: line of the first such import}."""
    graph = {}
    for module, path in modules.items():
        is_package = path.name == "__init__.py"
        own = set(_ancestors(module)) | {module}
        edges: dict[str, int] = {}
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if not isinstance(node, (ast.Import, ast.ImportFrom)):
                continue
            for name in _imported_names(node, module, is_package):
                target = _known(name, modules)
                if target is None:
                    continue
                implied = [p for p in _ancestors(target) if p in modules and p not in own]
                for dep in [target, *implied]:
                    if dep != module:
                        edges.setdefault(dep, node.lineno)
        graph[module] = edges
    return graph


def cycles(graph: dict[str, dict[str, int]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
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

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def cycle_path(graph: dict[str, dict[str, int]], component: list[str]) -> list[str]:
    """One shortest cycle through the component's first module, as "module:line" hops."""
    start, members = component[0], set(component)
    came_from: dict[str, str] = {}
    frontier = [start]
    while frontier and start not in came_from:
        following = []
        for v in frontier:
            for w in graph[v]:
                if w in members and w not in came_from:
                    came_from[w] = v
                    following.append(w)
        frontier = following
    hops, w = [start], start
    while True:
        w = came_from[w]
        hops.append(w)
        if w == start:
            break
    hops.reverse()
    return [f"{a}:{graph[a][b]}" for a, b in zip(hops, hops[1:])] + [start]


def describe(graph: dict[str, dict[str, int]]) -> list[str]:
    return [f"{len(c)} modules import each other: {', '.join(c)}\n  for instance "
            + " -> ".join(cycle_path(graph, c)) for c in cycles(graph)]


def test_the_packages_have_no_import_cycle():
    graph = import_graph(module_files(ROOT, PACKAGES))
    assert "pipeline.runner.driver" in graph and graph["pipeline.runner.driver"]
    problems = describe(graph)
    assert not problems, "import cycles:\n" + "\n".join(problems)


def _write(root: Path, files: dict[str, str]) -> None:
    for name, text in files.items():
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_text(text)


def test_a_cycle_through_a_function_level_import_and_a_package_init_is_found(tmp_path):
    _write(tmp_path, {
        "app/__init__.py": "",
        "app/runner/__init__.py": "from app.runner.driver import run\n",
        "app/runner/driver.py": "from ..report import write\n",
        "app/runner/tasks.py": "NAME = 'tasks'\n",
        "app/report/__init__.py": "def write():\n    from app.runner.tasks import NAME\n",
        "app/report/html.py": "from . import page\n",      # a name of its own package
    })
    graph = import_graph(module_files(tmp_path, ("app",)))
    assert graph["app.report"] == {"app.runner.tasks": 2, "app.runner": 2}
    assert "app.report" in graph["app.report.html"]
    assert cycles(graph) == [["app.report", "app.runner", "app.runner.driver"]]
    assert describe(graph)[0].endswith(
        "app.report:2 -> app.runner:1 -> app.runner.driver:1 -> app.report")


def test_imports_of_the_own_package_and_of_siblings_are_no_cycle(tmp_path):
    _write(tmp_path, {
        "app/__init__.py": "",
        "app/report/__init__.py": "from app.report.sections import SECTIONS\n",
        "app/report/sections.py": "from app.report import figures\nSECTIONS = ()\n",
        "app/report/figures.py": "import app.report.html\n",
        "app/report/html.py": "import numpy\n",
    })
    graph = import_graph(module_files(tmp_path, ("app",)))
    assert graph["app.report.sections"] == {"app.report.figures": 1}
    assert cycles(graph) == []
