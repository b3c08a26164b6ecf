"""The plug-in kit every adapter is built from.

* :mod:`.patching`: reversible per-instance patching (apply / remove / record).
* :mod:`.layer`: :class:`MatchingLayer` (the matcher a patched model runs) and :class:`MatchRecord`.
* :mod:`.kit`: the shared parts of an adapter's public API (options, patch/unpatch/patched).
"""

from .kit import (
    AdapterPreset,
    begin_patch,
    check_build_options,
    find_layer,
    last_matches_of,
    patched_context,
    set_ground_truth_of,
    unpatch_model,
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
    adapter_state_dict,
    apply_patch,
    get_patch,
    is_patched,
    is_patched_by,
    original_class,
    patched_restoring,
    remove_patch,
    unwrap_parallel,
)

__all__ = [
    "MATCHERS",
    "AdapterPreset",
    "MatchRecord",
    "MatchingLayer",
    "PatchRecord",
    "adapter_state_dict",
    "apply_patch",
    "begin_patch",
    "check_build_options",
    "find_layer",
    "get_patch",
    "is_patched",
    "is_patched_by",
    "iteration_weights",
    "last_matches_of",
    "layer_records",
    "original_class",
    "patched_context",
    "patched_restoring",
    "record_gap_loss",
    "record_inlier_ratio",
    "remove_patch",
    "set_ground_truth_of",
    "step_ground_truth",
    "unpatch_model",
    "unsupported_model",
    "unwrap_parallel",
]
