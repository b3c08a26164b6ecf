"""The module paths of 0.2 that 0.3.0 removed, and the one-line errors naming where their contents live.

0.3.0 grouped the runner by job (``train/``, ``compare/``, ``evaluate/``, ``results/``, ``datasets/``,
``io/``, ``bench/``). Importing a removed module, e.g. ``imatcher_core.experiments.loop``, raises
``ModuleNotFoundError`` naming its new path (:data:`MOVED_MODULES`, :func:`install`); a name asked of a
package that replaced a module of the same name, e.g. ``from imatcher_core.experiments.train import
TrainConfig``, raises ``ImportError`` naming the module that holds it now (:func:`moved_names`).
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import sys
from collections.abc import Callable, Sequence

__all__ = ["MOVED_MODULES", "install", "moved_names"]

_PKG = "imatcher_core.experiments"

#: removed module path (0.2) -> the module that holds its contents now (0.3.0)
MOVED_MODULES: dict[str, str] = {
    f"{_PKG}.{old}": f"{_PKG}.{new}"
    for old, new in {
        "config": "train.config",
        "train_args": "train.command",
        "build": "train.build",
        "loop": "train.loop",
        "distributed": "train.distributed",
        "scene_eval": "evaluate.scenes",
        "breakdown": "evaluate.breakdown",
        "report": "results.tables (statistics: results.stats, figures: results.plots)",
        "scene_data": "datasets.scenes",
        "data_stats": "datasets.stats (the default match radius: train.radius)",
        "atomic": "io.atomic",
        "folders": "io.folders",
        "rundir": "io.rundir",
        "checkpoint": "io.checkpoint",
        "bench_compile": "bench.compiled",
        "timing": "bench.timing",
    }.items()
}


class _MovedFinder(importlib.abc.MetaPathFinder):
    """Asked last (after every real finder): a removed module path raises an error naming its new one."""

    def find_spec(
        self, fullname: str, path: object = None, target: object = None
    ) -> importlib.machinery.ModuleSpec | None:
        if fullname in MOVED_MODULES:
            raise ModuleNotFoundError(f"{fullname} was removed in 0.3.0: use {MOVED_MODULES[fullname]}",
                                      name=fullname)  # fmt: skip
        return None


def install() -> None:
    """Append the finder of removed paths to ``sys.meta_path`` once (it never shadows an existing module)."""
    if not any(isinstance(f, _MovedFinder) for f in sys.meta_path):
        sys.meta_path.append(_MovedFinder())


def moved_names(package: str, modules: Sequence[str], submodules: Sequence[str]) -> Callable[[str], object]:
    """A package's module-level ``__getattr__``: a name of one of ``modules``' ``__all__`` raises ImportError.

    Args:
        package: the package's name (a path that was a module in 0.2).
        modules: the modules (full names) where the 0.2 module's names live now, looked up in order.
        submodules: the package's own submodules (never reported as moved).

    Returns:
        The ``__getattr__``; other names raise AttributeError as usual.
    """

    def __getattr__(name: str) -> object:
        if not name.startswith("_") and name not in submodules:
            for module in modules:
                if name in getattr(importlib.import_module(module), "__all__", ()):
                    raise ImportError(f"{package}.{name} moved in 0.3.0: import it from {module}", name=package)
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    return __getattr__
