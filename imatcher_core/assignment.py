"""The dual-softmax assignment of Eq. (19) and the dustbin view of a dustbin-less assignment.

* :func:`log_dual_softmax_assignment`: ``log S = log tau^X_i + log tau^Y_j + log softmax_row(S_hat)
  + log softmax_col(S_hat)``, padded rows and columns masked with :data:`MASKED_LOG_SCORE`.
* :func:`unassigned_log_scores`: the ``(B, M + 1, N + 1)`` form the gap loss consumes, with the
  unassigned mass ``log(1 - sum S)`` in a dustbin row and column.
* :func:`learned_bin_log_scores`: the same layout with a learned scalar bin score instead (ours, an
  option: SuperGlue's dustbin score appended to ``log S``).
* :func:`log_balanced_assignment`: one row-then-column normalisation of a soft assignment (ours, an
  evaluation option: the selection ``"balanced"`` of :mod:`imatcher_core.plugin.layer`).

Padded (masked) entries hold ``MASKED_LOG_SCORE = -1e12`` by convention, never ``-inf``.
"""

from __future__ import annotations

import math
from typing import NamedTuple, cast

import torch
from torch import Tensor

from ._checks import check, check_finite, check_mask, check_shape

__all__ = [
    "MASKED_LOG_SCORE",
    "DualSoftmax",
    "dual_softmax_normalisers",
    "learned_bin_log_scores",
    "log_balanced_assignment",
    "log_dual_softmax",
    "log_dual_softmax_assignment",
    "masked_dual_softmax",
    "pair_mask_or_none",
    "unassigned_log_scores",
]

#: Value written into log-score entries of padded rows/columns (``exp`` gives exactly 0). Finite, as
#: in GeoTransformer, so that losses and gradients never see ``inf - inf``.
MASKED_LOG_SCORE = -1e12

PAD_VALUE = MASKED_LOG_SCORE


def check_log_scores(log_scores: object, name: str, dims: list[str | int]) -> dict[str, int]:
    """Validate a finite floating 3-D score tensor and return its named sizes."""
    sizes = check_shape(log_scores, dims, name)
    log_scores = cast(Tensor, log_scores)
    check(log_scores.is_floating_point(), f"{name} must be a floating-point tensor, got {log_scores.dtype}")
    check_finite(log_scores, name)
    return sizes


def with_dustbin(mask: Tensor) -> Tensor:
    """Append an always-valid dustbin entry to a ``(B, L)`` mask, giving ``(B, L + 1)``."""
    return torch.cat([mask, mask.new_ones(mask.shape[0], 1)], dim=1)


def dual_softmax_normalisers(logits: Tensor) -> tuple[Tensor, Tensor]:
    """Row and column log-normalisers of the dual softmax: ``(B, M, N) -> (B, M), (B, N)``.

    ``logsumexp`` over both axes from one exponential map: ``E_ij = exp(x_ij - m_i)`` with the
    row maxima ``m_i`` gives ``lse_row_i = m_i + log sum_j E_ij`` and, with ``t = max_i m_i``,
    ``lse_col_j = t + log sum_i exp(m_i - t) E_ij`` (one GEMV). The shifts are constants for
    autograd, so the gradients are the two softmaxes, as for ``torch.logsumexp``.

    The column sums lose the terms of rows whose ``exp(m_i - t)`` underflows; each lost term is
    below the dtype's smallest normal number, so a column sum of at least ``tiny * M / eps`` is
    exact to rounding. Columns below that (a padded column, or scores spread over more than ~80
    nats in float32) are recomputed with ``torch.logsumexp``, branch-free (no host read): the
    recomputation runs on every call and is selected per column, so the result is the same bits.
    """
    with torch.no_grad():
        row_max = logits.amax(dim=2, keepdim=True)  # (B, M, 1)
        top = row_max.amax(dim=1, keepdim=True)  # (B, 1, 1)
        row_weight = (row_max - top).exp_()  # (B, M, 1) in (0, 1]
    shifted = torch.sub(logits, row_max).exp_()  # (B, M, N), every row's largest entry is 1
    row_lse = shifted.sum(dim=2).log_() + row_max.squeeze(2)
    col_sum = torch.bmm(row_weight.transpose(1, 2), shifted).squeeze(1)  # (B, N)
    info = torch.finfo(logits.dtype)
    too_small = col_sum < info.tiny * logits.shape[1] / info.eps
    # log of 1 where recomputed: log(0) would give an infinite gradient that the where turns into NaN
    safe = col_sum.masked_fill(too_small, 1.0).log() + top.squeeze(2)
    return row_lse, torch.where(too_small, logits.logsumexp(dim=1), safe)


