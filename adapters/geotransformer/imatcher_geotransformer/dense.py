"""Batched, memory-bounded dense (fine-level) matching over GeoTransformer's patch pairs.

Shapes: ``P`` patch (superpoint) correspondences, ``K`` points per patch (``num_points_in_patch``,
64 on 3DMatch, 128 on KITTI), ``C`` fine feature width (256). Rows are *reference* patch points,
columns *source* patch points, as in GeoTransformer's ``matching_scores``.

Both matchers return GeoTransformer's ``(P, K + 1, K + 1)`` log layout:

* :func:`imatcher_dense_matching`: iMatcher's ``log S`` per patch pair, bordered by
  :func:`imatcher_core.losses.unassigned_log_scores` (dustbin = ``log(1 - row/column mass)``).
  ``LocalGlobalRegistration`` exponentiates ``[:, :-1, :-1]`` (= ``S``) and keeps the mutual
  top-k per patch; the union over patches is the dense correspondence set (paper, KITTI section).
* :func:`sinkhorn_dense_matching`: GeoTransformer's 100-iteration learnable-dustbin Sinkhorn
  (:class:`imatcher_core.sinkhorn.LearnableLogOptimalTransport`), device-agnostic.

Both run over chunks of patches so that peak memory stays bounded (see :func:`patch_chunk_size`).
The chunking changes nothing: in training, iMatcher's h2 BatchNorm normalises over every patch of
the call at once and updates its running statistics once (:meth:`IMatcher.forward_chunked`).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from imatcher_core.assignment import unassigned_log_scores
from imatcher_core.geometry import invert_transform
from imatcher_core.matcher import IMatcher
from imatcher_core.plugin.provenance import check_weights
from imatcher_core.sinkhorn import LearnableLogOptimalTransport

__all__ = [
    "DEFAULT_MAX_CHUNK_ELEMENTS",
    "DEFAULT_MAX_RECOMPUTE_ELEMENTS",
    "imatcher_dense_matching",
    "lookup_rows",
    "patch_chunk_size",
    "scores_from_feats",
    "sinkhorn_dense_matching",
]

#: Default budget of one chunk, in elements of the ``P_chunk x K x K x d`` work estimate
#: (2**27 elements = 512 MiB in float32): 128 patches of K=64 or 32 patches of K=128 at d=256.
DEFAULT_MAX_CHUNK_ELEMENTS = 2**27

#: Default budget of one recomputed training chunk, in elements of its ``P_chunk x K x k x d`` edge
#: map (2**22 elements = 16 MiB in float32): 21 patches of K=64, k=12 or 4 of K=128, k=32 at d=256.
DEFAULT_MAX_RECOMPUTE_ELEMENTS = 2**22


def patch_chunk_size(num_patches: int, k_rows: int, k_cols: int, width: int,
                     max_elements: int = DEFAULT_MAX_CHUNK_ELEMENTS) -> int:
    """Number of patch pairs per chunk so that ``chunk x K_rows x K_cols x width <= max_elements``.

    Args:
        num_patches: P, the number of patch pairs.
        k_rows: points per reference patch.
        k_cols: points per source patch.
        width: the per-entry work width (the matcher width d).
        max_elements: the budget; at least one patch pair is always processed.

    Returns:
        The chunk size in ``[1, max(P, 1)]``.
    """
    per_patch = max(1, k_rows * k_cols * width)
    return max(1, min(max(num_patches, 1), max_elements // per_patch))


def _check_patches(ref_points: Tensor, src_points: Tensor, ref_masks: Tensor, src_masks: Tensor) -> None:
    if ref_points.dim() != 3 or ref_points.shape[-1] != 3 or src_points.dim() != 3 or src_points.shape[-1] != 3:
        raise ValueError(
            f"patch points must be (P, K, 3), got ref {tuple(ref_points.shape)} and src {tuple(src_points.shape)}"
        )
    if ref_points.shape[0] != src_points.shape[0]:
        raise ValueError(f"ref/src patch counts differ: {ref_points.shape[0]} vs {src_points.shape[0]}")
    if ref_masks.shape != ref_points.shape[:2] or src_masks.shape != src_points.shape[:2]:
        raise ValueError(
            f"masks must be (P, K): got ref {tuple(ref_masks.shape)} for points {tuple(ref_points.shape)}, "
            f"src {tuple(src_masks.shape)} for points {tuple(src_points.shape)}"
        )
    if ref_masks.dtype != torch.bool or src_masks.dtype != torch.bool:
        raise ValueError(f"masks must be bool, got {ref_masks.dtype} and {src_masks.dtype}")


def imatcher_dense_matching(
    matcher: IMatcher,
    ref_points: Tensor,
    src_points: Tensor,
    ref_feats: Tensor,
    src_feats: Tensor,
    ref_masks: Tensor,
    src_masks: Tensor,
    *,
    gt_transform: Tensor | None = None,
    chunk_size: int | None = None,
    max_chunk_elements: int = DEFAULT_MAX_CHUNK_ELEMENTS,
    eps: float = 1e-6,
    recompute: bool | None = None,
    max_recompute_elements: int = DEFAULT_MAX_RECOMPUTE_ELEMENTS,
) -> Tensor:
    """Run iMatcher on every patch pair, in chunks, in GeoTransformer's dustbin layout.

    For each patch correspondence ``i``, ``S_i = iMatcher(X_i, Y_i, F_i^X, F_i^Y)`` with the
    reference patch as rows (iMatcher's "source") and the source patch as columns.

    Args:
        matcher: the :class:`IMatcher` (its parameters' device/dtype must match the inputs).
        ref_points: :math:`(P, K, 3)` reference patch points (padded slots arbitrary).
        src_points: :math:`(P, K', 3)` source patch points.
        ref_feats: :math:`(P, K, C)` reference patch features.
        src_feats: :math:`(P, K', C)` source patch features.
        ref_masks: :math:`(P, K)` bool, False for padded slots (each patch needs one valid point).
        src_masks: :math:`(P, K')` bool.
        gt_transform: :math:`(4, 4)` or :math:`(P, 4, 4)` GeoTransformer GT ``transform``
            (maps *source* onto *reference*); inverted here because iMatcher's rows are the
            reference patch. Only used by iMatcher in training mode.
        chunk_size: patch pairs per chunk; ``None`` derives it from ``max_chunk_elements``. The
            result does not depend on it (in training h2's BatchNorm pools all patches, see
            :meth:`IMatcher.forward_chunked`).
        max_chunk_elements: budget for ``chunk x K x K' x d`` (see :func:`patch_chunk_size`).
        eps: smallest leftover mass of the dustbin entries.
        recompute: keep none of the GCNN's edge maps for the backward: recompute them per chunk in
            it (:meth:`IMatcher.forward_chunked`); ``None``: when autograd records (training). The
            result and its gradients are the same.
        max_recompute_elements: with ``recompute``, the chunk size (when ``chunk_size`` is None)
            bounds ``chunk x K x k x d``, one chunk's edge map: its training memory.

    Returns:
        :math:`(P, K + 1, K' + 1)` log-scores; ``[:, :-1, :-1]`` is ``log S`` (``-1e12`` on padded
        entries), the last column/row the log of the unassigned mass of each row/column.
    """
    _check_patches(ref_points, src_points, ref_masks, src_masks)
    p, k_ref, k_src = ref_points.shape[0], ref_points.shape[1], src_points.shape[1]
    if p == 0:
        return ref_points.new_zeros(0, k_ref + 1, k_src + 1)
    gt = None
    if gt_transform is not None:
        gt = invert_transform(gt_transform.to(ref_points.dtype))
        gt = gt.expand(p, 4, 4) if gt.dim() == 2 else gt
    if recompute is None:
        recompute = torch.is_grad_enabled()
    width = matcher.config.feature_dim
    if recompute:
        per_patch = max(k_ref, k_src) * matcher.config.k  # edges of the larger patch, per channel
        step = chunk_size or patch_chunk_size(p, per_patch, 1, width, max_recompute_elements)
    else:
        step = chunk_size or patch_chunk_size(p, k_ref, k_src, width, max_chunk_elements)
    # In training h2's BatchNorm sees every patch at once (one set of statistics, one running update),
    # whatever the chunking; each chunk's S is reduced to the dustbin layout as soon as it is computed.
    check_weights(matcher)  # forward_chunked bypasses forward's hooks: the provenance rule, applied here
    outputs = matcher.forward_chunked(
        ref_points, src_points, ref_feats, src_feats, src_mask=ref_masks, tgt_mask=src_masks, gt_transform=gt,
        chunk_size=step, recompute=recompute,
        reduce=lambda result, sl: unassigned_log_scores(result.log_scores, ref_masks[sl], src_masks[sl], eps=eps),
    )
    return torch.cat(outputs, dim=0)


def sinkhorn_dense_matching(
    optimal_transport: nn.Module,
    scores: Tensor,
    ref_masks: Tensor | None = None,
    src_masks: Tensor | None = None,
    *,
    chunk_size: int | None = None,
    max_chunk_elements: int = DEFAULT_MAX_CHUNK_ELEMENTS,
) -> Tensor:
    """GeoTransformer's learnable-dustbin Sinkhorn, chunked over patches, on any device.

    ``optimal_transport`` is GeoTransformer's ``LearnableLogOptimalTransport`` (or ours): its
    ``alpha``, ``num_iterations`` and ``inf`` are used, so the result equals its own forward (each
    patch is transported independently, so chunking changes nothing).

    Args:
        optimal_transport: a module with ``alpha`` (a one-element parameter), ``num_iterations``
            and ``inf``.
        scores: :math:`(P, K, K')` feature scores ``<f_i, f_j> / sqrt(C)``.
        ref_masks: :math:`(P, K)` bool or ``None``.
        src_masks: :math:`(P, K')` bool or ``None``.
        chunk_size: patch pairs per chunk; ``None`` derives it from ``max_chunk_elements``.
        max_chunk_elements: budget for ``chunk x (K+1) x (K'+1) x 4`` (a few live copies).

    Returns:
        :math:`(P, K + 1, K' + 1)` log assignment with dustbins.
    """
    p, k_ref, k_src = scores.shape
    step = chunk_size or patch_chunk_size(p, k_ref + 1, k_src + 1, 4, max_chunk_elements)
    outputs = []
    for start in range(0, max(p, 1), step):
        sl = slice(start, start + step)
        outputs.append(
            LearnableLogOptimalTransport.forward(
                optimal_transport,  # duck-typed: alpha, num_iterations, inf
                scores[sl],
                None if ref_masks is None else ref_masks[sl],
                None if src_masks is None else src_masks[sl],
            )
        )
    return torch.cat(outputs, dim=0)


@torch.no_grad()
def lookup_rows(table: Tensor, queries: Tensor) -> tuple[Tensor, Tensor]:
    """Index of each query row in ``table`` by exact equality (sort-based, no N x Q matrix).

    Used to recover which fine point a patch slot holds: GeoTransformer copies patch points out of
    the fine cloud with ``index_select``, so every valid slot equals one fine point bit for bit.

    Args:
        table: :math:`(N, D)` rows to search.
        queries: :math:`(Q, D)` rows to find.

    Returns:
        ``(index (Q,) long, found (Q,) bool)``; ``index`` is -1 where not found. When ``table``
        has duplicate rows, any one of them is returned.
    """
    n = table.shape[0]
    if queries.shape[0] == 0:
        empty = torch.zeros(0, dtype=torch.long, device=queries.device)
        return empty, empty.bool()
    _, inverse = torch.unique(torch.cat([table, queries], dim=0), dim=0, return_inverse=True)
    owner = torch.full((int(inverse.max()) + 1,), -1, dtype=torch.long, device=table.device)
    owner[inverse[:n]] = torch.arange(n, device=table.device)
    index = owner[inverse[n:]]
    return index, index >= 0


def scores_from_feats(ref_feats: Tensor, src_feats: Tensor) -> Tensor:
    """GeoTransformer's fine scores ``<f_i, f_j> / sqrt(C)``: ``(P, K, C) x (P, K', C) -> (P, K, K')``."""
    return torch.einsum("bnd,bmd->bnm", ref_feats, src_feats) / math.sqrt(ref_feats.shape[-1])
