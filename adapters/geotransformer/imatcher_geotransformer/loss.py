"""Fine-level losses for a patched GeoTransformer.

Three routes; the first two on ``output_dict['matching_scores']`` in the ``(P, K+1, K+1)`` layout:

* GeoTransformer's own ``FineMatchingLoss`` works unchanged: it averages ``-log S`` over every GT
  positive (several per row allowed: all pairs closer than ``positive_radius`` under the GT pose)
  and over the dustbin entries of unmatched rows/columns, which for iMatcher hold the log of the
  unassigned mass ``log(1 - sum S)``.
* :func:`fine_gap_loss`: MDGAT's gap loss (:func:`imatcher_core.losses.gap_loss`), which needs
  *one* positive per row and per column. Multiple positives are resolved as follows: the positive
  of a reference point is its nearest GT-transformed source point within ``positive_radius``
  (``-1`` = dustbin when none), and symmetrically for source points; every other pair within the
  radius is neither a positive nor a negative (its score is masked out of the hinge terms), so the
  loss never pushes down a true correspondence just because a closer one exists.
* Our implementation of GeoTransformer's own training loss, the paper's loss for this setting
  (``L_oc + L_m``, used by ``imatcher train/compare --adapter geotransformer``):
  :func:`overlap_circle_loss` on the superpoint features and :func:`point_matching_loss` on the
  fine matching scores (the same formula as upstream's ``FineMatchingLoss``, written here so that the
  built-in mini model trains without a checkout).
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor
from torch.nn import functional as F

from imatcher_core._checks import check_rigid_transform
from imatcher_core.geometry import apply_transform, masked_centroid, recentre_transform
from imatcher_core.losses import gap_loss
from imatcher_core.precision import exact_cdist

__all__ = ["fine_gap_loss", "nearest_gt_matches", "overlap_circle_loss", "point_matching_loss"]


@torch.no_grad()
def nearest_gt_matches(
    ref_points: Tensor, src_points: Tensor, ref_masks: Tensor, src_masks: Tensor, transform: Tensor,
    positive_radius: float,
) -> tuple[Tensor, Tensor, Tensor]:
    """One GT match per patch point: the nearest partner within ``positive_radius`` under the GT pose.

    Args:
        ref_points: :math:`(P, K, 3)`.
        src_points: :math:`(P, K', 3)`.
        ref_masks: :math:`(P, K)` bool.
        src_masks: :math:`(P, K')` bool.
        transform: :math:`(4, 4)` or :math:`(P, 4, 4)` GeoTransformer GT (source -> reference).
        positive_radius: the GT distance threshold (GeoTransformer: 0.05 m 3DMatch, 0.6 m KITTI).

    Returns:
        ``(gt0 (P, K) long, gt1 (P, K') long, positives (P, K, K') bool)``; ``-1`` marks unmatched.

    Distances are computed with each patch relative to its own (masked) centroid and the GT with
    them, so they keep float32 accuracy far from the origin.
    """
    # Each patch relative to its centroid, the GT with them: float32 distances far from the origin.
    ref_origin, src_origin = masked_centroid(ref_points, ref_masks), masked_centroid(src_points, src_masks)
    transform = transform.to(src_points)
    transform = transform.expand(src_points.shape[0], 4, 4) if transform.dim() == 2 else transform
    moved = apply_transform(recentre_transform(transform, src_origin, ref_origin), src_points - src_origin[:, None])
    local_ref = ref_points - ref_origin[:, None]
    dist = exact_cdist(local_ref, moved, torch.zeros_like(ref_origin))  # (P, K, K'): never TF32/bfloat16
    pair = ref_masks[:, :, None] & src_masks[:, None, :]
    positives = pair & (dist < positive_radius)
    far = dist.masked_fill(~positives, math.inf)
    best0, gt0 = far.min(dim=2)
    best1, gt1 = far.min(dim=1)
    gt0 = torch.where(torch.isfinite(best0), gt0, torch.full_like(gt0, -1))
    gt1 = torch.where(torch.isfinite(best1), gt1, torch.full_like(gt1, -1))
    return gt0, gt1, positives


def fine_gap_loss(
    output_dict: dict[str, Any], data_dict: dict[str, Any], positive_radius: float, margin: float = 0.5
) -> Tensor:
    """Gap loss on the patched model's fine scores (see the module docstring for the GT).

    Args:
        output_dict: the model output (``matching_scores`` (P, K+1, K+1) and the patch
            ``ref/src_node_corr_knn_points`` (P, K, 3) / ``_masks`` (P, K)).
        data_dict: the batch (``transform`` (4, 4)).
        positive_radius: GT distance threshold.
        margin: the gap.

    Returns:
        A scalar loss.

    Raises:
        ValueError: ``data_dict["transform"]`` is not a float (4, 4) rigid transform.
    """
    transform = data_dict["transform"]
    transform = check_rigid_transform(
        transform[None] if isinstance(transform, Tensor) and transform.dim() == 2 else transform,
        'data_dict["transform"]', 1)[0]  # fmt: skip
    ref_points = output_dict["ref_node_corr_knn_points"]
    src_points = output_dict["src_node_corr_knn_points"]
    ref_masks = output_dict["ref_node_corr_knn_masks"]
    src_masks = output_dict["src_node_corr_knn_masks"]
    scores = output_dict["matching_scores"]
    gt0, gt1, positives = nearest_gt_matches(
        ref_points, src_points, ref_masks, src_masks, data_dict["transform"], positive_radius
    )
    p, k_ref, k_src = positives.shape
    rows = torch.arange(k_ref, device=scores.device)
    cols = torch.arange(k_src, device=scores.device)
    chosen = (gt0[:, :, None] == cols[None, None, :]) | (gt1[:, None, :] == rows[None, :, None])
    ignore = torch.zeros_like(scores, dtype=torch.bool)
    ignore[:, :-1, :-1] = positives & ~chosen
    masked = scores.masked_fill(ignore, -1e12)
    return gap_loss(masked, gt0, gt1, margin=margin, src_mask=ref_masks, tgt_mask=src_masks)


# ------------------------------------------------------------------------------------------------
# GeoTransformer's own training loss (the paper's L_oc + L_m for this setting), our implementation.


def overlap_circle_loss(
    output_dict: dict[str, Any],
    *,
    positive_margin: float = 0.1,
    negative_margin: float = 1.4,
    positive_optimal: float = 0.1,
    negative_optimal: float = 1.4,
    log_scale: float = 24.0,
    positive_overlap: float = 0.1,
) -> Tensor:
    """L_oc: upstream's ``CoarseMatchingLoss`` (``weighted_circle_loss``) on the superpoint features, our code.

    With ``d_ij`` the distance of the normalised superpoint features and ``o_ij`` the GT overlap of patches
    ``i`` (reference) and ``j`` (source), positives are the pairs with ``o_ij > positive_overlap`` and
    negatives those with ``o_ij = 0``. For each reference superpoint with a positive and a negative::

        l_i = softplus(LSE_j [s w+_ij (d_ij - m+)] + LSE_j [s w-_ij (m- - d_ij)]) / s

    with ``w+_ij = sqrt(o_ij) * max(0, d_ij - opt+)`` on positives, ``w-_ij = max(0, opt- - d_ij)`` on
    negatives (both detached) and ``s = log_scale``. As upstream, both log-sum-exps run over the whole row: an
    entry that is not a positive (not a negative) has weight 0 and so still adds ``exp(0)`` to its sum. The same
    over the source superpoints (columns); the loss is the mean of the row mean and the column mean.

    Args:
        output_dict: ``ref_feats_c`` :math:`(N, C)` and ``src_feats_c`` :math:`(M, C)` (normalised),
            ``gt_node_corr_indices`` :math:`(G, 2)` long, ``gt_node_corr_overlaps`` :math:`(G,)`.
        positive_margin: m+.
        negative_margin: m-.
        positive_optimal: opt+.
        negative_optimal: opt-.
        log_scale: s.
        positive_overlap: smallest overlap of a positive.

    Returns:
        A scalar. Where upstream's mean over an empty set gives NaN, ours averages the directions that have an
        anchor and gives 0 (connected to the features) when neither has one.
    """
    ref, src = output_dict["ref_feats_c"], output_dict["src_feats_c"]
    idx, ov = output_dict["gt_node_corr_indices"], output_dict["gt_node_corr_overlaps"]
    overlaps = ref.new_zeros(ref.shape[0], src.shape[0])
    overlaps[idx[:, 0], idx[:, 1]] = ov.to(ref)
    dist = (2.0 - 2.0 * ref @ src.T).clamp_min(0.0).add(1e-12).sqrt()  # unit vectors: |a-b|^2 = 2 - 2 a.b
    pos, neg = overlaps > positive_overlap, overlaps == 0
    with torch.no_grad():  # weight 0 off the positives / negatives: those entries stay in the LSE as exp(0)
        w_pos = torch.where(pos, (dist - positive_optimal).clamp_min(0.0) * overlaps.sqrt(), 0.0)
        w_neg = torch.where(neg, (negative_optimal - dist).clamp_min(0.0), 0.0)
    pos_logits = log_scale * (dist - positive_margin) * w_pos
    neg_logits = log_scale * (negative_margin - dist) * w_neg
    terms = []
    for dim in (1, 0):
        valid = pos.any(dim) & neg.any(dim)
        if bool(valid.any()):
            lse = torch.logsumexp(pos_logits, dim=dim) + torch.logsumexp(neg_logits, dim=dim)
            terms.append((F.softplus(lse) / log_scale)[valid].mean())
    if not terms:
        return dist.sum() * 0.0
    return sum(terms) / len(terms)


def point_matching_loss(output_dict: dict[str, Any], transform: Tensor, positive_radius: float) -> Tensor:
    """L_m: the negative mean log score of the GT assignments of every patch pair (upstream's fine loss).

    GT: the pairs of valid patch points closer than ``positive_radius`` under the GT pose (several per row
    allowed); a valid row (column) without any is assigned to the dustbin column (row).

    Args:
        output_dict: ``matching_scores`` :math:`(P, K+1, K'+1)` log scores, the patch points
            ``ref/src_node_corr_knn_points`` :math:`(P, K, 3)` and masks :math:`(P, K)`.
        transform: :math:`(4, 4)` GT, source -> reference.
        positive_radius: GT radius (upstream 0.05 m on 3DMatch, 0.6 m on KITTI).

    Returns:
        A scalar (0, connected to the scores, when there is no patch pair).
    """
    scores = output_dict["matching_scores"]
    if scores.shape[0] == 0:
        return scores.sum() * 0.0
    _, _, positives = nearest_gt_matches(
        output_dict["ref_node_corr_knn_points"], output_dict["src_node_corr_knn_points"],
        output_dict["ref_node_corr_knn_masks"], output_dict["src_node_corr_knn_masks"], transform, positive_radius,
    )
    ref_m, src_m = output_dict["ref_node_corr_knn_masks"], output_dict["src_node_corr_knn_masks"]
    labels = torch.zeros_like(scores, dtype=torch.bool)
    labels[:, :-1, :-1] = positives
    labels[:, :-1, -1] = ~positives.any(2) & ref_m
    labels[:, -1, :-1] = ~positives.any(1) & src_m
    if not bool(labels.any()):
        return scores.sum() * 0.0
    return -scores[labels].mean()
