"""Where the experiment runner finds its adapters: entry points, a built-in fallback and user registrations.

An adapter is a module (or any object with attributes) that patches one registration network with
the iMatcher. The runner never imports an adapter by its module name; it asks this registry.

Sources, highest precedence first:

1. :func:`register_adapter` (``register_adapter("mine", "my_pkg.imatcher_adapter")``, a module
   object, or the path of a ``.py`` file / package folder): for users' own adapters.
2. The environment variable ``IMATCHER_ADAPTERS`` (:data:`ADAPTERS_ENV`): comma-separated
   ``name=source`` items, each source as for :func:`register_adapter` (``"toy=imatcher_toy"``,
   ``"mine=my_pkg.mod:ADAPTER,other=/path/to/adapter.py"``): an adapter that is neither installed nor
   bundled, for one shell or one test, with no code of the runner touched.
3. Entry points of the group ``imatcher.adapters`` (:data:`ENTRY_POINT_GROUP`), declared by any
   installed distribution, e.g. in this project's ``pyproject.toml``::

       [project.entry-points."imatcher.adapters"]
       mine = "imatcher_mine"

   An entry point's value is a module (``"pkg.mod"``) or an object in one (``"pkg.mod:attr"``).
4. :data:`BUNDLED` (:mod:`imatcher_core.plugin.bundled`): the module names of the adapters shipped in
   ``adapters/``, used for each name no entry point declares. Entry points exist only once the project is
   installed (``pip install -e .``); the fallback makes a source checkout on ``PYTHONPATH`` behave the same.

The default ``--adapter`` is the first known name (:func:`default_adapter`: the first bundled one).

An adapter can be trained (``imatcher train`` / ``imatcher compare``) when it follows the trainer protocol,
:mod:`imatcher_core.plugin.trainer`: the attributes of :data:`TRAINER_PROTOCOL` (its ``REQUIRED``) and any of
its optional hooks (``OPTIONAL``, each with its default: warm imports, size presets, data options, the need for
normals or for clouds of one size, the pose loss, the scene-level and ``imatcher run`` hooks, ...).
Adapters without the trainer protocol are still found by :func:`get_adapter` and listed by
:func:`adapter_names`.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import importlib.util
import os
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

from ..plugin import trainer
from ..plugin.bundled import BUNDLED

__all__ = [
    "ADAPTERS_ENV",
    "BUNDLED",
    "ENTRY_POINT_GROUP",
    "TRAINER_PROTOCOL",
    "adapter_names",
    "adapter_sources",
    "default_adapter",
    "get_adapter",
    "is_trainable",
    "missing_for_training",
    "register_adapter",
    "trainable_adapters",
    "unregister_adapter",
    "warm_imports",
]

#: The entry-point group adapters are declared in.
ENTRY_POINT_GROUP = "imatcher.adapters"

#: The environment variable of adapters that are neither installed nor bundled (``name=source,...``).
ADAPTERS_ENV = "IMATCHER_ADAPTERS"

#: What an adapter module must expose to be trained by :mod:`.loop` (:data:`imatcher_core.plugin.trainer.REQUIRED`).
TRAINER_PROTOCOL: tuple[str, ...] = trainer.REQUIRED

#: Empty: the bundled adapters declare their ``WARM_IMPORTS`` themselves (kept for code that read it).
BUNDLED_WARM_IMPORTS: dict[str, tuple[str, ...]] = {}

#: Adapters registered at run time: name -> module, import path or file path.
_REGISTERED: dict[str, ModuleType | str] = {}


def register_adapter(name: str, module_or_path: ModuleType | str | Path) -> None:
    """Make an adapter known under ``name`` (replacing any adapter of that name).

    Args:
        name: the name the runner uses (``--adapter NAME``, ``TrainConfig.adapter``).
        module_or_path: the adapter module itself, its import path (``"pkg.mod"`` or
            ``"pkg.mod:attr"``), or the path of a ``.py`` file or package folder. Import paths and
            files are imported on first use, not here.

    Raises:
        ValueError: for an empty name or an empty path.
        TypeError: for anything that is not a module, a string or a path.
    """
    if not isinstance(name, str) or not name:
        raise ValueError(f"adapter name must be a non-empty string, got {name!r}")
    if isinstance(module_or_path, Path):
        module_or_path = str(module_or_path)
    if isinstance(module_or_path, str):
        if not module_or_path.strip():
            raise ValueError(f"adapter {name!r}: empty module path")
    elif not isinstance(module_or_path, ModuleType):
        raise TypeError(f"adapter {name!r}: expected a module, an import path or a file path, "
                        f"got {type(module_or_path).__name__}")  # fmt: skip
    _REGISTERED[name] = module_or_path


def unregister_adapter(name: str) -> None:
    """Forget an adapter given to :func:`register_adapter` (entry points and bundled ones stay)."""
    _REGISTERED.pop(name, None)


def _entry_points() -> dict[str, str]:
    """Name -> value of the installed ``imatcher.adapters`` entry points."""
    return {ep.name: ep.value for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)}


def _from_environment() -> dict[str, str]:
    """Name -> source of the ``IMATCHER_ADAPTERS`` items (``name=source``, comma-separated).

    Raises:
        ValueError: an item without ``=``, an empty name or an empty source.
    """
    out: dict[str, str] = {}
    for item in filter(None, (part.strip() for part in os.environ.get(ADAPTERS_ENV, "").split(","))):
        name, sep, source = (x.strip() for x in item.partition("="))
        if not sep or not name or not source:
            raise ValueError(f"{ADAPTERS_ENV}: {item!r} is not NAME=MODULE (e.g. toy=imatcher_toy, "
                             "mine=pkg.mod:ADAPTER or mine=/path/to/adapter.py)")  # fmt: skip
        out[name] = source
    return out


def adapter_sources() -> dict[str, ModuleType | str]:
    """Every known adapter name -> where it comes from (module, import path or file path), by precedence.

    In the runner's order: the bundled names first (:data:`BUNDLED`), then the others as their sources list them.
    """
    sources: dict[str, ModuleType | str] = dict(BUNDLED)
    sources.update(_entry_points())
    sources.update(_from_environment())
    sources.update(_REGISTERED)
    return sources


def default_adapter() -> str:
    """The adapter ``imatcher train`` / ``compare`` use without ``--adapter``: the first of :func:`adapter_sources`."""
    return next(iter(adapter_sources()))


def adapter_names() -> list[str]:
    """The names of all known adapters, trainable or not, sorted."""
    return sorted(adapter_sources())


def _import_file(path: Path) -> ModuleType:
    """Import a ``.py`` file or a package folder under its stem as module name."""
    target = path / "__init__.py" if path.is_dir() else path
    name = path.stem if path.is_file() else path.name
    if name in sys.modules and getattr(sys.modules[name], "__file__", None) == str(target):
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(
        name, target, submodule_search_locations=[str(path)] if path.is_dir() else None
    )
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot import an adapter from {path}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
    except BaseException:
        sys.modules.pop(name, None)
        raise
    return module


def _resolve(source: ModuleType | str) -> Any:
    """The adapter a source names (see :func:`register_adapter`)."""
    if isinstance(source, ModuleType):
        return source
    path = Path(source)
    if source.endswith(".py") or (path.is_dir() and (path / "__init__.py").exists()):
        return _import_file(path)
    module_name, _, attr = source.partition(":")
    obj: Any = importlib.import_module(module_name.strip())
    for part in filter(None, attr.strip().split(".")):
        obj = getattr(obj, part)
    return obj


def get_adapter(name: str | ModuleType) -> Any:
    """The adapter called ``name`` (a module is returned unchanged).

    Raises:
        ValueError: for a name no source knows, listing the known ones.
    """
    if isinstance(name, ModuleType):
        return name
    sources = adapter_sources()
    if name not in sources:
        raise ValueError(f"unknown adapter {name!r}; known adapters: {sorted(sources)}")
    return _resolve(sources[name])


def missing_for_training(adapter: Any) -> list[str]:
    """The :data:`TRAINER_PROTOCOL` attributes ``adapter`` lacks (empty: it can be trained).

    The older ``gap_loss`` counts as ``training_loss``
    (:func:`imatcher_core.plugin.trainer.missing_trainer_attributes`).
    """
    return trainer.missing_trainer_attributes(adapter)


def is_trainable(adapter: Any) -> bool:
    """Whether ``adapter`` (a module) follows the trainer protocol."""
    return not missing_for_training(adapter)


def trainable_adapters() -> list[str]:
    """The names of the known adapters that import and follow the trainer protocol, sorted.

    An adapter that fails to import (a missing optional dependency) or whose entry point names a
    missing attribute is left out.
    """
    names = []
    for name in adapter_names():
        try:
            adapter = get_adapter(name)
        except (ImportError, AttributeError):
            continue
        if is_trainable(adapter):
            names.append(name)
    return names


def warm_imports(adapter: Any) -> tuple[str, ...]:
    """The modules to import before seeding for ``adapter``: its ``WARM_IMPORTS`` (none by default)."""
    return tuple(trainer.hook(adapter, "WARM_IMPORTS"))
