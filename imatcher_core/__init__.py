"""iMatcher: local-to-global geometric-consistency matching for point cloud registration.

The library: the layer (:class:`IMatcher`, its :class:`IMatcherConfig` and :class:`MatchResult`,
in :mod:`imatcher_core.matcher`), the dual-softmax assignment (:mod:`.assignment`), reference
Sinkhorn layers (:mod:`.sinkhorn`), the gap loss (:mod:`.losses`), geometry, correspondences,
pose solves (:mod:`.pose`), metrics, and the plug-in kit the adapters use (:mod:`.plugin`).
Data loaders live in :mod:`.data`; the experiment runner (training, A/B, benchmarks, the
``imatcher`` command) in :mod:`.experiments`.
"""

from .assignment import log_dual_softmax_assignment
from .matcher import ABLATIONS, PRESETS, IMatcher, IMatcherConfig, MatchResult

__all__ = [
    "ABLATIONS",
    "PRESETS",
    "IMatcher",
    "IMatcherConfig",
    "MatchResult",
    "log_dual_softmax_assignment",
]
__version__ = "0.3.0"
