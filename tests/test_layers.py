"""Imports go one way (README "Imports go one way"): checked on the source of every module
of the five packages, module-level and function-level imports alike (``ast.walk`` sees
every ``import`` statement: in functions, methods, ``if TYPE_CHECKING:`` blocks and
``try:`` blocks too).

- ``data_pipeline`` (the bottom) imports none of the other four;
- ``strategies``, ``backtests``, ``dashboards`` (the middle) import only ``data_pipeline``
  and themselves: never each other, never ``tradelab``;
- no package has an import cycle between its own modules (``from pkg import mod`` is an
  edge to ``pkg.mod`` when ``mod`` is a module; a package's ``__init__`` is an edge target
  only when imported itself, not for every import of one of its modules);
- ``data_pipeline`` and ``backtests`` never import torch;
- no module imports a private (underscore) name from another module: what another module
  needs is public there (a package may import its own private submodules);
- a command module (``tradelab/commands/*.py``) imports no other command module (what they
  share is ``tradelab.commands._common``), and ``tradelab.experiments`` imports nothing of
  ``tradelab.commands``.

Not seen: imports by string (``importlib.import_module``, the runner's job targets), which
only ``tradelab`` uses.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("data_pipeline", "strategies", "backtests", "dashboards", "tradelab")
MIDDLE = ("strategies", "backtests", "dashboards")
NO_TORCH = ("data_pipeline", "backtests")


@dataclass(frozen=True)
class Import:
    """One imported name: ``module`` imports ``target`` at ``line``."""

    module: str
    target: str
    line: int

    @property
    def target_package(self) -> str:
        return self.target.split(".")[0]

    def __str__(self) -> str:
        return f"{self.module} (line {self.line}) imports {self.target}"


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


@cache
def modules() -> dict[str, Path]:
    """Every module of the five packages: dotted name -> file."""
    found = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            found[_module_name(path)] = path
    return found


def _imports_of(name: str, path: Path) -> Iterator[Import]:
    known = modules()
    # The package a relative import is relative to.
    here = name if path.name == "__init__.py" else name.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield Import(name, alias.name, node.lineno)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = here.split(".")[:len(here.split(".")) - node.level + 1]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module
            submodules = [f"{source}.{a.name}" for a in node.names
                          if f"{source}.{a.name}" in known]
            if len(submodules) < len(node.names):     # names defined in ``source`` itself
                yield Import(name, source, node.lineno)
            for target in submodules:
                yield Import(name, target, node.lineno)


@cache
def all_imports() -> tuple[Import, ...]:
    return tuple(imp for name, path in modules().items() for imp in _imports_of(name, path))


def _package(module: str) -> str:
    return module.split(".")[0]


def _violations(packages: tuple[str, ...], allowed: set[str]) -> list[str]:
    """Imports from modules of ``packages`` into our packages outside ``allowed`` (a
    package may always import itself)."""
    return [str(i) for i in all_imports()
            if _package(i.module) in packages and i.target_package in PACKAGES
            and i.target_package not in allowed | {_package(i.module)}]


def test_the_checker_sees_every_package_and_function_level_imports():
    found = modules()
    for package in PACKAGES:
        assert package in found and found[package].name == "__init__.py"
    # A function-level import is seen (tradelab.commands import their stage lazily).
    assert any(i.module == "tradelab.commands.backtest" and i.target == "backtests.metrics"
               for i in all_imports())


def test_data_pipeline_imports_none_of_the_other_packages():
    bad = _violations(("data_pipeline",), set())
    assert not bad, "\n".join(bad)


def test_middle_packages_import_only_data_pipeline():
    bad = _violations(MIDDLE, {"data_pipeline"})
    assert not bad, "\n".join(bad)


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of the directed ``graph`` (as a path back to its start), or None."""
    state: dict[str, int] = {}                      # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        path.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return None


@pytest.mark.parametrize("package", PACKAGES)
def test_no_import_cycle_between_the_modules_of_a_package(package):
    known = modules()
    graph: dict[str, set[str]] = {m: set() for m in known if _package(m) == package}
    for i in all_imports():
        if (_package(i.module) == package and i.target in known
                and _package(i.target) == package and i.target != i.module):
            graph[i.module].add(i.target)
    cycle = _cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_data_pipeline_and_backtests_never_import_torch():
    bad = [str(i) for i in all_imports()
           if _package(i.module) in NO_TORCH and i.target_package == "torch"]
    assert not bad, "\n".join(bad)


def test_the_cycle_finder_finds_cycles():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b", "c"}, "b": {"c"}, "c": set()}) is None


# ------------------------------------------------------------------ private names
def _private(name: str) -> bool:
    return name.startswith("_") and not name.startswith("__")


