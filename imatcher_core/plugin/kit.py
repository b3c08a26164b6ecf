"""The adapter-independent part of every adapter's public API (``tag`` is the adapter's name)."""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

from torch import Tensor, nn

from ..matcher import IMatcherConfig
from .layer import MatchingLayer, MatchRecord, layer_records
from .patching import PatchRecord, get_patch, is_patched_by, remove_patch

__all__ = [
    "AdapterPreset",
    "begin_patch",
    "check_build_options",
    "find_layer",
    "last_matches_of",
    "patched_context",
    "set_ground_truth_of",
    "unpatch_model",
    "unsupported_model",
]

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
    match_threshold: float = 0.05  # GT match radius for the gap loss (units of the data; adapter's choice)
    emb_dims: int = 512  # backbone width used by build_model
    train_iterations: int | None = None  # RPMNet: iterations in training (2), None for DCP
    eval_iterations: int | None = None  # RPMNet: iterations in evaluation (5), None for DCP


def find_layer(net: nn.Module, tag: str) -> MatchingLayer:
    """The :class:`MatchingLayer` an adapter called ``tag`` put on ``net``.

    Raises:
        ValueError: ``net`` is not patched by that adapter.
    """
    record = get_patch(net)
    if record is None or record.tag != tag:
        raise ValueError(f"the model is not patched by imatcher_{tag} (call imatcher_{tag}.patch(net) first)")
    return record.state["layer"]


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
    if preset not in presets:
        raise ValueError(f"unknown preset {preset!r}; valid presets: {sorted(presets)}")
    unknown = sorted(set(overrides) - set(valid))
    if unknown:
        raise TypeError(f"unknown build_model option(s) {unknown}; valid: {list(valid)}")


def _own_patch(net: nn.Module, tag: str, other_message: str) -> PatchRecord | None:
    """``net``'s patch record (None when unpatched); ValueError(``other_message``) if another adapter's.

    ``other_message`` is formatted with ``other`` (the patching adapter's tag) and ``tag``.
    """
    record = get_patch(net)
    if record is not None and record.tag != tag:
        raise ValueError(other_message.format(other=record.tag, tag=tag))
    return record


def begin_patch(net: nn.Module, tag: str, options: dict[str, Any]) -> bool:
    """Get ``net`` ready for adapter ``tag``'s ``patch(net, **options)``.

    Returns:
        False when ``net`` already has that very patch (nothing to do); True otherwise, after
        removing a previous patch of ``tag`` with other options.

    Raises:
        ValueError: ``net`` is patched by another adapter.
    """
    record = _own_patch(net, tag, "the model is already patched by imatcher_{other}: unpatch it first")
    if record is not None:
        if record.options == options:
            return False
        remove_patch(net)
    return True


def unpatch_model(net: nn.Module, tag: str) -> PatchRecord | None:
    """Remove adapter ``tag``'s patch from ``net`` (no-op when unpatched).

    Returns:
        The removed :class:`~imatcher_core.patching.PatchRecord` (for adapter-specific clean-up),
        or None when ``net`` was not patched.

    Raises:
        ValueError: ``net`` is patched by another adapter.
    """
    record = _own_patch(net, tag, "the model is patched by imatcher_{other}, not imatcher_{tag}")
    if record is not None:
        remove_patch(net)
    return record


@contextmanager
def patched_context(
    patch_fn: Callable[..., nn.Module],
    unpatch_fn: Callable[[nn.Module], nn.Module],
    tag: str,
    net: nn.Module,
    matcher: str,
    /,
    **kwargs: Any,
) -> Iterator[nn.Module]:
    """Adapter ``tag``'s ``patched()``: ``patch_fn(net, matcher, **kwargs)`` on entry, ``unpatch_fn(net)`` on exit.

    A model already patched by ``tag`` with the same options stays patched on exit; one patched
    by ``tag`` with other options is a ValueError.
    """
    was = is_patched_by(net, tag)
    before = dict(get_patch(net).options) if was else None  # type: ignore[union-attr]
    patch_fn(net, matcher, **kwargs)
    same = before is not None and before == get_patch(net).options  # type: ignore[union-attr]
    if was and not same:
        raise ValueError("the model is already patched with other options: unpatch it before using patched()")
    try:
        yield net
    finally:
        if not same:
            unpatch_fn(net)


def last_matches_of(net: nn.Module, tag: str) -> list[MatchRecord]:
    """The records of the last forward pass of a model patched by adapter ``tag`` (a new list).

    Raises:
        ValueError: not patched by ``tag``, or no forward pass yet.
    """
    return list(layer_records(find_layer(net, tag)))


def set_ground_truth_of(net: nn.Module, tag: str, gt_transform: Tensor | None) -> None:
    """Give the matching layer of adapter ``tag`` the (detached) GT of the next forward passes, or None."""
    find_layer(net, tag).gt_transform = None if gt_transform is None else gt_transform.detach()
