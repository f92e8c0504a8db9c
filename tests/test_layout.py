"""The package's imports run one way: down the layers of :data:`LAYERS`, with no cycles and no private names
taken from another module, function-level imports included.

A unit is a top-level module ``roa_gym.X`` or a subpackage (``roa_gym.policies``, ``roa_gym.reproduce``, ...)
with everything inside it. A unit may import from its own layer or below; inside one layer the cycle check
keeps the imports one way. A module added to the package goes into a layer here (the test names it until it
is placed), so the order stays written down.

Private names: ``from roa_gym.X import _name`` (or ``X._name`` on an imported module) is refused where the
importing module lies outside X's unit. The modules of one subpackage may share privates (``reproduce/*`` use
``reproduce.common``'s helpers, ``wrappers/pixels`` uses ``wrappers/reset_to_state``'s): the subpackage is the
unit that hides them.
"""

from __future__ import annotations

import ast
import functools
from dataclasses import dataclass
from pathlib import Path

import roa_gym

PKG = Path(roa_gym.__file__).resolve().parent

#: The layers, top to bottom (names relative to ``roa_gym.``). This is README's "where things live" order
#: with one change the code asked for: report / plots / video sit below scorecard / leaderboard (the README
#: had them above evaluate / callbacks), since ``Leaderboard.ranking`` / ``Leaderboard.plot`` use report and
#: plots, callbacks draws with plots, and none of the three imports evaluate, callbacks, scorecard or
#: leaderboard. The modules the README did not place: asymmetric and recipes sit with train (train and
#: distill build on recipes, recipes runs episodes through evaluate); check_env and suite_file just above
#: tasks (they read task files; cli, callbacks and suites use them); threads at the bottom.
LAYERS: list[set[str]] = [
    {"cli"},
    {"train", "distill", "drq", "asymmetric", "recipes", "reproduce"},
    {"suites", "leaderboard_site"},
    {"evaluate", "callbacks"},
    {"scorecard", "leaderboard"},
    {"report", "plots", "video"},
    {"rollout", "backends", "policies", "models", "check_env", "suite_file", "batched_mujoco",
     "batched_classic"},
    {"tasks", "bundles", "wrappers", "envs"},
    {"scaling"},
    {"search"},
    {"config", "invariant"},
    {"attack", "gradients"},
    {"systems"},
    {"closed_loop", "criteria"},
    {"specs", "builtin_specs", "preprocess", "sb3_zip", "safe_pickle"},
    {"errors", "paths", "log", "clock", "threads"},
]

#: Imports that still run upward: (importing unit, imported unit) -> the file that must change, and why.
#: Empty: every edge runs down. An entry here must still be needed (the test says when one is stale).
UPWARD_EXCEPTIONS: dict[tuple[str, str], str] = {}

#: Private names still imported across units: (importing module, "module.name") -> the file that must change.
#: Where the defining module is public now, the old name is kept there as an alias until the importer switches.
PRIVATE_EXCEPTIONS: dict[tuple[str, str], str] = {
    ("roa_gym.reproduce.pendulum_pixels", "roa_gym.plots._save"):
        "plots.py: make it public (save_figure or the like); then reproduce/pendulum_pixels.py imports that",
}


@dataclass(frozen=True)
class Import:
    module: str  # the importing module, e.g. roa_gym.policies.sb3
    line: int
    target: str  # the imported module, e.g. roa_gym.safe_pickle
    name: str | None  # the name taken from it (from-imports and attribute uses), None for a plain import

    def where(self) -> str:
        return f"{self.module}:{self.line}"


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PKG.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _unit(name: str) -> str:
    """The unit a module belongs to: roa_gym.X for a module, the subpackage for anything inside one."""
    parts = name.split(".")
    return ".".join(parts[:2]) if len(parts) > 1 else name


def _is_private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def module_imports(source: str, module: str, modules: set[str]) -> list[Import]:
    """Every roa_gym import in one module's source (module level and inside functions alike), and every
    ``m._name`` on a roa_gym module bound by an import. ``modules``: the package's module names."""
    tree = ast.parse(source)
    out: list[Import] = []
    bound: dict[str, str] = {}  # a local name -> the roa_gym module it is bound to
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("roa_gym."):
                    out.append(Import(module, node.lineno, a.name, None))
                    if a.asname:
                        bound[a.asname] = a.name
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "roa_gym":
            if node.level:
                raise AssertionError(f"{module}:{node.lineno}: a relative import; write roa_gym.X in full")
            for a in node.names:
                sub = f"{node.module}.{a.name}"
                if sub in modules:  # from roa_gym import plots: the module plots
                    out.append(Import(module, node.lineno, sub, None))
                    bound[a.asname or a.name] = sub
                else:
                    out.append(Import(module, node.lineno, node.module, a.name))
    for node in ast.walk(tree):
        if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in bound
                and _is_private(node.attr)):
            out.append(Import(module, node.lineno, bound[node.value.id], node.attr))
    return out


