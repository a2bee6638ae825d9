"""The project's own modules import one another without a cycle.

Every module of the installed package (``vlar_torchrl/``, with ``envs/`` installed as
``vlar_torchrl.envs`` and ``trainers/`` as ``vlar_torchrl.trainers``, see pyproject's
``package-dir``) is parsed with :mod:`ast`, and every import it holds, at module level or
inside a function, relative ones resolved, becomes an edge to the project module it
names. A cycle there (even one that only runs lazily, inside a function) means two
modules cannot be understood, tested or moved apart; the test prints it.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE_OF = {
    "vlar_torchrl": "vlar_torchrl",
    "envs": "vlar_torchrl.envs",
    "trainers": "vlar_torchrl.trainers",
}


def project_modules() -> dict[str, tuple[Path, bool]]:
    """``{module name: (file, is a package)}`` of every module the package installs."""
    modules = {}
    for folder, package in PACKAGE_OF.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            parts = path.relative_to(ROOT / folder).with_suffix("").parts
            is_package = parts[-1] == "__init__"
            if is_package:
                parts = parts[:-1]
            modules[".".join((package, *parts))] = (path, is_package)
    return modules


def _owner(name: str, modules) -> str | None:
    """The project module ``name`` refers to: itself or its longest module prefix."""
    parts = name.split(".")
    for end in range(len(parts), 0, -1):
        candidate = ".".join(parts[:end])
        if candidate in modules:
            return candidate
    return None


def imported_modules(module: str, modules) -> set[str]:
    """The project modules ``module`` imports anywhere in its file."""
    path, is_package = modules[module]
    package = module if is_package else module.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parts = package.split(".")
                base = ".".join(parts[: len(parts) - node.level + 1])
                source = f"{base}.{node.module}" if node.module else base
            else:
                source = node.module or ""
            # `from package import submodule` imports the submodule, `from module import
            # name` the module
            names = [
                f"{source}.{alias.name}" if f"{source}.{alias.name}" in modules else source
                for alias in node.names
            ]
        else:
            continue
        for name in names:
            owner = _owner(name, modules)
            if owner is not None and owner != module:
                found.add(owner)
    return found


def import_graph() -> dict[str, set[str]]:
    modules = project_modules()
    return {module: imported_modules(module, modules) for module in modules}


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of ``graph`` as ``[a, b, ..., a]``, or None (iterative depth-first)."""
    state = {}  # 1: on the current path, 2: done
    for start in sorted(graph):
        if start in state:
            continue
        path, stack = [start], [iter(sorted(graph[start]))]
        state[start] = 1
        while stack:
            step = next(stack[-1], None)
            if step is None:
                state[path.pop()] = 2
                stack.pop()
            elif state.get(step) == 1:
                return path[path.index(step) :] + [step]
            elif step not in state:
                state[step] = 1
                path.append(step)
                stack.append(iter(sorted(graph.get(step, ()))))
    return None


def test_the_graph_sees_every_kind_of_import():
    graph = import_graph()
    # module level, relative: the reasoner imports the search package
    assert "vlar_torchrl.search" in graph["vlar_torchrl.reasoner"]
    # `from . import submodule`
    assert "vlar_torchrl.search.counter_rng" in graph["vlar_torchrl.search.planner"]
    # inside a function: the registry's expert factory
    assert "vlar_torchrl.policies.expert" in graph["vlar_torchrl.policies.registry"]
    # envs/ and trainers/ under their installed names
    assert "vlar_torchrl.envs" in graph and "vlar_torchrl.trainers.pipeline" in graph


def test_find_cycle_reports_the_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"a2"}, "a2": set(), "b": {"b"}}) == ["b", "b"]


def test_the_project_import_graph_has_no_cycle():
    cycle = find_cycle(import_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle)
