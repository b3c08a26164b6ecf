"""The plug-in kit every adapter is built from.

* :mod:`.adapter`: :class:`Adapter`, an adapter's seam, whose methods are its public patch API
  (``patch`` / ``unpatch`` / ``is_patched`` / ``patched`` / ``without_patch``, parallel wrappers
  unwrapped, one behaviour for every adapter).
* :mod:`.patching`: reversible per-instance patching (apply / remove / suspend / resume / record).
* :mod:`.layer`: :class:`MatchingLayer` (the matcher a patched model runs) and the switches over its layers.
* :mod:`.record`: :class:`MatchRecord` (what it keeps of each step) and the gap loss and IR computed from it.
* :mod:`.correspondence_record`: :class:`CorrespondenceRecord`, the record of a model whose matching ends in dense
  correspondences (one list per pair), and its IR.
* :mod:`.provenance`: where a patch's matcher weights come from; no evaluation of untrained ones.
* :mod:`.kit`: presets, option checks, matcher configs and the unsupported-model error.
* :mod:`.testing`: loading a baseline's stand-in in isolation (adapter tests).
* :mod:`.compiled`: :func:`compile_matchers`, ``torch.compile`` for the matchers of a patched model.
* :mod:`.trainer`: the trainer protocol (required attributes, optional hooks with their defaults, the check).
* :mod:`.bundled`: the adapters shipped in ``adapters/``, by name.
* :mod:`.upstream`: finding the user's checkout of a baseline (a path, ``IMATCHER_<NAME>_SRC``, the package).
"""

from .adapter import Adapter, PatchPlan, Target
from .compiled import compile_matchers
from .correspondence_record import CorrespondenceRecord, record_correspondence_inlier_ratio
from .kit import (
    CONFIG_FIELDS,
    AdapterPreset,
    check_build_options,
    check_choice,
    check_config_overrides,
    check_preset_or_config,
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
    AdapterWeightsNotLoadedWarning,
    PatchRecord,
    SuspendedPatch,
    adapter_state_dict,
    allow_untrained,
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
from .provenance import ALLOW_UNTRAINED_ENV, MatcherWeightsNotLoadedError, weights_provenance

__all__ = [
    "ALLOW_UNTRAINED_ENV",
    "CONFIG_FIELDS",
    "MATCHERS",
    "Adapter",
    "AdapterPreset",
    "AdapterWeightsNotLoadedWarning",
    "CorrespondenceRecord",
    "MatchRecord",
    "MatcherWeightsNotLoadedError",
    "MatchingLayer",
    "PatchPlan",
    "PatchRecord",
    "SuspendedPatch",
    "Target",
    "adapter_state_dict",
    "allow_untrained",
    "apply_patch",
    "check_build_options",
    "check_choice",
    "check_config_overrides",
    "check_preset_or_config",
    "compile_matchers",
    "get_patch",
    "is_patched",
    "is_patched_by",
    "iteration_weights",
    "layer_records",
    "matcher_config",
    "original_class",
    "place_like",
    "record_correspondence_inlier_ratio",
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
    "weights_provenance",
]
