"""What a patched model runs at each matching step: :class:`MatchingLayer`, and the switches over its layers.

:class:`MatchingLayer` is the child module every adapter registers on the model it patches: it
runs the chosen matcher (``softmax``, ``sinkhorn`` or ``imatcher``) on one matching step and keeps
a :class:`~.record.MatchRecord` of it, so that :func:`~.record.record_gap_loss` can train it with
MDGAT's gap loss without re-running the model (:mod:`.record`: the record, the gap loss and IR
computed from it, and the options of ours it carries: the training dustbin, the evaluation
selection, the GT matches; their names are importable from here too).

Pose estimators in evaluation (:data:`ESTIMATORS`): ``"mutual_top1"`` selects the mutual
(source-to-target and target-to-source) top-1 pairs of S and solves a weighted Procrustes on them
with their scores as weights (the paper's object-centric protocol binarises S, i.e. weights 1; the
score weights are ours, :func:`imatcher_core.pose.mutual_top1_procrustes`); ``"native"`` is the host
baseline's own estimator (e.g. RPMNet's soft solve); ``"default"`` is each adapter's per-matcher
default: the paper's protocol for the iMatcher, and for the Sinkhorn arm the adapter's choice (ours:
the paper gives no pose rule for the Sinkhorn arms; DCP mutual top-1, RPMNet and LoGDesc their own).
:func:`resolve_estimator` turns an option into ``"mutual_top1"``/``"native"``;
:func:`evaluation_estimator` switches a patched model's layers for a block of code,
:func:`evaluation_selection` their selection and :func:`set_gt_matches` their GT-match rule.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager

import torch
from torch import Tensor, nn

from .._checks import check
from ..assignment import MASKED_LOG_SCORE
from ..matcher import IMatcher, IMatcherConfig
from ..pose import mutual_top1_procrustes, soft_procrustes
from ..sinkhorn import rpm_sinkhorn
from .record import (
    BIN_SCORE_INIT,
    DUSTBINS,
    GT_MATCHES,
    SELECTIONS,
    MatchRecord,
    record_gap_loss,
    record_inlier_ratio,
    step_ground_truth,
)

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
    building the model, as :func:`imatcher_core.experiments.train.build.build_patched_model` does.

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
