"""Pose from a soft assignment, and what the DCP / RPMNet adapters record for the gap loss.

The one place where both adapters turn a score matrix into a rigid transform:

* :func:`soft_procrustes`: training-time solve, soft targets ``y_bar_i = sum_j S_ij y_j / sum_j S_ij``
  weighted by the row sums ``w_i = sum_j S_ij`` (DCP's soft correspondences; RPMNet's weighted
  reference points).
* :func:`mutual_top1_procrustes`: evaluation-time solve of the paper's object-centric protocol:
  binarise ``S`` by mutual (source-to-target and target-to-source) top-1 selection, then weighted
  Procrustes over the kept pairs with their scores as weights.

Both call :func:`imatcher_core.geometry.weighted_procrustes`; degenerate items (fewer than 3
pairs, zero weights, collinear points) give the identity and ``valid = False`` instead of an
exception, with finite gradients.

:class:`MatchRecord` is what a patched model keeps of each matching step (the points the matcher
saw, in the frame it saw them, and its log-scores), so that :func:`record_gap_loss` can train it
with MDGAT's gap loss without re-running the model; :class:`AdapterPreset` is the frozen
training configuration of the paper's table the adapters expose as ``PRESETS``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor, nn

from ._checks import check, check_mask, check_shape
from .correspondences import ground_truth_matches, mutual_topk
from .geometry import apply_transform, invert_transform, weighted_procrustes
from .losses import gap_loss, unassigned_log_scores
from .matcher import MASKED_LOG_SCORE, IMatcher, IMatcherConfig, MatchResult
from .patching import PatchRecord, get_patch, is_patched_by, remove_patch
from .precision import exact_cdist, exact_matmul
from .sinkhorn import rpm_sinkhorn

__all__ = [
    "MATCHERS",
    "AdapterPreset",
    "MatchRecord",
    "MatchingLayer",
    "begin_patch",
    "check_build_options",
    "last_matches_of",
    "mutual_top1_mask",
    "mutual_top1_procrustes",
    "patched_context",
    "record_gap_loss",
    "record_inlier_ratio",
    "set_ground_truth_of",
    "soft_procrustes",
    "step_ground_truth",
    "unpatch_model",
    "unsupported_model",
]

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
) -> tuple[Tensor, Tensor, Tensor]:
    """Binarise by mutual top-1 selection, then weighted Procrustes with the kept pairs' scores.

    The paper's object-centric evaluation protocol (TUD-L, MVP-RG). Items with fewer than
    ``min_pairs`` kept pairs (or degenerate ones) give the identity and ``valid = False``.
    Gradients flow into the kept scores (the selection itself is not differentiable).

    Args:
        scores: :math:`(B, M, N)` non-negative scores S.
        src: :math:`(B, M, 3)` source points.
        tgt: :math:`(B, N, 3)` target points.
        src_mask: :math:`(B, M)` bool. tgt_mask: :math:`(B, N)` bool.
        threshold: a pair is kept only when its score is strictly above it.
        min_pairs: fewest pairs for a solve (3 for a rigid transform).
        eps: degeneracy threshold of :func:`weighted_procrustes`.

    Returns:
        ``(transform (B, 4, 4), valid (B,) bool, num_pairs (B,) long)``.
    """
    check(isinstance(min_pairs, int) and min_pairs >= 1, f"min_pairs must be an int >= 1, got {min_pairs!r}")
    keep = mutual_top1_mask(scores, src_mask, tgt_mask, threshold)
    num_pairs = keep.sum(dim=(1, 2))
    sparse = torch.where(keep, scores, torch.zeros_like(scores))
    transform, valid = soft_procrustes(sparse, src, tgt, src_mask, tgt_mask, eps=eps)
    enough = num_pairs >= min_pairs
    eye = torch.eye(4, dtype=transform.dtype, device=transform.device).expand_as(transform)
    transform = torch.where(enough[:, None, None], transform, eye)
    return transform, valid & enough, num_pairs


@dataclass
class MatchRecord:
    """One matching step of a patched model, enough to compute the gap loss afterwards.

    Attributes:
        matcher: which matcher produced it (``"softmax"``, ``"sinkhorn"``, ``"imatcher"``).
        log_scores: :math:`(B, M, N)` log of the soft assignment S (``-1e12`` where S is 0).
        src_xyz: :math:`(B, M, 3)` the source points the matcher saw, in the frame it saw them.
        tgt_xyz: :math:`(B, N, 3)` the target points it saw.
        src_mask: :math:`(B, M)` bool. tgt_mask: :math:`(B, N)` bool.
        src_to_input: :math:`(B, 4, 4)` maps ``src_xyz`` back to the source the user passed in
            (identity for DCP; RPMNet's iterations see the source moved by the previous
            estimate). The GT of this step is ``gt_transform @ src_to_input``.
        reversed: True when the step matched target onto source (DCP with ``cycle=True``, second
            call): its GT is then ``inverse(gt_transform) @ src_to_input``.
        iteration: index of the step within the forward pass.
        result: the full :class:`~imatcher_core.matcher.MatchResult` for the iMatcher, else None.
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

    @property
    def scores(self) -> Tensor:
        """:math:`(B, M, N)` the soft assignment S."""
        return self.log_scores.exp()

    @property
    def log_scores_with_dustbin(self) -> Tensor:
        """:math:`(B, M+1, N+1)` log-scores with the unassigned mass in a dustbin row/column.

        :func:`imatcher_core.losses.unassigned_log_scores` for every matcher, so that both sides
        of an A/B comparison are trained with the same loss on the same footing.
        """
        return unassigned_log_scores(self.log_scores, self.src_mask, self.tgt_mask)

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
    directions (:func:`imatcher_core.correspondences.ground_truth_matches`).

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
        record.src_xyz.detach(), record.tgt_xyz.detach(), gt.detach(), threshold, record.src_mask, record.tgt_mask
    )
    return gap_loss(record.log_scores_with_dustbin, gt0, gt1, margin, record.src_mask, record.tgt_mask)


