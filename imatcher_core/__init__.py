"""iMatcher: local-to-global geometric-consistency matching for point cloud registration.

The library: the layer (:class:`IMatcher`, its :class:`IMatcherConfig` and :class:`MatchResult`,
in :mod:`imatcher_core.matcher`), the dual-softmax assignment (:mod:`.assignment`), reference
Sinkhorn layers (:mod:`.sinkhorn`), the gap loss (:mod:`.losses`), geometry, correspondences,
pose solves (:mod:`.pose`), metrics, and the plug-in kit the adapters use (:mod:`.plugin`).
Data loaders live in :mod:`.data`; the experiment runner (training, A/B, benchmarks, the
``imatcher`` command) in :mod:`.experiments`; a trained model on a user's own clouds in
:mod:`.inference` (:func:`load`, ``imatcher register``).
"""

from __future__ import annotations

from os import PathLike
from typing import TYPE_CHECKING, Any

from .assignment import log_dual_softmax_assignment
from .matcher import ABLATIONS, PRESETS, IMatcher, IMatcherConfig, MatchResult

if TYPE_CHECKING:
    from .inference.registrar import Registrar


def load(run_dir: str | PathLike[str], arm: str | None = "imatcher", **options: Any) -> Registrar:
    """A trained model of a ``train`` / ``compare`` folder, ready to register clouds (:func:`.inference.load`).

    ``load(run_dir, arm="imatcher", seed=None, device="cpu", estimator="default")`` returns a
    :class:`~.inference.Registrar` whose ``register(src (M, 3), tgt (N, 3))`` gives ``(transform (4, 4),
    correspondences (C, 2), scores (C,))`` (``(B, M, 3)`` clouds: a batch).
    """
    from .inference.registrar import load as _load

    return _load(run_dir, arm, **options)


__all__ = [
    "ABLATIONS",
    "PRESETS",
    "IMatcher",
    "IMatcherConfig",
    "MatchResult",
    "load",
    "log_dual_softmax_assignment",
]
__version__ = "0.3.0"