@functools.lru_cache(maxsize=1)
def package_imports() -> tuple[Import, ...]:
    """Every roa_gym import of the package's modules (read once per test run)."""
    paths = sorted(PKG.rglob("*.py"))
    modules = {_module_name(p) for p in paths}
    out: list[Import] = []
    for path in paths:
        out += module_imports(path.read_text(encoding="utf-8"), _module_name(path), modules)
    return tuple(out)


def import_graph(imports: tuple[Import, ...] | None = None) -> dict[str, set[str]]:
    """unit -> the units it imports (module level and inside functions alike). The package root
    (``roa_gym/__init__.py``, whose names load lazily) is left out: everything may import it."""
    graph: dict[str, set[str]] = {}
    for path in PKG.rglob("*.py"):
        if (unit := _unit(_module_name(path))) != "roa_gym":
            graph.setdefault(unit, set())
    for imp in package_imports() if imports is None else imports:
        me, it = _unit(imp.module), _unit(imp.target)
        if "roa_gym" not in (me, it) and me != it:
            graph.setdefault(me, set()).add(it)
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


def layer_of(layers: list[set[str]]) -> dict[str, int]:
    """unit (roa_gym.X) -> its layer's index, 0 the top."""
    return {f"roa_gym.{name}": i for i, layer in enumerate(layers) for name in layer}


def upward_imports(imports: tuple[Import, ...] | list[Import], layers: list[set[str]]) -> list[Import]:
    """The imports whose target's unit sits in a higher layer than the importer's."""
    level = layer_of(layers)
    return [imp for imp in imports
            if (me := _unit(imp.module)) in level and (it := _unit(imp.target)) in level and level[it] < level[me]]


def private_imports(imports: tuple[Import, ...] | list[Import]) -> list[Import]:
    """The imports of a private name from a module of another unit."""
    return [imp for imp in imports
            if imp.name is not None and _is_private(imp.name) and _unit(imp.module) != _unit(imp.target)]


def test_no_import_cycles():
    graph = import_graph()
    assert len(graph) > 20  # the walk saw the package
    cycle = _cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_every_unit_has_one_layer():
    names = [name for layer in LAYERS for name in layer]
    assert len(names) == len(set(names)), "a unit in two layers: " + ", ".join(n for n in names if names.count(n) > 1)
    units = set(import_graph())
    placed = set(layer_of(LAYERS))
    assert not units - placed, f"place these modules in a layer of LAYERS: {sorted(units - placed)}"
    assert not placed - units, f"LAYERS names modules the package no longer has: {sorted(placed - units)}"


def test_imports_run_down_the_layers():
    """A module imports only from its own layer or below: ``LAYERS`` is the order, top to bottom."""
    imports = package_imports()
    bad = [imp for imp in upward_imports(imports, LAYERS)
           if (_unit(imp.module), _unit(imp.target)) not in UPWARD_EXCEPTIONS]
    assert not bad, "imports against the layer order (move the code, or the unit's layer in LAYERS):\n" + "\n".join(
        f"  {imp.where()} imports {imp.target}" for imp in bad)
    still = {(_unit(imp.module), _unit(imp.target)) for imp in upward_imports(imports, LAYERS)}
    stale = sorted(set(UPWARD_EXCEPTIONS) - still)
    assert not stale, f"these upward imports are gone: remove them from UPWARD_EXCEPTIONS: {stale}"


def test_no_private_names_across_modules():
    """``from roa_gym.X import _name`` only inside X's own unit (a subpackage's modules share theirs)."""
    found = private_imports(package_imports())
    bad = [imp for imp in found if (imp.module, f"{imp.target}.{imp.name}") not in PRIVATE_EXCEPTIONS]
    assert not bad, "private names taken from another module (make them public there):\n" + "\n".join(
        f"  {imp.where()} takes {imp.target}.{imp.name}" for imp in bad)
    stale = sorted(set(PRIVATE_EXCEPTIONS) - {(imp.module, f"{imp.target}.{imp.name}") for imp in found})
    assert not stale, f"these private imports are gone: remove them from PRIVATE_EXCEPTIONS: {stale}"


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


def test_the_checks_find_an_upward_import_and_a_private_name():
    """The walk sees function-level imports, ``from roa_gym import m`` and ``m._name``; the checks flag them."""
    modules = {"roa_gym.low", "roa_gym.high", "roa_gym.sub", "roa_gym.sub.a", "roa_gym.sub.b"}
    low = module_imports("from roa_gym.sub.a import f\n\ndef g():\n    from roa_gym.high import _h\n",
                         "roa_gym.low", modules)
    assert low == [Import("roa_gym.low", 1, "roa_gym.sub.a", "f"), Import("roa_gym.low", 4, "roa_gym.high", "_h")]
    layers = [{"high"}, {"low"}, {"sub"}]
    assert upward_imports(low, layers) == [low[1]]
    assert private_imports(low) == [low[1]]
    mod = module_imports("from roa_gym import high\n\ndef g():\n    return high._h()\n", "roa_gym.low", modules)
    assert upward_imports(mod, layers) == mod and private_imports(mod) == [mod[1]]
    inside = module_imports("from roa_gym.sub.a import _f\n", "roa_gym.sub.b", modules)
    assert private_imports(inside) == []  # one subpackage's modules share their privates