@torch.no_grad()
def record_inlier_ratio(record: MatchRecord, gt_transform: Tensor, threshold: float) -> Tensor:
    """Share of the mutual top-1 pairs of a step whose GT residual is below ``threshold``.

    Args:
        record: the step. gt_transform: :math:`(B, 4, 4)` GT, user's source -> target.
        threshold: inlier radius.

    Returns:
        :math:`(B,)` inlier ratio (0 for an item without pairs).
    """
    keep = mutual_top1_mask(record.scores, record.src_mask, record.tgt_mask)
    moved = apply_transform(record.ground_truth(gt_transform), record.src_xyz)
    dist = exact_cdist(moved, record.tgt_xyz)
    good = (keep & (dist < threshold)).sum(dim=(1, 2)).to(dist.dtype)
    return good / keep.sum(dim=(1, 2)).clamp_min(1).to(dist.dtype)


@dataclass(frozen=True)
class AdapterPreset:
    """A training setup of the paper's table "Training parameters", for one adapter.

    ``matcher`` carries the iMatcher hyper-parameters (``input_dim`` is filled in by the adapter
    from the backbone); the rest is what the training runner reads.
    """

    name: str  # e.g. "tudl"
    matcher: IMatcherConfig  # d and k of the paper's table
    epochs: int  # paper: TUD-L DCP 20, TUD-L RPMNet 30
    batch_size: int  # paper: 16
    lr: float = 1e-4  # Adam learning rate (paper: Adam; 1e-4 as RPMNet)
    optimizer: str = "adam"
    weight_decay: float = 0.0
    loss: str = "gap"  # MDGAT gap loss (paper)
    gap_margin: float = 0.5  # MDGAT's gamma
    match_threshold: float = 0.05  # GT match radius for the gap loss (units of the data; adapter's choice)
    emb_dims: int = 512  # backbone width used by build_model
    train_iterations: int | None = None  # RPMNet: iterations in training (2), None for DCP
    eval_iterations: int | None = None  # RPMNet: iterations in evaluation (5), None for DCP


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
            correspondences.
    """

    def __init__(self, matcher: str, config: IMatcherConfig | None = None, binarize: bool = False) -> None:
        super().__init__()
        if matcher not in MATCHERS:
            raise ValueError(f"unknown matcher {matcher!r}; valid matchers: {list(MATCHERS)}")
        self.matcher = matcher
        self.binarize = bool(binarize)
        self.imatcher = IMatcher(config) if matcher == "imatcher" else None
        self.records: list[MatchRecord] = []
        self.gt_transform: Tensor | None = None

    def extra_repr(self) -> str:
        return f"matcher={self.matcher!r}, binarize={self.binarize}"

    def begin(self) -> None:
        """Forget the records of the previous forward pass."""
        self.records = []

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
            n_iters: Sinkhorn iterations. slack: Sinkhorn slack row/column.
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
        )
        self.records.append(record)
        return scores, record

    def solve(self, scores: Tensor, src_xyz: Tensor, tgt_xyz: Tensor) -> tuple[Tensor, Tensor]:
        """Pose from scores: soft correspondences, or mutual top-1 pairs in evaluation with ``binarize``.

        Args:
            scores: :math:`(B, M, N)`. src_xyz: :math:`(B, M, 3)`. tgt_xyz: :math:`(B, N, 3)`.

        Returns:
            ``(transform (B, 4, 4) src -> tgt, valid (B,) bool)``.
        """
        if self.use_binarized:
            transform, valid, _ = mutual_top1_procrustes(scores, src_xyz, tgt_xyz)
            return transform, valid
        return soft_procrustes(scores, src_xyz, tgt_xyz)


def find_layer(net: nn.Module, tag: str) -> MatchingLayer:
    """The :class:`MatchingLayer` an adapter called ``tag`` put on ``net``.

    Raises:
        ValueError: ``net`` is not patched by that adapter.
    """
    record = get_patch(net)
    if record is None or record.tag != tag:
        raise ValueError(f"the model is not patched by imatcher_{tag} (call imatcher_{tag}.patch(net) first)")
    return record.state["layer"]


def layer_records(layer: MatchingLayer) -> list[MatchRecord]:
    """The records of the last forward pass, or a ValueError when there was none."""
    if not layer.records:
        raise ValueError("no forward pass since the model was patched: run the model first")
    return layer.records


def iteration_weights(count: int, discount: float) -> list[float]:
    """RPMNet's loss weights ``discount ** (count - 1 - i)`` over ``count`` iterations."""
    return [math.pow(discount, count - 1 - i) for i in range(count)]