def _private_imports(name: str, path: Path) -> Iterator[str]:
    """``module (line N) imports X from Y`` for every underscore name ``X`` that ``name``
    imports from another module ``Y`` (``from Y import _x``, ``import Y._x``). Allowed: a
    package importing its own private submodule (``strategies.accel`` imports
    ``strategies.accel._loader``), and the private module ``tradelab.commands._common``,
    the commands' shared room (the name says "not an API" to users, not to the commands),
    and ``_typeshed``, the type checker's stub-only module (imported under
    ``TYPE_CHECKING`` for its protocol types; it does not exist at run time)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    known = modules()

    def allowed(target: str) -> bool:
        return target in ("tradelab.commands._common", "_typeshed") or (
            target in known and target.rpartition(".")[0] == package)

    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom) and node.module != "__future__":
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                base = ".".join(parts[:len(parts) - node.level + 1] + ([base] if base else []))
            if any(_private(p) for p in base.split(".")) and not allowed(base):
                yield f"{name} (line {node.lineno}) imports from the private module {base}"
            for alias in node.names:
                if _private(alias.name) and not allowed(f"{base}.{alias.name}"):
                    yield f"{name} (line {node.lineno}) imports {alias.name} from {base}"
        elif isinstance(node, ast.Import):
            for alias in node.names:
                parts = alias.name.split(".")
                if any(_private(p) for p in parts) and not allowed(alias.name):
                    yield f"{name} (line {node.lineno}) imports {alias.name}"


def test_no_module_imports_a_private_name_from_another_module():
    bad = [line for name, path in modules().items() for line in _private_imports(name, path)]
    assert not bad, "\n".join(bad)


def test_the_private_name_checker_sees_private_imports(tmp_path):
    path = tmp_path / "probe.py"
    path.write_text("def f():\n    from dashboards.run_page import _fmt\n"
                    "from strategies.accel import _loader\nimport backtests._fused\n")
    found = list(_private_imports("tradelab.commands.probe", path))
    assert len(found) == 3
    assert any(line.endswith("(line 2) imports _fmt from dashboards.run_page") for line in found)
    assert not list(_private_imports("strategies.accel", ROOT / "strategies/accel/__init__.py"))


# ------------------------------------------------------------------ commands and experiments
def _command_modules() -> list[str]:
    return [m for m in modules() if m.startswith("tradelab.commands.")
            and m != "tradelab.commands._common"]


def test_command_modules_import_no_other_command_module():
    """A command module parses options and calls the library; what commands share is in
    ``tradelab.commands._common`` (or a small helper module: ``checks``, ``choices``,
    ``hints``, ``options``, which import no command either)."""
    commands = set(_command_modules())
    helpers = {"tradelab.commands.checks", "tradelab.commands.choices",
               "tradelab.commands.hints", "tradelab.commands.options"}
    bad = [str(i) for i in all_imports()
           if i.module in commands and i.target in commands - helpers
           and i.target != i.module]
    assert not bad, "\n".join(bad)


def test_experiments_import_nothing_from_commands():
    bad = [str(i) for i in all_imports() if i.module.startswith("tradelab.experiments")
           and (i.target == "tradelab.commands" or i.target.startswith("tradelab.commands."))]
    assert not bad, "\n".join(bad)


def test_the_command_rule_sees_the_command_modules():
    found = _command_modules()
    assert "tradelab.commands.train" in found and "tradelab.commands.cartpole" in found
    assert "tradelab.commands._common" not in found


# ------------------------------------------------------------------ the rooms of tradelab
# docs/architecture.md: cli -> commands -> experiments/{trading,cartpole} -> run core ->
# envs -> utilities. A room may import the rooms after it, never one before it; the two
# experiment rooms do not import each other. Every module of tradelab has a room.
ROOMS = ("cli", "commands", "experiments", "core", "envs", "utilities")
CORE = {"training", "population_training", "runner", "policies", "population_policies",
        "provenance", "config", "tensorboard", "strategy_loading", "strategy_adapters"}
UTILITIES = {"errors", "paths", "logs", "items", "sizes", "cleanup", "folder_lock"}


def _room(module: str) -> str | None:
    """The room of a tradelab module (None for tradelab's ``__init__``, which anyone may
    import for ``__version__``, and for modules of other packages)."""
    parts = module.split(".")
    if parts[0] != "tradelab" or len(parts) == 1:
        return None
    top = parts[1]
    if top in ("cli", "commands", "envs", "experiments"):
        return top
    if top in CORE:
        return "core"
    if top in UTILITIES:
        return "utilities"
    raise AssertionError(f"{module} has no room in docs/architecture.md: add it to a room "
                         "(tests/test_layers.py CORE / UTILITIES) and to the doc")


def _experiment_side(module: str) -> str:
    """'trading' or 'cartpole' for a module of tradelab.experiments ('' for its __init__)."""
    parts = module.split(".")
    return parts[2] if len(parts) > 2 else ""


def _room_violations(imports) -> list[str]:
    bad = []
    for i in imports:
        a, b = _room(i.module), _room(i.target)
        if a is None or b is None or a == b and a != "experiments":
            continue
        if a == b == "experiments":
            # experiments.trading and experiments.cartpole do not import each other
            here, there = _experiment_side(i.module), _experiment_side(i.target)
            if here and there and here != there:
                bad.append(str(i))
        elif ROOMS.index(b) < ROOMS.index(a):
            bad.append(f"{i} (room {a} may not import room {b})")
    return bad


def test_tradelab_rooms_import_one_way():
    modules_of = [m for m in modules() if m.startswith("tradelab.")]
    assert {_room(m) for m in modules_of} == set(ROOMS)
    bad = _room_violations(all_imports())
    assert not bad, "\n".join(bad)


def test_the_room_rule_sees_an_import_back_up():
    fake = [Import("tradelab.training", "tradelab.experiments.trading.grid", 3),
            Import("tradelab.envs.trading", "tradelab.policies", 4),
            Import("tradelab.experiments.cartpole.grid", "tradelab.experiments.trading.data", 5),
            Import("tradelab.commands.train", "tradelab.training", 6)]
    found = _room_violations(fake)
    assert len(found) == 3 and not any("commands.train" in f for f in found)