def log_dual_softmax(logits: Tensor, row_norm: Tensor, col_norm: Tensor, pair_mask: Tensor | None) -> Tensor:
    """``2 logits_ij - row_norm_i - col_norm_j`` (two passes), ``MASKED_LOG_SCORE`` where ``pair_mask`` is False.

    With ``row_norm = lse_row - log tau^X`` and ``col_norm = lse_col - log tau^Y`` this is
    ``log tau^X_i + log tau^Y_j + log softmax_row + log softmax_col``.
    """
    log_s = torch.add(row_norm.neg().unsqueeze(2), logits, alpha=2.0).sub_(col_norm.unsqueeze(1))
    if pair_mask is not None:
        log_s = log_s.masked_fill_(~pair_mask, MASKED_LOG_SCORE)
    return log_s


def pair_mask_or_none(src_mask: Tensor | None, tgt_mask: Tensor | None, like: Tensor | None = None) -> Tensor | None:
    """``(B, M, N)`` bool mask of real pairs, or ``None`` when both masks are ``None`` (every point real).

    Decided from what the caller passed, never by reading the masks (no host synchronisation): an
    all-True mask gives an all-True pair mask. ``like``: a ``(B, M, N)`` tensor giving the shape
    of a missing mask when only one is given.
    """
    if src_mask is None and tgt_mask is None:
        return None
    if src_mask is None or tgt_mask is None:
        if like is None:
            raise ValueError("pair_mask_or_none needs like= (a (B, M, N) tensor) when only one mask is given")
        b, m, n = like.shape
        src_mask = like.new_ones(b, m, dtype=torch.bool) if src_mask is None else src_mask
        tgt_mask = like.new_ones(b, n, dtype=torch.bool) if tgt_mask is None else tgt_mask
    return src_mask[:, :, None] & tgt_mask[:, None, :]


class DualSoftmax(NamedTuple):
    """The masked initial scores and their dual-softmax log-normalisers, shared by every use of one S_hat."""

    logits: Tensor  # (B, M, N) S_hat, MASKED_LOG_SCORE on padded pairs
    row_lse: Tensor  # (B, M) logsumexp over each row
    col_lse: Tensor  # (B, N) logsumexp over each column
    pair_mask: Tensor | None  # (B, M, N) bool real pairs, None when nothing is padded


def masked_dual_softmax(initial_scores: Tensor, src_mask: Tensor | None, tgt_mask: Tensor | None) -> DualSoftmax:
    """Mask ``initial_scores`` :math:`(B, M, N)` and compute its row/column log-normalisers once.

    Args:
        initial_scores: :math:`(B, M, N)` S_hat.
        src_mask: :math:`(B, M)` bool, or None (every point real: no masking pass).
        tgt_mask: :math:`(B, N)` bool, or None.

    Returns:
        A :class:`DualSoftmax` for :func:`log_dual_softmax_assignment` (``normalisers=``).
    """
    pair_mask = pair_mask_or_none(src_mask, tgt_mask, initial_scores)
    logits = initial_scores if pair_mask is None else initial_scores.masked_fill(~pair_mask, MASKED_LOG_SCORE)
    row_lse, col_lse = dual_softmax_normalisers(logits)
    return DualSoftmax(logits, row_lse, col_lse, pair_mask)


