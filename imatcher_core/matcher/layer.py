"""The iMatcher layer: local-to-global geometric-consistency matching (paper, section "Proposed Method").

Read bottom-up: small helpers (masked normalisation, kNN, pairwise distances), the pure score
function :func:`log_dual_softmax_assignment`, the three blocks (:class:`LocalConsistency` = GCNN,
:class:`SpatialCompatibility` = FOSC + h2, :class:`MatchabilityHead` = h3), then :class:`IMatcher`.

Shapes: ``B`` batch, ``M`` source points, ``N`` target points, ``D`` input feature width, ``d`` the
matcher width (``IMatcherConfig.feature_dim``), ``k`` graph neighbours.

Choices where the paper is silent (each one is also documented where it is made):

* Input projection: ``Linear(D, d)`` when ``D != d`` (or when the GCNN is ablated), identity otherwise.
* kNN graph: neighbours in descriptor space exclude the point itself; padded points never enter.
* GroupNorm in h1 normalises over all valid (point, neighbour) edges of one cloud and the channels
  of a group (PyTorch's GroupNorm over a ``(C, M, k)`` map, restricted to real points); 8 groups.
* Initial scores ``S_hat = <h_i, h_j> / sqrt(d)`` (the DCP/GeoTransformer scaling).
* Guided Procrustes: soft targets ``y_bar_i = sum_j P_ij y_j / sum_j P_ij`` with ``P`` the dual
  softmax of ``S_hat``, weights ``w_i = sum_j P_ij`` (high for confident, mutual rows).
* ``sigma = exp(log_sigma)``, learned, initialised to ``sigma_init``.
* BatchNorm in h2 pools the valid points of both clouds (one set of statistics per forward).
* h3 has ReLU between its four layers and no normalisation (the paper names none).
* Ablations: without bilateral matching, the paired feature ``h^{X<-Y}`` is replaced by a linear
  map of the point's own descriptor (LightGlue-style matchability); without global consistency,
  ``v_hat`` is dropped from h3's input. The switches reproduce the paper's rows (a)-(e).

How it is computed (the same function as the plain definition; ``tests/test_matcher.py`` checks
each against a naive EdgeConv / softmax): h1's first layer runs per point and is gathered; its
GroupNorm statistics come from per-point sums; biases fold into the normalisations; the last layer
is pooled before it is normalised; edges are neighbour-major, layer 1's rows channels-last (one
``index_select`` per chunk) and the later maps channels-first; inference streams the edges a few
neighbour ranks at a time. The bilateral projection and h3's first layer compose into one linear
map. The M x N stages share one pair of dual-softmax normalisers and compute distances as single
GEMMs; no ``M x N x d`` tensor is ever built.

Float32 matmul precision: the learned products (h1's edge GEMMs, the descriptor kNN, ``S_hat``, the
linear layers) follow ``torch.set_float32_matmul_precision``, so ``"medium"`` runs them in bfloat16
on AMX CPUs (TF32 on CUDA with ``"high"``). The geometry (3D distances and nearest neighbours,
the Procrustes sums, FOSC) and the GroupNorm statistics always use full float32 products
(:mod:`imatcher_core.precision`).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, fields
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .._checks import check, check_finite, check_mask, check_points, check_same_device_dtype, check_shape
from ..assignment import (
    MASKED_LOG_SCORE,
    dual_softmax_normalisers,
    log_dual_softmax,
    log_dual_softmax_assignment,
    pair_mask_or_none,
    unassigned_log_scores,
)
from ..geometry import apply_transform, procrustes_unchecked
from ..precision import autocast_enabled, exact_matmul
from .config import ABLATIONS, PRESETS, IMatcherConfig

__all__ = [
    "ABLATIONS",
    "MASKED_LOG_SCORE",
    "PRESETS",
    "IMatcher",
    "IMatcherConfig",
    "MatchResult",
    "log_dual_softmax_assignment",
    "spatial_consistency",
]

@dataclass
class MatchResult:
    """Everything :class:`IMatcher` computes; the same fields on every path (ablations included).

    Padded rows/columns hold ``MASKED_LOG_SCORE`` in the log fields and 0 in the others.
    """

    scores: Tensor  # (B, M, N) final S in [0, 1] (Eq. imatcher_eq_softmax)
    log_scores: Tensor  # (B, M, N) log S, computed in the log domain
    initial_scores: Tensor  # (B, M, N) S_hat, the GCNN inner products (Eq. intermediate matrix)
    src_matchability: Tensor  # (B, M) tau^X (Eq. imatcher_eq_tau)
    tgt_matchability: Tensor  # (B, N) tau^Y
    src_consistency: Tensor  # (B, M) alpha^X (Eq. imatcher_alpha_mean)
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
        return {f.name: getattr(self, f.name) for f in fields(self)}


# ----------------------------------------------------------------------------------------------
# Helpers


def _affine_from_sums(
    s1: Tensor, s2: Tensor, count: Tensor, norm: nn.GroupNorm, bias: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """GroupNorm as a per-channel affine map, from per-channel sums over the valid edges.

    Args:
        s1: :math:`(B, C)` sum of ``x`` over the valid edges. s2: :math:`(B, C)` sum of ``x**2``.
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


def _channel_moments(y: Tensor) -> tuple[Tensor, Tensor]:
    """Per-channel sum and sum of squares of a channels-first edge map ``y (B, C, E)``: ``(B, C)`` each.

    Both reduce along the contiguous edge axis; the squares come from ``vector_norm`` (one fused
    pass, no squared copy of the map).
    """
    if torch.is_grad_enabled() and y.requires_grad:
        return _ChannelMoments.apply(y)
    return y.sum(-1), torch.linalg.vector_norm(y, dim=-1).square()


def _max_candidates(y: Tensor, blocked: Tensor | None) -> Tensor:
    """``y (B, C, k, M)`` with the ``blocked (B, 1, k, M)`` edges at -inf (``y`` itself when None)."""
    return y if blocked is None else y.masked_fill(blocked, -math.inf)


