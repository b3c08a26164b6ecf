"""The iMatcher layer (paper, section "Proposed Method"): configuration, definition and implementation.

* :mod:`.config`: :class:`IMatcherConfig`, its presets and the ablation rows (a)-(e).
* :mod:`.reference`: the paper in plain torch, one function per equation (the definition).
* :mod:`.fused`: the same functions as optimised kernels (the default implementation); h1's in :mod:`.edgeconv`.
* :mod:`.layer`: :class:`IMatcher` (the paper's steps, each through either); its docstring lists the
  choices where the paper is silent and where we deviate from it. Its parts: :mod:`.blocks` (the
  parameters), :mod:`.results` (:class:`MatchResult`), :mod:`.validation` (the input checks),
  :mod:`.frames` (the centroid frames).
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
