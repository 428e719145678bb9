"""Import direction (docs/architecture.md, "Import direction"): no import cycle between the modules of
``sb3_pref``, a module imports only from its own layer or lower ones, and it imports the package's modules at module
level (a function imports only optional third-party dependencies).

Every module under ``sb3_pref/`` is parsed with ``ast`` (nothing is imported). An import is any ``import`` or
``from ... import`` statement anywhere in the file, module level or inside a function, absolute or relative, plus
two lazy forms: ``importlib.import_module("sb3_pref....")`` with a literal name and a ``"sb3_pref.module:attr"``
string (a registry entry imported on first use).
"""

from __future__ import annotations

import ast
import itertools
from collections.abc import Iterable, Mapping
from pathlib import Path

import pytest

PACKAGE = "sb3_pref"
ROOT = Path(__file__).resolve().parents[1] / PACKAGE

# Lowest first (docs/architecture.md). A module belongs to the layer of the longest prefix that names it
# (``sb3_pref.data.collect`` is in "collection", the rest of ``sb3_pref.data`` in "data"); it may import modules of
# its own layer and lower ones.
LAYERS: list[tuple[str, tuple[str, ...]]] = [
    ("base", ("sb3_pref._version", "sb3_pref.gemm", "sb3_pref.utils", "sb3_pref.precision", "sb3_pref.registry", "sb3_pref.safe_yaml")),
    # datasets, their readers, preference pairs, the scripted teacher
    ("data", ("sb3_pref.data",)),
    # reward models fit on data
    ("reward", ("sb3_pref.reward",)),
    # make_env, MuJoCo state access, and the wrappers (LearnedRewardWrapper relabels with a reward model)
    ("envs", ("sb3_pref.envs",)),
    ("augment and algos", ("sb3_pref.augment", "sb3_pref.algos")),
    # rolling policies out in environments to make datasets: above envs, and above algos for the fused SAC
    ("collection", ("sb3_pref.data.collect",)),
    ("evaluation and label", ("sb3_pref.evaluation", "sb3_pref.label")),
    ("pipeline", ("sb3_pref.pipeline",)),
    # the experiment, its config sections, the search, enjoy, the benchmark
    ("zoo", ("sb3_pref.zoo",)),
    # argument parsing only, each command handing over to the layers below
    ("commands", ("sb3_pref.commands",)),
    # the package facade: lazily imported public names, and the gymnasium ids registered on import (sb3_pref.envs);
    # no module of the package imports it (the version is sb3_pref._version's)
    ("package", ("sb3_pref",)),
]

# Algorithm packages are siblings; one imports another only where it extends it.
ALGO_EXTENDS = {("sb3_pref.algos.ipl", "sb3_pref.algos.iql")}  # IPL is IQL with an implicit reward


# ---------------------------------------------------------------------- the graph
def module_files(root: Path = ROOT, package: str = PACKAGE) -> dict[str, Path]:
    """Dotted module name -> file, for every ``.py`` under ``root`` (a package's ``__init__`` is the package)."""
    out = {}
    for path in sorted(root.rglob("*.py")):
        parts = [package, *path.relative_to(root).with_suffix("").parts]
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = path
    return out


def _lazy_target(node: ast.AST) -> str | None:
    """The module named by ``importlib.import_module("...")`` or a ``"module:attr"`` string, else None."""
    if isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant):
        func = node.func
        name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", None)
        if name == "import_module" and isinstance(node.args[0].value, str):
            return node.args[0].value
    if isinstance(node, ast.Constant) and isinstance(node.value, str) and node.value.startswith(PACKAGE + "."):
        module, sep, attr = node.value.partition(":")
        if sep and attr.isidentifier() and all(p.isidentifier() for p in module.split(".")):
            return module
    return None


