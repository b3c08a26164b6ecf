"""h1, the GCNN's EdgeConv on the descriptor-space kNN graph, fused: its kernels (paper Sec. 4.1, Eqs. (3)-(4)).

The optimised form of :func:`.reference.local_consistency`: the kNN graph (:class:`EdgeGraph`), the
first layer per point (:func:`first_layer_affine`), GroupNorm as affine maps from per-channel sums
(:func:`affine_from_sums`), the custom autograd reductions, and every edge map whole for autograd
and ``torch.compile`` (:func:`forward_full`). The streaming inference path is
:func:`.streaming.forward_streaming`; :func:`.fused.local_consistency` chooses between the two.
:mod:`.fused`'s docstring says what makes each piece fast; these functions are re-exported there.

No tensor is read on the host, except the fold check of the streaming path on CPU tensors
(:func:`scale_out_offset`: no device to synchronise there); padding is known from Python (a mask of
None: every point real).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..precision import exact_matmul
from .reference import EdgeConvWeights

__all__ = [
    "FUSED_ADD_RELU",
    "EdgeGraph",
    "add_relu",
    "affine_from_sums",
    "affine_relu",
    "batched_linear_channels_first",
    "channel_major_linear",
    "channel_moments",
    "edge_sum",
    "first_layer_affine",
    "forward_full",
    "gamma_sign",
    "is_channel_major",
    "knn_in_feature_space",
    "pool_and_project",
    "pool_with_moments",
    "scale_out_offset",
    "sum_of_squares",
]

#: Names that moved out of this module, and the module that has them now (still importable from here).
_MOVED = {"STREAM_COLUMNS": "streaming", "forward_streaming": "streaming", "local_consistency": "fused"}


def __getattr__(name: str) -> object:
    """The names in :data:`_MOVED`, from their new modules (imported on first use: no import cycle)."""
    if name in _MOVED:
        import importlib

        return getattr(importlib.import_module(f".{_MOVED[name]}", __package__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

# ----------------------------------------------------------------------------------------------
# Kernels


def affine_from_sums(
    s1: Tensor, s2: Tensor, count: Tensor, norm: nn.GroupNorm, bias: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """GroupNorm as a per-channel affine map, from per-channel sums over the valid edges.

    Args:
        s1: :math:`(B, C)` sum of ``x`` over the valid edges.
        s2: :math:`(B, C)` sum of ``x**2``.
        count: :math:`(B, 1)` number of valid edges.
        norm: the module holding ``num_groups``, ``eps``, ``weight`` and ``bias``.
        bias: :math:`(C,)` a bias that was *not* added to ``x`` (a linear layer's, folded here).

    Returns:
        ``scale``, ``shift``: :math:`(B, C)` such that ``GroupNorm(x + bias) = x * scale + shift``.
    """
    b, c = s1.shape
    g = norm.num_groups
    if bias is not None:  # sums of x + bias from sums of x
        s2 = s2 + 2 * bias * s1 + count * bias.square()
        s1 = s1 + count * bias
    n = (count * (c // g)).clamp_min(1.0)  # (B, 1)
    mean = s1.reshape(b, g, c // g).sum(-1) / n  # (B, G)
    var = (s2.reshape(b, g, c // g).sum(-1) / n - mean.square()).clamp_min(0.0)
    rstd = torch.rsqrt(var + norm.eps)
    scale = rstd.repeat_interleave(c // g, dim=1) * norm.weight  # (B, C)
    shift = norm.bias - mean.repeat_interleave(c // g, dim=1) * scale
    if bias is not None:
        shift = shift + bias * scale
    return scale, shift


class _ChannelMoments(torch.autograd.Function):
    """``y (B, C, E) -> (sum_e y, sum_e y**2)``, each ``(B, C)``; backward is one fused pass."""

    @staticmethod
    def forward(ctx: Any, y: Tensor) -> tuple[Tensor, Tensor]:
        ctx.save_for_backward(y)
        return y.sum(-1), torch.linalg.vector_norm(y, dim=-1).square()

    @staticmethod
    def backward(ctx: Any, grad_sum: Tensor, grad_sq: Tensor) -> Tensor:
        (y,) = ctx.saved_tensors
        return torch.addcmul(grad_sum.unsqueeze(-1), y, 2 * grad_sq.unsqueeze(-1))


def is_channel_major(y: Tensor) -> bool:
    """Whether a ``(B, C, ...)`` map is a view of ``(C, B, ...)`` memory (:func:`channel_major_linear`'s layout)."""
    return y.shape[0] > 1 and y.shape[1] > 1 and y.stride(0) < y.stride(1)


def channel_moments(y: Tensor) -> tuple[Tensor, Tensor]:
    """Per-channel sum and sum of squares of a channels-first edge map ``y (B, C, E)``: ``(B, C)`` each.

    Both reduce along the contiguous edge axis; the squares come from ``vector_norm`` (one fused
    pass, no squared copy of the map). A channel-major map is reduced in its storage order (a
    reduction over the transposed view is 2-3x slower) and its sums come back as ``(B, C)`` views.
    """
    if torch.is_grad_enabled() and y.requires_grad:
        return _ChannelMoments.apply(y)
    if is_channel_major(y):
        stored = y.transpose(0, 1)
        return stored.sum(-1).t(), torch.linalg.vector_norm(stored, dim=-1).square().t()
    return y.sum(-1), torch.linalg.vector_norm(y, dim=-1).square()


def edge_sum(y: Tensor) -> Tensor:
    """``y.sum(-1)`` of a ``(B, C, E)`` edge map, ``(B, C)``; a channel-major map reduced in its storage order."""
    return y.transpose(0, 1).sum(-1).t() if is_channel_major(y) else y.sum(-1)


def _max_candidates(y: Tensor, blocked: Tensor | None) -> Tensor:
    """``y (B, C, k, M)`` with the ``blocked (B, 1, k, M)`` edges at -inf (``y`` itself when None)."""
    return y if blocked is None else y.masked_fill(blocked, -math.inf)


def sum_of_squares(y: Tensor) -> Tensor:
    """``(y ** 2).sum((2, 3))`` for ``y (B, C, k, M)`` in one fused pass: ``(B, C)`` (channel-major: as stored)."""
    if is_channel_major(y):
        return torch.linalg.vector_norm(y.transpose(0, 1), dim=(2, 3)).square().t()
    return torch.linalg.vector_norm(y, dim=(2, 3)).square()


class _PoolWithMoments(torch.autograd.Function):
    """Per-channel sum of squares and max over the neighbours of an edge map, with a fused backward.

    ``y (B, C, k, M)``, ``blocked (B, 1, k, M)`` bool or ``None`` (edges left out of the max; they
    must be zero in ``y``) -> ``(sum of y**2 (B, C), max over k (B, C, M))``. The max has
    ``torch.amax``'s gradient (split evenly among ties); the backward writes the edge map's
    gradient in two passes instead of the five that autograd's composition needs.
    """

    @staticmethod
    def forward(ctx: Any, y: Tensor, blocked: Tensor | None) -> tuple[Tensor, Tensor]:
        peak = _max_candidates(y, blocked).amax(dim=2)  # the blocked copy is transient: not saved
        ctx.save_for_backward(y, blocked, peak)
        return sum_of_squares(y), peak

    @staticmethod
    def backward(ctx: Any, grad_sq: Tensor, grad_peak: Tensor) -> tuple[Tensor, None]:
        y, blocked, peak = ctx.saved_tensors
        hit = torch.eq(y, peak.unsqueeze(2))  # (B, C, k, M) bool, >= 1 hit per (channel, point)
        if blocked is not None:  # a blocked edge (0 in y) is no candidate, even where the max is 0
            hit &= ~blocked
        ties = hit.view(torch.uint8).sum(dim=2, dtype=torch.uint8 if y.shape[2] < 256 else torch.int32)
        grad = hit * (grad_peak / ties).unsqueeze(2)
        return grad.addcmul_(y, 2 * grad_sq[..., None, None]), None


def pool_with_moments(y: Tensor, blocked: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Sum of squares ``(B, C)`` of ``y (B, C, k, M)`` and its max over the k neighbours ``(B, C, M)``.

    ``blocked (B, 1, k, M)``: edges excluded from the max (padding); they must be zero in ``y``.
    """
    if torch.is_grad_enabled() and y.requires_grad:
        return _PoolWithMoments.apply(y, blocked)
    return sum_of_squares(y), _max_candidates(y, blocked).amax(dim=2)


FUSED_ADD_RELU = hasattr(torch.ops.aten, "_add_relu")


def add_relu(x: Tensor, other: Tensor, *, alpha: float = 1.0, out: Tensor) -> Tensor:
    """``ReLU(x + alpha * other)`` written into ``out`` (which may alias ``x`` or ``other``); no autograd.

    One pass on CPU with ATen's fused add-ReLU kernel (``aten::add_relu``, the one TorchScript's
    add + ReLU fusion emits); an add then an in-place ReLU elsewhere.
    """
    if out.device.type == "cpu" and FUSED_ADD_RELU and not torch.compiler.is_compiling():  # no fake kernel
        return torch.ops.aten._add_relu.out(x, other, alpha=alpha, out=out)
    return torch.add(x, other, alpha=alpha, out=out).relu_()


def affine_relu(x: Tensor, scale: Tensor, shift: Tensor) -> Tensor:
    """``ReLU(x * scale + shift)``; in place on ``x`` when no gradient is recorded (no new edge map).

    ``mul`` then an add + ReLU rather than ``addcmul``: with a ``scale`` broadcast along the
    contiguous axis, ``addcmul``'s CPU kernel is about 3x slower than the vectorised passes.
    """
    if torch.is_grad_enabled() or torch.compiler.is_compiling():  # compiled: inductor fuses the passes itself
        return (x * scale).add_(shift).relu_()
    return add_relu(x.mul_(scale), shift, out=x)


def batched_linear_channels_first(
    weight: Tensor, x: Tensor, out: Tensor | None = None, bias: Tensor | None = None
) -> Tensor:
    """``weight (C_out, C_in)`` or ``(B, C_out, C_in)`` applied to ``x (B, C_in, E)`` -> contiguous ``(B, C_out, E)``.

    One GEMM per item (with ``bias (C_out,)`` added in it when given). ``x`` may be a transposed
    view of a channels-last ``(B, E, C_in)`` map; the GEMM reads it as is. ``out``: an optional
    contiguous ``(B, C_out, E)`` tensor to write into (no autograd).
    """
    if weight.dim() == 2:
        weight = weight.expand(x.shape[0], -1, -1)
    if bias is not None:
        return torch.baddbmm(bias[:, None], weight, x, out=out)
    return torch.bmm(weight, x, out=out)


def channel_major_linear(weight: Tensor, x: Tensor, out: Tensor | None = None, bias: Tensor | None = None) -> Tensor:
    """:func:`batched_linear_channels_first` with a shared ``weight (C_out, C_in)``, as one GEMM over the batch.

    ``x`` is a ``(B, C_in, E)`` view of channel-major ``(C_in, B, E)`` memory, or of channels-last
    ``(B, E, C_in)`` rows (both read as one ``(C_in, B E)`` matrix); the result (and ``out``, when
    given) is a ``(B, C_out, E)`` view of channel-major ``(C_out, B, E)`` memory. One
    ``(C_out, C_in) x (C_in, B E)`` GEMM instead of B small ones: for many small items (GeoTransformer's
    patches, ``E`` = 64-768 edges each) h1's two edge GEMMs ran 6 % and 28 % faster on a 2-core CPU.
    """
    b, c_in, e = x.shape
    rows = x.transpose(0, 1).reshape(c_in, b * e)  # a view for both layouts above
    if out is None:  # also under autograd
        product = weight @ rows if bias is None else torch.addmm(bias[:, None], weight, rows)
        return product.view(-1, b, e).transpose(0, 1)
    target = out.transpose(0, 1).view(weight.shape[0], b * e)
    if bias is not None:
        torch.addmm(bias[:, None], weight, rows, out=target)
    else:
        torch.mm(weight, rows, out=target)
    return out


def scale_out_offset(scale: Tensor, shift: Tensor) -> Tensor | None:
    """``shift / scale`` where ``ReLU(x * scale + shift) = scale * ReLU(x + shift / scale)`` holds, else None.

    ``scale``, ``shift``: :math:`(B, C)`. The identity needs every ``scale > 0`` (and a finite
    quotient). It lets an affine + ReLU pass run as an add + ReLU (a multiply broadcast along the
    contiguous axis is the slowest CPU pass of the three) with ``scale`` absorbed by the weight
    columns of the linear layer that follows. It reads the verdict on the host: used for CPU
    tensors only (no device synchronisation there), never while ``torch.compile`` traces.
    """
    if not bool((scale > 0).all()):
        return None
    offset = shift / scale
    return offset if bool(torch.isfinite(offset).all()) else None


def knn_in_feature_space(feats: Tensor, mask: Tensor | None, k: int) -> tuple[Tensor, Tensor]:
    """The k nearest neighbours of each point in descriptor space, excluding itself and padding.

    Ranks ``2 <g_i, g_j> - ||g_j||^2`` (largest first) with ``g = f - mean(f)`` (mean over the
    real points): minus the squared distance plus the row constant ``||g_i||^2``, in one fused
    GEMM; the ranking of every row is unchanged (``topk`` of the largest values is the faster CPU
    kernel). Centring first keeps the expansion from cancelling when the descriptors share a large
    common component (all-positive post-ReLU features, or bfloat16 GEMMs under
    ``torch.set_float32_matmul_precision("medium")``).

    Args:
        feats: :math:`(B, M, d)`.
        mask: :math:`(B, M)` bool, or None (every point real; no masking pass).
        k: neighbours per point.

    Returns:
        ``idx (B, M, k)`` long and ``valid (B, M, k)`` bool (False where a cloud has fewer than
        ``k + 1`` real points, or for padded query points).
    """
    with torch.no_grad():
        if mask is None:
            centre = feats.sum(1, keepdim=True) / feats.new_full((feats.shape[0], 1, 1), feats.shape[1])
        else:
            weight = mask.to(feats.dtype)[..., None]  # (B, M, 1)
            centre = (feats * weight).sum(1, keepdim=True) / weight.sum(1, keepdim=True).clamp_min(1.0)
        feats = feats - centre  # (B, M, d); padded rows are masked out below
        sq = feats.square().sum(-1)  # (B, M)
        closeness = torch.baddbmm(sq.neg()[:, None, :], feats, feats.transpose(1, 2), alpha=2.0)  # (B, M, M)
        closeness.diagonal(dim1=1, dim2=2).fill_(-math.inf)
        if mask is not None:
            closeness.masked_fill_(~mask[:, None, :], -math.inf)
        best, idx = closeness.topk(k, dim=-1)
        valid = torch.isfinite(best)
        if mask is not None:
            valid &= mask[:, :, None]
    return idx, valid



@dataclass
class EdgeGraph:
    """The descriptor-space kNN graph of one batch, edges ordered neighbour-major.

    Edge ``e = r M + i`` joins point ``i`` to its r-th neighbour ``idx[:, r, i]``.
    """

    idx: Tensor  # (B, k, M) long
    valid: Tensor  # (B, k, M) bool, False for padded edges
    weight: Tensor  # (B, k, M) float, valid as 0/1
    count: Tensor  # (B, 1) number of real edges
    all_valid: bool  # no padded point (mask None, as Python knows: no host read); skips every mask
    bags: Tensor  # (B M, k) long: the neighbours of each point as rows of the flattened (B M, C) map
    bag_weight: Tensor | None  # (B M, k) float: ``weight`` point-major, None when all_valid
    rows: Tensor  # (B, k, M) long: ``idx`` as rows of the flattened (B M, C) map (``bags`` neighbour-major)
    # (B, k, M) bool: the padded edges of points that have a real one (those the max over the
    # neighbours must skip), None when all_valid. A point without any real edge (a padded
    # point) pools to 0 whatever its edges hold.
    max_blocked: Tensor | None = None
    lonely: Tensor | None = None  # (B, 1, M) bool: points without any real edge, None when all_valid

    @classmethod
    def build(cls, feats: Tensor, mask: Tensor | None, k: int) -> EdgeGraph:
        """The graph of ``feats (B, M, d)``, ``mask (B, M)`` (:func:`knn_in_feature_space`), in every layout used.

        ``mask`` None (every point real, ``k < M``) gives the unpadded graph; a mask, even an all-True
        one, the masked form (the same function; never decided by reading the mask).
        """
        if mask is None and k >= feats.shape[1]:
            raise ValueError(f"k={k} must be smaller than the number of points M={feats.shape[1]}")
        idx, valid = knn_in_feature_space(feats, mask, k)  # (B, M, k), point-major
        b, m, _ = idx.shape
        all_valid = mask is None
        offsets = torch.arange(b, device=idx.device)[:, None, None] * m if b > 1 else 0
        bags = (idx + offsets).reshape(b * m, k)
        bag_weight = None if all_valid else valid.to(feats.dtype).reshape(b * m, k)
        rows = bags.view(b, m, k).transpose(1, 2).contiguous()
        idx, valid = idx.transpose(1, 2).contiguous(), valid.transpose(1, 2).contiguous()
        weight = valid.to(feats.dtype)
        max_blocked = lonely = None
        if not all_valid:
            has_edge = valid.any(dim=1, keepdim=True)  # (B, 1, M)
            lonely = ~has_edge
            max_blocked = ~valid & has_edge
        return cls(idx, valid, weight, weight.sum((1, 2))[:, None], all_valid, bags, bag_weight, rows, max_blocked,
                   lonely)  # fmt: skip

    def neighbour_sum(self, rows: Tensor) -> Tensor:
        """``rows (B, M, C)`` channels-last -> ``(B, M, C)``: the sum over the real neighbours of each point.

        One ``embedding_bag`` over the rows (no ``(B, k, M, C)`` gather).
        """
        b, m, c = rows.shape
        summed = F.embedding_bag(self.bags, rows.reshape(b * m, c), mode="sum", per_sample_weights=self.bag_weight)
        return summed.view(b, m, c)

    def rank_chunks(self, columns: int) -> list[slice]:
        """Consecutive neighbour ranks in chunks of about ``columns`` edges per batch item."""
        b, k, m = self.idx.shape
        step = max(1, min(k, columns // (b * m)))
        return [slice(r, min(r + step, k)) for r in range(0, k, step)]

    def gather_rows(self, table: Tensor, ranks: slice = slice(None), out: Tensor | None = None) -> Tensor:
        """Rows of a channels-last ``table (B M, C)`` at the neighbours of ``ranks``: ``(B, r, M, C)``.

        One ``index_select`` of whole rows (several times faster than a channels-first ``gather``;
        ``table`` must be contiguous, a strided one takes a slow path). ``out``: an optional
        contiguous ``(B r M, C)`` tensor to write into (no autograd).
        """
        b, _, m = self.idx.shape
        picked = torch.index_select(table, 0, self.rows[:, ranks].reshape(-1), out=out)
        return picked.view(b, -1, m, table.shape[1])


# ----------------------------------------------------------------------------------------------
# The edge layers (h1) and the pooled projection


def first_layer_affine(
    block: EdgeConvWeights, graph: EdgeGraph, centre: Tensor, neighbour: Tensor
) -> tuple[Tensor, Tensor]:
    """Layer 1 on edge ``(i, j)`` as ``ReLU(point_shift_i - table_j)``, both channels-last (k times fewer FLOPs).

    ``W [f_i, f_i - f_j] + b = (W_a + W_b) f_i - W_b f_j + b``: ``centre`` (``A = (W_a + W_b) f``)
    and ``neighbour`` (``B = W_b f``), :math:`(B, M, d)`. GroupNorm statistics of ``e_ij = A_i - B_j``
    from per-point sums: ``sum e = sum_i deg_i A_i - sum_j indeg_j B_j`` and ``sum e^2 = sum_i
    deg_i A_i^2 - 2 sum_i A_i nbr_sum_i + sum_j indeg_j B_j^2``, with ``nbr_sum_i = sum_{j in N(i)}
    B_j`` (real edges only); ``GroupNorm(e + b) = scale e + shift = point_shift_i - table_j``.

    Returns:
        ``table (B M, d)`` contiguous, the rows ``scale * B_j``; ``point_shift (B, M, d)``,
        ``scale * A_i + shift``.
    """
    b, m, d = centre.shape
    degree = graph.weight.sum(dim=1)[..., None]  # (B, M, 1) real neighbours of each point
    in_degree = torch.zeros(b, m, dtype=centre.dtype, device=centre.device)
    in_degree.scatter_add_(1, graph.idx.reshape(b, -1), graph.weight.reshape(b, -1))  # times used
    in_degree = in_degree[..., None]  # (B, M, 1)
    s1 = (degree * centre).sum(1) - (in_degree * neighbour).sum(1)  # (B, d)
    s2 = (
        (degree * centre.square()).sum(1)
        - 2 * (centre * graph.neighbour_sum(neighbour)).sum(1)
        + (in_degree * neighbour.square()).sum(1)
    )
    scale, shift = affine_from_sums(s1, s2, graph.count, block.norm1, block.edge1.bias)
    table = (neighbour * scale[:, None]).view(b * m, d)
    return table, centre * scale[:, None] + shift[:, None]


def gamma_sign(norm: nn.GroupNorm) -> Tensor:
    """``(C,)`` the sign of GroupNorm's gamma, 0 counted as +1: folded into the preceding weight rows, ``|s| >= 0``."""
    return torch.where(norm.weight < 0, -1.0, 1.0).to(norm.weight.dtype)


def pool_and_project(block: EdgeConvWeights, graph: EdgeGraph, y_max: Tensor, sum_x: Tensor, sum_sq: Tensor) -> Tensor:
    """GroupNorm + ReLU of layer 3 on the pooled map (k times less work), then ``Linear(2d, d)``: ``(B, M, d)``.

    Args:
        block: the h1 parameters.
        graph: the kNN graph.
        y_max: :math:`(B, 2d, M)` max over the real neighbours of ``sign * W3 x``.
        sum_x: :math:`(B, d)` sum of layer 3's input over the real edges.
        sum_sq: :math:`(B, 2d)` sum of ``(W3 x)**2`` over the real edges.

    A channel-major ``y_max`` (:func:`.streaming.forward_streaming`'s layout for many small items) is projected
    by one GEMM over the batch.

    Returns:
        :math:`(B, M, d)`, a view of channels-first ``(B, d, M)`` (channel-major: ``(d, B, M)``) memory.
    """
    # (B, 2d) sum of W3 x. Exact whatever the float32 matmul setting: GroupNorm's variance is
    # E[y^2] - E[y]^2, and a bfloat16-rounded E[y] would cancel into it.
    s1 = exact_matmul(sum_x, block.edge3.weight.t())
    scale, shift = affine_from_sums(s1, sum_sq, graph.count, block.norm3, block.edge3.bias)
    lonely = graph.lonely  # (B, 1, M) a point without any real neighbour, None when all_valid
    in_place = not torch.is_grad_enabled()  # y_max is the caller's scratch then
    if lonely is not None:
        y_max = y_max.masked_fill_(lonely, 0.0) if in_place else y_max.masked_fill(lonely, 0.0)
    pooled = affine_relu(y_max, scale.abs()[..., None], shift[..., None])  # (B, 2d, M), in place without autograd
    if lonely is not None:
        pooled = pooled.masked_fill_(lonely, 0.0) if in_place else pooled.masked_fill(lonely, 0.0)
    # Channels-first GEMM (B, d, M), returned as a (B, M, d) view: a linear layer on the
    # transposed pooled map would first copy it to channels-last.
    linear = channel_major_linear if is_channel_major(pooled) else batched_linear_channels_first
    return linear(block.out.weight, pooled, bias=block.out.bias).transpose(1, 2)


def forward_full(block: EdgeConvWeights, graph: EdgeGraph, table: Tensor, point_shift: Tensor) -> Tensor:
    """Every edge map whole, for autograd: layer 1 ``(B, k, M, d)``, layer 2 ``(B, d, E)``, layer 3 ``(B, 2d, E)``.

    ``table (B M, d)``, ``point_shift (B, M, d)``: layer 1, from :func:`first_layer_affine`.
    """
    b, m, d = point_shift.shape
    k = graph.idx.shape[1]
    x = (point_shift[:, None] - graph.gather_rows(table)).relu()  # (B, k, M, d) layer 1, channels-last
    if not graph.all_valid:
        x = x * graph.weight[..., None]

    y = batched_linear_channels_first(block.edge2.weight, x.view(b, k * m, d).transpose(1, 2))  # (B, d, E)
    scale, shift = affine_from_sums(*channel_moments(y), graph.count, block.norm2, block.edge2.bias)
    x = affine_relu(y, scale[..., None], shift[..., None])
    if not graph.all_valid:
        x = x * graph.weight.reshape(b, 1, k * m)

    weight3 = block.edge3.weight * gamma_sign(block.norm3)[:, None]
    y_signed = batched_linear_channels_first(weight3, x).view(b, -1, k, m)  # (B, 2d, k, M)
    # padded edges of real points (zero in y); a padded point's own edges pool to 0 in pool_and_project anyway
    blocked = None if graph.max_blocked is None else graph.max_blocked[:, None]
    sum_sq, y_max = pool_with_moments(y_signed, blocked)
    return pool_and_project(block, graph, y_max, x.sum(-1), sum_sq)