def log_dual_softmax_assignment(
    initial_scores: Tensor,
    log_src_matchability: Tensor,
    log_tgt_matchability: Tensor,
    src_mask: Tensor,
    tgt_mask: Tensor,
    *,
    normalisers: DualSoftmax | None = None,
) -> Tensor:
    """Log-scores ``log S = log tau^X_i + log tau^Y_j + log softmax_row(S_hat)_ij + log softmax_col(S_hat)_ij``.

    The log of Eq. (19) with the matchability matrix of Eq. (18); padded rows/columns neither receive
    nor contribute mass.

    Args:
        initial_scores: :math:`(B, M, N)` S_hat.
        log_src_matchability: :math:`(B, M)` log tau^X.
        log_tgt_matchability: :math:`(B, N)` log tau^Y.
        src_mask: :math:`(B, M)` bool.
        tgt_mask: :math:`(B, N)` bool.
        normalisers: ``masked_dual_softmax(initial_scores, src_mask, tgt_mask)`` when the caller
            already has it (it then replaces the masking and the two logsumexps; same result).

    Returns:
        :math:`(B, M, N)` log-scores, ``MASKED_LOG_SCORE`` on padded entries.
    """
    if normalisers is None:
        normalisers = masked_dual_softmax(initial_scores, src_mask, tgt_mask)
    logits, row_lse, col_lse, pair_mask = normalisers
    return log_dual_softmax(logits, row_lse - log_src_matchability, col_lse - log_tgt_matchability, pair_mask)


def log_balanced_assignment(
    log_scores: Tensor, src_mask: Tensor | None = None, tgt_mask: Tensor | None = None
) -> Tensor:
    """One Sinkhorn step on a soft assignment: ``log S`` normalised over each row, then over each column.

    Ours, not the paper's (an evaluation option). The dual softmax of Eq. (19) has no
    marginal constraint, so several rows can put their maximum on one "hub" column and share a
    single mutual top-1 pair; one row-then-column normalisation spreads that mass before the mutual
    top-1 selection (measured in ``benchmarks/matching_budgets/``: it triples the mutual pairs of a
    trained iMatcher). Every valid
    column of the result sums to 1 over the valid rows. It is monotone within each row and within
    each column only up to the other axis' normaliser, so it changes which pairs are mutual.

    Args:
        log_scores: :math:`(B, M, N)` log of a soft assignment, finite (``MASKED_LOG_SCORE`` for zeros).
        src_mask: :math:`(B, M)` bool validity of the rows; ``None`` means all valid.
        tgt_mask: :math:`(B, N)` bool validity of the columns; ``None`` means all valid.

    Returns:
        :math:`(B, M, N)` log-scores, ``MASKED_LOG_SCORE`` on padded pairs.

    Raises:
        TypeError: ``log_scores`` is not a tensor.
        ValueError: bad shape, dtype or device, NaN/Inf, an empty cloud, or a bad mask.
    """
    sizes = check_log_scores(log_scores, "log_scores", ["B", "M", "N"])
    check(sizes["M"] > 0 and sizes["N"] > 0, f"log_scores must be non-empty, got shape {tuple(log_scores.shape)}")
    src_mask = check_mask(src_mask, sizes["B"], sizes["M"], "src_mask", log_scores.device)
    tgt_mask = check_mask(tgt_mask, sizes["B"], sizes["N"], "tgt_mask", log_scores.device)
    pair_mask = src_mask[:, :, None] & tgt_mask[:, None, :]
    x = log_scores.masked_fill(~pair_mask, MASKED_LOG_SCORE)
    # re-masked after each step: a padded row normalises to finite values, which must not reach the columns
    x = (x - torch.logsumexp(x, dim=2, keepdim=True)).masked_fill(~pair_mask, MASKED_LOG_SCORE)
    x = x - torch.logsumexp(x, dim=1, keepdim=True)
    return x.masked_fill(~pair_mask, MASKED_LOG_SCORE)


def _log1mexp(x: Tensor) -> Tensor:
    """``log(1 - exp(x))`` for ``x < 0``, accurate near 0 and for very negative ``x``."""
    near_zero = x > -math.log(2.0)
    # Each branch sees a safe stand-in where it is not selected, so neither can produce an
    # infinite gradient that the ``where`` would turn into NaN.
    small = torch.log(-torch.expm1(torch.where(near_zero, x, torch.full_like(x, -1.0))))
    large = torch.log1p(-torch.exp(torch.where(near_zero, torch.full_like(x, -1.0), x)))
    return torch.where(near_zero, small, large)


