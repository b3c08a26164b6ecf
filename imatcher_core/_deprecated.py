"""Old module paths (before the 0.2 layout) that keep working for one release, with a DeprecationWarning.

``import imatcher_core.train`` (and every other path in :data:`MOVED`) gives the module at its
new path, the very same module object, so monkeypatching either name patches both;
``imatcher_core.registration`` gives a module that forwards each name to where it now lives.
CHANGELOG.md lists the moves.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import sys
import types
import warnings
from collections.abc import Sequence

#: old path -> new path
MOVED: dict[str, str] = {
    "imatcher_core.patching": "imatcher_core.plugin.patching",
    **{
        f"imatcher_core.{name}": f"imatcher_core.experiments.{new}"
        for name, new in (("train", "train.command"), ("compare", "compare.command"), ("evaluate", "evaluate.objects"),
                          ("report", "results.report"), ("bench", "bench.matcher"), ("cli", "cli"),
                          ("checkpoint", "io.checkpoint"), ("distributed", "train.distributed"),
                          ("datasets", "datasets.resolve"))
    },
}

#: old path -> the new modules its names were split between (looked up in order)
SPLIT: dict[str, tuple[str, ...]] = {
    "imatcher_core.registration": ("imatcher_core.pose", "imatcher_core.plugin"),
}


def _warn(old: str, new: str) -> None:
    warnings.warn(
        f"{old} moved to {new}; the old path will be removed in the next release", DeprecationWarning, stacklevel=3
    )


class _SplitModule(types.ModuleType):
    """A module whose attributes are looked up in the modules a split module's names went to."""

    def __init__(self, name: str, targets: Sequence[str]) -> None:
        super().__init__(name, f"Deprecated: the names of {name} now live in {', '.join(targets)}.")
        self._targets = tuple(targets)

    def __getattr__(self, attr: str) -> object:
        for target in self._targets:
            module = importlib.import_module(target)
            if hasattr(module, attr):
                return getattr(module, attr)
        raise AttributeError(f"module {self.__name__!r} has no attribute {attr!r} (see {', '.join(self._targets)})")


class _AliasLoader(importlib.abc.Loader):
    def __init__(self, old: str) -> None:
        self.old = old

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> types.ModuleType:
        if self.old in SPLIT:
            _warn(self.old, " and ".join(SPLIT[self.old]))
            return _SplitModule(self.old, SPLIT[self.old])
        _warn(self.old, MOVED[self.old])
        return importlib.import_module(MOVED[self.old])

    def exec_module(self, module: types.ModuleType) -> None:
        """Nothing to run: the module is the new one (or a forwarding one)."""


class _AliasFinder(importlib.abc.MetaPathFinder):
    def find_spec(
        self, fullname: str, path: object = None, target: object = None
    ) -> importlib.machinery.ModuleSpec | None:
        if fullname in MOVED or fullname in SPLIT:
            return importlib.machinery.ModuleSpec(fullname, _AliasLoader(fullname))
        return None


def install() -> None:
    """Put the alias finder on ``sys.meta_path`` once."""
    if not any(isinstance(f, _AliasFinder) for f in sys.meta_path):
        sys.meta_path.insert(0, _AliasFinder())
