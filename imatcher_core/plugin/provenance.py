"""Where a patched model's matcher weights come from, and the rule that no result comes from untrained ones.

A patched model's iMatcher starts from a random initialisation. That is right while the whole model
is fresh (the user is about to train it), and wrong once the rest of the model holds trained weights:
a checkpoint of the unpatched model (upstream's), or of another matcher, loads its backbone and
leaves the iMatcher random (:class:`~imatcher_core.plugin.patching.AdapterWeightsNotLoadedWarning`).
Its scores are then noise, and every number computed from them is wrong without an error.

So each patch records the provenance of its matcher weights (``PatchRecord.state["weights"]``):

* ``"initial"``: as built by ``patch`` (nothing loaded yet);
* ``"given"``: ``patch(..., imatcher=module)`` passed an existing matcher;
* ``"loaded"``: a ``load_state_dict`` that held them;
* ``"trained"``: a training-mode forward with gradients enabled ran (the user trains them);
* ``"not loaded"``: a ``load_state_dict`` that did not hold them loaded the rest of the model.

An evaluation-mode forward of a matcher whose weights are ``"not loaded"`` raises
:class:`MatcherWeightsNotLoadedError`, naming the adapter and where the checkpoint was loaded,
unless the user said so: ``patch(..., allow_untrained=True)``,
:func:`imatcher_core.plugin.patching.allow_untrained`, or the
environment variable ``IMATCHER_ALLOW_UNTRAINED=1`` (what ``imatcher run --allow-untrained`` sets),
e.g. to look at a model before fine-tuning its matcher from upstream weights. A training-mode
forward clears the state: the weights are then being trained. The check reads Python state only
(no tensor), so it costs nothing on the device and does not break ``torch.compile`` graphs.
"""

from __future__ import annotations

import os
import sys
from typing import Any

from torch import nn

__all__ = [
    "ALLOW_UNTRAINED_ENV",
    "MatcherWeightsNotLoadedError",
    "check_weights",
    "install_weights_guard",
    "note_loaded",
    "set_allow_untrained",
    "weights_provenance",
]

#: Set to ``1`` to evaluate matchers whose weights were neither trained nor loaded (``imatcher run --allow-untrained``).
ALLOW_UNTRAINED_ENV = "IMATCHER_ALLOW_UNTRAINED"
_KEY, _WHERE, _ALLOW = "weights", "weights_source", "allow_untrained"


class MatcherWeightsNotLoadedError(RuntimeError):
    """An evaluation forward of a patched matcher whose weights were neither trained nor loaded."""


def _caller() -> str:
    """``file:line`` of the first frame outside torch and this package (where a checkpoint was loaded)."""
    frame = sys._getframe(1)
    own = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    while frame is not None:
        path = os.path.abspath(frame.f_code.co_filename)
        if not (path.startswith(own) or f"{os.sep}torch{os.sep}" in path):
            return f"{path}:{frame.f_lineno}"
        frame = frame.f_back
    return "an unknown place"


def weights_provenance(record: Any) -> str:
    """The provenance of a :class:`~imatcher_core.plugin.patching.PatchRecord`'s matcher weights (see above)."""
    return str(record.state.get(_KEY, "initial"))


def note_loaded(record: Any, present: bool, count: int) -> None:
    """Record a ``load_state_dict`` into the patched model: with its ``count`` matcher weights (``present``) or not.

    Weights that were trained, loaded or given keep that provenance when a checkpoint without them is
    loaded (they keep their values); only initial ones become ``"not loaded"``.
    """
    if present:
        record.state[_KEY] = "loaded"
        record.state.pop(_WHERE, None)
    elif weights_provenance(record) == "initial" and count:
        record.state[_KEY] = "not loaded"
        record.state[_WHERE] = f"the state_dict loaded at {_caller()} had none of its {count} weights"


def set_allow_untrained(record: Any, allowed: bool = True) -> None:
    """Let a patch's matcher be evaluated although its weights were neither trained nor loaded (or not)."""
    record.state[_ALLOW] = bool(allowed)


class _WeightsGuard:
    """A forward pre-hook on a patched model's matcher: enforces the rule of the module docstring."""

    def __init__(self, record: Any) -> None:
        self.record = record

    def __call__(self, module: nn.Module, args: Any) -> None:
        import torch

        state = self.record.state
        if module.training:
            if torch.is_grad_enabled():
                state[_KEY] = "trained"
                state.pop(_WHERE, None)
            return
        if state.get(_KEY) != "not loaded" or state.get(_ALLOW) or os.environ.get(ALLOW_UNTRAINED_ENV) == "1":
            return
        raise MatcherWeightsNotLoadedError(
            f"imatcher_{self.record.tag}: the matcher's weights were neither trained nor loaded "
            f"({state.get(_WHERE, 'no state_dict held them')}: a checkpoint of the unpatched model or of another "
            f"matcher), so its scores would be those of a random initialisation. Load a checkpoint saved from a model "
            f"patched the same way (imatcher train / imatcher run write them), train the matcher first, or evaluate "
            f"it as initialised on purpose with patch(..., allow_untrained=True), "
            f"imatcher_core.plugin.allow_untrained(model) or {ALLOW_UNTRAINED_ENV}=1 (imatcher run --allow-untrained)"
        )


def install_weights_guard(record: Any, allowed: bool = False) -> None:
    """Register the guard on every matcher module the patch added (see :class:`_WeightsGuard`).

    Args:
        record: the new patch's :class:`~imatcher_core.plugin.patching.PatchRecord`.
        allowed: the user's ``allow_untrained``.
    """
    from ..matcher import IMatcher

    record.state.setdefault(_KEY, "initial")
    set_allow_untrained(record, allowed)
    guard = _WeightsGuard(record)
    for module, _, added in record.changed:
        for name in added:
            for sub in getattr(module, name).modules():
                if isinstance(sub, IMatcher):
                    sub.register_forward_pre_hook(guard)


def check_weights(module: nn.Module) -> None:
    """Apply the guard of ``module`` (a patched matcher) for a call that bypasses its ``forward``.

    For entry points such as ``IMatcher.forward_chunked``, which forward pre-hooks do not see; a
    module without a guard (not patched) passes.
    """
    for hook in list(module._forward_pre_hooks.values()):
        if isinstance(hook, _WeightsGuard):
            hook(module, ())