def _leftover_log_mass(log_scores: Tensor, dim: int, other_valid: Tensor, eps: float) -> Tensor:
    """``log(max(1 - sum S, eps))`` along ``dim`` of ``(B, M, N)`` log-scores, over valid entries.

    ``other_valid`` masks the summed axis: shape ``(B, N)`` for ``dim=2``, ``(B, M)`` for ``dim=1``.
    """
    keep = other_valid[:, None, :] if dim == 2 else other_valid[:, :, None]
    masked = log_scores.masked_fill(~keep, PAD_VALUE)
    total = torch.logsumexp(masked, dim=dim)
    total = total.clamp(max=math.log1p(-eps))  # a sum >= 1 - eps leaves mass eps (zero gradient)
    return _log1mexp(total).clamp(min=math.log(eps))


def unassigned_log_scores(
    log_scores: Tensor,
    src_mask: Tensor | None = None,
    tgt_mask: Tensor | None = None,
    eps: float = 1e-6,
) -> Tensor:
    """Append dustbins holding the unassigned mass of a dustbin-less soft assignment.

    This is how a dustbin-less matcher (iMatcher's final ``S``, whose row and column sums are at
    most 1) is trained with :func:`gap_loss`: the dustbin entry of row ``i`` is
    ``log(1 - sum_j S_ij)`` and that of column ``j`` is ``log(1 - sum_i S_ij)``, both computed in
    log space (``log1mexp`` of the logsumexp) and clamped below at ``log(eps)``; the unused corner
    is ``log(eps)``.

    Why this choice: for a matched point the gap loss then rewards putting mass on its true match
    (it must beat the leftover mass and every other entry by the margin), and for an unmatched
    point it rewards leaving the row (column) empty, since its positive is the leftover mass.
    It is a pure function of ``S`` with no extra parameters (unlike a learned dustbin score), and
    it is exactly the slack mass RPMNet's Sinkhorn leaves in its slack row and column, so a valid
    row of ``exp(result)`` sums to 1 including its dustbin (as long as its sum is below
    ``1 - eps``).

    Args:
        log_scores: log of the soft assignment ``S``, shape ``(B, M, N)``, finite (use ``-1e12``
            rather than ``-inf`` for zeros).
        src_mask: bool validity of the rows, shape ``(B, M)``; ``None`` means all valid.
        tgt_mask: bool validity of the columns, shape ``(B, N)``; ``None`` means all valid.
        eps: the smallest leftover mass, in ``(0, 1)``; it bounds the dustbin entries below by
            ``log(eps)`` and keeps them finite when a row or column sums to 1.

    Returns:
        Log-scores with dustbins, shape ``(B, M + 1, N + 1)``. Entries of masked rows and
        columns (including their dustbin entries) are ``-1e12``.

    Raises:
        TypeError: ``log_scores`` is not a tensor.
        ValueError: bad shape, dtype or device, NaN/Inf, an empty mask, or ``eps`` outside (0, 1).
    """
    sizes = check_log_scores(log_scores, "log_scores", ["B", "M", "N"])
    check(
        isinstance(eps, int | float) and 0.0 < eps < 1.0,
        f"eps must be a number in (0, 1), got {eps!r}",
    )
    b, m, n = log_scores.shape
    check(m > 0 and n > 0, f"log_scores must be non-empty, got shape {(b, m, n)}")
    src_mask = check_mask(src_mask, sizes["B"], sizes["M"], "src_mask", log_scores.device)
    tgt_mask = check_mask(tgt_mask, sizes["B"], sizes["N"], "tgt_mask", log_scores.device)

    row_bins = _leftover_log_mass(log_scores, 2, tgt_mask, eps)  # (B, M)
    col_bins = _leftover_log_mass(log_scores, 1, src_mask, eps)  # (B, N)
    corner = log_scores.new_full((b, 1, 1), math.log(eps))
    return _append_dustbins(log_scores, row_bins, col_bins, corner, src_mask, tgt_mask)


