"""What :class:`~imatcher_core.IMatcher` returns (:class:`MatchResult`) and hands from steps 1-3 on (MatchState)."""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch
from torch import Tensor, nn

from ..assignment import DualSoftmax, unassigned_log_scores
from .frames import LocalFrames

__all__ = ["MatchResult", "MatchState", "empty_result", "mask_or_ones"]


@dataclass
class MatchResult:
    """Everything :class:`IMatcher` computes; the same fields on every path (ablations included).

    Padded rows/columns hold ``MASKED_LOG_SCORE`` in the log fields and 0 in the others.
    """

    scores: Tensor  # (B, M, N) final S in [0, 1] (Eq. (19))
    log_scores: Tensor  # (B, M, N) log S, computed in the log domain
    initial_scores: Tensor  # (B, M, N) S_hat, the GCNN inner products (Eq. (5))
    src_matchability: Tensor  # (B, M) tau^X (Eq. (17))
    tgt_matchability: Tensor  # (B, N) tau^Y
    src_consistency: Tensor  # (B, M) alpha^X (Eq. (14))
    tgt_consistency: Tensor  # (B, N) alpha^Y
    pre_alignment: Tensor  # (B, 4, 4) the repositioning transform src -> tgt (identity without Rep)
    pre_alignment_valid: Tensor  # (B,) bool, False where the guided Procrustes was degenerate
    src_pairs: Tensor  # (B, M) long, index i~ of the target paired with each source point
    tgt_pairs: Tensor  # (B, N) long, index j~ of the source paired with each target point
    src_descriptors: Tensor  # (B, M, d) h_hat^X, the local-consistency descriptors
    tgt_descriptors: Tensor  # (B, N, d) h_hat^Y
    src_mask: Tensor  # (B, M) bool
    tgt_mask: Tensor  # (B, N) bool

    def with_dustbin(self, eps: float = 1e-6) -> Tensor:
        """Log-scores with an "unassigned" row/column, :math:`(B, M+1, N+1)`, for the gap loss.

        See :func:`imatcher_core.assignment.unassigned_log_scores`.
        """
        return unassigned_log_scores(self.log_scores, self.src_mask, self.tgt_mask, eps=eps)

    def to_dict(self) -> dict[str, Tensor]:
        """The fields by name."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass
class MatchState:
    """What steps 1-3 of :class:`IMatcher` (:meth:`IMatcher.prepare`) hand to h2 and to steps 4-5.

    Per-point tensors, and S_hat only when kept: :meth:`IMatcher.finish` recomputes a dropped S_hat
    (the same GEMM on the same descriptors, the same bits).
    """

    src_mask: Tensor | None  # (B, M) bool, None when every point is real (known without reading a tensor)
    tgt_mask: Tensor | None  # (B, N) bool or None
    src_desc: Tensor  # (B, M, d) h_hat^X
    tgt_desc: Tensor  # (B, N, d) h_hat^Y
    transform: Tensor  # (B, 4, 4) the pre-alignment src -> tgt, in the centroid frames
    valid: Tensor  # (B,) bool
    src_pairs: Tensor  # (B, M) long, i~
    tgt_pairs: Tensor  # (B, N) long
    src_alpha: Tensor  # (B, M) alpha^X (Eq. (14))
    tgt_alpha: Tensor  # (B, N) alpha^Y
    initial_scores: Tensor | None = None  # (B, M, N) S_hat, None when not kept
    dual: DualSoftmax | None = None  # its shared dual-softmax normalisers (fused path), None when not kept
    frames: LocalFrames | None = None  # the clouds' centroid frames (the geometry ran in them; see .frames)
    given_gt: Tensor | None = None  # (B, 4, 4) the GT as given, input frames
    local_gt: Tensor | None = None  # (B, 4, 4) the GT in the centroid frames

    def consistency_input(self) -> tuple[Tensor, Tensor | None]:
        """h2's input: both clouds' alpha ``(B, M + N)`` and masks ``(B, M + N)`` (None: no padding), source first."""
        alpha = torch.cat([self.src_alpha, self.tgt_alpha], dim=1)
        if self.src_mask is None and self.tgt_mask is None:
            return alpha, None
        masks = [mask_or_ones(self.src_mask, self.src_alpha), mask_or_ones(self.tgt_mask, self.tgt_alpha)]
        return alpha, torch.cat(masks, dim=1)


def mask_or_ones(mask: Tensor | None, like: Tensor) -> Tensor:
    """``mask``, or an all-True ``(B, L)`` bool mask shaped like ``like``'s first two dimensions when None."""
    return like.new_ones(like.shape[:2], dtype=torch.bool) if mask is None else mask


def empty_result(
    matcher: nn.Module, src_xyz: Tensor, tgt_xyz: Tensor, src_feats: Tensor, tgt_feats: Tensor,
    src_mask: Tensor, tgt_mask: Tensor,
) -> MatchResult:
    """The :class:`MatchResult` of a batch of 0 pairs: every field with batch size 0.

    Its float fields are connected to the features and the parameters (with zero gradients), so a
    loss summed over an empty batch backpropagates like any other.
    """
    b, m, n = src_xyz.shape[0], src_xyz.shape[1], tgt_xyz.shape[1]
    zero = src_feats.sum() * 0 + tgt_feats.sum() * 0
    zero = zero + sum((p.sum() * 0 for p in matcher.parameters() if p.requires_grad), zero.new_zeros(()))

    def floats(*shape: int) -> Tensor:
        return src_xyz.new_zeros(shape) + zero

    d = matcher.config.feature_dim
    return MatchResult(
        scores=floats(b, m, n), log_scores=floats(b, m, n), initial_scores=floats(b, m, n),
        src_matchability=floats(b, m), tgt_matchability=floats(b, n),
        src_consistency=floats(b, m), tgt_consistency=floats(b, n),
        pre_alignment=floats(b, 4, 4), pre_alignment_valid=torch.zeros(b, dtype=torch.bool, device=src_xyz.device),
        src_pairs=torch.zeros(b, m, dtype=torch.long, device=src_xyz.device),
        tgt_pairs=torch.zeros(b, n, dtype=torch.long, device=src_xyz.device),
        src_descriptors=floats(b, m, d), tgt_descriptors=floats(b, n, d), src_mask=src_mask, tgt_mask=tgt_mask,
    )  # fmt: skip
