"""Fine-level losses for a patched GeoTransformer.

Two routes, both on ``output_dict['matching_scores']`` in the ``(P, K+1, K+1)`` layout:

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
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor

from imatcher_core._checks import check_rigid_transform
from imatcher_core.geometry import apply_transform, masked_centroid, recentre_transform
from imatcher_core.losses import gap_loss
from imatcher_core.precision import exact_cdist

__all__ = ["fine_gap_loss", "nearest_gt_matches"]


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
