"""Reversible, per-instance patching of third-party models (the mechanism every adapter uses).

Modelled on ``torch.nn.utils.parametrize``: the patched module's ``__class__`` is swapped for a
subclass created for that one instance, which overrides the methods the adapter replaces; the
new parts are registered as child modules, so ``state_dict``, ``.to()``, ``.train()`` and
optimizers see them. :func:`unpatch` restores the original class and removes the children, so
the model behaves bit for bit as before. Other instances of the same class are never touched.

Checkpoint compatibility: the patched root also accepts a checkpoint of the *unpatched* model in
``load_state_dict`` (strict or not): when none of the adapter's keys are present, the adapter keeps
its current weights and only the original model's weights are loaded, with one
:class:`AdapterWeightsNotLoadedWarning` listing the adapter keys left at their current (initial)
values (a Sinkhorn-patched DCP's state_dict, which has no adapter keys, is such a checkpoint); the
result's ``missing_keys`` lists those adapter keys (strict or not), so that a caller's own check of
what was not loaded, and every report built on it, counts them. A
checkpoint holding some of the adapter's keys but not all is a ValueError (strict or not): its
adapter weights would be partly loaded, partly random.

Serialisation: the per-instance class is created at run time, so a patched module refuses to be
pickled (its ``__getstate__`` raises, as ``torch.nn.utils.parametrize``'s modules do): save the
``state_dict`` instead. ``copy.deepcopy`` works (the class also defines ``__deepcopy__``) and gives
the copy per-instance classes of its own, so the copy is an independent patched model.
"""

from __future__ import annotations

import copy
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import nn

from .provenance import note_loaded, set_allow_untrained

