"""iMatcher in place of LoGDesc_reg's Sinkhorn (float64), its MVP-RG evaluation, and the trainer protocol."""

from .adapter import (
    ADAPTER,
    DEFAULT_ESTIMATORS,
    MATCHERS,
    PRESETS,
    SIZES,
    detect,
    extract_matches,
    is_patched,
    patch,
    patched,
    unpatch,
)
from .evaluation import estimate_transform, evaluate_mvp, logdesc_vote
from .inference import min_points
from .inputs import InputSettings, logdesc_inputs
from .training import (
    DATA_OPTIONS,
    ESTIMATOR_LABELS,
    build_model,
    estimate,
    gap_loss,
    inlier_ratio,
    input_settings,
    last_match,
    last_matches,
    pose_loss,
    rmse_points,
    set_ground_truth,
    training_loss,
)

#: Imported before the trainer seeds the RNG: none (the checkout's modules are imported by build_model).
WARM_IMPORTS: tuple[str, ...] = ()

__all__ = [
    "ADAPTER",
    "DATA_OPTIONS",
    "DEFAULT_ESTIMATORS",
    "ESTIMATOR_LABELS",
    "MATCHERS",
    "PRESETS",
    "SIZES",
    "WARM_IMPORTS",
    "InputSettings",
    "build_model",
    "detect",
    "estimate",
    "estimate_transform",
    "evaluate_mvp",
    "extract_matches",
    "gap_loss",
    "inlier_ratio",
    "input_settings",
    "is_patched",
    "last_match",
    "last_matches",
    "logdesc_inputs",
    "logdesc_vote",
    "min_points",
    "patch",
    "patched",
    "pose_loss",
    "rmse_points",
    "set_ground_truth",
    "training_loss",
    "unpatch",
]