def imported_names(source: str, module: str, is_package: bool) -> list[tuple[tuple[str, ...], int]]:
    """Everything ``source`` imports, as (candidate absolute names, line): the first candidate that is a module
    of the package is the one imported (``from a import b`` is the submodule ``a.b`` if there is one, else ``a``)."""
    base = module.split(".") if is_package else module.split(".")[:-1]
    found: list[tuple[tuple[str, ...], int]] = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [((alias.name,), node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: one level is the module's own package
                anchor = base[: len(base) - node.level + 1]
                origin = ".".join([*anchor, *([node.module] if node.module else [])])
            else:
                origin = node.module or ""
            found += [((f"{origin}.{alias.name}", origin), node.lineno) for alias in node.names]
        else:
            target = _lazy_target(node)
            if target is not None:
                found.append(((target,), node.lineno))
    return found


def import_graph(files: Mapping[str, Path]) -> dict[str, dict[str, int]]:
    """module -> {module of the package it imports: first line}. Self-references are dropped."""
    graph: dict[str, dict[str, int]] = {}
    for module, path in files.items():
        edges: dict[str, int] = {}
        for candidates, line in imported_names(path.read_text(), module, path.name == "__init__.py"):
            target = next((name for name in candidates if name in files), None)
            if target is not None and target != module and (target not in edges or line < edges[target]):
                edges[target] = line
        graph[module] = edges
    return graph


def find_cycle(graph: Mapping[str, Iterable[str]]) -> list[str] | None:
    """One import cycle as ``[a, b, ..., a]``, or None. Depth-first search over the graph, nodes in sorted order."""
    state: dict[str, int] = {}  # 1 on the current path, 2 finished
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return [*path[path.index(nxt) :], nxt]
            if nxt not in state:
                cycle = visit(nxt)
                if cycle:
                    return cycle
        path.pop()
        state[node] = 2
        return None

    for start in sorted(graph):
        if start not in state:
            cycle = visit(start)
            if cycle:
                return cycle
    return None


def layer_of(module: str, layers: list[tuple[str, tuple[str, ...]]] = LAYERS) -> tuple[int, str] | None:
    """(rank, name) of the layer whose longest prefix names ``module``, or None."""
    best: tuple[int, int, str] | None = None
    for rank, (name, prefixes) in enumerate(layers):
        for prefix in prefixes:
            if (module == prefix or module.startswith(prefix + ".")) and (best is None or len(prefix) > best[0]):
                best = (len(prefix), rank, name)
    return None if best is None else (best[1], best[2])


def layer_violations(graph: Mapping[str, Mapping[str, int]], layers=LAYERS) -> list[str]:
    """``importer (layer) line N imports module (higher layer)`` for every import that goes up."""
    out = []
    for module, edges in sorted(graph.items()):
        own = layer_of(module, layers)
        for target, line in sorted(edges.items()):
            theirs = layer_of(target, layers)
            if own is not None and theirs is not None and theirs[0] > own[0]:
                out.append(f"{module} ({own[1]}), line {line}, imports {target} ({theirs[1]})")
    return out


@pytest.fixture(scope="module")
def graph():
    return import_graph(module_files())


# ---------------------------------------------------------------------- the rules
def test_every_module_has_a_layer(graph):
    assert len(graph) > 30  # the walk found the package
    missing = [m for m in graph if layer_of(m) is None]
    assert not missing, f"add these modules to a layer in LAYERS: {missing}"


def test_no_import_cycle(graph):
    cycle = find_cycle(graph)
    if cycle is not None:
        steps = " -> ".join(f"{a} (line {graph[a][b]})" for a, b in itertools.pairwise(cycle))
        pytest.fail(f"import cycle: {steps} -> {cycle[-1]}")


def test_imports_point_down_the_layers(graph):
    bad = layer_violations(graph)
    assert not bad, "imports that go up a layer (see docs/architecture.md, Import direction):\n" + "\n".join(bad)


def test_algorithms_import_each_other_only_where_one_extends_another(graph):
    def algo_package(module: str) -> str | None:  # sb3_pref.algos.<name> for a module of an algorithm package
        parts = module.split(".")
        is_package = len(parts) >= 3 and parts[1] == "algos" and (ROOT / "algos" / parts[2]).is_dir()
        return ".".join(parts[:3]) if is_package else None

    bad = []
    for module, edges in sorted(graph.items()):
        own = algo_package(module)
        for target, line in edges.items():
            theirs = algo_package(target)
            if own and theirs and own != theirs and (own, theirs) not in ALGO_EXTENDS:
                bad.append(f"{module}, line {line}, imports {target}")
    assert not bad, "shared pieces go to sb3_pref/algos/common.py or preference_common.py:\n" + "\n".join(bad)


def function_level_imports(source: str) -> list[tuple[str, int]]:
    """``(module, line)`` of every ``import`` of a ``sb3_pref`` module (absolute or relative) inside a function."""
    found = []
    for fn in ast.walk(ast.parse(source)):
        if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
            for node in ast.walk(fn):
                if isinstance(node, ast.ImportFrom) and (node.level or (node.module or "").split(".")[0] == PACKAGE):
                    found.append(("." * node.level + (node.module or ""), node.lineno))
                elif isinstance(node, ast.Import):
                    found += [(a.name, node.lineno) for a in node.names if a.name.split(".")[0] == PACKAGE]
    return found


def test_package_imports_sit_at_module_level():
    """A function imports only optional third-party dependencies (minari, h5py, optuna, ...), never a module of the
    package: the import graph is then what a reader sees at the top of each file."""
    bad = [f"{module}, line {line}, imports {name}" for module, path in module_files().items()
           for name, line in function_level_imports(path.read_text())]  # fmt: skip
    assert not bad, "move these imports to the top of the module:\n" + "\n".join(bad)


# ---------------------------------------------------------------------- the checker itself
def test_find_cycle_reports_a_hand_made_cycle():
    assert find_cycle({"a": ["b"], "b": ["c"], "c": []}) is None
    assert find_cycle({"a": ["b"], "b": ["c"], "c": ["a"], "d": ["a"]}) == ["a", "b", "c", "a"]
    assert find_cycle({"x": ["y"], "y": ["y2"], "y2": ["y"]}) == ["y", "y2", "y"]


def test_parser_sees_function_level_relative_and_lazy_imports(tmp_path):
    pkg = tmp_path / "sb3_pref"
    (pkg / "data").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "data" / "__init__.py").write_text("from sb3_pref.data.dataset import OfflineDataset\n")
    (pkg / "data" / "dataset.py").write_text("def from_lire():\n    from . import importers\n")
    (pkg / "data" / "importers.py").write_text("from .dataset import X\nimport importlib\n")
    (pkg / "data" / "lazy.py").write_text("import importlib\nM = importlib.import_module('sb3_pref.data.teacher')\n")
    (pkg / "data" / "teacher.py").write_text("ENTRY = 'sb3_pref.data.dataset:OfflineDataset'\nfrom sb3_pref import data\n")
    (pkg / "top.py").write_text("from sb3_pref.data import OfflineDataset\n")
    g = import_graph(module_files(pkg))
    assert g["sb3_pref.data.dataset"] == {"sb3_pref.data.importers": 2}  # inside a function, relative
    assert g["sb3_pref.data.importers"] == {"sb3_pref.data.dataset": 1}
    assert g["sb3_pref.data.lazy"] == {"sb3_pref.data.teacher": 2}
    assert g["sb3_pref.data.teacher"] == {"sb3_pref.data.dataset": 1, "sb3_pref.data": 2}
    assert g["sb3_pref.top"] == {"sb3_pref.data": 1}  # a name from a package's __init__
    assert find_cycle(g) == ["sb3_pref.data.dataset", "sb3_pref.data.importers", "sb3_pref.data.dataset"]


def test_function_level_imports_are_found():
    source = "import os\nfrom sb3_pref import utils\ndef f():\n    import json\n    from sb3_pref.data import x\n" \
        "    from . import y\n    import sb3_pref.envs\n"
    assert function_level_imports(source) == [("sb3_pref.data", 5), (".", 6), ("sb3_pref.envs", 7)]


def test_layer_rule_flags_an_upward_import():
    layers = [("low", ("p.low",)), ("high", ("p.high",)), ("top", ("p.high.cli",))]
    assert layer_of("p.high.cli.main", layers) == (2, "top")
    g = {"p.low.a": {"p.high.b": 3}, "p.high.b": {"p.low.a": 1}, "p.high.cli": {"p.high.b": 1}}
    assert layer_violations(g, layers) == ["p.low.a (low), line 3, imports p.high.b (high)"]