# ----------------------------------------------------------------------------------------------
# The adapter-independent part of every adapter's public API (``TAG`` is the adapter's name)


def unsupported_model(tag: str, net: object, why: str, flavors: Mapping[str, str], supported: str = "") -> TypeError:
    """The TypeError of adapter ``tag`` for a model it cannot patch, listing the supported flavours.

    The message reads ``imatcher_<tag> does not support <module>.<class>: <why>. Supported:
    <supported><flavour> (<description>); ...``.
    """
    listing = "; ".join(f"{k} ({v})" for k, v in flavors.items())
    return TypeError(
        f"imatcher_{tag} does not support {type(net).__module__}.{type(net).__qualname__}: {why}. "
        f"Supported: {supported}{listing}"
    )


def check_build_options(
    preset: str, presets: Mapping[str, AdapterPreset], overrides: Mapping[str, Any], valid: Sequence[str]
) -> None:
    """Validate an adapter's ``build_model(preset, **overrides)`` arguments.

    Raises:
        ValueError: ``preset`` is not a key of ``presets``. TypeError: an override not in ``valid``.
    """
    if preset not in presets:
        raise ValueError(f"unknown preset {preset!r}; valid presets: {sorted(presets)}")
    unknown = sorted(set(overrides) - set(valid))
    if unknown:
        raise TypeError(f"unknown build_model option(s) {unknown}; valid: {list(valid)}")


def _own_patch(net: nn.Module, tag: str, other_message: str) -> PatchRecord | None:
    """``net``'s patch record (None when unpatched); ValueError(``other_message``) if another adapter's.

    ``other_message`` is formatted with ``other`` (the patching adapter's tag) and ``tag``.
    """
    record = get_patch(net)
    if record is not None and record.tag != tag:
        raise ValueError(other_message.format(other=record.tag, tag=tag))
    return record


def begin_patch(net: nn.Module, tag: str, options: dict[str, Any]) -> bool:
    """Get ``net`` ready for adapter ``tag``'s ``patch(net, **options)``.

    Returns:
        False when ``net`` already has that very patch (nothing to do); True otherwise, after
        removing a previous patch of ``tag`` with other options.

    Raises:
        ValueError: ``net`` is patched by another adapter.
    """
    record = _own_patch(net, tag, "the model is already patched by imatcher_{other}: unpatch it first")
    if record is not None:
        if record.options == options:
            return False
        remove_patch(net)
    return True


def unpatch_model(net: nn.Module, tag: str) -> PatchRecord | None:
    """Remove adapter ``tag``'s patch from ``net`` (no-op when unpatched).

    Returns:
        The removed :class:`~imatcher_core.patching.PatchRecord` (for adapter-specific clean-up),
        or None when ``net`` was not patched.

    Raises:
        ValueError: ``net`` is patched by another adapter.
    """
    record = _own_patch(net, tag, "the model is patched by imatcher_{other}, not imatcher_{tag}")
    if record is not None:
        remove_patch(net)
    return record


@contextmanager
def patched_context(
    patch_fn: Callable[..., nn.Module],
    unpatch_fn: Callable[[nn.Module], nn.Module],
    tag: str,
    net: nn.Module,
    matcher: str,
    /,
    **kwargs: Any,
) -> Iterator[nn.Module]:
    """Adapter ``tag``'s ``patched()``: ``patch_fn(net, matcher, **kwargs)`` on entry, ``unpatch_fn(net)`` on exit.

    A model already patched by ``tag`` with the same options stays patched on exit; one patched
    by ``tag`` with other options is a ValueError.
    """
    was = is_patched_by(net, tag)
    before = dict(get_patch(net).options) if was else None  # type: ignore[union-attr]
    patch_fn(net, matcher, **kwargs)
    same = before is not None and before == get_patch(net).options  # type: ignore[union-attr]
    if was and not same:
        raise ValueError("the model is already patched with other options: unpatch it before using patched()")
    try:
        yield net
    finally:
        if not same:
            unpatch_fn(net)


def last_matches_of(net: nn.Module, tag: str) -> list[MatchRecord]:
    """The records of the last forward pass of a model patched by adapter ``tag`` (a new list).

    Raises:
        ValueError: not patched by ``tag``, or no forward pass yet.
    """
    return list(layer_records(find_layer(net, tag)))


def set_ground_truth_of(net: nn.Module, tag: str, gt_transform: Tensor | None) -> None:
    """Give the matching layer of adapter ``tag`` the (detached) GT of the next forward passes, or None."""
    find_layer(net, tag).gt_transform = None if gt_transform is None else gt_transform.detach()
