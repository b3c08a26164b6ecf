"""Test support for adapters: import a baseline's stand-in (or checkout) in isolation."""

from __future__ import annotations

import importlib.util
import sys
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from types import ModuleType

__all__ = ["isolated_import_path", "load_module"]


@contextmanager
def isolated_import_path(path: str | Path, top_level: Sequence[str]) -> Iterator[None]:
    """``path`` first on ``sys.path`` inside, with the packages ``top_level`` imported afresh from it.

    On exit ``sys.path`` is restored, the modules imported under ``top_level`` are dropped and the
    ones that were loaded before are put back, so two baselines' packages of the same name (or a
    stand-in and the real checkout) never see each other.

    Args:
        path: the folder holding the packages.
        top_level: the top-level package names to isolate (e.g. ``("models",)``).
    """
    saved_path = list(sys.path)
    saved = {k: v for k, v in sys.modules.items() if k.split(".")[0] in top_level}
    for k in saved:
        del sys.modules[k]
    sys.path.insert(0, str(path))
    try:
        yield
    finally:
        sys.path[:] = saved_path
        for k in [k for k in sys.modules if k.split(".")[0] in top_level]:
            del sys.modules[k]
        sys.modules.update(saved)


def load_module(path: str | Path, name: str) -> ModuleType:
    """Import the file ``path`` as a module called ``name`` (not entered in ``sys.modules``).

    Args:
        path: the ``.py`` file (e.g. a stand-in's ``experiments/<name>/model.py``, not a package).
        name: the module's ``__name__``.

    Returns:
        The executed module.
    """
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot load {path}")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
