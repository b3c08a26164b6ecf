"""What a patched model runs and keeps at each matching step: :class:`MatchingLayer` and :class:`MatchRecord`.

:class:`MatchingLayer` is the child module every adapter registers on the model it patches: it
runs the chosen matcher (``softmax``, ``sinkhorn`` or ``imatcher``) on one matching step and keeps
a :class:`MatchRecord` of it (the points the matcher saw, in the frame it saw them, and its
log-scores), so that :func:`record_gap_loss` can train it with MDGAT's gap loss without re-running
the model.

Pose estimators in evaluation (:data:`ESTIMATORS`): ``"mutual_top1"`` binarises S by mutual
(source-to-target and target-to-source) top-1 selection and solves a weighted Procrustes on the
kept pairs, the paper's object-centric protocol; ``"native"`` is the host baseline's own estimator
(e.g. RPMNet's soft solve); ``"default"`` is each adapter's per-matcher default (the paper's
protocol for the iMatcher, the baseline's own for its Sinkhorn). :func:`resolve_estimator` turns an
option into ``"mutual_top1"``/``"native"``; :func:`evaluation_estimator` switches a patched model's
layers for a block of code.

Options of ours (not the paper's; the defaults are the paper's method):

* Training dustbin of the iMatcher's gap loss (:data:`DUSTBINS`, ``MatchingLayer(dustbin=...)``, the
  adapters' ``patch(dustbin=...)``): ``"unassigned"`` (default) appends the leftover mass
  ``log(1 - sum S)`` (:func:`~imatcher_core.assignment.unassigned_log_scores`); ``"learned"`` appends
  one learned scalar ``bin_score`` (a parameter of the layer, so of the patched model's
  ``state_dict``; :func:`~imatcher_core.assignment.learned_bin_log_scores`); ``"none"`` uses no
  dustbin (:func:`~imatcher_core.losses.gap_loss` with ``dustbin=False``). Training only: ``S``
  does not depend on it.
* Evaluation selection (:data:`SELECTIONS`, :func:`evaluation_selection`): ``"S"`` (default) selects
  the mutual top-1 pairs of the final ``S`` of Eq. (imatcher_eq_softmax); ``"dual_softmax"`` (iMatcher
  only) selects them, and weights their Procrustes, with the tau-free dual softmax
  ``softmax_row(S_hat) * softmax_col(S_hat)``, i.e. ``S`` without the matchability matrix ``S^M``
  (Eq. imatcher_eq_tau_matrice). ``"balanced"`` (ours, any matcher) uses ``S`` after one
  row-then-column normalisation (:func:`~imatcher_core.assignment.log_balanced_assignment`): the dual
  softmax has no marginal constraint, and its "hub" columns cost mutual pairs.
  :meth:`MatchRecord.ranking_log_scores` gives each matrix.
* GT matches of the gap loss (:data:`GT_MATCHES`, :func:`set_gt_matches`; training only, any matcher):
  ``"nearest"`` (default, MDGAT's) makes each point's nearest GT neighbour within the radius its
  positive, in each direction independently, so several sources may share one target;
  ``"mutual"`` keeps only the mutual nearest pairs as positives (the others go to the dustbin), a
  one-to-one supervision that does not reward the "hub" columns above.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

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
from ..matcher import IMatcher, IMatcherConfig, MatchResult
from ..pose import mutual_top1_mask, mutual_top1_procrustes, soft_procrustes
from ..precision import exact_cdist
from ..sinkhorn import rpm_sinkhorn

__all__ = [
    "BIN_SCORE_INIT",
    "DUSTBINS",
    "ESTIMATORS",
    "GT_MATCHES",
    "MATCHERS",
    "SELECTIONS",
    "MatchRecord",
    "MatchingLayer",
    "estimator_of",
    "evaluation_estimator",
    "evaluation_selection",
    "iteration_weights",
    "layer_records",
    "matching_layers",
    "record_gap_loss",
    "record_inlier_ratio",
    "resolve_estimator",
    "set_gt_matches",
    "step_ground_truth",
]

#: The evaluation pose estimators an adapter's ``estimator=`` option takes (see the module docstring).
ESTIMATORS = ("default", "mutual_top1", "native")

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


def resolve_estimator(estimator: str, default: str, binarize: bool | None = None) -> str:
    """The estimator an ``estimator=`` (and legacy ``binarize=``) option means: ``"mutual_top1"`` or ``"native"``.

    Args:
        estimator: one of :data:`ESTIMATORS`.
        default: what ``"default"`` means for this adapter and matcher (``"mutual_top1"`` or ``"native"``).
        binarize: the older boolean option (True: ``"mutual_top1"``, False: ``"native"``); None: not given.

    Returns:
        ``"mutual_top1"`` or ``"native"``.

    Raises:
        ValueError: an unknown ``estimator``, or ``binarize`` contradicting an explicit ``estimator``.
    """
    if estimator not in ESTIMATORS:
        raise ValueError(f"unknown estimator {estimator!r}; valid estimators: {list(ESTIMATORS)}")
    legacy = None if binarize is None else ("mutual_top1" if binarize else "native")
    if estimator == "default":
        return legacy or default
    if legacy is not None and legacy != estimator:
        raise ValueError(f"binarize={binarize!r} contradicts estimator={estimator!r}: give one of them")
    return estimator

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
            ranking: ``"S"``: :attr:`log_scores` (the paper's final S, Eq. imatcher_eq_softmax);
                ``"dual_softmax"`` (ours, iMatcher only): ``log softmax_row(S_hat) + log softmax_col(S_hat)``,
                the same S without its matchability factor ``tau_i tau_j`` (Eq. imatcher_eq_tau_matrice),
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


#: The matchers an adapter can put inside a model.
MATCHERS = ("softmax", "sinkhorn", "imatcher")


class MatchingLayer(nn.Module):
    """The matcher an adapter registers on a patched model, and what it saw last.

    A child module of the patched model, so ``state_dict``, ``.to()``, ``.train()``/``.eval()``
    and optimizers see the iMatcher's parameters (``softmax`` and ``sinkhorn`` have none). It
    keeps the :class:`MatchRecord` of every matching step of the current forward pass and the
    ground truth given by ``set_ground_truth`` (used by the iMatcher's training-time warp).

    Args:
        matcher: one of :data:`MATCHERS`.
        config: the iMatcher's configuration (``matcher="imatcher"`` only).
        binarize: in evaluation mode, solve from the mutual top-1 pairs instead of the soft
            correspondences (:attr:`estimator` ``"mutual_top1"``; else ``"native"``).
        dustbin: the gap loss's dustbin (:data:`DUSTBINS`; ours but the default, see the module
            docstring); not ``"unassigned"`` for the iMatcher only. ``"learned"`` adds one
            parameter, ``bin_score`` (0-dim, initialised to :data:`BIN_SCORE_INIT`, created without
            drawing random numbers, so the iMatcher's initial weights stay those of the default).

    Attributes:
        selection: what mutual top-1 selection runs on in evaluation mode (:data:`SELECTIONS`;
            ``"S"``); switched for a block of code by :func:`evaluation_selection`.
        gt_matches: how the gap loss picks its GT matches (:data:`GT_MATCHES`; ``"nearest"``); set by
            :func:`set_gt_matches`.
    """

    def __init__(
        self, matcher: str, config: IMatcherConfig | None = None, binarize: bool = False, dustbin: str = "unassigned"
    ) -> None:
        super().__init__()
        if matcher not in MATCHERS:
            raise ValueError(f"unknown matcher {matcher!r}; valid matchers: {list(MATCHERS)}")
        if dustbin not in DUSTBINS:
            raise ValueError(f"unknown dustbin {dustbin!r}; valid dustbins: {list(DUSTBINS)}")
        if dustbin != "unassigned" and matcher != "imatcher":
            raise ValueError(f"dustbin={dustbin!r} is an option of the iMatcher only, not of matcher={matcher!r}")
        self.matcher = matcher
        self.binarize = bool(binarize)
        self.dustbin = dustbin
        self.selection = "S"
        self.gt_matches = GT_MATCHES[0]
        self.imatcher = IMatcher(config) if matcher == "imatcher" else None
        self.bin_score = nn.Parameter(torch.tensor(BIN_SCORE_INIT)) if dustbin == "learned" else None
        self.records: list[MatchRecord] = []
        self.gt_transform: Tensor | None = None

    def extra_repr(self) -> str:
        """The matcher and the binarisation flag (and a non-default dustbin), for ``repr``."""
        extra = "" if self.dustbin == "unassigned" else f", dustbin={self.dustbin!r}"
        return f"matcher={self.matcher!r}, binarize={self.binarize}{extra}"

    def begin(self) -> None:
        """Forget the records of the previous forward pass."""
        self.records = []

    @property
    def estimator(self) -> str:
        """The evaluation pose estimator: ``"mutual_top1"`` (``binarize``) or ``"native"``."""
        return "mutual_top1" if self.binarize else "native"

    @property
    def use_binarized(self) -> bool:
        """True when the current mode solves from mutual top-1 pairs (evaluation with ``binarize``)."""
        return self.binarize and not self.training

    def _step_ground_truth(self, batch: int, src_to_input: Tensor, reversed: bool) -> Tensor | None:
        if self.gt_transform is None or not self.training:
            return None
        gt = self.gt_transform
        check(
            tuple(gt.shape) == (batch, 4, 4),
            f"the ground truth given to set_ground_truth has shape {tuple(gt.shape)} but the batch has "
            f"{batch} items: call set_ground_truth(net, gt) with a (B, 4, 4) tensor for every batch, or None",
        )
        return step_ground_truth(gt.to(device=src_to_input.device, dtype=src_to_input.dtype), src_to_input, reversed)

    def match(
        self,
        src_xyz: Tensor,
        tgt_xyz: Tensor,
        src_feats: Tensor | None = None,
        tgt_feats: Tensor | None = None,
        *,
        logits: Tensor | None = None,
        n_iters: int = 5,
        slack: bool = True,
        src_to_input: Tensor | None = None,
        reversed: bool = False,
    ) -> tuple[Tensor, MatchRecord]:
        """Run the matcher once and record the step.

        Args:
            src_xyz: :math:`(B, M, 3)` source points as the matcher sees them.
            tgt_xyz: :math:`(B, N, 3)` target points.
            src_feats: :math:`(B, M, D)` source features (iMatcher only).
            tgt_feats: :math:`(B, N, D)` target features (iMatcher only).
            logits: :math:`(B, M, N)` the host model's matching logits (softmax: row-softmax of
                them; sinkhorn: slack Sinkhorn of them). Unused by the iMatcher.
            n_iters: Sinkhorn iterations.
            slack: Sinkhorn slack row/column.
            src_to_input: :math:`(B, 4, 4)` see :class:`MatchRecord` (default identity).
            reversed: see :class:`MatchRecord`.

        Returns:
            ``(scores (B, M, N), record)``.
        """
        b, m, _ = src_xyz.shape
        n = tgt_xyz.shape[1]
        if src_to_input is None:
            src_to_input = torch.eye(4, dtype=src_xyz.dtype, device=src_xyz.device).expand(b, 4, 4)
        src_mask = torch.ones(b, m, dtype=torch.bool, device=src_xyz.device)
        tgt_mask = torch.ones(b, n, dtype=torch.bool, device=src_xyz.device)
        result = None
        if self.matcher == "imatcher":
            check(src_feats is not None and tgt_feats is not None, "the iMatcher needs src_feats and tgt_feats")
            gt = self._step_ground_truth(b, src_to_input, reversed)
            result = self.imatcher(src_xyz, tgt_xyz, src_feats, tgt_feats, gt_transform=gt)  # type: ignore[misc]
            log_scores, scores = result.log_scores, result.scores
        else:
            check(logits is not None, f"matcher {self.matcher!r} needs the host model's logits")
            if self.matcher == "softmax":
                scores = torch.softmax(logits, dim=2)  # type: ignore[arg-type]
                log_scores = torch.log_softmax(logits, dim=2)  # type: ignore[arg-type]
            else:
                log_scores = rpm_sinkhorn(logits, n_iters=n_iters, slack=slack)  # type: ignore[arg-type]
                scores = log_scores.exp()
            log_scores = log_scores.clamp_min(MASKED_LOG_SCORE)
        record = MatchRecord(
            matcher=self.matcher,
            log_scores=log_scores,
            src_xyz=src_xyz,
            tgt_xyz=tgt_xyz,
            src_mask=src_mask,
            tgt_mask=tgt_mask,
            src_to_input=src_to_input,
            reversed=reversed,
            iteration=len(self.records),
            result=result,
            dustbin=self.dustbin,
            bin_score=self.bin_score,
            selection=self.selection,
            gt_matches=self.gt_matches,
        )
        self.records.append(record)
        return scores, record

    def binarized_scores(self, scores: Tensor) -> Tensor:
        """The matrix the mutual top-1 pose of the last step selects on and weights with.

        ``scores`` (the step's S) unless :attr:`selection` is another of :data:`SELECTIONS` in
        evaluation mode: then the last record's :attr:`MatchRecord.selection_scores` (the tau-free
        dual softmax, or the balanced S) for both the selection and the Procrustes weights (ours).

        Args:
            scores: :math:`(B, M, N)` the S of the last :meth:`match`.
        """
        if self.selection == "S" or self.training:
            return scores
        return layer_records(self)[-1].selection_scores

    def solve(self, scores: Tensor, src_xyz: Tensor, tgt_xyz: Tensor) -> tuple[Tensor, Tensor]:
        """Pose from scores: soft correspondences, or mutual top-1 pairs in evaluation with ``binarize``.

        The mutual top-1 pairs and their weights come from :meth:`binarized_scores`.

        Args:
            scores: :math:`(B, M, N)`.
            src_xyz: :math:`(B, M, 3)`.
            tgt_xyz: :math:`(B, N, 3)`.

        Returns:
            ``(transform (B, 4, 4) src -> tgt, valid (B,) bool)``.
        """
        if self.use_binarized:
            transform, valid, _ = mutual_top1_procrustes(self.binarized_scores(scores), src_xyz, tgt_xyz)
            return transform, valid
        return soft_procrustes(scores, src_xyz, tgt_xyz)


def matching_layers(net: nn.Module) -> list[MatchingLayer]:
    """The :class:`MatchingLayer` modules of a patched model (empty for an unpatched one)."""
    return [m for m in net.modules() if isinstance(m, MatchingLayer)]


def _patch_options(net: nn.Module) -> dict | None:
    """The patch options of a model patched without a MatchingLayer that names its ``estimator`` (LoGDesc), or None."""
    from .patching import get_patch, unwrap_parallel

    record = get_patch(unwrap_parallel(net))
    return record.options if record is not None and "estimator" in record.options else None


def estimator_of(net: nn.Module) -> str | None:
    """The evaluation estimator of a patched model (``"mutual_top1"``/``"native"``), None without one.

    From its :class:`MatchingLayer` modules, else from the ``estimator`` its patch options name
    (adapters whose forward reads it there, e.g. LoGDesc's).
    """
    layers = matching_layers(net)
    if not layers:
        options = _patch_options(net)
        return None if options is None else str(options["estimator"])
    names = {layer.estimator for layer in layers}
    return names.pop() if len(names) == 1 else None


@contextmanager
def evaluation_estimator(net: nn.Module, estimator: str | None) -> Iterator[nn.Module]:
    """Context manager: ``net``'s matching layers evaluate with ``estimator`` inside, as before after.

    Args:
        net: a patched model.
        estimator: ``"mutual_top1"`` or ``"native"``; ``None`` or ``"default"`` leaves the patch's.

    Raises:
        ValueError: an unknown estimator, or one given for a model without matching layers.
    """
    if estimator in (None, "default"):
        yield net
        return
    if estimator not in ESTIMATORS:
        raise ValueError(f"unknown estimator {estimator!r}; valid estimators: {list(ESTIMATORS)}")
    layers = matching_layers(net)
    options = None if layers else _patch_options(net)
    if options is not None:  # an adapter whose forward reads the estimator from its patch options
        saved_option = options["estimator"]
        try:
            options["estimator"] = estimator
            yield net
        finally:
            options["estimator"] = saved_option
        return
    if not layers:
        raise ValueError(f"estimator={estimator!r} needs a model patched by an adapter with a MatchingLayer")
    saved = [layer.binarize for layer in layers]
    try:
        for layer in layers:
            layer.binarize = estimator == "mutual_top1"
        yield net
    finally:
        for layer, flag in zip(layers, saved):
            layer.binarize = flag


@contextmanager
def evaluation_selection(net: nn.Module, selection: str | None) -> Iterator[nn.Module]:
    """Context manager: ``net``'s matching layers select mutual top-1 pairs on ``selection`` inside, as before after.

    Args:
        net: a patched model.
        selection: one of :data:`SELECTIONS`; ``None`` leaves the layers' (``"S"`` unless changed).

    Raises:
        ValueError: an unknown selection, anything but ``"S"`` for a model without matching layers,
            ``"dual_softmax"`` for a layer that is not the iMatcher's.
    """
    if selection is None:
        yield net
        return
    if selection not in SELECTIONS:
        raise ValueError(f"unknown selection {selection!r}; valid selections: {list(SELECTIONS)}")
    layers = matching_layers(net)
    if selection != "S":
        check(bool(layers), f"selection={selection!r} needs a model patched by an adapter with a MatchingLayer")
    if selection == "dual_softmax":
        others = sorted({layer.matcher for layer in layers if layer.matcher != "imatcher"})
        if others:
            raise ValueError(f"selection={selection!r} needs the iMatcher's S_hat; this model runs {others}")
    saved = [layer.selection for layer in layers]
    try:
        for layer in layers:
            layer.selection = selection
        yield net
    finally:
        for layer, value in zip(layers, saved):
            layer.selection = value


def set_gt_matches(net: nn.Module, rule: str) -> nn.Module:
    """Make every matching layer of ``net`` train its gap loss on ``rule``'s GT matches; returns ``net``.

    A training setting of the patched model (not saved in its ``state_dict``): set it again after
    building the model, as :func:`imatcher_core.experiments.build.build_patched_model` does.

    Args:
        net: a patched model.
        rule: one of :data:`GT_MATCHES` (``"nearest"``, MDGAT's, or ``"mutual"``, ours).

    Raises:
        ValueError: an unknown rule, or ``"mutual"`` for a model without matching layers (an
            adapter whose gap loss is not computed from :class:`MatchRecord`, e.g. LoGDesc's).
    """
    if rule not in GT_MATCHES:
        raise ValueError(f"unknown gt_matches {rule!r}; valid: {list(GT_MATCHES)}")
    layers = matching_layers(net)
    if rule != GT_MATCHES[0]:
        check(bool(layers), f"gt_matches={rule!r} needs a model patched by an adapter with a MatchingLayer")
    for layer in layers:
        layer.gt_matches = rule
    return net


def layer_records(layer: MatchingLayer) -> list[MatchRecord]:
    """The records of the last forward pass, or a ValueError when there was none."""
    if not layer.records:
        raise ValueError("no forward pass since the model was patched: run the model first")
    return layer.records


def iteration_weights(count: int, discount: float) -> list[float]:
    """RPMNet's loss weights ``discount ** (count - 1 - i)`` over ``count`` iterations."""
    return [math.pow(discount, count - 1 - i) for i in range(count)]
