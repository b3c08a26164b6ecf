"""The iMatcher layer (paper, Sec. 4 "Proposed Method"): configuration, definition and implementation.

* :mod:`.config`: :class:`IMatcherConfig`, its presets and the ablation rows (a)-(e).
* :mod:`.layer`: :class:`IMatcher`, the paper's steps 1-5 in order, cited by the paper's equation
  numbers; its docstring lists the choices where the paper is silent and where we deviate from it.
* :mod:`.steps`: the one interface of those steps (:class:`~.steps.MatcherSteps`), implemented by
  :mod:`.reference` (the paper in plain torch, the definition) and :mod:`.fused` (the same steps
  under the same names as optimised kernels, the default; h1's kernels in :mod:`.edgeconv`, its
  streaming inference path in :mod:`.streaming`), chosen once by ``IMatcherConfig.implementation``.
* :mod:`.chunked`: a batch evaluated in slices as one batch (:meth:`IMatcher.forward_chunked`).
* The layer's parts: :mod:`.blocks` (the parameters), :mod:`.results` (:class:`MatchResult`),
  :mod:`.validation` (the input checks), :mod:`.frames` (the centroid frames).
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