def _sum_of_squares(y: Tensor) -> Tensor:
    """``(y ** 2).sum((2, 3))`` for ``y (B, C, k, M)`` in one fused pass: ``(B, C)``."""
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
        candidates = _max_candidates(y, blocked)
        peak = candidates.amax(dim=2)
        ctx.save_for_backward(y, candidates, peak)
        return _sum_of_squares(y), peak

    @staticmethod
    def backward(ctx: Any, grad_sq: Tensor, grad_peak: Tensor) -> tuple[Tensor, None]:
        y, candidates, peak = ctx.saved_tensors
        hit = torch.eq(candidates, peak.unsqueeze(2))  # (B, C, k, M) bool, >= 1 hit per (channel, point)
        ties = hit.view(torch.uint8).sum(dim=2, dtype=torch.uint8 if y.shape[2] < 256 else torch.int32)
        grad = hit * (grad_peak / ties).unsqueeze(2)
        return grad.addcmul_(y, 2 * grad_sq[..., None, None]), None


def _pool_with_moments(y: Tensor, blocked: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Sum of squares ``(B, C)`` of ``y (B, C, k, M)`` and its max over the k neighbours ``(B, C, M)``.

    ``blocked (B, 1, k, M)``: edges excluded from the max (padding); they must be zero in ``y``.
    """
    if torch.is_grad_enabled() and y.requires_grad:
        return _PoolWithMoments.apply(y, blocked)
    return _sum_of_squares(y), _max_candidates(y, blocked).amax(dim=2)


_FUSED_ADD_RELU = hasattr(torch.ops.aten, "_add_relu")


def _add_relu(x: Tensor, other: Tensor, *, alpha: float = 1.0, out: Tensor) -> Tensor:
    """``ReLU(x + alpha * other)`` written into ``out`` (which may alias ``x`` or ``other``); no autograd.

    One pass on CPU with ATen's fused add-ReLU kernel (``aten::_add_relu``, the one TorchScript's
    add + ReLU fusion emits); an add then an in-place ReLU elsewhere.
    """
    if out.device.type == "cpu" and _FUSED_ADD_RELU:
        return torch.ops.aten._add_relu.out(x, other, alpha=alpha, out=out)
    return torch.add(x, other, alpha=alpha, out=out).relu_()


def _affine_relu(x: Tensor, scale: Tensor, shift: Tensor) -> Tensor:
    """``ReLU(x * scale + shift)``; in place on ``x`` when no gradient is recorded (no new edge map).

    ``mul`` then an add + ReLU rather than ``addcmul``: with a ``scale`` broadcast along the
    contiguous axis, ``addcmul``'s CPU kernel is about 3x slower than the vectorised passes.
    """
    if torch.is_grad_enabled():
        return (x * scale).add_(shift).relu_()
    return _add_relu(x.mul_(scale), shift, out=x)


def _batched_linear_channels_first(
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


def _scale_out_offset(scale: Tensor, shift: Tensor) -> Tensor | None:
    """``shift / scale`` where ``ReLU(x * scale + shift) = scale * ReLU(x + shift / scale)`` holds, else None.

    ``scale``, ``shift``: :math:`(B, C)`. The identity needs every ``scale > 0`` (and a finite
    quotient). It lets an affine + ReLU pass run as an add + ReLU (a multiply broadcast along the
    contiguous axis is the slowest CPU pass of the three) with ``scale`` absorbed by the weight
    columns of the linear layer that follows.
    """
    if not bool((scale > 0).all()):
        return None
    offset = shift / scale
    return offset if bool(torch.isfinite(offset).all()) else None


def _knn_in_feature_space(feats: Tensor, mask: Tensor, k: int) -> tuple[Tensor, Tensor]:
    """k nearest neighbours of each point in descriptor space, excluding itself and padding.

    Ranks ``2 <g_i, g_j> - ||g_j||^2`` (largest first) with ``g = f - mean(f)`` (mean over the
    real points): minus the squared distance plus the row constant ``||g_i||^2``, in one fused
    GEMM; the ranking of every row is unchanged (``topk`` of the largest values is the faster CPU
    kernel). Centring first keeps the expansion from cancelling when the descriptors share a large
    common component (all-positive post-ReLU features, or bfloat16 GEMMs under
    ``torch.set_float32_matmul_precision("medium")``).

    Args:
        feats: :math:`(B, M, d)`; mask: :math:`(B, M)` bool.

    Returns:
        ``idx (B, M, k)`` long and ``valid (B, M, k)`` bool (False where a cloud has fewer than
        ``k + 1`` real points, or for padded query points).
    """
    with torch.no_grad():
        weight = mask.to(feats.dtype)[..., None]  # (B, M, 1)
        centre = (feats * weight).sum(1, keepdim=True) / weight.sum(1, keepdim=True).clamp_min(1.0)
        feats = feats - centre  # (B, M, d); padded rows are masked out below
        sq = feats.square().sum(-1)  # (B, M)
        closeness = torch.baddbmm(sq.neg()[:, None, :], feats, feats.transpose(1, 2), alpha=2.0)  # (B, M, M)
        closeness.diagonal(dim1=1, dim2=2).fill_(-math.inf)
        if not bool(mask.all()):
            closeness.masked_fill_(~mask[:, None, :], -math.inf)
        best, idx = closeness.topk(k, dim=-1)
        valid = torch.isfinite(best) & mask[:, :, None]
    return idx, valid


def _gather_rows(x: Tensor, idx: Tensor) -> Tensor:
    """``x (B, N, C)``, ``idx (B, ...)`` long -> ``(B, ..., C)`` with ``out[b, ...] = x[b, idx[b, ...]]``.

    One ``index_select`` of whole rows (it reads one index per row, where ``gather`` would read
    one per element).
    """
    b, n, c = x.shape
    flat = idx.reshape(b, -1)
    if b > 1:
        flat = flat + torch.arange(b, device=idx.device)[:, None] * n
    out = x.reshape(b * n, c).index_select(0, flat.reshape(-1))
    return out.reshape(*idx.shape, c)


def _squared_distance(a: Tensor, b: Tensor) -> Tensor:
    """``||a_i - b_j||^2`` as one GEMM: ``(B, M, 3) x (B, N, 3) -> (B, M, N)``.

    ``[a, |a|^2, 1] . [-2 b, 1, |b|^2]``; the result can be slightly negative from rounding.
    """
    one_a = a.new_ones((*a.shape[:-1], 1))
    one_b = b.new_ones((*b.shape[:-1], 1))
    a_aug = torch.cat([a, a.square().sum(-1, keepdim=True), one_a], dim=-1)  # (B, M, 5)
    b_aug = torch.cat([-2 * b, one_b, b.square().sum(-1, keepdim=True)], dim=-1)  # (B, N, 5)
    return exact_matmul(a_aug, b_aug.transpose(1, 2))  # geometry: never TF32/bfloat16


def _pairwise_distance(a: Tensor, b: Tensor) -> Tensor:
    """Euclidean distances ``(B, M, 3) x (B, N, 3) -> (B, M, N)`` with finite gradients at 0.

    Squared distances below the dtype's epsilon are clamped (zero gradient there), then rooted;
    in place when no gradient is recorded.
    """
    d2 = _squared_distance(a, b)
    tiny = torch.finfo(a.dtype).eps
    if torch.is_grad_enabled():
        return d2.clamp_min(tiny).sqrt()
    return d2.clamp_min_(tiny).sqrt_()


def _mutual_nearest(a: Tensor, b: Tensor, a_mask: Tensor, b_mask: Tensor) -> tuple[Tensor, Tensor]:
    """Nearest neighbour in 3D both ways: ``a (B, M, 3)``, ``b (B, N, 3)`` -> ``(B, M)``, ``(B, N)`` long.

    ``a_to_b[i] = argmin_j ||a_i - b_j||`` over the real ``j`` and ``b_to_a[j]`` likewise; rows
    of padded points hold an arbitrary index. One squared-distance map serves both directions.
    """
    with torch.no_grad():
        d2 = _squared_distance(a, b)
        if not (bool(a_mask.all()) and bool(b_mask.all())):
            d2.masked_fill_(~(a_mask[:, :, None] & b_mask[:, None, :]), math.inf)
        # ``min(...).indices`` is argmin (first minimum on ties) in a faster kernel.
        return d2.min(dim=2).indices, d2.min(dim=1).indices


def spatial_consistency(points: Tensor, paired_points: Tensor, mask: Tensor, sigma: Tensor) -> Tensor:
    """First-order spatial compatibility score of each correspondence (Eq. imatcher_alpha_mean).

    ``G_ij = | ||x_i - x_j|| - ||y_i~ - y_j~|| |`` and ``alpha_i = mean_j exp(-sigma G_ij)`` over the
    valid ``j`` (``j = i`` included, as in the paper's sum over all M). Memory :math:`O(B M^2)`;
    in place when no gradient is recorded.

    Args:
        points: :math:`(B, M, 3)` one cloud. paired_points: :math:`(B, M, 3)` the partner of each
            point in the other cloud. mask: :math:`(B, M)` bool. sigma: scalar tensor > 0.

    Returns:
        :math:`(B, M)` alpha in (0, 1], 0 on padded points.
    """
    fmask = mask.to(points.dtype)
    own = _pairwise_distance(points, points)
    paired = _pairwise_distance(paired_points, paired_points)
    neg_sigma = -sigma.to(points.dtype)
    if torch.is_grad_enabled():
        compat = torch.exp((own - paired).abs() * neg_sigma)
    else:
        compat = own.sub_(paired).abs_().mul_(neg_sigma).exp_()
    total = exact_matmul(compat, fmask[..., None]).squeeze(-1)  # (B, M), sum over the real j
    return total / fmask.sum(-1, keepdim=True) * fmask


# ----------------------------------------------------------------------------------------------
# Blocks


@dataclass
class _EdgeGraph:
    """The descriptor-space kNN graph of one batch, edges ordered neighbour-major.

    Edge ``e = r M + i`` joins point ``i`` to its r-th neighbour ``idx[:, r, i]``.
    """

    idx: Tensor  # (B, k, M) long
    valid: Tensor  # (B, k, M) bool, False for padded edges
    weight: Tensor  # (B, k, M) float, valid as 0/1
    count: Tensor  # (B, 1) number of real edges
    all_valid: bool  # no padded edge anywhere (the common case: skips every mask)
    bags: Tensor  # (B M, k) long: the neighbours of each point as rows of the flattened (B M, C) map
    bag_weight: Tensor | None  # (B M, k) float: ``weight`` point-major, None when all_valid
    rows: Tensor  # (B, k, M) long: ``idx`` as rows of the flattened (B M, C) map (``bags`` neighbour-major)

    @classmethod
    def build(cls, feats: Tensor, mask: Tensor, k: int) -> _EdgeGraph:
        idx, valid = _knn_in_feature_space(feats, mask, k)  # (B, M, k), point-major
        b, m, _ = idx.shape
        all_valid = bool(valid.all())
        offsets = torch.arange(b, device=idx.device)[:, None, None] * m if b > 1 else 0
        bags = (idx + offsets).reshape(b * m, k)
        bag_weight = None if all_valid else valid.to(feats.dtype).reshape(b * m, k)
        rows = bags.view(b, m, k).transpose(1, 2).contiguous()
        idx, valid = idx.transpose(1, 2).contiguous(), valid.transpose(1, 2).contiguous()
        weight = valid.to(feats.dtype)
        return cls(idx, valid, weight, weight.sum((1, 2))[:, None], all_valid, bags, bag_weight, rows)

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


#: Edges per batch item that the inference path keeps in flight per chunk (see
#: :meth:`LocalConsistency.forward`); about 3 MB of layer-2 activations at d = 256 (4 neighbour ranks
#: at M = 768, the fastest of 1-12 ranks on a 2-core AVX-512 CPU).
_STREAM_COLUMNS = 3072


#: Largest number of points (both clouds) that :meth:`IMatcher.describe_pair` describes as one batch.
_STACKED_POINTS = 2048


class LocalConsistency(nn.Module):
    """GCNN local consistency (paper section "Graph CNN-based local consistency enforcement").

    EdgeConv on the descriptor-space kNN graph: edge input ``[f_i, f_i - f_j]`` (2d), h1 = three
    linear layers of widths d, d, 2d each with GroupNorm and ReLU, max-pool over the k neighbours,
    then ``Linear(2d, d)``. The first layer ``W [f_i, f_i - f_j] + b`` is evaluated as
    ``(W_a + W_b) f_i + b - W_b f_j`` per point and gathered, k times fewer FLOPs than on edges;
    its parameters keep the shape of the plain ``Linear(2d, d)``.
    """

    def __init__(self, d: int, k: int, num_groups: int) -> None:
        super().__init__()
        self.k = k
        self.edge1 = nn.Linear(2 * d, d)
        self.norm1 = nn.GroupNorm(num_groups, d)
        self.edge2 = nn.Linear(d, d)
        self.norm2 = nn.GroupNorm(num_groups, d)
        self.edge3 = nn.Linear(d, 2 * d)
        self.norm3 = nn.GroupNorm(num_groups, 2 * d)
        self.out = nn.Linear(2 * d, d)

    def forward(self, feats: Tensor, mask: Tensor) -> Tensor:
        """``feats (B, M, d)``, ``mask (B, M)`` -> local descriptors ``h_hat (B, M, d)`` (view of ``(B, d, M)``).

        Layout: the ``E = k M`` edges are ordered neighbour-major (``e = r M + i`` for the r-th
        neighbour of point i). Layer 1 is ``ReLU(point_shift_i - table_j)`` on channels-last rows
        ``(B, k, M, d)`` gathered by ``index_select`` (:meth:`_first_layer_affine`); layer 2's GEMM
        reads them as a transposed view and writes channels-first ``(B, C, E)``, so that every
        later GroupNorm statistic reduces along contiguous rows and the max over the k neighbours
        is an element-wise max of k contiguous slices. Padded edges are zeroed before each GEMM
        (biases are folded into the normalisation), so they add nothing to the sums.

        The last layer is never normalised edge by edge: ``max_k ReLU(s y + t) = ReLU(|s| max_k(sign(s) y) + t)``,
        so GroupNorm and ReLU run on the pooled ``(B, 2d, M)`` map only, with the same value and gradient.

        Without autograd the edges stream through layers 1 and 3 a few neighbour ranks at a time
        (:meth:`_forward_streaming`): only layer 2's ``(B, d, E)`` map is ever whole, the rest
        stays in cache, and no ``(B, 2d, E)`` map is allocated. With autograd every map is kept
        for the backward (:meth:`_forward_full`). Both compute the same function.
        """
        graph = _EdgeGraph.build(feats, mask, self.k)
        w_a, w_b = self.edge1.weight[:, : feats.shape[-1]], self.edge1.weight[:, feats.shape[-1] :]
        centre = F.linear(feats, w_a + w_b)  # A, (B, M, d); the bias is folded into the normalisation
        neighbour = F.linear(feats, w_b)  # B, (B, M, d)
        first_layer = self._first_layer_affine(graph, centre, neighbour)
        del centre, neighbour  # (B, M, d) each: not needed by the edge layers
        if torch.is_grad_enabled():
            return self._forward_full(graph, *first_layer)
        return self._forward_streaming(graph, *first_layer)

    # -- the pieces both paths share ------------------------------------------------------
    def _first_layer_affine(self, graph: _EdgeGraph, centre: Tensor, neighbour: Tensor) -> tuple[Tensor, Tensor]:
        """Layer 1 on edge ``(i, j)`` as ``ReLU(point_shift_i - table_j)``, both channels-last.

        ``centre`` (``A = (W_a + W_b) f``) and ``neighbour`` (``B = W_b f``): :math:`(B, M, d)`; the
        bias ``b`` of the edge input ``A_i - B_j + b`` enters through the normalisation's sums.
        GroupNorm statistics of ``e_ij = A_i - B_j`` from per-point sums: ``sum e = sum_i deg_i A_i
        - sum_j indeg_j B_j`` and ``sum e^2 = sum_i deg_i A_i^2 - 2 sum_i A_i nbr_sum_i + sum_j
        indeg_j B_j^2``, with ``nbr_sum_i = sum_{j in N(i)} B_j`` (real edges only). With the
        affine map ``(scale, shift)`` of GroupNorm, ``GroupNorm(e + b) = scale e + shift = point_shift_i - table_j``.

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
        scale, shift = _affine_from_sums(s1, s2, graph.count, self.norm1, self.edge1.bias)
        table = (neighbour * scale[:, None]).view(b * m, d)
        return table, centre * scale[:, None] + shift[:, None]

    @staticmethod
    def _gamma_sign(norm: nn.GroupNorm) -> Tensor:
        """``(C,)`` the sign of GroupNorm's per-channel scale gamma, 0 counted as +1.

        Folded into the rows of the preceding layer's weight, it makes GroupNorm's affine scale
        non-negative: ``GroupNorm(y) = |s| (sign * y) + t``.
        """
        return torch.where(norm.weight < 0, -1.0, 1.0).to(norm.weight.dtype)

    def _pool_and_project(self, graph: _EdgeGraph, y_max: Tensor, sum_x: Tensor, sum_sq: Tensor) -> Tensor:
        """GroupNorm + ReLU of layer 3 on the pooled map, then ``Linear(2d, d)``: ``(B, M, d)``.

        Args:
            y_max: :math:`(B, 2d, M)` max over the real neighbours of ``sign * W3 x``.
            sum_x: :math:`(B, d)` sum of layer 3's input over the real edges.
            sum_sq: :math:`(B, 2d)` sum of ``(W3 x)**2`` over the real edges.
        """
        # (B, 2d) sum of W3 x. Exact whatever the float32 matmul setting: GroupNorm's variance is
        # E[y^2] - E[y]^2, and a bfloat16-rounded E[y] would cancel into it.
        s1 = exact_matmul(sum_x, self.edge3.weight.t())
        scale, shift = _affine_from_sums(s1, sum_sq, graph.count, self.norm3, self.edge3.bias)
        if not graph.all_valid:
            lonely = ~graph.valid.any(dim=1)[:, None]  # (B, 1, M) a point without any real neighbour
            y_max = y_max.masked_fill(lonely, 0.0)
        pooled = _affine_relu(y_max, scale.abs()[..., None], shift[..., None])  # (B, 2d, M), in place without autograd
        if not graph.all_valid:
            pooled = pooled.masked_fill(lonely, 0.0)
        # Channels-first GEMM (B, d, M), returned as a (B, M, d) view: a linear layer on the
        # transposed pooled map would first copy it to channels-last.
        return _batched_linear_channels_first(self.out.weight, pooled, bias=self.out.bias).transpose(1, 2)

    # -- the two paths --------------------------------------------------------------------
    def _forward_full(self, graph: _EdgeGraph, table: Tensor, point_shift: Tensor) -> Tensor:
        """Every edge map whole, for autograd: layer 1 ``(B, k, M, d)``, layer 2 ``(B, d, E)``, layer 3 ``(B, 2d, E)``.

        ``table (B M, d)``, ``point_shift (B, M, d)``: layer 1, from :meth:`_first_layer_affine`.
        """
        b, m, d = point_shift.shape
        k = graph.idx.shape[1]
        x = (point_shift[:, None] - graph.gather_rows(table)).relu()  # (B, k, M, d) layer 1, channels-last
        if not graph.all_valid:
            x = x * graph.weight[..., None]

        y = _batched_linear_channels_first(self.edge2.weight, x.view(b, k * m, d).transpose(1, 2))  # (B, d, E)
        scale, shift = _affine_from_sums(*_channel_moments(y), graph.count, self.norm2, self.edge2.bias)
        x = _affine_relu(y, scale[..., None], shift[..., None])
        if not graph.all_valid:
            x = x * graph.weight.reshape(b, 1, k * m)

        weight3 = self.edge3.weight * self._gamma_sign(self.norm3)[:, None]
        y_signed = _batched_linear_channels_first(weight3, x).view(b, -1, k, m)  # (B, 2d, k, M)
        blocked = None if graph.all_valid else ~graph.valid[:, None]  # padded edges (zero in y)
        sum_sq, y_max = _pool_with_moments(y_signed, blocked)
        return self._pool_and_project(graph, y_max, x.sum(-1), sum_sq)

    def _forward_streaming(self, graph: _EdgeGraph, table: Tensor, point_shift: Tensor) -> Tensor:
        """Inference: layers 1 and 3 a chunk of neighbour ranks at a time, in place, no autograd.

        Two allocations carry every edge map: layer 2's output (the one whole map, chunk after
        chunk in one block) and one chunk-sized scratch buffer, reused from chunk to chunk: it holds
        the gathered layer-1 rows while layer 2 runs and layer 3's outputs after.

        The same function as :meth:`_forward_full`, in fewer memory passes: layer 2 runs with
        ``sign(gamma_2)`` folded into its weight rows, so that its GroupNorm scale ``s`` is positive
        and ``ReLU(s y + t) = s ReLU(y + t / s)``: ``s`` goes into layer 3's weight columns
        (:func:`_scale_out_offset`).
        """
        b, m, d = point_shift.shape
        chunks = graph.rank_chunks(_STREAM_COLUMNS)
        widths = [b * (r.stop - r.start) * m for r in chunks]  # edges of each chunk, whole batch
        layer2 = [y.view(b, d, -1) for y in point_shift.new_empty(d * sum(widths)).split([d * w for w in widths])]
        scratch = point_shift.new_empty(2 * d * max(widths))  # (B r M, d) gathers, then (B, 2d, r M) layer 3
        shift_rows = point_shift[:, None]  # (B, 1, M, d)

        # Layer 2: its statistics need every edge, so its output is the one whole map.
        sign2 = self._gamma_sign(self.norm2)  # (d,)
        weight2 = self.edge2.weight * sign2[:, None]
        sum2 = sq2 = table.new_zeros(b, d)
        for ranks, width, y in zip(chunks, widths, layer2):
            x = graph.gather_rows(table, ranks, out=scratch[: d * width].view(-1, d))  # (B, r, M, d)
            x = _add_relu(shift_rows, x, alpha=-1.0, out=x)  # ReLU(point_shift_i - table_j)
            if not graph.all_valid:
                x.mul_(graph.weight[:, ranks, :, None])
            _batched_linear_channels_first(weight2, x.view(b, -1, d).transpose(1, 2), out=y)  # sign2 * W2 x
            s1, s2 = _channel_moments(y)  # (B, d) each
            sum2, sq2 = sum2 + s1, sq2 + s2
        scale2, shift2 = _affine_from_sums(sum2 * sign2, sq2, graph.count, self.norm2, self.edge2.bias)
        scale2 = scale2 * sign2  # |scale2|: GroupNorm(y + b2) = scale2 * (sign2 * y) + shift2

        # Layer 3, chunk by chunk: its (B, 2d, r M) output is reduced (squares, max) and dropped.
        weight3 = self.edge3.weight * self._gamma_sign(self.norm3)[:, None]  # (2d, d)
        # The fold costs per-item weights, (B, 2d, d): worth it only when they are small next to
        # the (B, d, k M) map whose multiply pass they save (not for GeoTransformer's small patches).
        offset2 = _scale_out_offset(scale2, shift2) if 8 * d <= graph.idx.shape[1] * m else None
        if offset2 is not None:  # layer 3's input is scale2 * ReLU(y + offset2): scale2 goes into W3
            weight3 = weight3 * scale2[:, None, :]  # (B, 2d, d)
        sum_x = table.new_zeros(b, d)
        sum_sq = table.new_zeros(b, 2 * d)
        y_max: Tensor | None = None
        for ranks, width, y2 in zip(chunks, widths, layer2):
            if offset2 is None:
                _affine_relu(y2, scale2[..., None], shift2[..., None])
            else:
                _add_relu(y2, offset2[..., None], out=y2)
            x = y2.view(b, d, -1, m)
            if not graph.all_valid:
                x.mul_(graph.weight[:, None, ranks])
            x = x.flatten(2)
            sum_x += x.sum(-1)
            y = _batched_linear_channels_first(weight3, x, out=scratch[: 2 * d * width].view(b, 2 * d, -1))
            y = y.view(b, 2 * d, -1, m)
            sum_sq += _sum_of_squares(y)
            if not graph.all_valid:  # the chunk buffer is scratch: block padded edges in place
                y.masked_fill_(~graph.valid[:, None, ranks], -math.inf)
            ranks_left = range(y.shape[2])
            if y_max is None:  # the first chunk starts the running max from its first two ranks (no copy, no fill)
                y_max = torch.maximum(y[:, :, 0], y[:, :, 1]) if y.shape[2] > 1 else y[:, :, 0].clone()
                ranks_left = range(2, y.shape[2])
            for rank in ranks_left:  # running max, one (B, 2d, M) slice at a time (amax fills, then reduces)
                torch.maximum(y_max, y[:, :, rank], out=y_max)
        if offset2 is not None:
            sum_x = sum_x * scale2
        return self._pool_and_project(graph, y_max, sum_x, sum_sq)


class SpatialCompatibility(nn.Module):
    """First-order spatial compatibility and its encoder h2 (paper, "1st Order spatial compatibility").

    ``G_ij = | ||x_i - x_j|| - ||y_i~ - y_j~|| |``, ``alpha_i = mean_j exp(-sigma G_ij)`` over the
    valid j (Eq. imatcher_alpha_mean), and ``v_hat_i = h2(alpha_i)`` with h2 = 1 -> d/4 -> d/2 -> d,
    each Linear followed by BatchNorm and ReLU. ``sigma = exp(log_sigma)`` is learned.
    """

    def __init__(self, d: int, sigma_init: float) -> None:
        super().__init__()
        self.log_sigma = nn.Parameter(torch.tensor(math.log(sigma_init)))
        widths = [1, d // 4, d // 2, d]
        self.linears = nn.ModuleList(nn.Linear(a, b) for a, b in itertools.pairwise(widths))
        self.norms = nn.ModuleList(nn.BatchNorm1d(b) for b in widths[1:])

    @property
    def sigma(self) -> Tensor:
        return self.log_sigma.exp()

    def encode(self, alpha: Tensor, mask: Tensor) -> Tensor:
        """h2 on the valid points: ``alpha (B, M)``, ``mask (B, M)`` -> ``v_hat (B, M, d)``.

        In eval mode each BatchNorm (running statistics) is folded into the linear layer before
        it, one pass instead of two; in training it normalises with the batch statistics.
        """
        everything = bool(mask.all())
        x = alpha.reshape(-1, 1) if everything else alpha[mask][:, None]  # (valid, 1)
        for linear, norm in zip(self.linears, self.norms):
            if norm.training or norm.running_var is None:
                x = F.relu(norm(linear(x)))
            else:
                scale = norm.weight * torch.rsqrt(norm.running_var + norm.eps)
                bias = (linear.bias - norm.running_mean) * scale + norm.bias
                x = F.relu(F.linear(x, linear.weight * scale[:, None], bias))
        if everything:
            return x.reshape(*alpha.shape, x.shape[-1])
        out = alpha.new_zeros(*alpha.shape, x.shape[-1])
        out[mask] = x
        return out


class MatchabilityHead(nn.Module):
    """h3: four linear layers of widths d/4, d/4, d/2, 1 (ReLU between) -> logit of tau (Eq. imatcher_eq_tau)."""

    def __init__(self, in_dim: int, d: int) -> None:
        super().__init__()
        widths = [in_dim, d // 4, d // 4, d // 2, 1]
        layers: list[nn.Module] = []
        for i, (a, b) in enumerate(itertools.pairwise(widths)):
            layers.append(nn.Linear(a, b))
            if i < len(widths) - 2:
                layers.append(nn.ReLU())
        self.mlp = nn.Sequential(*layers)

    def forward(self, x: Tensor) -> Tensor:
        """``(B, M, in_dim)`` -> ``(B, M)`` logits."""
        return self.mlp(x).squeeze(-1)


# ----------------------------------------------------------------------------------------------
# The layer


class IMatcher(nn.Module):
    """iMatcher: a drop-in replacement for a Sinkhorn layer that returns a soft assignment S.

    Example:
        >>> import torch
        >>> from imatcher_core import IMatcher, IMatcherConfig
        >>> matcher = IMatcher(IMatcherConfig(feature_dim=32, k=4)).eval()
        >>> src, tgt = torch.randn(2, 40, 3), torch.randn(2, 50, 3)
        >>> out = matcher(src, tgt, torch.randn(2, 40, 32), torch.randn(2, 50, 32))
        >>> out.scores.shape, out.src_matchability.shape
        (torch.Size([2, 40, 50]), torch.Size([2, 40]))
    """

    def __init__(self, config: IMatcherConfig | None = None, **overrides: Any) -> None:
        super().__init__()
        config = config or IMatcherConfig()
        if overrides:
            config = config.replace(**overrides)
        self.config = config
        d = config.feature_dim
        in_dim = config.input_dim or d
        self.input_proj: nn.Module = nn.Linear(in_dim, d) if (in_dim != d or not config.use_gcnn) else nn.Identity()
        self.local = LocalConsistency(d, config.k, config.num_groups) if config.use_gcnn else None
        # Bilateral matching: W [h_i, h_i~] + b (Eq. imatcher_linear_proj); ablated: W h_i + b.
        self.pair_proj = nn.Linear(2 * d if config.use_bilateral else d, d)
        self.compat = SpatialCompatibility(d, config.sigma_init) if config.use_global_consistency else None
        head_in = d * (2 if config.use_global_consistency else 1)
        self.matchability = MatchabilityHead(head_in, d)

    # -- validation ------------------------------------------------------------------------
    def _validate(
        self,
        src_xyz: Tensor,
        tgt_xyz: Tensor,
        src_feats: Tensor,
        tgt_feats: Tensor,
        src_mask: Tensor | None,
        tgt_mask: Tensor | None,
        gt_transform: Tensor | None,
    ) -> tuple[Tensor, Tensor]:
        sizes: dict[str, int] = {}
        check_shape(src_xyz, ["B", "M", 3], "src_xyz", sizes)
        check_shape(tgt_xyz, ["B", "N", 3], "tgt_xyz", sizes)
        check_shape(src_feats, ["B", "M", "D"], "src_feats", sizes)
        check_shape(tgt_feats, ["B", "N", "D"], "tgt_feats", sizes)
        check_same_device_dtype(
            {
                "src_xyz": src_xyz,
                "tgt_xyz": tgt_xyz,
                "src_feats": src_feats,
                "tgt_feats": tgt_feats,
                "gt_transform": gt_transform,
            }
        )
        param = next(self.parameters())
        if src_feats.dtype != param.dtype or src_feats.device != param.device:
            raise ValueError(
                f"src_feats is {src_feats.dtype} on {src_feats.device} but the IMatcher parameters are "
                f"{param.dtype} on {param.device}: move the module with .to(...)"
            )
        expected_d = self.config.input_dim or self.config.feature_dim
        check(
            sizes["D"] == expected_d,
            f"src_feats/tgt_feats have width {sizes['D']} but the matcher expects {expected_d} "
            f"(set IMatcherConfig.input_dim={sizes['D']} to add a projection)",
        )
        check_points(src_xyz, "src_xyz", "M", sizes)
        check_points(tgt_xyz, "tgt_xyz", "N", sizes)
        check_finite(src_feats, "src_feats")
        check_finite(tgt_feats, "tgt_feats")
        b, m, n = sizes["B"], sizes["M"], sizes["N"]
        k = self.config.k
        if self.local is not None:
            check(k < m, f"k={k} must be smaller than the number of source points M={m} (src_xyz)")
            check(k < n, f"k={k} must be smaller than the number of target points N={n} (tgt_xyz)")
        src_mask = check_mask(src_mask, b, m, "src_mask", src_xyz.device)
        tgt_mask = check_mask(tgt_mask, b, n, "tgt_mask", src_xyz.device)
        if gt_transform is not None:
            check_shape(gt_transform, [b, 4, 4], "gt_transform")
            check_finite(gt_transform, "gt_transform")
        return src_mask, tgt_mask

    # -- stages ----------------------------------------------------------------------------
    def describe(self, feats: Tensor, mask: Tensor) -> Tensor:
        """Local descriptors h_hat: ``(B, M, D)`` features -> contiguous ``(B, M, d)`` (zeros on padding)."""
        x = self.input_proj(feats)
        if self.local is not None:
            x = self.local(x, mask)  # may be a (B, M, d) view of channels-first memory
        fmask = mask[..., None].to(x.dtype)
        if torch.is_grad_enabled() or x.is_contiguous():
            return (x * fmask).contiguous()
        return torch.mul(x, fmask, out=torch.empty_like(x, memory_format=torch.contiguous_format))

    def describe_pair(
        self, src_feats: Tensor, tgt_feats: Tensor, src_mask: Tensor, tgt_mask: Tensor
    ) -> tuple[Tensor, Tensor]:
        """Both clouds' local descriptors: ``(B, M, D), (B, N, D) -> (B, M, d), (B, N, d)``.

        Small same-sized clouds (``2 B M <= 2048`` points) go through :meth:`describe` as one batch
        of 2B items: every statistic of the local-consistency block (kNN graph, GroupNorm moments)
        is per item, so this is the same function as two calls, with half the operator launches
        (4-12% faster at B = 1, M = 256-768 on a 2-core CPU). Larger inputs gain nothing from it and
        would double the peak memory of the inference path, so they are described one cloud at a
        time.
        """
        if src_feats.shape != tgt_feats.shape or 2 * src_feats.shape[0] * src_feats.shape[1] > _STACKED_POINTS:
            return self.describe(src_feats, src_mask), self.describe(tgt_feats, tgt_mask)
        both = self.describe(torch.cat([src_feats, tgt_feats]), torch.cat([src_mask, tgt_mask]))
        return both[: src_feats.shape[0]], both[src_feats.shape[0] :]

    def initial_scores(self, src_desc: Tensor, tgt_desc: Tensor) -> Tensor:
        """S_hat = <h_hat^X_i, h_hat^Y_j> / sqrt(d): ``(B, M, d) x (B, N, d) -> (B, M, N)``."""
        return (src_desc / math.sqrt(src_desc.shape[-1])) @ tgt_desc.transpose(1, 2)

    def reposition(
        self, src_xyz: Tensor, tgt_xyz: Tensor, log_dual: Tensor, src_mask: Tensor, tgt_mask: Tensor
    ) -> tuple[Tensor, Tensor]:
        """Pre-alignment by weighted Procrustes guided by S_hat (Eq. imatcher_equation_warping).

        Soft targets ``y_bar_i = sum_j P_ij y_j / sum_j P_ij`` and weights ``w_i = sum_j P_ij`` with
        ``P = exp(log_dual)`` the dual softmax of S_hat (the paper leaves the weighting open).

        Returns:
            ``(transform (B, 4, 4), valid (B,) bool)``.
        """
        prob = log_dual.exp()  # (B, M, N), zero on padded columns
        # One GEMM gives sum_j P_ij y_j and sum_j P_ij: P @ [y, 1].
        y_one = torch.cat([tgt_xyz, tgt_xyz.new_ones((*tgt_xyz.shape[:-1], 1))], dim=-1)
        sums = exact_matmul(prob, y_one)  # (B, M, 4)
        weight = sums[..., 3] * src_mask.to(prob.dtype)  # (B, M)
        soft_tgt = sums[..., :3] / sums[..., 3:].clamp_min(torch.finfo(prob.dtype).tiny)
        return procrustes_unchecked(src_xyz, soft_tgt, weight, self.config.procrustes_eps)

    def matchability_logits(
        self, src_desc: Tensor, tgt_desc: Tensor, src_pairs: Tensor, tgt_pairs: Tensor, v_hat: Tensor | None
    ) -> tuple[Tensor, Tensor]:
        """Logits of tau^X ``(B, M)`` and tau^Y ``(B, N)``: h3 of ``[v_hat_i, W_p [h_i, h_i~] + b_p]``.

        Args:
            src_desc: :math:`(B, M, d)` h_hat^X. tgt_desc: :math:`(B, N, d)` h_hat^Y.
            src_pairs: :math:`(B, M)` long, the target paired with each source point (i~).
            tgt_pairs: :math:`(B, N)` long.
            v_hat: :math:`(B, M + N, d)` the h2 encodings of both clouds' alpha, or None when
                global consistency is ablated.

        The bilateral projection (Eq. imatcher_linear_proj) and h3's first layer have no
        activation between them, so they compose into one linear map, applied per cloud before the
        pairs are gathered: ``W_1 [v, W_p [h_i, h_i~] + b_p] + b_1 = W_v v + A h_i + C h_i~ + c``
        with ``A, C`` of shape ``(d/4, d)``. The same function as projecting, concatenating and
        applying h3, with a quarter of the projection's FLOPs and no ``(B, M, 2d)`` copies.
        """
        d = src_desc.shape[-1]
        first, rest = self.matchability.mlp[0], self.matchability.mlp[1:]
        w_pair = first.weight if v_hat is None else first.weight[:, d:]  # (d/4, d), acts on W_p [...] + b_p
        w = w_pair @ self.pair_proj.weight  # (d/4, 2d) bilateral, (d/4, d) ablated
        bias = w_pair @ self.pair_proj.bias + first.bias
        if self.config.use_bilateral:
            own, paired = w[:, :d], w[:, d:]
            src_pre = F.linear(src_desc, own, bias) + _gather_rows(F.linear(tgt_desc, paired), src_pairs)
            tgt_pre = F.linear(tgt_desc, own, bias) + _gather_rows(F.linear(src_desc, paired), tgt_pairs)
        else:
            src_pre, tgt_pre = F.linear(src_desc, w, bias), F.linear(tgt_desc, w, bias)
        both = torch.cat([src_pre, tgt_pre], dim=1)  # (B, M + N, d/4): the rest of h3 in one pass
        if v_hat is not None:
            both = both + F.linear(v_hat, first.weight[:, :d])
        logits = rest(both).squeeze(-1)  # (B, M + N)
        return logits[:, : src_desc.shape[1]], logits[:, src_desc.shape[1] :]

    def forward(
        self,
        src_xyz: Tensor,
        tgt_xyz: Tensor,
        src_feats: Tensor,
        tgt_feats: Tensor,
        *,
        src_mask: Tensor | None = None,
        tgt_mask: Tensor | None = None,
        gt_transform: Tensor | None = None,
    ) -> MatchResult:
        """Match two batched clouds.

        Args:
            src_xyz: :math:`(B, M, 3)` source points X.
            tgt_xyz: :math:`(B, N, 3)` target points Y.
            src_feats: :math:`(B, M, D)` source features F^X.
            tgt_feats: :math:`(B, N, D)` target features F^Y.
            src_mask: :math:`(B, M)` bool, False for padded points (default all True).
            tgt_mask: :math:`(B, N)` bool.
            gt_transform: :math:`(B, 4, 4)` ground-truth src -> tgt; in training mode it replaces
                the estimated pre-alignment (paper: avoids early divergence). Ignored in eval.

        Returns:
            A :class:`MatchResult`; ``scores`` is the final S of Eq. (imatcher_eq_softmax).

        Under ``torch.autocast`` the matcher steps out of it and runs in its parameters' dtype
        (float16/bfloat16 inputs are cast up): autocast would run the Procrustes SVD and the 3D
        distances in half precision. For lower-precision GEMMs in the learned layers with exact
        geometry, use ``torch.set_float32_matmul_precision`` (:mod:`imatcher_core.precision`).
        """
        device_type = src_xyz.device.type if isinstance(src_xyz, Tensor) else "cpu"
        if autocast_enabled(device_type):
            dtype = next(self.parameters()).dtype

            def lift(t: Tensor | None) -> Tensor | None:
                half = isinstance(t, Tensor) and t.dtype in (torch.float16, torch.bfloat16)
                return t.to(dtype) if half else t

            with torch.autocast(device_type, enabled=False):
                return self.forward(
                    lift(src_xyz), lift(tgt_xyz), lift(src_feats), lift(tgt_feats),
                    src_mask=src_mask, tgt_mask=tgt_mask, gt_transform=lift(gt_transform),
                )  # fmt: skip
        src_mask, tgt_mask = self._validate(src_xyz, tgt_xyz, src_feats, tgt_feats, src_mask, tgt_mask, gt_transform)
        cfg = self.config
        fmask_src = src_mask.to(src_xyz.dtype)
        fmask_tgt = tgt_mask.to(src_xyz.dtype)

        # 1. Local consistency -> S_hat, and the dual-softmax normalisers every later use shares.
        src_desc, tgt_desc = self.describe_pair(src_feats, tgt_feats, src_mask, tgt_mask)
        s_hat = self.initial_scores(src_desc, tgt_desc)
        pair_mask = pair_mask_or_none(src_mask, tgt_mask)  # None when nothing is padded
        logits = s_hat if pair_mask is None else s_hat.masked_fill(~pair_mask, MASKED_LOG_SCORE)
        row_lse, col_lse = dual_softmax_normalisers(logits)

        # 2. Bilateral pairs: repositioning + 3D nearest neighbours, or the best rows/columns of S_hat.
        valid_transform = torch.ones(src_xyz.shape[0], dtype=torch.bool, device=src_xyz.device)
        if cfg.use_repositioning:
            if self.training and gt_transform is not None and cfg.use_gt_in_training:
                transform = gt_transform
            else:
                log_dual = log_dual_softmax(logits, row_lse, col_lse, pair_mask)
                transform, valid_transform = self.reposition(src_xyz, tgt_xyz, log_dual, src_mask, tgt_mask)
                del log_dual
            src_pairs, tgt_pairs = _mutual_nearest(apply_transform(transform, src_xyz), tgt_xyz, src_mask, tgt_mask)
        else:
            transform = torch.eye(4, dtype=src_xyz.dtype, device=src_xyz.device).repeat(src_xyz.shape[0], 1, 1)
            with torch.no_grad():
                masked = logits if pair_mask is None else s_hat.masked_fill(~pair_mask, -math.inf)
                src_pairs = masked.max(dim=2).indices
                tgt_pairs = masked.max(dim=1).indices

        # 3. Global consistency (FOSC) alpha, always reported; encoded by h2 when enabled.
        paired_tgt_xyz = _gather_rows(tgt_xyz, src_pairs)  # (B, M, 3)
        paired_src_xyz = _gather_rows(src_xyz, tgt_pairs)  # (B, N, 3)
        compat = self.compat
        sigma = compat.sigma if compat is not None else torch.tensor(cfg.sigma_init)
        with torch.set_grad_enabled(torch.is_grad_enabled() and compat is not None):
            src_alpha = spatial_consistency(src_xyz, paired_tgt_xyz, src_mask, sigma)
            tgt_alpha = spatial_consistency(tgt_xyz, paired_src_xyz, tgt_mask, sigma)

        # 4. Matchability tau from [v_hat, h^{X<-Y}] (Eq. imatcher_eq_tau).
        v_hat = None
        if compat is not None:
            v_hat = compat.encode(torch.cat([src_alpha, tgt_alpha], dim=1), torch.cat([src_mask, tgt_mask], dim=1))
        src_logit, tgt_logit = self.matchability_logits(src_desc, tgt_desc, src_pairs, tgt_pairs, v_hat)

        # 5. Fusion: S = (tau^X tau^Y^T) o softmax_row(S_hat) o softmax_col(S_hat).
        log_scores = log_dual_softmax(
            logits, row_lse - F.logsigmoid(src_logit), col_lse - F.logsigmoid(tgt_logit), pair_mask
        )
        scores = log_scores.exp()
        return MatchResult(
            scores=scores,
            log_scores=log_scores,
            initial_scores=s_hat if pair_mask is None else s_hat.masked_fill(~pair_mask, 0.0),
            src_matchability=torch.sigmoid(src_logit) * fmask_src,
            tgt_matchability=torch.sigmoid(tgt_logit) * fmask_tgt,
            src_consistency=src_alpha,
            tgt_consistency=tgt_alpha,
            pre_alignment=transform,
            pre_alignment_valid=valid_transform,
            src_pairs=src_pairs.masked_fill(~src_mask, -1),
            tgt_pairs=tgt_pairs.masked_fill(~tgt_mask, -1),
            src_descriptors=src_desc,
            tgt_descriptors=tgt_desc,
            src_mask=src_mask,
            tgt_mask=tgt_mask,
        )
