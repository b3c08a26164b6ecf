"""The package layout: no import cycles, the library never imports the experiment runner, removed paths say where to."""

from __future__ import annotations

import ast
import importlib
import sys
import warnings
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = {
    "imatcher_core": ROOT / "imatcher_core",
    **{f"imatcher_{name}": ROOT / "adapters" / name / f"imatcher_{name}" for name in
       ("dcp", "rpmnet", "geotransformer", "logdesc")},
}  # fmt: skip


def _modules() -> dict[str, Path]:
    found = {}
    for package, folder in PACKAGES.items():
        for path in folder.rglob("*.py"):
            parts = [package, *path.relative_to(folder).with_suffix("").parts]
            if parts[-1] == "__init__":
                parts = parts[:-1]
            found[".".join(parts)] = path
    return found


def import_graph(modules: dict[str, Path]) -> dict[str, set[str]]:
    """Module -> the project modules it imports, anywhere in its body (function-level imports included).

    ``from a.b import c`` counts as importing ``a.b.c`` when that is a module, else ``a.b``;
    parents a module's own import implies (its packages' ``__init__``) are not edges.
    """
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        is_package = path.name == "__init__.py"
        package = name if is_package else name.rpartition(".")[0]
        edges: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text())):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = package.split(".")
                    anchor = anchor[: len(anchor) - node.level + 1]
                    base = ".".join([*anchor, base] if base else anchor)
                targets = [
                    f"{base}.{alias.name}" if f"{base}.{alias.name}" in modules else base for alias in node.names
                ]
            for target in targets:
                while target and target not in modules:
                    target = target.rpartition(".")[0]
                if target and target != name:
                    edges.add(target)
        graph[name] = edges
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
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


def test_no_import_cycle():
    assert cycles(import_graph(_modules())) == []


def test_cycle_detector_finds_a_loop():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_library_never_imports_the_runner_or_an_adapter():
    runner = ("imatcher_core.experiments", "imatcher_core.inference")  # inference: trained runs on users' clouds
    graph = import_graph(_modules())
    for name, edges in graph.items():
        if name.startswith("imatcher_core") and not name.startswith(runner):
            bad = {e for e in edges if e.startswith(runner) or not e.startswith("imatcher_core")}
            if name == "imatcher_core":  # imatcher_core.load() imports the runner's registrar when it is called
                bad.discard("imatcher_core.inference.registrar")
            assert not bad, f"{name} imports {sorted(bad)}"


@pytest.mark.parametrize(
    ("old", "new"),
    [
        ("imatcher_core.experiments.loop", "imatcher_core.experiments.train.loop"),
        ("imatcher_core.experiments.checkpoint", "imatcher_core.experiments.io.checkpoint"),
        ("imatcher_core.experiments.report", "imatcher_core.experiments.results.tables"),
        ("imatcher_core.experiments.scene_eval", "imatcher_core.experiments.evaluate.scenes"),
    ],
)
def test_a_removed_module_path_names_its_new_one(old, new):
    with pytest.raises(ModuleNotFoundError, match=f"{old} was removed in 0.3.0: use {new}".replace(".", r"\.")):
        importlib.import_module(old)


def test_every_moved_module_exists():
    from imatcher_core.experiments.moved import MOVED_MODULES

    for old, new in MOVED_MODULES.items():
        assert old not in sys.modules
        importlib.import_module(new.split(" ")[0])


@pytest.mark.parametrize(
    ("package", "name", "home"),
    [
        ("imatcher_core.experiments.train", "TrainConfig", "imatcher_core.experiments.train.config"),
        ("imatcher_core.experiments.train", "reconcile_log", "imatcher_core.experiments.io.rundir"),
        ("imatcher_core.experiments.compare", "compare", "imatcher_core.experiments.compare.command"),
        ("imatcher_core.experiments.evaluate", "EvalResult", "imatcher_core.experiments.evaluate.objects"),
        ("imatcher_core.experiments.datasets", "resolve_data", "imatcher_core.experiments.datasets.resolve"),
        ("imatcher_core.experiments.bench", "run_benchmark", "imatcher_core.experiments.bench.matcher"),
    ],
)
def test_a_name_of_a_module_turned_package_names_its_module(package, name, home):
    module = importlib.import_module(package)
    with pytest.raises(ImportError, match=f"import it from {home}$".replace(".", r"\.")):
        exec(f"from {package} import {name}", {})
    with pytest.raises(AttributeError, match="no attribute 'not_a_name'"):
        _ = module.not_a_name
    assert importlib.import_module(home).__name__ == home  # the submodule itself still imports


@pytest.mark.parametrize("old", ["imatcher_core.train", "imatcher_core.patching", "imatcher_core.registration"])
def test_the_0_1_paths_are_gone(old):
    sys.modules.pop(old, None)
    with pytest.raises(ModuleNotFoundError):
        importlib.import_module(old)


def test_new_paths_do_not_warn():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        importlib.import_module("imatcher_core.experiments.train.command")
        importlib.import_module("imatcher_core.experiments.compare.command")
        importlib.import_module("imatcher_core.plugin")
