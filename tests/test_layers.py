"""The layout's import rules, read from the source: each layer imports only the layers below
it, only the composition root imports ``web``, and no module imports itself back through a
cycle — counting imports inside functions and under ``TYPE_CHECKING`` (every ``import``
statement anywhere in a module is an edge).

Layers, lowest first (see docs/architecture.md)::

    drivers  <  server.core  <  server.io  <  server.sim  <  server.app  <  web
                                                               (server.app.runner imports web)
    benchmarks: anything but tests;   tests: anything
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("drivers", "server", "web", "tests", "benchmarks")

#: Each layer and the layers (module-name prefixes) it may import.
ALLOWED: dict[str, tuple[str, ...]] = {
    "drivers": ("drivers",),
    "server": ("drivers",),  # the package itself, and any module outside the four layers
    "server.core": ("drivers", "server.core"),
    "server.io": ("drivers", "server.core", "server.io"),
    "server.sim": ("drivers", "server.core", "server.io", "server.sim"),
    "server.app": ("drivers", "server"),
    "web": ("drivers", "server.core", "server.io", "server.app.session", "server.app.auth", "web"),
    "benchmarks": ("drivers", "server", "web", "benchmarks"),
    "tests": PACKAGES,
}
#: The composition root: the one module of server that may import web.
COMPOSITION_ROOT = "server.app.runner"


def module_name(path: Path) -> str:
    """``server/core/params.py`` -> ``server.core.params`` (a package's ``__init__`` is the
    package)."""
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def project_modules() -> dict[str, Path]:
    """Every module of the project's packages, by dotted name."""
    found = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            if ".venv" not in path.parts:
                found[module_name(path)] = path
    return found


def imported_names(path: Path, name: str) -> set[str]:
    """The dotted names every import statement of the module names (relative imports
    resolved), wherever the statement stands."""
    tree = ast.parse(path.read_text(), str(path))
    package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                prefix = ".".join(base + ([node.module] if node.module else []))
            else:
                prefix = node.module or ""
            names.add(prefix)
            names.update(f"{prefix}.{a.name}" for a in node.names)
    return names


def import_graph() -> dict[str, set[str]]:
    """Module -> the project modules it imports (a name resolves to its longest module)."""
    modules = project_modules()

    def resolve(dotted: str) -> str | None:
        while dotted and dotted not in modules:
            dotted = dotted.rpartition(".")[0]
        return dotted or None

    graph = {}
    for name, path in modules.items():
        targets = {resolve(n) for n in imported_names(path, name)}
        graph[name] = {t for t in targets if t is not None and t != name}
    return graph


def layer_of(module: str) -> str:
    """The layer a module belongs to (the longest prefix in :data:`ALLOWED`)."""
    best = max((k for k in ALLOWED if module == k or module.startswith(k + ".")), key=len)
    return best


def within(module: str, prefixes: tuple[str, ...]) -> bool:
    """Whether ``module`` is one of ``prefixes`` or inside one."""
    return any(module == p or module.startswith(p + ".") for p in prefixes)


def violations(graph: dict[str, set[str]]) -> list[str]:
    """Every import a module's layer does not allow."""
    bad = []
    for module, targets in sorted(graph.items()):
        allowed = ALLOWED[layer_of(module)]
        if module == COMPOSITION_ROOT:
            allowed = (*allowed, "web")
        bad += [f"{module} -> {t}" for t in sorted(targets) if not within(t, allowed)]
    return bad


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    found: list[list[str]] = []
    counter = 0
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            v, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph[child]))))
                elif child in on_stack:
                    low[v] = min(low[v], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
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
    return found


def test_every_module_imports_only_the_layers_below_it() -> None:
    assert violations(import_graph()) == []


def test_no_import_cycles_not_even_inside_functions() -> None:
    assert cycles(import_graph()) == []


def test_the_checker_sees_a_forbidden_import_and_a_cycle() -> None:
    graph = {
        "server.core.pipeline": {"server.app.session"},  # core reaching up: forbidden
        "server.app.session": {"server.core.pipeline"},
        "server.app.cli.main": {"web.viewer"},  # only the runner may import web
        "web.viewer": set(),
        "server.app.runner": {"web.viewer"},
    }
    assert violations(graph) == [
        "server.app.cli.main -> web.viewer",
        "server.core.pipeline -> server.app.session",
    ]
    assert cycles(graph) == [["server.app.session", "server.core.pipeline"]]


@pytest.mark.parametrize(
    "source",
    [
        "def f():\n    from server.app import runner\n",
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import server.app.runner\n",
        "class C:\n    def m(self):\n        from ..app import runner\n",
    ],
    ids=["in-a-function", "type-checking", "relative-in-a-method"],
)
def test_an_import_inside_a_function_counts(tmp_path: Path, source: str) -> None:
    path = tmp_path / "mod.py"
    path.write_text(source)
    assert "server.app.runner" in imported_names(path, "server.core.mod")
