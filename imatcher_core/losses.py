"""Matching losses on log-assignment scores with dustbins.

* :func:`gap_loss`: MDGAT's gap loss, implemented from its formula (the published code's column
  term is misaligned and it round-trips ``-log(exp(S))``, which overflows on padding).
* :func:`unassigned_log_scores`: turns the dustbin-less scores of a matcher whose row and column
  sums are at most 1 into the ``(B, M + 1, N + 1)`` form the gap loss consumes.

Padded (masked) rows and columns are filled with ``-1e12`` by convention, never ``-inf``.

References:
    Shi et al., "Keypoint Matching for Point Cloud Registration using Multiplex Dynamic Graph
    Attention Networks" (MDGAT), RA-L 2021.
"""

from __future__ import annotations

import math
from typing import cast

import torch
from torch import Tensor

from ._checks import check, check_mask, check_shape
from .assignment import check_log_scores, unassigned_log_scores, with_dustbin

__all__ = ["gap_loss", "unassigned_log_scores"]

_REDUCTIONS = ("mean", "sum", "none")


def _check_matches(matches: object, name: str, valid: Tensor, other_valid: Tensor) -> Tensor:
    """Validate ``(B, L)`` integer GT matches in ``[-1, L_other)``; return them as long.

    Args:
        matches: the GT matches to check.
        name: the argument's name, for error messages.
        valid: validity of this side, shape ``(B, L)``; it gives the expected shape and device.
        other_valid: validity of the other side, shape ``(B, L_other)``. Valid entries of
            ``matches`` must be ``-1`` (unmatched) or the index of a valid point there.
    """
    batch, length = valid.shape
    n_other = other_valid.shape[1]
    check_shape(matches, [batch, length], name)
    matches = cast(Tensor, matches)
    check(
        not matches.is_floating_point() and not matches.is_complex() and matches.dtype != torch.bool,
        f"{name} must be an integer tensor, got {matches.dtype}",
    )
    check(
        matches.device == valid.device,
        f"{name} is on {matches.device} but log_scores is on {valid.device}: use one device",
    )
    matches = matches.long()
    out_of_range = (matches < -1) | (matches >= n_other)
    if bool(out_of_range.any()):
        bad = matches[out_of_range]
        raise ValueError(
            f"{name} must hold -1 (unmatched) or an index in [0, {n_other - 1}], "
            f"got values in [{int(bad.min())}, {int(bad.max())}]"
        )
    target = torch.gather(other_valid, 1, matches.clamp(min=0))
    to_padding = valid & (matches >= 0) & ~target
    if bool(to_padding.any()):
        items = to_padding.any(dim=1).nonzero().flatten().tolist()
        raise ValueError(f"{name} matches a valid point to a masked (padded) one in batch item(s) {items}")
    return matches


def _hinge_terms(
    scores: Tensor, positives: Tensor, anchor_valid: Tensor, negative_valid: Tensor, margin: float
) -> Tensor:
    """Per-anchor ``2 * log(1 + sum_j relu(margin + S_aj - S_a,pos(a)))`` over the allowed negatives.

    Args:
        scores: anchors along dim 1, candidates along dim 2, shape ``(B, A, C)``.
        positives: index of each anchor's positive candidate, shape ``(B, A)``, in ``[0, C)``.
        anchor_valid: shape ``(B, A)``; invalid anchors get 0.
        negative_valid: which candidates may serve as negatives, shape ``(B, C)``.
        margin: the gap ``gamma``.

    Returns:
        Shape ``(B, A)``.
    """
    pos_score = torch.gather(scores, 2, positives[:, :, None])  # (B, A, 1)
    is_pos = torch.arange(scores.shape[2], device=scores.device) == positives[:, :, None]  # (B, A, C)
    allowed = anchor_valid[:, :, None] & negative_valid[:, None, :] & ~is_pos
    hinge = torch.relu(margin + scores - pos_score)
    hinge = torch.where(allowed, hinge, torch.zeros_like(hinge))
    return 2.0 * torch.log1p(hinge.sum(dim=2))


def _masked_mean(values: Tensor, valid: Tensor) -> Tensor:
    """Mean over dim 1 of ``(B, L)`` values restricted to ``valid`` (0 where none is); returns ``(B,)``."""
    values = torch.where(valid, values, torch.zeros_like(values))
    return values.sum(dim=1) / valid.to(values.dtype).sum(dim=1).clamp_min(1.0)


