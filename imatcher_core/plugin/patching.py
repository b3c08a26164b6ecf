"""Reversible, per-instance patching of third-party models (the mechanism every adapter uses).

Modelled on ``torch.nn.utils.parametrize``: the patched module's ``__class__`` is swapped for a
subclass created for that one instance, which overrides the methods the adapter replaces; the
new parts are registered as child modules, so ``state_dict``, ``.to()``, ``.train()`` and
optimizers see them. :func:`unpatch` restores the original class and removes the children, so
the model behaves bit for bit as before. Other instances of the same class are never touched.

Checkpoint compatibility: the patched root also accepts a checkpoint of the *unpatched* model in
``load_state_dict`` (strict or not): when none of the adapter's keys are present, the adapter keeps
its current weights and only the original model's weights are loaded.

Note: the per-instance class is created at run time, so pickle the ``state_dict`` (not the whole
patched module) to save a patched model; ``copy.deepcopy`` works.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import nn

__all__ = [
    "PatchRecord",
    "adapter_state_dict",
    "apply_patch",
    "get_patch",
    "is_patched",
    "is_patched_by",
    "original_class",
    "patched_restoring",
    "remove_patch",
    "unwrap_parallel",
]

_RECORD_ATTR = "_imatcher_patch"


@dataclass
class PatchRecord:
    """What :func:`apply_patch` changed, enough to undo it."""

    tag: str  # which adapter patched the model ("dcp", "rpmnet", ...)
    options: dict[str, Any]  # the options given to the adapter's patch()
    # (module, original class, names of the child modules added to it)
    changed: list[tuple[nn.Module, type, list[str]]] = field(default_factory=list)
    root_prefixes: list[str] = field(default_factory=list)  # state-dict prefixes of the adapter's modules
    state: dict[str, Any] = field(default_factory=dict)  # the adapter's scratch space (last outputs, ...)


def get_patch(model: nn.Module) -> PatchRecord | None:
    """The patch record of ``model``, or ``None`` when it is not patched."""
    return model.__dict__.get(_RECORD_ATTR)


def is_patched(model: nn.Module) -> bool:
    """True when an iMatcher adapter has patched ``model``."""
    return get_patch(model) is not None


def unwrap_parallel(model: nn.Module) -> nn.Module:
    """The module a ``DataParallel`` / ``DistributedDataParallel`` wrapper holds (else ``model``)."""
    if isinstance(model, nn.DataParallel | nn.parallel.DistributedDataParallel):
        return model.module
    return model


def is_patched_by(model: nn.Module, tag: str) -> bool:
    """True when the adapter called ``tag`` (``"dcp"``, ``"rpmnet"``, ...) has patched ``model``."""
    record = get_patch(model)
    return record is not None and record.tag == tag


def original_class(model: nn.Module) -> type:
    """The class ``model`` had before :func:`apply_patch` (its own class when it is not patched).

    ``model`` is the patched root (the record lives there); adapters read the original ``forward``
    signature from it.
    """
    record = get_patch(model)
    if record is not None:
        for module, original, _ in record.changed:
            if module is model:
                return original
    return type(model)


def _swap_class(module: nn.Module, methods: Mapping[str, Callable[..., Any]], suffix: str) -> type:
    original = type(module)
    patched = type(f"{original.__name__}{suffix}", (original,), dict(methods))
    patched.__module__ = original.__module__
    patched.__qualname__ = f"{original.__qualname__}{suffix}"
    module.__class__ = patched
    return original


def _tolerant_load_state_dict(
    self: nn.Module, state_dict: Mapping[str, Any], strict: bool = True, assign: bool = False
) -> Any:
    """``load_state_dict`` that accepts checkpoints of the unpatched model (adapter keys absent)."""
    record = get_patch(self)
    base = super(type(self), self).load_state_dict  # type: ignore[misc]
    if record is None:
        return base(state_dict, strict=strict, assign=assign)
    own = self.state_dict()
    adapter_keys = [k for k in own if any(k.startswith(p) for p in record.root_prefixes)]
    if adapter_keys and not any(k in state_dict for k in adapter_keys):
        state_dict = {**dict(state_dict), **{k: own[k] for k in adapter_keys}}
    return base(state_dict, strict=strict, assign=assign)


def apply_patch(
    root: nn.Module,
    tag: str,
    options: dict[str, Any],
    targets: list[tuple[nn.Module, Mapping[str, Callable[..., Any]], Mapping[str, nn.Module]]],
) -> PatchRecord:
    """Patch ``root`` in place.

    Args:
        root: the user's model (what ``state_dict`` / ``load_state_dict`` is called on).
        tag: the adapter's name.
        options: the adapter options, kept for :func:`is_patched` callers and re-patching.
        targets: for each module to change (``root`` itself or one of its descendants): the
            methods its per-instance class overrides and the child modules to register on it.

    Returns:
        The :class:`PatchRecord` stored on ``root``. Patching a patched model first removes the
        previous patch, so patching twice is one patch.
    """
    if is_patched(root):
        remove_patch(root)
    names = {id(m): n for n, m in root.named_modules()}
    record = PatchRecord(tag=tag, options=dict(options))
    for module, methods, children in targets:
        if id(module) not in names:
            raise ValueError(f"{type(module).__name__} is not a submodule of the model being patched")
        methods = dict(methods)
        if module is root:
            methods.setdefault("load_state_dict", _tolerant_load_state_dict)
        original = _swap_class(module, methods, "WithIMatcher")
        added = []
        for child_name, child in children.items():
            if hasattr(module, child_name):
                raise ValueError(f"{type(module).__name__} already has an attribute {child_name!r}")
            module.add_module(child_name, child)
            added.append(child_name)
            prefix = names[id(module)]
            record.root_prefixes.append(f"{prefix}.{child_name}." if prefix else f"{child_name}.")
        record.changed.append((module, original, added))
    if not any(module is root for module, _, _ in record.changed):
        original = _swap_class(root, {"load_state_dict": _tolerant_load_state_dict}, "WithIMatcher")
        record.changed.append((root, original, []))
    root.__dict__[_RECORD_ATTR] = record
    return record


def remove_patch(root: nn.Module) -> None:
    """Undo :func:`apply_patch`: original classes back, added child modules removed."""
    record = get_patch(root)
    if record is None:
        return
    for module, original, added in reversed(record.changed):
        for name in added:
            delattr(module, name)
        module.__class__ = original
    del root.__dict__[_RECORD_ATTR]


def adapter_state_dict(root: nn.Module) -> dict[str, torch.Tensor]:
    """Only the adapter's weights (for sharing iMatcher weights without the backbone)."""
    record = get_patch(root)
    if record is None:
        raise ValueError("the model is not patched")
    return {k: v for k, v in root.state_dict().items() if any(k.startswith(p) for p in record.root_prefixes)}


@contextlib.contextmanager
def patched_restoring(
    patch_fn: Callable[..., nn.Module],
    unpatch_fn: Callable[[nn.Module], nn.Module],
    tag: str,
    model: nn.Module,
    matcher: str,
    /,
    **options: Any,
) -> Iterator[nn.Module]:
    """An adapter's ``patched()``: ``patch_fn(model, matcher, **options)`` inside, the previous state after.

    On exit ``unpatch_fn(model)`` runs; if adapter ``tag`` had patched the model before, that patch
    is applied again with its options and its ``imatcher`` child (trained weights included).
    ``DataParallel`` wrappers are unwrapped.
    """
    root = unwrap_parallel(model)
    previous = get_patch(root)
    previous_options = dict(previous.options) if previous is not None and previous.tag == tag else None
    previous_module = getattr(root, "imatcher", None) if previous_options is not None else None
    patch_fn(model, matcher, **options)
    try:
        yield model
    finally:
        unpatch_fn(model)
        if previous_options is not None:
            patch_fn(model, previous_options.pop("matcher"), imatcher=previous_module, **previous_options)
