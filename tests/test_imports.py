"""No import cycles in the project's packages, read from the source (nothing is imported).

A cycle makes a module's meaning depend on which of its partners was imported first, and the lazy import that
usually hides one (inside a function) still ties the two modules together: neither can be read, tested or moved
without the other. So every `import` and `from ... import` counts, at module level and inside functions alike.
Imports under `if TYPE_CHECKING:` are left out: they never run. A package's `__init__` that its submodules import
only implicitly (by being inside it) is not an edge either: Python has always started it by then.

Two graphs must be acyclic: modules of `drivers`, `orchestrator`, `models` and `protocols`, and the subpackages
(and top-level modules) of `drivers` (`drivers.sim`, `drivers.arm`, `drivers.rigs`, ...), the layering a reader
follows: descriptions and errors at the bottom, simulated world, robot models and devices above, the rig assembly
on top.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("drivers", "orchestrator", "models", "protocols")


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))}


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _imports(tree: ast.AST):
    """Every Import / ImportFrom node, skipping the bodies of `if TYPE_CHECKING:`."""
    stack = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            stack.extend(node.orelse)
            continue
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
        stack.extend(ast.iter_child_nodes(node))


def _resolve(module: str, is_package: bool, node: ast.ImportFrom) -> str:
    if not node.level:
        return node.module or ""
    base = module.split(".") if is_package else module.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def import_graph() -> dict[str, set[str]]:
    """module → the project modules it imports. `from x import y` is an edge to `x.y` when that is a module (a
    submodule imported by name), else to `x`; `import a.b.c` is an edge to `a.b.c`."""
    modules = _modules()
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for module, path in modules.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for node in _imports(tree):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            else:
                source = _resolve(module, path.name == "__init__.py", node)
                for alias in node.names:
                    sub = f"{source}.{alias.name}"
                    targets.append(sub if sub in modules else source)
            for target in targets:
                while target and target not in modules:  # `import a.b.attr`-like names: the module they are in
                    target = target.rpartition(".")[0]
                if target and target != module:
                    graph[module].add(target)
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle as [a, b, ..., a], or None (depth-first search, iterative)."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    for start in sorted(graph):
        if start in state:
            continue
        path, iters = [start], [iter(sorted(graph[start]))]
        state[start] = 1
        while path:
            nxt = next(iters[-1], None)
            if nxt is None:
                state[path.pop()] = 2
                iters.pop()
            elif state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            elif nxt not in state:
                state[nxt] = 1
                path.append(nxt)
                iters.append(iter(sorted(graph.get(nxt, ()))))
    return None


def _drivers_part(module: str) -> str:
    parts = module.split(".")
    return ".".join(parts[:2]) if len(parts) > 1 else module


def package_graph(graph: dict[str, set[str]]) -> dict[str, set[str]]:
    """drivers' subpackages and top-level modules (drivers.sim, drivers.description, ...) → those they import."""
    out: dict[str, set[str]] = {}
    for module, targets in graph.items():
        if not module.startswith("drivers."):
            continue
        src = _drivers_part(module)
        out.setdefault(src, set())
        for t in targets:
            if t.startswith("drivers.") and _drivers_part(t) != src:
                out[src].add(_drivers_part(t))
    return out


def test_the_graph_sees_lazy_and_submodule_imports():
    graph = import_graph()
    assert "drivers.errors" in graph["drivers.base"] or "drivers.types" in graph["drivers.base"]
    # `from orchestrator.audit.runner import audit_run` inside a function of orchestrator/audit/__init__.py
    assert "orchestrator.audit.runner" in graph["orchestrator.audit"]


def test_a_cycle_is_found():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_no_module_import_cycle():
    cycle = find_cycle(import_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_drivers_subpackages_are_layered():
    cycle = find_cycle(package_graph(import_graph()))
    assert cycle is None, "package cycle in drivers: " + " -> ".join(cycle)


if __name__ == "__main__":
    pytest.main([__file__, "-q"])