def gap_loss(
    log_scores: Tensor,
    gt_matches0: Tensor,
    gt_matches1: Tensor,
    margin: float = 0.5,
    src_mask: Tensor | None = None,
    tgt_mask: Tensor | None = None,
    reduction: str = "mean",
    *,
    dustbin: bool = True,
) -> Tensor:
    """MDGAT's gap loss on log-assignment scores with dustbins (or, as an option, without).

    With ``S = log_scores``, ``g0(i)`` the GT column of row ``i`` (``-1`` meaning the dustbin
    column ``N``) and ``g1(j)`` the GT row of column ``j`` (``-1`` meaning the dustbin row ``M``),
    per batch item::

        L_row = mean_{valid i} 2 log(1 + sum_{j in validcols + {N}, j != g0(i)} relu(m + S_ij - S_{i,g0(i)}))
        L_col = mean_{valid j} 2 log(1 + sum_{i in validrows + {M}, i != g1(j)} relu(m + S_ij - S_{g1(j),j}))
        L = (L_row + L_col) / 2

    The dustbin row and column are never anchors and the corner is unused. Padded rows and
    columns are neither anchors nor negatives, so padding an item does not change its loss, and
    ``-1e12`` padding gives finite values and gradients. The loss works on ``S`` directly (no
    ``exp``/``log`` round trip).

    ``dustbin=False`` (ours, an option; MDGAT's formula always has the dustbins): ``log_scores`` is
    ``(B, M, N)`` with no dustbin, only GT-matched rows and columns are anchors, and their negatives
    are the valid real columns (rows) only::

        L_row = mean_{valid i, g0(i) >= 0} 2 log(1 + sum_{valid j != g0(i)} relu(m + S_ij - S_{i,g0(i)}))

    (``L_col`` likewise); an item without a matched row (column) gets 0 for that term. Unmatched
    points then enter only as negatives of the matched ones.

    Args:
        log_scores: log-assignment scores with dustbins, shape ``(B, M + 1, N + 1)``, finite
            (``(B, M, N)`` with ``dustbin=False``).
        gt_matches0: GT column of each row, shape ``(B, M)``, integer in ``[-1, N)``.
        gt_matches1: GT row of each column, shape ``(B, N)``, integer in ``[-1, M)``.
        margin: the gap ``m`` (MDGAT uses 0.5).
        src_mask: bool validity of the rows, shape ``(B, M)``; ``None`` means all valid.
        tgt_mask: bool validity of the columns, shape ``(B, N)``; ``None`` means all valid.
        reduction: ``"mean"`` (over the batch, a scalar), ``"sum"`` (a scalar) or ``"none"``
            (shape ``(B,)``).
        dustbin: False for the dustbin-less form above.

    Returns:
        The loss: a scalar, or shape ``(B,)`` for ``reduction="none"``.

    Raises:
        TypeError: a tensor argument is not a tensor.
        ValueError: bad shapes, dtypes or devices, NaN/Inf scores, GT indices out of range or
            pointing to padded points, an item without valid rows or columns, a bad ``margin`` or
            ``reduction``.
    """
    extra = 1 if dustbin else 0
    sizes = check_log_scores(log_scores, "log_scores", ["B", "M+1", "N+1"] if dustbin else ["B", "M", "N"])
    check(reduction in _REDUCTIONS, f"reduction must be one of {_REDUCTIONS}, got {reduction!r}")
    check(
        isinstance(margin, int | float) and math.isfinite(margin),
        f"margin must be a finite number, got {margin!r}",
    )
    b, m1, n1 = log_scores.shape
    m, n = m1 - extra, n1 - extra
    layout = "(B, M + 1, N + 1)" if dustbin else "(B, M, N)"
    check(m > 0 and n > 0, f"log_scores must have shape {layout} with M, N >= 1, got {(b, m1, n1)}")
    device = log_scores.device
    src_mask = check_mask(src_mask, sizes["B"], m, "src_mask", device)
    tgt_mask = check_mask(tgt_mask, sizes["B"], n, "tgt_mask", device)
    g0 = _check_matches(gt_matches0, "gt_matches0", src_mask, tgt_mask)
    g1 = _check_matches(gt_matches1, "gt_matches1", tgt_mask, src_mask)

    if dustbin:
        pos0 = torch.where(g0 < 0, torch.full_like(g0, n), g0)  # dustbin column for unmatched rows
        pos1 = torch.where(g1 < 0, torch.full_like(g1, m), g1)  # dustbin row for unmatched columns
        row_anchors, col_anchors = src_mask, tgt_mask
        row_negatives, col_negatives = with_dustbin(tgt_mask), with_dustbin(src_mask)
    else:  # matched anchors only, real negatives only
        pos0, pos1 = g0.clamp(min=0), g1.clamp(min=0)
        row_anchors, col_anchors = src_mask & (g0 >= 0), tgt_mask & (g1 >= 0)
        row_negatives, col_negatives = tgt_mask, src_mask
    row_terms = _hinge_terms(log_scores[:, :m, :], pos0, row_anchors, row_negatives, margin)
    col_terms = _hinge_terms(log_scores[:, :, :n].transpose(1, 2), pos1, col_anchors, col_negatives, margin)
    per_item = 0.5 * (_masked_mean(row_terms, row_anchors) + _masked_mean(col_terms, col_anchors))
    if reduction == "none":
        return per_item
    return per_item.sum() if reduction == "sum" else per_item.mean()


