"""The small shared helpers of the adapters' seams: presets, option checks, matcher configs, errors."""

from __future__ import annotations

from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any

from torch import Tensor, nn

from ..matcher import IMatcherConfig

__all__ = [
    "CONFIG_FIELDS",
    "AdapterPreset",
    "check_build_options",
    "check_choice",
    "check_config_overrides",
    "check_preset_or_config",
    "matcher_config",
    "place_like",
    "supported_root",
    "to_device",
    "training_api",
    "unsupported_model",
]

#: The :class:`~imatcher_core.matcher.IMatcherConfig` fields (what ``**config`` overrides may name).
CONFIG_FIELDS = frozenset(f.name for f in fields(IMatcherConfig))

@dataclass(frozen=True)
class AdapterPreset:
    """A training setup of the paper's table "Training parameters", for one adapter.

    ``matcher`` carries the iMatcher hyper-parameters (``input_dim`` is filled in by the adapter
    from the backbone); the rest is what the training runner reads.
    """

    name: str  # e.g. "tudl"
    matcher: IMatcherConfig  # d and k of the paper's table
    epochs: int  # paper: TUD-L DCP 20, TUD-L RPMNet 30
    batch_size: int  # paper: 16
    lr: float = 1e-4  # Adam learning rate (paper: Adam; 1e-4 as RPMNet)
    optimizer: str = "adam"
    weight_decay: float = 0.0
    loss: str = "gap"  # MDGAT gap loss (paper)
    gap_margin: float = 0.5  # MDGAT's gamma
    match_threshold: float | None = None  # GT match radius of the gap loss (data units); None: from the data's
    # point density (imatcher_core.experiments.train.radius.default_match_radius; no upstream radius exists)
    emb_dims: int = 512  # backbone width used by build_model
    train_iterations: int | None = None  # RPMNet: iterations in training (2), None for DCP
    eval_iterations: int | None = None  # RPMNet: iterations in evaluation (5), None for DCP
    data: str = "synthetic-tudl"  # the built-in set of this benchmark, the runner's data when none is given


def training_api() -> list[str]:
    """The functions a one-module adapter offers the experiment runner, for its ``__all__``.

    ``build_model``, ``detect``, ``estimate``, ``gap_loss``, ``inlier_ratio``, ``is_patched``,
    ``last_match``, ``last_matches``, ``patch``, ``patched``, ``set_ground_truth``, ``training_loss``,
    ``unpatch`` (the trainer protocol, :mod:`.trainer`, with the patch API).
    """
    return ["build_model", "detect", "estimate", "gap_loss", "inlier_ratio", "is_patched", "last_match",
            "last_matches", "patch", "patched", "set_ground_truth", "training_loss", "unpatch"]


def unsupported_model(tag: str, net: object, why: str, flavors: Mapping[str, str], supported: str = "") -> TypeError:
    """The TypeError of adapter ``tag`` for a model it cannot patch, listing the supported flavours.

    The message reads ``imatcher_<tag> does not support <module>.<class>: <why>. Supported:
    <supported><flavour> (<description>); ...``.
    """
    listing = "; ".join(f"{k} ({v})" for k, v in flavors.items())
    return TypeError(
        f"imatcher_{tag} does not support {type(net).__module__}.{type(net).__qualname__}: {why}. "
        f"Supported: {supported}{listing}"
    )


def check_build_options(
    preset: str, presets: Mapping[str, AdapterPreset], overrides: Mapping[str, Any], valid: Sequence[str]
) -> None:
    """Validate an adapter's ``build_model(preset, **overrides)`` arguments.

    Raises:
        ValueError: ``preset`` is not a key of ``presets``. TypeError: an override not in ``valid``.
    """
    check_choice("preset", preset, sorted(presets))
    unknown = sorted(set(overrides) - set(valid))
    if unknown:
        raise TypeError(f"unknown build_model option(s) {unknown}; valid: {list(valid)}")


def check_choice(kind: str, value: Any, valid: Collection[Any], where: str = "") -> None:
    """Raise ``ValueError("unknown <kind> <value><where>; valid <kind>s: [...]")`` unless ``value in valid``."""
    if value not in valid:
        raise ValueError(f"unknown {kind} {value!r}{where}; valid {kind}s: {list(valid)}")


