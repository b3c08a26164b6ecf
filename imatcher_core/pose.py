"""Pose from a soft assignment: the one place where every adapter turns scores into a rigid transform.

* :func:`soft_procrustes`: training-time solve, soft targets ``y_bar_i = sum_j S_ij y_j / sum_j S_ij``
  weighted by the row sums ``w_i = sum_j S_ij`` (DCP's soft correspondences; RPMNet's weighted
  reference points).
* :func:`mutual_top1_procrustes`: evaluation-time solve after the paper's object-centric protocol:
  binarise ``S`` by mutual (source-to-target and target-to-source) top-1 selection, then weighted
  Procrustes over the kept pairs: with their scores as weights (ours, the default) or with 0/1
  weights (``binarize=True``, the paper's binarised ``S``).

Both call :func:`imatcher_core.geometry.weighted_procrustes`; degenerate items (fewer than 3
pairs, zero weights, collinear points) give the identity and ``valid = False`` instead of an
exception, with finite gradients.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ._checks import check, check_mask, check_shape
from .correspondences import mutual_topk
from .geometry import weighted_procrustes
from .precision import exact_matmul

__all__ = ["MIN_PAIRS", "mutual_top1_mask", "mutual_top1_procrustes", "soft_procrustes"]

#: Fewest mutual pairs a rigid solve accepts (below that the item falls back to the identity).
MIN_PAIRS = 3


def _masked_scores(scores: Tensor, src_mask: Tensor | None, tgt_mask: Tensor | None) -> Tensor:
    b, m, n = scores.shape
    src_mask = check_mask(src_mask, b, m, "src_mask", scores.device)
    tgt_mask = check_mask(tgt_mask, b, n, "tgt_mask", scores.device)
    pair = src_mask[:, :, None] & tgt_mask[:, None, :]
    return torch.where(pair, scores, torch.zeros_like(scores))


def soft_procrustes(
    scores: Tensor,
    src: Tensor,
    tgt: Tensor,
    src_mask: Tensor | None = None,
    tgt_mask: Tensor | None = None,
    *,
    eps: float = 1e-6,
) -> tuple[Tensor, Tensor]:
    """Weighted Procrustes over the soft correspondences of a non-negative score matrix.

    Row ``i`` contributes the pair ``(src_i, sum_j S_ij tgt_j / sum_j S_ij)`` with weight
    ``sum_j S_ij``. With a row-stochastic ``S`` (DCP's softmax) the weights are all one and this is
    DCP's SVD head.

    Args:
        scores: :math:`(B, M, N)` non-negative scores S (probabilities, not logs).
        src: :math:`(B, M, 3)` source points.
        tgt: :math:`(B, N, 3)` target points.
        src_mask: :math:`(B, M)` bool, False for padded rows (default all True).
        tgt_mask: :math:`(B, N)` bool, False for padded columns.
        eps: degeneracy threshold of :func:`weighted_procrustes`.

    Returns:
        ``(transform (B, 4, 4) src -> tgt, valid (B,) bool)``.
    """
    sizes = check_shape(scores, ["B", "M", "N"], "scores")
    check_shape(src, [sizes["B"], sizes["M"], 3], "src")
    check_shape(tgt, [sizes["B"], sizes["N"], 3], "tgt")
    s = _masked_scores(scores, src_mask, tgt_mask)
    weight = s.sum(-1)  # (B, M)
    soft_tgt = exact_matmul(s, tgt) / weight.clamp_min(torch.finfo(s.dtype).tiny)[..., None]
    return weighted_procrustes(src, soft_tgt, weight, eps=eps, return_valid=True)


def mutual_top1_mask(
    scores: Tensor, src_mask: Tensor | None = None, tgt_mask: Tensor | None = None, threshold: float = 0.0
) -> Tensor:
    """:math:`(B, M, N)` bool of the mutual top-1 pairs of ``scores`` with score > ``threshold``.

    See :func:`imatcher_core.correspondences.mutual_topk` (ties at the maximum all count).
    """
    return mutual_topk(scores.detach(), k=1, threshold=threshold, src_mask=src_mask, tgt_mask=tgt_mask).mask()


def mutual_top1_procrustes(
    scores: Tensor,
    src: Tensor,
    tgt: Tensor,
    src_mask: Tensor | None = None,
    tgt_mask: Tensor | None = None,
    *,
    threshold: float = 0.0,
    min_pairs: int = MIN_PAIRS,
    eps: float = 1e-6,
    binarize: bool = False,
) -> tuple[Tensor, Tensor, Tensor]:
    """Mutual top-1 selection, then weighted Procrustes over the kept pairs.

    The paper's object-centric evaluation protocol (TUD-L, MVP-RG) binarises ``S`` by mutual top-1
    selection: every kept pair has weight 1 (``binarize=True``). The default is ours: the kept pairs
    are weighted by their scores, so a confident pair counts more than a barely kept one. Measured on
    controlled pairs with 30 % of the kept pairs wrong (``benchmarks/faithfulness/pose_weights.md``):
    mean RRE 2.9° with score weights against 8.7° with 0/1 weights when the wrong pairs score a
    quarter of the right ones, but 10.3° against 8.7° when the scores do not tell them apart. Items
    with fewer than ``min_pairs`` kept pairs (or degenerate ones) give the identity and
    ``valid = False``. With score weights, gradients flow into the kept scores (the selection itself
    is not differentiable); with ``binarize=True`` the transform does not depend on the score values.

    Args:
        scores: :math:`(B, M, N)` non-negative scores S.
        src: :math:`(B, M, 3)` source points.
        tgt: :math:`(B, N, 3)` target points.
        src_mask: :math:`(B, M)` bool, False for padded rows.
        tgt_mask: :math:`(B, N)` bool, False for padded columns.
        threshold: a pair is kept only when its score is strictly above it.
        min_pairs: fewest pairs for a solve (3 for a rigid transform).
        eps: degeneracy threshold of :func:`weighted_procrustes`.
        binarize: weight every kept pair 1 (the paper's binarised ``S``) instead of by its score (ours).

    Returns:
        ``(transform (B, 4, 4), valid (B,) bool, num_pairs (B,) long)``.
    """
    check(isinstance(min_pairs, int) and min_pairs >= 1, f"min_pairs must be an int >= 1, got {min_pairs!r}")
    keep = mutual_top1_mask(scores, src_mask, tgt_mask, threshold)
    num_pairs = keep.sum(dim=(1, 2))
    sparse = keep.to(scores.dtype) if binarize else torch.where(keep, scores, torch.zeros_like(scores))
    transform, valid = soft_procrustes(sparse, src, tgt, src_mask, tgt_mask, eps=eps)
    enough = num_pairs >= min_pairs
    eye = torch.eye(4, dtype=transform.dtype, device=transform.device).expand_as(transform)
    transform = torch.where(enough[:, None, None], transform, eye)
    return transform, valid & enough, num_pairs