__all__ = [
    "AdapterWeightsNotLoadedWarning",
    "PatchRecord",
    "RepatchWarning",
    "SuspendedPatch",
    "adapter_state_dict",
    "allow_untrained",
    "apply_patch",
    "get_patch",
    "is_patched",
    "is_patched_by",
    "matcher_parameters",
    "original_class",
    "remove_patch",
    "resume_patch",
    "suspend_patch",
    "unwrap_parallel",
    "warn_repatch",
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
    """The module a ``DataParallel`` / ``DistributedDataParallel`` wrapper holds (else ``model``).

    Nested wrappers are unwrapped down to the innermost module.

    Raises:
        TypeError: ``model`` is not a ``torch.nn.Module`` (the message names what it is).
    """
    if not isinstance(model, nn.Module):
        raise TypeError(f"model must be a torch.nn.Module (or a DataParallel of one), got {type(model).__name__}")
    while isinstance(model, nn.DataParallel | nn.parallel.DistributedDataParallel):
        model = model.module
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


def _refuse_pickling(self: nn.Module) -> Any:
    """``__getstate__`` of a per-instance patched class: pickling would need the run-time class."""
    raise RuntimeError(
        f"{type(self).__qualname__} is patched by iMatcher (a per-instance class made at run time) and cannot be "
        "pickled: save the state_dict instead (torch.save(model.state_dict(), ...)) and load it into a model "
        "patched the same way"
    )


def _fresh_class(cls: type) -> type:
    """A new class with the same bases and attributes as the per-instance class ``cls``."""
    attrs = {k: v for k, v in vars(cls).items() if k not in ("__dict__", "__weakref__")}
    return type(cls.__name__, cls.__bases__, attrs)


def _patched_deepcopy(self: nn.Module, memo: dict[int, Any]) -> nn.Module:
    """``__deepcopy__`` of a per-instance patched class: the copy gets a per-instance class of its own."""
    replica = memo.get(id(self))
    if replica is not None:
        return replica
    replica = object.__new__(_fresh_class(type(self)))
    memo[id(self)] = replica
    replica.__dict__ = copy.deepcopy(self.__dict__, memo)
    return replica


def _swap_class(module: nn.Module, methods: Mapping[str, Any], suffix: str) -> type:
    original = type(module)
    attrs = {"__getstate__": _refuse_pickling, "__deepcopy__": _patched_deepcopy, **methods}
    patched = type(f"{original.__name__}{suffix}", (original,), attrs)
    patched.__module__ = original.__module__
    patched.__qualname__ = f"{original.__qualname__}{suffix}"
    module.__class__ = patched
    return original


class AdapterWeightsNotLoadedWarning(UserWarning):
    """A checkpoint without the adapter's weights was loaded into a patched model: they keep their values."""


def _tolerant_load_state_dict(
    self: nn.Module, state_dict: Mapping[str, Any], strict: bool = True, assign: bool = False
) -> Any:
    """``load_state_dict`` that accepts checkpoints of the unpatched model (adapter keys absent).

    Warns (:class:`AdapterWeightsNotLoadedWarning`, once per call, listing the keys) when the
    adapter's weights are absent; raises ValueError when only some of them are present.
    """
    record = get_patch(self)
    base = super(type(self), self).load_state_dict  # type: ignore[misc]
    if record is None:
        return base(state_dict, strict=strict, assign=assign)
    own = self.state_dict()
    adapter_keys = [k for k in own if any(k.startswith(p) for p in record.root_prefixes)]
    present = [k for k in adapter_keys if k in state_dict]
    if adapter_keys:
        note_loaded(record, bool(present), len(adapter_keys))
    if adapter_keys and not present:
        shown = ", ".join(adapter_keys[:8]) + (f", ... ({len(adapter_keys)} in all)" if len(adapter_keys) > 8 else "")
        warnings.warn(
            f"the state_dict has none of the {record.tag} adapter's {len(adapter_keys)} weights (a checkpoint of the "
            f"unpatched model, or of another matcher): they keep their current, e.g. initial, values, and an "
            f"evaluation forward raises until they are trained or loaded (allow_untrained=True to allow it): {shown}",
            AdapterWeightsNotLoadedWarning,
            stacklevel=2,
        )
        result = base({**dict(state_dict), **{k: own[k] for k in adapter_keys}}, strict=strict, assign=assign)
        result.missing_keys.extend(k for k in adapter_keys if k not in result.missing_keys)
        return result
    elif len(present) < len(adapter_keys):
        missing = [k for k in adapter_keys if k not in state_dict]
        raise ValueError(
            f"the state_dict has {len(present)} of the {record.tag} adapter's {len(adapter_keys)} weights: missing "
            f"{', '.join(missing[:8])}{', ...' if len(missing) > 8 else ''}; it is neither a checkpoint of the "
            f"unpatched model nor one of a model patched the same way. {_same_options_hint(record)}"
        )
    wrong = [f"{k} {tuple(state_dict[k].shape)} vs {tuple(own[k].shape)}" for k in present
             if hasattr(state_dict[k], "shape") and tuple(state_dict[k].shape) != tuple(own[k].shape)]  # fmt: skip
    if wrong:
        raise ValueError(
            f"the state_dict's {record.tag} adapter weights have other shapes than this model's ({'; '.join(wrong[:3])}"
            f"{'; ...' if len(wrong) > 3 else ''}): it was trained with other matcher options. "
            f"{_same_options_hint(record)}"
        )
    return base(state_dict, strict=strict, assign=assign)


class RepatchWarning(UserWarning):
    """Re-patching replaced a patched model's matcher parameters: an optimizer created before misses the new ones."""


def matcher_parameters(record: PatchRecord) -> list[nn.Parameter]:
    """The parameters of the child modules a patch added (its matcher's), in order."""
    return [p for module, _, added in record.changed for name in added for p in getattr(module, name).parameters()]


def warn_repatch(root: nn.Module, before: PatchRecord, old: list[nn.Parameter], after: PatchRecord) -> None:
    """One :class:`RepatchWarning` when re-patching ``root`` (``before`` -> ``after``) replaced matcher parameters.

    Silent when neither patch has parameters (Sinkhorn to Sinkhorn). The message names the options that
    changed, the counts of old and new parameters and how to rebuild an optimizer.
    """
    new = matcher_parameters(after)
    if not old and not new:
        return
    changed = [f"{k}: {before.options.get(k)!r} -> {after.options.get(k)!r}"
               for k in dict.fromkeys([*before.options, *after.options])
               if before.options.get(k) is not after.options.get(k) and before.options.get(k) != after.options.get(k)]
    what = "; ".join(changed) if changed else "the same options, another imatcher module"
    fresh = "" if after.state.get("weights") == "given" else ", initialised afresh"
    warnings.warn(
        f"re-patched {original_class(root).__qualname__} with {after.tag} ({what}): its {len(old)} matcher "
        f"parameter(s) were replaced by {len(new)} new one(s){fresh}. "
        f"An optimizer created before this patch holds the old parameters and does not train the new ones: create "
        f"it again from model.parameters() (to re-patch without this warning, unpatch() the model first)",
        RepatchWarning,
        stacklevel=3,
    )


def _same_options_hint(record: PatchRecord) -> str:
    """What to do with a checkpoint trained under another patch (the error's second sentence)."""
    given = {k: v for k, v in record.options.items() if not isinstance(v, nn.Module)}
    return (f"A checkpoint trained with the iMatcher loads into a model patched with the options it was trained "
            f"with (this model: patch(..., {', '.join(f'{k}={v!r}' for k, v in given.items())}); under imatcher run, "
            f"the same --adapter and -o options); for the plain upstream weights, drop the adapter's keys "
            f"({', '.join(p + '*' for p in record.root_prefixes)}) from the checkpoint.")


def apply_patch(
    root: nn.Module,
    tag: str,
    options: dict[str, Any],
    targets: list[tuple[nn.Module, Mapping[str, Any], Mapping[str, nn.Module]]],
) -> PatchRecord:
    """Patch ``root`` in place.

    Args:
        root: the user's model (what ``state_dict`` / ``load_state_dict`` is called on).
        tag: the adapter's name.
        options: the adapter options, kept for :func:`is_patched` callers and re-patching.
        targets: for each module to change (``root`` itself or one of its descendants): the
            methods (or other class attributes) its per-instance class defines and the child
            modules to register on it.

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


def allow_untrained(model: nn.Module, allowed: bool = True) -> nn.Module:
    """Let ``model``'s matcher be evaluated although its weights were neither trained nor loaded; returns ``model``.

    See :mod:`imatcher_core.plugin.provenance` (the rule) and ``patch(..., allow_untrained=True)``.

    Raises:
        ValueError: ``model`` is not patched.
    """
    record = get_patch(unwrap_parallel(model))
    if record is None:
        raise ValueError("the model is not patched")
    set_allow_untrained(record, allowed)
    return model


def adapter_state_dict(root: nn.Module) -> dict[str, torch.Tensor]:
    """Only the adapter's weights (for sharing iMatcher weights without the backbone)."""
    record = get_patch(root)
    if record is None:
        raise ValueError("the model is not patched")
    return {k: v for k, v in root.state_dict().items() if any(k.startswith(p) for p in record.root_prefixes)}


@dataclass
class SuspendedPatch:
    """A patch taken off by :func:`suspend_patch`, with what :func:`resume_patch` puts back."""

    record: PatchRecord
    classes: list[type]  # the per-instance class of each module of ``record.changed``
    children: list[dict[str, nn.Module]]  # the child modules the patch had added to each


def suspend_patch(root: nn.Module) -> SuspendedPatch | None:
    """Take the patch off ``root`` like :func:`remove_patch`, keeping it for :func:`resume_patch`.

    Returns:
        The suspended patch (its classes, child modules and record, the very objects), or None
        when ``root`` is not patched.
    """
    record = get_patch(root)
    if record is None:
        return None
    classes = [type(module) for module, _, _ in record.changed]
    children = [{name: getattr(module, name) for name in added} for module, _, added in record.changed]
    remove_patch(root)
    return SuspendedPatch(record, classes, children)


def resume_patch(root: nn.Module, suspended: SuspendedPatch) -> PatchRecord:
    """Put a suspended patch back on ``root``: the same classes, child modules (weights) and record.

    Raises:
        ValueError: ``root`` is patched, or a module's class changed since it was suspended.
    """
    if is_patched(root):
        raise ValueError("cannot resume a suspended patch: the model is patched")
    for module, original, _ in suspended.record.changed:
        if type(module) is not original:
            raise ValueError(f"cannot resume a suspended patch: {original.__name__} changed class")
    for (module, _, _), cls, children in zip(suspended.record.changed, suspended.classes, suspended.children):
        module.__class__ = cls
        for name, child in children.items():
            module.add_module(name, child)
    root.__dict__[_RECORD_ATTR] = suspended.record
    return suspended.record
