"""iMatcher as GeoTransformer's fine-level (dense, per patch pair) matcher.

>>> from imatcher_geotransformer import patch, unpatch, patched
>>> patch(model, matcher="imatcher", k=32)     # doctest: +SKIP
>>> output_dict = model(data_dict)              # doctest: +SKIP  (matching_scores: (P, K+1, K+1) log)
>>> unpatch(model)                              # doctest: +SKIP

See ``adapters/geotransformer/README.md`` for how the patch hooks into the real model.
"""

from .adapter import ADAPTER, MATCHERS, detect, is_patched, patch, patched, unpatch
from .dense import (
    DEFAULT_MAX_CHUNK_ELEMENTS,
    DEFAULT_MAX_RECOMPUTE_ELEMENTS,
    imatcher_dense_matching,
    lookup_rows,
    patch_chunk_size,
    scores_from_feats,
    sinkhorn_dense_matching,
)
from .harness import ab_evaluate, registration_summary
from .loss import fine_gap_loss, nearest_gt_matches

__all__ = [
    "ADAPTER",
    "DEFAULT_MAX_CHUNK_ELEMENTS",
    "DEFAULT_MAX_RECOMPUTE_ELEMENTS",
    "MATCHERS",
    "ab_evaluate",
    "detect",
    "fine_gap_loss",
    "imatcher_dense_matching",
    "is_patched",
    "lookup_rows",
    "nearest_gt_matches",
    "patch",
    "patch_chunk_size",
    "patched",
    "registration_summary",
    "scores_from_feats",
    "sinkhorn_dense_matching",
    "unpatch",
]
