"""The plug-in kit every adapter is built from.

* :mod:`.adapter`: :class:`Adapter`, an adapter's seam, whose methods are its public patch API
  (``patch`` / ``unpatch`` / ``is_patched`` / ``patched`` / ``without_patch``, parallel wrappers
  unwrapped, one behaviour for every adapter).
* :mod:`.patching`: reversible per-instance patching (apply / remove / suspend / resume / record).
* :mod:`.layer`: :class:`MatchingLayer` (the matcher a patched model runs) and :class:`MatchRecord`.
* :mod:`.kit`: presets, option checks, matcher configs and the unsupported-model error.
* :mod:`.testing`: loading a baseline's stand-in in isolation (adapter tests).
* :mod:`.compiled`: :func:`compile_matchers`, ``torch.compile`` for the matchers of a patched model.
"""

from .adapter import Adapter, PatchPlan, Target
from .compiled import compile_matchers
from .kit import (
    CONFIG_FIELDS,
    AdapterPreset,
    check_build_options,
    check_choice,
    check_config_overrides,
    matcher_config,
    place_like,
    supported_root,
    training_api,
    unsupported_model,
)
from .layer import (
    MATCHERS,
    MatchingLayer,
    MatchRecord,
    iteration_weights,
    layer_records,
    record_gap_loss,
    record_inlier_ratio,
    step_ground_truth,
)
from .patching import (
    PatchRecord,
    SuspendedPatch,
    adapter_state_dict,
    apply_patch,
    get_patch,
    is_patched,
    is_patched_by,
    original_class,
    remove_patch,
    resume_patch,
    suspend_patch,
    unwrap_parallel,
)

__all__ = [
    "CONFIG_FIELDS",
    "MATCHERS",
    "Adapter",
    "AdapterPreset",
    "MatchRecord",
    "MatchingLayer",
    "PatchPlan",
    "PatchRecord",
    "SuspendedPatch",
    "Target",
    "adapter_state_dict",
    "apply_patch",
    "check_build_options",
    "check_choice",
    "check_config_overrides",
    "compile_matchers",
    "get_patch",
    "is_patched",
    "is_patched_by",
    "iteration_weights",
    "layer_records",
    "matcher_config",
    "original_class",
    "place_like",
    "record_gap_loss",
    "record_inlier_ratio",
    "remove_patch",
    "resume_patch",
    "step_ground_truth",
    "supported_root",
    "suspend_patch",
    "training_api",
    "unsupported_model",
    "unwrap_parallel",
]
