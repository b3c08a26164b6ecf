"""What a patched model keeps of each matching step (:class:`MatchRecord`), and the gap loss and IR computed from it.

A :class:`~.layer.MatchingLayer` writes one :class:`MatchRecord` per matching step: the points the
matcher saw, in the frame it saw them, and its log-scores, so that :func:`record_gap_loss` trains the
matcher with MDGAT's gap loss (and :func:`record_inlier_ratio` measures its mutual top-1 pairs)
without re-running the model.

Options of ours (not the paper's; the defaults are the paper's method), carried by each record:

* Training dustbin of the iMatcher's gap loss (:data:`DUSTBINS`, ``MatchingLayer(dustbin=...)``, the
  adapters' ``patch(dustbin=...)``): ``"unassigned"`` (default) appends the leftover mass
  ``log(1 - sum S)`` (:func:`~imatcher_core.assignment.unassigned_log_scores`); ``"learned"`` appends
  one learned scalar ``bin_score`` (a parameter of the layer, so of the patched model's
  ``state_dict``; :func:`~imatcher_core.assignment.learned_bin_log_scores`); ``"none"`` uses no
  dustbin (:func:`~imatcher_core.losses.gap_loss` with ``dustbin=False``). Training only: ``S``
  does not depend on it.
* Evaluation selection (:data:`SELECTIONS`, :func:`~.layer.evaluation_selection`): ``"S"`` (default)
  selects the mutual top-1 pairs of the final ``S`` of Eq. (19); ``"dual_softmax"``
  (iMatcher only) selects them, and weights their Procrustes, with the tau-free dual softmax
  ``softmax_row(S_hat) * softmax_col(S_hat)``, i.e. ``S`` without the matchability matrix ``S^M``
  (Eq. (18)). ``"balanced"`` (ours, any matcher) uses ``S`` after one
  row-then-column normalisation (:func:`~imatcher_core.assignment.log_balanced_assignment`): the dual
  softmax has no marginal constraint, and its "hub" columns cost mutual pairs.
  :meth:`MatchRecord.ranking_log_scores` gives each matrix.
* GT matches of the gap loss (:data:`GT_MATCHES`, :func:`~.layer.set_gt_matches`; training only, any
  matcher): ``"nearest"`` (default, MDGAT's) makes each point's nearest GT neighbour within the radius
  its positive, in each direction independently, so several sources may share one target;
  ``"mutual"`` keeps only the mutual nearest pairs as positives (the others go to the dustbin), a
  one-to-one supervision that does not reward the "hub" columns above.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

from .._checks import check
from ..assignment import (
    MASKED_LOG_SCORE,
    learned_bin_log_scores,
    log_balanced_assignment,
    log_dual_softmax_assignment,
    unassigned_log_scores,
)
from ..correspondences import ground_truth_matches
from ..geometry import apply_transform, invert_transform, masked_centroid, recentre_transform
from ..losses import gap_loss
from ..matcher import MatchResult
from ..pose import mutual_top1_mask
from ..precision import exact_cdist

__all__ = [
    "BIN_SCORE_INIT",
    "DUSTBINS",
    "GT_MATCHES",
    "SELECTIONS",
    "MatchRecord",
    "record_gap_loss",
    "record_inlier_ratio",
    "step_ground_truth",
]

#: The dustbins the iMatcher's gap loss can be trained with (see the module docstring); the first is the default.
DUSTBINS = ("unassigned", "learned", "none")

#: Initial value of the learned dustbin score (``dustbin="learned"``): ``log(1/2)``, ours (the paper has no
#: learned bin). A pair then starts "matched" when ``S_ij > 1/2``, where the default ``"unassigned"`` dustbin
#: of a row holding a single entry ``S_ij`` breaks even too (``log(1 - S_ij) = log S_ij``).
BIN_SCORE_INIT = math.log(0.5)

#: The score matrices mutual top-1 selection and the IR@n ranking can use in evaluation (see the module
#: docstring); the first is the default (the paper's).
SELECTIONS = ("S", "dual_softmax", "balanced")

#: How the gap loss picks its GT matches (see the module docstring); the first is the default (MDGAT's).
GT_MATCHES = ("nearest", "mutual")



@dataclass
class MatchRecord:
    """One matching step of a patched model, enough to compute the gap loss afterwards.

    Attributes:
        matcher: which matcher produced it (``"softmax"``, ``"sinkhorn"``, ``"imatcher"``).
        log_scores: :math:`(B, M, N)` log of the soft assignment S (``-1e12`` where S is 0).
        src_xyz: :math:`(B, M, 3)` the source points the matcher saw, in the frame it saw them.
        tgt_xyz: :math:`(B, N, 3)` the target points it saw.
        src_mask: :math:`(B, M)` bool.
        tgt_mask: :math:`(B, N)` bool.
        src_to_input: :math:`(B, 4, 4)` maps ``src_xyz`` back to the source the user passed in
            (identity for DCP; RPMNet's iterations see the source moved by the previous
            estimate). The GT of this step is ``gt_transform @ src_to_input``.
        reversed: True when the step matched target onto source (DCP with ``cycle=True``, second
            call): its GT is then ``inverse(gt_transform) @ src_to_input``.
        iteration: index of the step within the forward pass.
        result: the full :class:`~imatcher_core.matcher.MatchResult` for the iMatcher, else None.
        dustbin: the gap loss's dustbin, one of :data:`DUSTBINS` (the layer's).
        bin_score: the learned dustbin score (0-dim) for ``dustbin="learned"``, else None.
        selection: what mutual top-1 selects on, one of :data:`SELECTIONS` (the layer's at match time).
        gt_matches: how :func:`record_gap_loss` picks the GT matches, one of :data:`GT_MATCHES` (the layer's).
    """

    matcher: str
    log_scores: Tensor
    src_xyz: Tensor
    tgt_xyz: Tensor
    src_mask: Tensor
    tgt_mask: Tensor
    src_to_input: Tensor
    reversed: bool = False
    iteration: int = 0
    result: MatchResult | None = field(default=None, repr=False)
    dustbin: str = "unassigned"
    bin_score: Tensor | None = field(default=None, repr=False)
    selection: str = "S"
    gt_matches: str = "nearest"

    @classmethod
    def of_scores(cls, matcher: str, log_scores: Tensor, src_xyz: Tensor, tgt_xyz: Tensor) -> MatchRecord:
        """The record of a step whose scores the host model computed itself (every point valid, the input frame).

        For an adapter whose matching step is not a :class:`~.layer.MatchingLayer` call (the baseline's own
        transport with its own dustbin): its ``records`` (:class:`~.adapter.Adapter`) build one per step.

        Args:
            matcher: the matcher that produced them.
            log_scores: :math:`(B, M, N)` log S, without a dustbin (clamped below at the masked score).
            src_xyz: :math:`(B, M, 3)`.
            tgt_xyz: :math:`(B, N, 3)`.
        """
        b, m, n = src_xyz.shape[0], src_xyz.shape[1], tgt_xyz.shape[1]
        ones_src = torch.ones(b, m, dtype=torch.bool, device=src_xyz.device)
        ones_tgt = torch.ones(b, n, dtype=torch.bool, device=src_xyz.device)
        eye = torch.eye(4, dtype=src_xyz.dtype, device=src_xyz.device).expand(b, 4, 4)
        return cls(matcher=matcher, log_scores=log_scores.clamp_min(MASKED_LOG_SCORE), src_xyz=src_xyz,
                   tgt_xyz=tgt_xyz, src_mask=ones_src, tgt_mask=ones_tgt, src_to_input=eye)  # fmt: skip

    @property
    def scores(self) -> Tensor:
        """:math:`(B, M, N)` the soft assignment S."""
        return self.log_scores.exp()

    @property
    def log_scores_with_dustbin(self) -> Tensor:
        """:math:`(B, M+1, N+1)` log-scores with a dustbin row/column, as the gap loss sees them.

        ``dustbin="unassigned"`` (default): the unassigned mass,
        :func:`imatcher_core.losses.unassigned_log_scores`, for every matcher, so that both sides
        of an A/B comparison are trained with the same loss on the same footing. ``"learned"``
        (ours): :func:`imatcher_core.assignment.learned_bin_log_scores` with :attr:`bin_score`.

        Raises:
            ValueError: ``dustbin="none"`` (there is no dustbin layout; see :func:`record_gap_loss`).
        """
        if self.dustbin == "learned":
            check(self.bin_score is not None, "a record with dustbin='learned' needs its bin_score")
            return learned_bin_log_scores(self.log_scores, self.bin_score, self.src_mask, self.tgt_mask)  # type: ignore[arg-type]
        check(self.dustbin == "unassigned", f"a record with dustbin={self.dustbin!r} has no dustbin layout")
        return unassigned_log_scores(self.log_scores, self.src_mask, self.tgt_mask)

    def ranking_log_scores(self, ranking: str = "S") -> Tensor:
        """:math:`(B, M, N)` the log-scores that rank this step's pairs, for selection or the IR@n budgets.

        Args:
            ranking: ``"S"``: :attr:`log_scores` (the paper's final S, Eq. (19));
                ``"dual_softmax"`` (ours, iMatcher only): ``log softmax_row(S_hat) + log softmax_col(S_hat)``,
                the same S without its matchability factor ``tau_i tau_j`` (Eq. (18)),
                computed from the result's ``initial_scores`` (S_hat) by
                :func:`~imatcher_core.assignment.log_dual_softmax_assignment` with ``log tau = 0``;
                ``"balanced"`` (ours, any matcher): :attr:`log_scores` normalised over each row,
                then each column (:func:`~imatcher_core.assignment.log_balanced_assignment`).

        Raises:
            ValueError: an unknown ``ranking``, or ``"dual_softmax"`` for a step without an iMatcher result.
        """
        check(ranking in SELECTIONS, f"unknown ranking {ranking!r}; valid: {list(SELECTIONS)}")
        if ranking == "S":
            return self.log_scores
        if ranking == "balanced":
            return log_balanced_assignment(self.log_scores, self.src_mask, self.tgt_mask)
        check(self.result is not None, f"ranking={ranking!r} needs the iMatcher's S_hat; this ran {self.matcher!r}")
        s_hat = self.result.initial_scores  # type: ignore[union-attr]
        zeros_src = s_hat.new_zeros(s_hat.shape[:2])
        zeros_tgt = s_hat.new_zeros(s_hat.shape[0], s_hat.shape[2])
        return log_dual_softmax_assignment(s_hat, zeros_src, zeros_tgt, self.src_mask, self.tgt_mask)

    @property
    def selection_scores(self) -> Tensor:
        """:math:`(B, M, N)` what mutual top-1 selection runs on: :attr:`scores`, or the :attr:`selection` matrix."""
        return self.scores if self.selection == "S" else self.ranking_log_scores(self.selection).exp()

    def ground_truth(self, gt_transform: Tensor) -> Tensor:
        """:math:`(B, 4, 4)` the GT mapping ``src_xyz`` onto ``tgt_xyz``, from the input-frame GT (src -> tgt)."""
        return step_ground_truth(gt_transform.to(self.src_to_input.dtype), self.src_to_input, self.reversed)


def step_ground_truth(gt_transform: Tensor, src_to_input: Tensor, reversed: bool = False) -> Tensor:
    """GT of one matching step: ``gt @ src_to_input`` (``inverse(gt) @ src_to_input`` when reversed).

    Args:
        gt_transform: :math:`(B, 4, 4)` GT, user's source -> target.
        src_to_input: :math:`(B, 4, 4)` maps the step's source points to the user's source frame.
        reversed: the step matched the target onto the source.

    Returns:
        :math:`(B, 4, 4)`.
    """
    gt = invert_transform(gt_transform) if reversed else gt_transform
    return gt @ src_to_input


def record_gap_loss(record: MatchRecord, gt_transform: Tensor, threshold: float, margin: float = 0.5) -> Tensor:
    """MDGAT's gap loss of one recorded step against the ground-truth pose.

    GT matches: nearest neighbour of each (GT-moved) point within ``threshold``, in both
    directions (:func:`imatcher_core.correspondences.ground_truth_matches`); only the mutual ones
    when the record's ``gt_matches`` is ``"mutual"`` (ours, :func:`set_gt_matches`). The dustbin is the
    record's (:data:`DUSTBINS`): :attr:`MatchRecord.log_scores_with_dustbin`, or for ``"none"``
    the dustbin-less :func:`~imatcher_core.losses.gap_loss` (``dustbin=False``) on ``log S``.

    Args:
        record: the step.
        gt_transform: :math:`(B, 4, 4)` GT, user's source -> target.
        threshold: match radius, in the units of the points.
        margin: the gap (MDGAT: 0.5).

    Returns:
        Scalar loss (batch mean).
    """
    gt = record.ground_truth(gt_transform)
    gt0, gt1 = ground_truth_matches(
        record.src_xyz.detach(), record.tgt_xyz.detach(), gt.detach(), threshold, record.src_mask, record.tgt_mask,
        mutual=record.gt_matches == "mutual",
    )
    if record.dustbin == "none":
        return gap_loss(record.log_scores, gt0, gt1, margin, record.src_mask, record.tgt_mask, dustbin=False)
    return gap_loss(record.log_scores_with_dustbin, gt0, gt1, margin, record.src_mask, record.tgt_mask)


@torch.no_grad()
def record_inlier_ratio(record: MatchRecord, gt_transform: Tensor, threshold: float) -> Tensor:
    """Share of a step's mutual top-1 pairs (of :attr:`MatchRecord.selection_scores`) within ``threshold`` under the GT.

    Args:
        record: the step.
        gt_transform: :math:`(B, 4, 4)` GT, user's source -> target.
        threshold: inlier radius.

    Returns:
        :math:`(B,)` inlier ratio (0 for an item without pairs).
    """
    keep = mutual_top1_mask(record.selection_scores, record.src_mask, record.tgt_mask)
    # Both clouds relative to their centroids, the GT with them: float32 distances far from the origin.
    src_origin = masked_centroid(record.src_xyz, record.src_mask)
    tgt_origin = masked_centroid(record.tgt_xyz, record.tgt_mask)
    local_gt = recentre_transform(record.ground_truth(gt_transform), src_origin, tgt_origin)
    moved = apply_transform(local_gt, record.src_xyz - src_origin[:, None])
    dist = exact_cdist(moved, record.tgt_xyz - tgt_origin[:, None], torch.zeros_like(tgt_origin))
    good = (keep & (dist < threshold)).sum(dim=(1, 2)).to(dist.dtype)
    return good / keep.sum(dim=(1, 2)).clamp_min(1).to(dist.dtype)
