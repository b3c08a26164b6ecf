"""iMatcher as GeoTransformer's fine-level (dense, per patch pair) matcher.

>>> from imatcher_geotransformer import patch, unpatch, patched
>>> patch(model, matcher="imatcher", k=32)     # doctest: +SKIP
>>> output_dict = model(data_dict)              # doctest: +SKIP  (matching_scores: (P, K+1, K+1) log)
>>> unpatch(model)                              # doctest: +SKIP

See ``adapters/geotransformer/README.md`` for how the patch hooks into the real model. The trainer
protocol (``imatcher train/compare --adapter geotransformer``) trains our GeoTransformer-shaped mini model
(:mod:`.mini`) with GeoTransformer's loss (:mod:`.training`), or the experiment of the user's own checkout
(:mod:`.upstream`: ``--upstream-experiment`` / ``--upstream-src``).
"""

import sys as _sys

from . import upstream
from .adapter import ADAPTER, MATCHERS, detect, is_patched, patch, patched, unpatch
from .compat import export_upstream_state_dict, upstream_compat
from .dense import (
    DEFAULT_MAX_CHUNK_ELEMENTS,
    DEFAULT_MAX_RECOMPUTE_ELEMENTS,
    imatcher_dense_matching,
    lookup_rows,
    patch_chunk_size,
    scores_from_feats,
    sinkhorn_dense_matching,
)
from .evaluation import confidence_threshold_of, evaluation_timing, set_confidence_threshold
from .loss import fine_gap_loss, nearest_gt_matches, overlap_circle_loss, point_matching_loss
from .mini import MiniConfig, MiniGeoTransformer, build_data_dict
from .training import (
    DATA_KINDS,
    EVALUATION_OVERRIDES,
    PRESETS,
    SCENE_ORACLE_COARSE,
    SIZES,
    build_model,
    coarse_precision,
    describe_model,
    estimate,
    gap_loss,
    inlier_ratio,
    last_correspondences,
    last_match,
    last_outputs,
    overrides_from_data,
    pose_loss,
    set_ground_truth,
    training_loss,
    upstream_overrides,
)

#: What ``imatcher run --adapter geotransformer`` wraps the upstream script in (``--no-compat``: nothing).
RUN_COMPAT = upstream_compat

__all__ = [
    "ADAPTER",
    "DATA_KINDS",
    "DEFAULT_MAX_CHUNK_ELEMENTS",
    "DEFAULT_MAX_RECOMPUTE_ELEMENTS",
    "EVALUATION_OVERRIDES",
    "MATCHERS",
    "PRESETS",
    "RUN_COMPAT",
    "SCENE_ORACLE_COARSE",
    "SIZES",
    "MiniConfig",
    "MiniGeoTransformer",
    "build_data_dict",
    "build_model",
    "coarse_precision",
    "confidence_threshold_of",
    "describe_model",
    "detect",
    "estimate",
    "evaluation_timing",
    "export_upstream_state_dict",
    "fine_gap_loss",
    "gap_loss",
    "imatcher_dense_matching",
    "inlier_ratio",
    "is_patched",
    "last_correspondences",
    "last_match",
    "last_outputs",
    "lookup_rows",
    "nearest_gt_matches",
    "overlap_circle_loss",
    "overrides_from_data",
    "patch",
    "patch_chunk_size",
    "patched",
    "point_matching_loss",
    "pose_loss",
    "scores_from_feats",
    "set_confidence_threshold",
    "set_ground_truth",
    "sinkhorn_dense_matching",
    "training_loss",
    "unpatch",
    "upstream_compat",
    "upstream_overrides",
]

#: ``imatcher_geotransformer.checkout``: the module's name before it was called :mod:`.upstream`.
checkout = upstream
_sys.modules.setdefault(f"{__name__}.checkout", upstream)

#: Removed names -> what replaces them (a one-line error on access).
_REMOVED = {
    "ab_evaluate": "compare the arms with the runner: `imatcher compare --adapter geotransformer` (both arms in "
                   "eval mode, scene-level FMR / IR / RR, imatcher_core.experiments)",
    "registration_summary": "the runner's scene-level metrics (`imatcher compare --adapter geotransformer`)",
}


def __getattr__(name: str) -> object:
    if name in _REMOVED:
        raise AttributeError(f"imatcher_geotransformer.{name} was removed: {_REMOVED[name]}")
    raise AttributeError(f"module 'imatcher_geotransformer' has no attribute {name!r}")