def _append_dustbins(
    log_scores: Tensor, row_bins: Tensor, col_bins: Tensor, corner: Tensor, src_mask: Tensor, tgt_mask: Tensor
) -> Tensor:
    """``(B, M, N)`` log-scores with dustbin column ``row_bins (B, M)``, row ``col_bins (B, N)``, ``corner (B, 1, 1)``.

    Entries of masked rows and columns (their dustbin entries included) become ``PAD_VALUE``.
    """
    out = torch.cat([log_scores, row_bins[:, :, None]], dim=2)
    out = torch.cat([out, torch.cat([col_bins[:, None, :], corner], dim=2)], dim=1)
    invalid = ~with_dustbin(src_mask)[:, :, None] | ~with_dustbin(tgt_mask)[:, None, :]
    return out.masked_fill(invalid, PAD_VALUE)


def learned_bin_log_scores(
    log_scores: Tensor,
    bin_score: Tensor,
    src_mask: Tensor | None = None,
    tgt_mask: Tensor | None = None,
) -> Tensor:
    """Append a dustbin row and column holding one learned scalar, for the gap loss (ours, an option).

    Ours, not the paper's: the paper trains iMatcher's dustbin-less ``S`` (Eq. (19))
    with the gap loss and does not say how unmatched points enter it; the default,
    :func:`unassigned_log_scores`, uses the leftover mass ``log(1 - sum S)``. This alternative is
    SuperGlue's / LoGDesc's learned dustbin score ``alpha`` put beside ``log S`` with no
    normalisation (iMatcher has no Sinkhorn to spread it): every dustbin entry of a valid row or
    column, and the corner, is ``alpha``, so under the gap loss an unmatched point must keep all
    its ``log S_ij`` below ``alpha - margin`` and a matched one must lift its true ``log S_ij``
    above ``alpha + margin``; ``alpha`` is a threshold on ``log S`` learned with the matcher.
    ``S`` itself (and so evaluation) does not depend on ``alpha``.

    Args:
        log_scores: log of the soft assignment ``S``, shape ``(B, M, N)``, finite.
        bin_score: the learned scalar ``alpha``, a 0-dim (or one-element) floating tensor; gradients
            flow into it.
        src_mask: bool validity of the rows, shape ``(B, M)``; ``None`` means all valid.
        tgt_mask: bool validity of the columns, shape ``(B, N)``; ``None`` means all valid.

    Returns:
        Shape ``(B, M + 1, N + 1)``, in the dtype of ``log_scores``; entries of masked rows and
        columns (their dustbin entries included) are ``-1e12``.

    Raises:
        TypeError: a tensor argument is not a tensor.
        ValueError: bad shapes, dtype or device, NaN/Inf, or ``bin_score`` not one finite number.
    """
    sizes = check_log_scores(log_scores, "log_scores", ["B", "M", "N"])
    check(isinstance(bin_score, Tensor), f"bin_score must be a tensor, got {type(bin_score).__name__}")
    check(
        bin_score.numel() == 1 and bin_score.is_floating_point(),
        f"bin_score must be one floating-point number, got shape {tuple(bin_score.shape)} and {bin_score.dtype}",
    )
    check(bin_score.device == log_scores.device,
          f"bin_score is on {bin_score.device} but log_scores is on {log_scores.device}: use one device")  # fmt: skip
    check_finite(bin_score, "bin_score")
    b, m, n = log_scores.shape
    check(m > 0 and n > 0, f"log_scores must be non-empty, got shape {(b, m, n)}")
    src_mask = check_mask(src_mask, sizes["B"], sizes["M"], "src_mask", log_scores.device)
    tgt_mask = check_mask(tgt_mask, sizes["B"], sizes["N"], "tgt_mask", log_scores.device)
    alpha = bin_score.reshape(()).to(log_scores.dtype)
    return _append_dustbins(
        log_scores, alpha.expand(b, m), alpha.expand(b, n), alpha.expand(b, 1, 1), src_mask, tgt_mask
    )
