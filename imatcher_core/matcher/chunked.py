"""Chunked evaluation of :class:`~imatcher_core.IMatcher`: a batch in slices, normalised as one batch.

:func:`forward_chunked` (:meth:`IMatcher.forward_chunked`) runs the matcher over slices of a batch
(GeoTransformer's patch chunks). In training, h2's BatchNorm (Eq. (15)) couples the samples of a
batch, so steps 1-3 (:meth:`IMatcher.prepare`) run per slice, h2 once over the alphas of every
slice (one set of statistics and one running update, whatever the slicing), and steps 4-5
(:meth:`IMatcher.finish`) per slice again, keeping only per-point tensors in between. Otherwise
the samples are independent and each slice is one :meth:`IMatcher.forward`.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from typing import Any

import torch
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from .._checks import check
from ..precision import autocast_enabled
from .results import MatchResult, MatchState
from .validation import lift_half, validate_inputs

__all__ = ["forward_chunked"]


def _part(t: Tensor | None, sl: slice) -> Tensor | None:
    """``t[sl]``, or None for a missing input."""
    return None if t is None else t[sl]


def forward_chunked(
    matcher: nn.Module,
    src_xyz: Tensor,
    tgt_xyz: Tensor,
    src_feats: Tensor,
    tgt_feats: Tensor,
    *,
    src_mask: Tensor | None = None,
    tgt_mask: Tensor | None = None,
    gt_transform: Tensor | None = None,
    chunk_size: int,
    reduce: Callable[[MatchResult, slice], Any] | None = None,
    recompute: bool = False,
) -> list[Any]:
    """:meth:`IMatcher.forward_chunked`: ``matcher`` over slices of ``chunk_size`` samples of the batch, as one batch.

    With batch statistics (:attr:`IMatcher.batch_statistics`, training), h2 runs once over the alphas of
    every slice: its BatchNorm takes one set of statistics over all real points of the batch and
    updates its running statistics once, whatever ``chunk_size``; steps 1-3 and 4-5 run per slice
    (:meth:`IMatcher.prepare`, :meth:`IMatcher.finish`), keeping only per-point tensors between them. Otherwise
    each slice is an independent :meth:`IMatcher.forward`.

    Args:
        matcher: the :class:`~imatcher_core.IMatcher` (typed as a module: this module is a part of it).
        src_xyz: :math:`(B, M, 3)`.
        tgt_xyz: :math:`(B, N, 3)`.
        src_feats: :math:`(B, M, D)`.
        tgt_feats: :math:`(B, N, D)`.
        src_mask: :math:`(B, M)` bool or None.
        tgt_mask: :math:`(B, N)` bool or None.
        gt_transform: :math:`(B, 4, 4)` or None.
        chunk_size: samples per slice (>= 1).
        reduce: ``reduce(result, batch_slice)`` applied to each slice's :class:`MatchResult` as
            soon as it is computed (so that only what it returns is kept); default: the result.
        recompute: with autograd and batch statistics, keep none of steps 1-3's activations (the
            GCNN's ``k``-times-larger edge maps) for the backward: each slice's :meth:`IMatcher.prepare`
            runs under ``torch.utils.checkpoint`` and is recomputed, one slice at a time, in the
            backward. Training memory then grows with one slice's edge maps instead of every
            slice's, for one more forward of steps 1-3; the same outputs and gradients. A single
            slice is not recomputed (nothing to gain).

    Returns:
        One entry per slice, in batch order.
    """
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1:
        raise ValueError(f"chunk_size must be a positive int, got {chunk_size!r}")
    check(isinstance(src_xyz, Tensor) and src_xyz.dim() >= 1, "src_xyz must be a (B, M, 3) tensor")
    slices = [slice(start, start + chunk_size) for start in range(0, src_xyz.shape[0], chunk_size)]
    if not slices:  # an empty batch has no slices
        return []
    reduce = reduce or (lambda result, _: result)
    inputs = (src_xyz, tgt_xyz, src_feats, tgt_feats, src_mask, tgt_mask, gt_transform)
    if not matcher.batch_statistics:  # the samples are independent: one forward per slice
        return [reduce(_forward(matcher, *(_part(t, sl) for t in inputs)), sl) for sl in slices]
    return _pooled(matcher, slices, inputs, reduce, recompute)


def _forward(
    matcher: nn.Module, src_xyz: Tensor, tgt_xyz: Tensor, src_feats: Tensor, tgt_feats: Tensor,
    src_mask: Tensor | None, tgt_mask: Tensor | None, gt_transform: Tensor | None,
) -> MatchResult:
    """One slice as an independent :meth:`IMatcher.forward` (its hooks included)."""
    return matcher(src_xyz, tgt_xyz, src_feats, tgt_feats, src_mask=src_mask, tgt_mask=tgt_mask,
                   gt_transform=gt_transform)  # fmt: skip


def _pooled(
    matcher: nn.Module, slices: list[slice], inputs: tuple[Tensor | None, ...],
    reduce: Callable[[MatchResult, slice], Any], recompute: bool,
) -> list[Any]:
    """The slices with batch statistics: checked once, steps 1-3 per slice, h2 once, steps 4-5 per slice."""
    src_xyz = inputs[0]
    device_type = src_xyz.device.type
    no_autocast = autocast_enabled(device_type)  # as forward: step out of autocast, lift half inputs
    if no_autocast:
        dtype = next(matcher.parameters()).dtype
        inputs = (*(lift_half(t, dtype) for t in inputs[:4]), inputs[4], inputs[5], lift_half(inputs[6], dtype))

    def outside_autocast() -> contextlib.AbstractContextManager[Any]:
        return torch.autocast(device_type, enabled=False) if no_autocast else contextlib.nullcontext()

    with outside_autocast():
        src_mask, tgt_mask, gt_transform = validate_inputs(matcher, *inputs)
        inputs = (*inputs[:4], src_mask, tgt_mask, gt_transform)
        states, v_parts = _prepare_and_encode(matcher, slices, inputs, recompute)
    return list(_finish(matcher, slices, states, v_parts, reduce, outside_autocast))


def _prepare_and_encode(
    matcher: nn.Module, slices: list[slice], inputs: tuple[Tensor | None, ...], recompute: bool
) -> tuple[list[MatchState], list[Tensor | None]]:
    """Steps 1-3 per slice, then h2 (Eq. (15)) once over every slice's alpha: the states and each slice's ``v_hat``."""
    keep = len(slices) == 1
    checkpointed = recompute and torch.is_grad_enabled() and len(slices) > 1  # one slice: nothing to gain

    def prepare(*args: Any, keep_scores: bool) -> MatchState:
        if checkpointed:  # nothing saved for the backward: recomputed there, one slice at a time
            return checkpoint(matcher.prepare, *args, keep_scores=keep_scores, use_reentrant=False)
        return matcher.prepare(*args, keep_scores=keep_scores)

    states = [prepare(*(_part(t, sl) for t in inputs), keep_scores=keep) for sl in slices]
    alpha, mask = zip(*(state.consistency_input() for state in states), strict=True)
    both_mask = None if mask[0] is None else torch.cat(mask)  # the same for every slice: None or a tensor
    v_hat = matcher.encode_compatibility(torch.cat(alpha), both_mask)  # one BatchNorm call per layer
    if v_hat is None:
        return states, [None] * len(states)
    return states, list(v_hat.split([state.src_alpha.shape[0] for state in states]))


def _finish(
    matcher: nn.Module, slices: list[slice], states: list[MatchState], v_parts: list[Tensor | None],
    reduce: Callable[[MatchResult, slice], Any], outside_autocast: Callable[[], contextlib.AbstractContextManager[Any]],
) -> Iterator[Any]:
    """Steps 4-5 per slice, each result reduced at once and its state dropped (only what ``reduce`` returns is kept)."""
    for i, sl in enumerate(slices):
        with outside_autocast():
            result = matcher.finish(states[i], v_parts[i])
        yield reduce(result, sl)
        states[i] = None  # type: ignore[call-overload]
        del result
