"""The correspondences a patched model kept in its last forward, as points of the clouds it was given.

Two sources, whichever the adapter has (the runner's existing protocol, no new hook):

* ``last_correspondences(net)`` (scene-level adapters, GeoTransformer): per pair ``(ref (C, 3), src (C, 3),
  scores (C,))``, the model's own dense correspondences (reference = the target);
* else ``last_match(net)``, the main :class:`~imatcher_core.plugin.record.MatchRecord`: its mutual top-1
  pairs on the selection scores (what the ``mutual_top1`` pose and the IR use), the score being ``S`` there;
  the record's points are brought back to the input frames (``src_to_input``; a reversed step is swapped).

:func:`nearest_indices` turns those points into indices of the clouds the model was given.
"""

from __future__ import annotations

from types import ModuleType

import numpy as np
import torch
from torch import Tensor, nn

from ..geometry import apply_transform
from ..pose import mutual_top1_mask

__all__ = ["kept_correspondences", "match_sample", "nearest_indices"]


def _from_record(record: object) -> list[tuple[Tensor, Tensor, Tensor]]:
    """Per pair ``(src points (C, 3), tgt points (C, 3), scores (C,))`` of a record's mutual top-1 pairs."""
    scores = record.selection_scores  # type: ignore[attr-defined]
    keep = mutual_top1_mask(scores, record.src_mask, record.tgt_mask)  # type: ignore[attr-defined]
    src = apply_transform(record.src_to_input.to(record.src_xyz.dtype), record.src_xyz)  # type: ignore[attr-defined]
    tgt = record.tgt_xyz  # type: ignore[attr-defined]
    out = []
    for b in range(scores.shape[0]):
        i, j = keep[b].nonzero(as_tuple=True)
        a, c, s = src[b, i], tgt[b, j], scores[b, i, j]
        out.append((c, a, s) if record.reversed else (a, c, s))  # type: ignore[attr-defined]
    return out


@torch.no_grad()
def kept_correspondences(adapter: ModuleType, net: nn.Module) -> list[tuple[Tensor, Tensor, Tensor]]:
    """The correspondences of each pair of the last forward (see the module docstring).

    Args:
        adapter: the model's adapter (``last_correspondences`` or ``last_match``).
        net: the patched model, after a forward.

    Returns:
        Per pair ``(src_points (C, 3), tgt_points (C, 3), scores (C,))`` in the frames of the clouds given to
        the model (source, target), scores as the model ranks them (higher is better).
    """
    dense = getattr(adapter, "last_correspondences", None)
    if dense is not None:
        return [(s, r, c) for r, s, c in dense(net)]
    record = adapter.last_match(net)
    if isinstance(record, list | tuple):
        record = record[-1]
    return _from_record(record)


def nearest_indices(cloud: np.ndarray, points: np.ndarray) -> np.ndarray:
    """:math:`(C,)` int64: the row of ``cloud`` :math:`(N, 3)` nearest to each of ``points`` :math:`(C, 3)`."""
    if len(points) == 0:
        return np.zeros(0, dtype=np.int64)
    from scipy.spatial import cKDTree

    _, idx = cKDTree(np.asarray(cloud, dtype=np.float64)).query(np.asarray(points, dtype=np.float64), k=1)
    return np.asarray(idx, dtype=np.int64)


def match_sample(adapter: ModuleType, net: nn.Module, index: int) -> dict[str, np.ndarray]:
    """The kept correspondences of pair ``index`` of the last forward, for an evaluation's picture samples.

    Returns:
        ``{"match_src": (C, 3), "match_tgt": (C, 3), "match_scores": (C,)}`` float32, best first (the source and
        target frames of the pair as given to the model); empty when the adapter records none.
    """
    try:
        src, tgt, scores = kept_correspondences(adapter, net)[index]
    except (AttributeError, IndexError, RuntimeError, ValueError):  # an adapter without a match record
        return {}
    order = scores.double().argsort(descending=True).cpu()
    return {key: value.detach().cpu()[order].float().numpy()
            for key, value in (("match_src", src), ("match_tgt", tgt), ("match_scores", scores))}