def check_config_overrides(overrides: Mapping[str, Any], exclude: Collection[str] = ()) -> None:
    """Raise TypeError when ``overrides`` names anything but an IMatcherConfig field (less ``exclude``)."""
    valid = CONFIG_FIELDS - set(exclude)
    unknown = sorted(set(overrides) - valid)
    if unknown:
        raise TypeError(f"unknown iMatcher option(s) {unknown}; valid: {sorted(valid)}")


def check_preset_or_config(preset: str | None, config: IMatcherConfig | None, presets: Collection[str]) -> None:
    """The one preset-versus-config rule of every adapter's ``patch``: ``preset=`` or ``config=``, not both.

    A preset names a row of the adapter's presets (the paper's d and k); ``config`` is a full
    :class:`~imatcher_core.matcher.IMatcherConfig`. Either is the base that keyword options (``k=``,
    ``feature_dim=``, any other config field) then change; with neither, the adapter's default preset.

    Raises:
        ValueError: both given, or an unknown preset. TypeError: ``config`` is not an ``IMatcherConfig``.
    """
    if preset is not None and config is not None:
        raise ValueError(f"give preset= or config=, not both (preset={preset!r} is a full config too: change its "
                         "fields with keyword options such as k= or feature_dim=)")  # fmt: skip
    if preset is not None:
        check_choice("preset", preset, sorted(presets))
    if config is not None and not isinstance(config, IMatcherConfig):
        raise TypeError(f"config must be an IMatcherConfig, got {type(config).__name__}")


def matcher_config(config: IMatcherConfig | None, default: str, *, k: int | None, width: int | None,
                   feature_dim: int | None = None) -> IMatcherConfig:
    """The iMatcher config of a ``patch(k=..., config=...)`` call.

    Args:
        config: the user's full config, or None for ``IMatcherConfig.preset(default)``.
        default: the preset name used when ``config`` is None.
        k: overrides the config's ``k`` when given.
        feature_dim: overrides the config's ``feature_dim`` (d) when given.
        width: the backbone's descriptor width; becomes ``input_dim`` when it differs from
            ``feature_dim`` and the config sets no ``input_dim``.

    Returns:
        The config.
    """
    config = config or IMatcherConfig.preset(default)
    if k is not None:
        config = config.replace(k=k)
    if feature_dim is not None:
        config = config.replace(feature_dim=feature_dim)
    if width is not None and width != config.feature_dim and config.input_dim is None:
        config = config.replace(input_dim=width)
    return config


def place_like(module: nn.Module, like: Tensor | None, training: bool, dtype: Any = None) -> nn.Module:
    """Move ``module`` to ``like``'s device (and dtype, or ``dtype``) and set its training mode.

    Args:
        module: the new matcher module.
        like: a tensor of the model (None: leave device and dtype).
        training: the model's ``training`` flag.
        dtype: the dtype to use; default ``like``'s when it is floating point.

    Returns:
        ``module``.
    """
    if like is not None:
        if dtype is None and like.is_floating_point():
            dtype = like.dtype
        module.to(device=like.device, dtype=dtype)
    return module.train(training)


def supported_root(
    tag: str, net: object, submodules: Sequence[str], flavors: Mapping[str, str], supported: str = ""
) -> nn.Module:
    """The model a parallel wrapper holds (or ``net``), once it is a module with the given submodules.

    Raises:
        TypeError: :func:`unsupported_model`'s, when ``net`` is not an ``nn.Module`` or lacks a submodule.
    """
    while isinstance(net, nn.DataParallel | nn.parallel.DistributedDataParallel):
        net = net.module
    if not isinstance(net, nn.Module):
        raise unsupported_model(tag, net, "not a torch.nn.Module", flavors, supported)
    for attr in submodules:
        if not isinstance(getattr(net, attr, None), nn.Module):
            raise unsupported_model(tag, net, f"no submodule {attr!r}", flavors, supported)
    return net


def to_device(obj: Any, device: Any, *, contiguous: bool = False) -> Any:
    """``obj`` with every tensor in it (nested dicts, lists and tuples) moved to ``device``; the rest as is.

    ``contiguous=True`` also makes each tensor contiguous, as a copy to another device does (upstream
    GeoTransformer ``view``s sliced neighbour tables after its own ``to_cuda``).
    """
    if isinstance(obj, Tensor):
        moved = obj.to(device)
        return moved.contiguous() if contiguous else moved
    if isinstance(obj, dict):
        return {k: to_device(v, device, contiguous=contiguous) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return type(obj)(to_device(v, device, contiguous=contiguous) for v in obj)
    return obj
