"""A fifth adapter, built from the kit alone: the iMatcher in place of ToyRegNet's Sinkhorn (test-only).

Layout as the bundled adapters': ``adapter`` (the patch), ``training`` (the trainer protocol), ``upstream``
(access to the baseline's code), ``presets``. ``docs/adding-an-adapter.md`` walks through it.
"""

from .adapter import ADAPTER, detect, is_patched, patch, patched, unpatch
from .presets import DEFAULT_ESTIMATORS, ESTIMATOR_LABELS, MATCHERS, PRESETS, SIZES
from .training import build_model, estimate, inlier_ratio, last_match, pose_loss, set_ground_truth, training_loss

__all__ = ["ADAPTER", "DEFAULT_ESTIMATORS", "ESTIMATOR_LABELS", "MATCHERS", "PRESETS", "SIZES", "build_model",
           "detect", "estimate", "inlier_ratio", "is_patched", "last_match", "patch", "patched", "pose_loss",
           "set_ground_truth", "training_loss", "unpatch"]
