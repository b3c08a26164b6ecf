"""The iMatcher layer (paper, section "Proposed Method"): configuration, definition and implementation.

* :mod:`.config`: :class:`IMatcherConfig`, its presets and the ablation rows (a)-(e).
* :mod:`.layer`: :class:`IMatcher` and :class:`MatchResult`.
"""

from ..assignment import MASKED_LOG_SCORE, log_dual_softmax_assignment
from .config import ABLATIONS, PRESETS, IMatcherConfig
from .layer import IMatcher, MatchResult, spatial_consistency

__all__ = [
    "ABLATIONS",
    "MASKED_LOG_SCORE",
    "PRESETS",
    "IMatcher",
    "IMatcherConfig",
    "MatchResult",
    "log_dual_softmax_assignment",
    "spatial_consistency",
]
