"""The package's imports run one way: no cycles among roa_gym's modules, function-level imports included."""

from __future__ import annotations

import ast
from pathlib import Path

import roa_gym

PKG = Path(roa_gym.__file__).resolve().parent


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PKG.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _unit(name: str) -> str:
    """The unit a module belongs to: roa_gym.X for a module, the subpackage for anything inside one."""
    parts = name.split(".")
    return ".".join(parts[:2]) if len(parts) > 1 else name


def import_graph() -> dict[str, set[str]]:
    """unit -> the units it imports (module level and inside functions alike)."""
    graph: dict[str, set[str]] = {}
    for path in PKG.rglob("*.py"):
        mod = _module_name(path)
        me = _unit(mod)
        edges = graph.setdefault(me, set())
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module] + [f"{node.module}.{a.name}" for a in node.names if node.module == "roa_gym"]
            else:
                continue
            for n in names:
                if n.startswith("roa_gym.") and _unit(n) != me:
                    edges.add(_unit(n))
    return graph


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(u: str) -> list[str] | None:
        state[u] = 1
        stack.append(u)
        for v in sorted(graph.get(u, ())):
            if state.get(v) == 1:
                return stack[stack.index(v):] + [v]
            if v not in state and (c := visit(v)) is not None:
                return c
        state[u] = 2
        stack.pop()
        return None

    for u in sorted(graph):
        if u not in state and (c := visit(u)) is not None:
            return c
    return None


def test_no_import_cycles():
    graph = import_graph()
    assert len(graph) > 20  # the walk saw the package
    cycle = _cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_the_core_imports_nothing_above_it():
    """specs -> closed loop -> gradients -> attack -> search stay free of tasks, policies and the storage layers."""
    graph = import_graph()
    above = {"roa_gym.tasks", "roa_gym.policies", "roa_gym.evaluate", "roa_gym.scorecard", "roa_gym.leaderboard",
             "roa_gym.suites", "roa_gym.report", "roa_gym.cli", "roa_gym.rollout", "roa_gym.train"}
    for core in ("roa_gym.specs", "roa_gym.closed_loop", "roa_gym.gradients", "roa_gym.attack", "roa_gym.search",
                 "roa_gym.config", "roa_gym.invariant"):
        assert not graph[core] & above, (core, graph[core] & above)


def test_the_cycle_finder_finds_a_cycle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None
