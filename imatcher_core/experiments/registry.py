"""Where the experiment runner finds its adapters: entry points, a built-in fallback and user registrations.

An adapter is a module (or any object with attributes) that patches one registration network with
the iMatcher. The runner never imports an adapter by its module name; it asks this registry.

Sources, highest precedence first:

1. :func:`register_adapter` (``register_adapter("mine", "my_pkg.imatcher_adapter")``, a module
   object, or the path of a ``.py`` file / package folder): for users' own adapters.
2. Entry points of the group ``imatcher.adapters`` (:data:`ENTRY_POINT_GROUP`), declared by any
   installed distribution, e.g. in this project's ``pyproject.toml``::

       [project.entry-points."imatcher.adapters"]
       dcp = "imatcher_dcp"

   An entry point's value is a module (``"pkg.mod"``) or an object in one (``"pkg.mod:attr"``).
3. :data:`BUNDLED`: the module names of the adapters shipped in ``adapters/``, used for each name no
   entry point declares. Entry points exist only once the project is installed (``pip install -e .``);
   the fallback makes a source checkout on ``PYTHONPATH`` behave the same.

Trainer protocol: an adapter can be trained (``imatcher train`` / ``imatcher compare``) when it has
every attribute of :data:`TRAINER_PROTOCOL`:

* ``PRESETS``: preset name -> an object with ``epochs``, ``batch_size``, ``lr`` (optionally
  ``weight_decay``, ``match_threshold``, ``gap_margin``).
* ``build_model(preset, **overrides) -> nn.Module``: the unpatched backbone, in training mode.
* ``patch(net, matcher, preset=..., **matcher_options)``: swap the matcher in place.
* ``set_ground_truth(net, T_gt | None)``: the GT transform the next forward records for the loss.
* ``estimate(net, src, tgt, **normals) -> (B, 4, 4)``: the pose, through the patched matcher.
* ``gap_loss(net, T_gt, threshold, margin=...) -> Tensor``: the gap loss of the last forward.
* ``last_match(net)`` and ``inlier_ratio(net, T_gt, threshold) -> (B,)``: for the evaluation.

Optionally ``WARM_IMPORTS``: modules the trainer imports before it seeds the RNG (a module whose
import consumes the RNG would otherwise make the first model built in a process differ from later
ones); the bundled DCP / RPMNet adapters, which build learning3d models, get ``learning3d.models``
from :data:`BUNDLED_WARM_IMPORTS` while they do not declare it themselves.

Optionally ``SIZES``: the adapter's size presets beside its paper ``PRESETS``, size name -> ``{"train":
TrainConfig overrides, "data": DataOptions overrides}`` (``--size quick`` / ``--size cpu``; gathered by
:func:`.config.size_presets`). The bundled DCP and RPMNet declare ``quick`` and ``cpu``, LoGDesc ``quick``.

Optionally ``DATA_OPTIONS``: data options the adapter needs (LoGDesc: ``{"mvp_points": None}``, the
full clouds) and ``rmse_points(net)``: the points MVP-RG's L_RMSE averages over for the last forward
(LoGDesc: its keypoints). Trainable today: DCP, RPMNet, LoGDesc (``preset="mvp"``) and GeoTransformer
(``preset="3dmatch"`` / ``"kitti"``: its mini model, :mod:`imatcher_geotransformer.training`).

Each ``AdapterPreset.data`` names the built-in set used without ``--data`` (GeoTransformer's presets:
``synthetic-3dmatch`` and ``synthetic-kitti``; :func:`.config.data_spec_for`). Scene-level data
(``DataBundle.kind`` ``"3dmatch"`` / ``"kitti"``) is evaluated by :mod:`.scene_eval`, which needs
``last_correspondences(net)`` (and reads an optional ``SCENE_ORACLE_COARSE``). Optionally ``RUN_COMPAT``: a
context-manager factory ``imatcher run`` wraps the upstream script in (GeoTransformer's compatibility shims).

Adapters without the trainer protocol are still found by :func:`get_adapter` and listed by
:func:`adapter_names`.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import importlib.util
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

__all__ = [
    "BUNDLED",
    "BUNDLED_WARM_IMPORTS",
    "ENTRY_POINT_GROUP",
    "TRAINER_PROTOCOL",
    "adapter_names",
    "adapter_sources",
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

#: Adapter name -> module name of the adapters bundled in ``adapters/``: the fallback for names no
#: installed entry point declares (a source checkout that was never ``pip install``-ed).
BUNDLED: dict[str, str] = {
    "dcp": "imatcher_dcp",
    "rpmnet": "imatcher_rpmnet",
    "geotransformer": "imatcher_geotransformer",
    "logdesc": "imatcher_logdesc",
}

#: What an adapter module must expose to be trained by :mod:`.loop` (see the module docstring).
TRAINER_PROTOCOL: tuple[str, ...] = (
    "PRESETS",
    "build_model",
    "patch",
    "set_ground_truth",
    "estimate",
    "gap_loss",
    "last_match",
    "inlier_ratio",
)

#: Module name -> modules to import before seeding, for bundled adapters that do not declare
#: ``WARM_IMPORTS`` themselves.
BUNDLED_WARM_IMPORTS: dict[str, tuple[str, ...]] = {
    "imatcher_dcp": ("learning3d.models",),
    "imatcher_rpmnet": ("learning3d.models",),
}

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


def adapter_sources() -> dict[str, ModuleType | str]:
    """Every known adapter name -> where it comes from (module, import path or file path), by precedence."""
    sources: dict[str, ModuleType | str] = dict(BUNDLED)
    sources.update(_entry_points())
    sources.update(_REGISTERED)
    return sources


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
    """The :data:`TRAINER_PROTOCOL` attributes ``adapter`` lacks (empty: it can be trained)."""
    return [attr for attr in TRAINER_PROTOCOL if not hasattr(adapter, attr)]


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
    """The modules to import before seeding for ``adapter``: its ``WARM_IMPORTS``, else the bundled default."""
    declared = getattr(adapter, "WARM_IMPORTS", None)
    if declared is not None:
        return tuple(declared)
    return BUNDLED_WARM_IMPORTS.get(getattr(adapter, "__name__", ""), ())
