"""iMatcher: local-to-global geometric-consistency matching for point cloud registration.

The layer (:class:`IMatcher`), its configuration and result; reference Sinkhorn layers live in
:mod:`imatcher_core.sinkhorn`, the gap loss in :mod:`imatcher_core.losses`, geometry in
:mod:`imatcher_core.geometry`, metrics in :mod:`imatcher_core.metrics`.
"""

from .matcher import ABLATIONS, PRESETS, IMatcher, IMatcherConfig, MatchResult, log_dual_softmax_assignment

__all__ = [
    "ABLATIONS",
    "PRESETS",
    "IMatcher",
    "IMatcherConfig",
    "MatchResult",
    "log_dual_softmax_assignment",
]
__version__ = "0.1.0"
