"""The optimised implementation of the iMatcher layer: the same functions as :mod:`.reference`, computed faster.

Each step of the paper has one name on both paths: every function here named like one of
:mod:`.reference` computes the same step (``tests/test_matcher.py`` checks them, and the two paths of
:class:`~imatcher_core.IMatcher`, against each other, values and gradients); :mod:`.steps` gives
both paths one call signature. h1's kernels (the GCNN's EdgeConv) live in :mod:`.edgeconv` and its
streaming inference path in :mod:`.streaming`, both re-exported here. What makes them fast, and why
each piece exists:

* h1's first layer runs per point and is gathered (k times fewer FLOPs than on the edges); its
  GroupNorm statistics come from per-point sums (no ``(B, M, k, 2d)`` edge tensor).
* Biases fold into the normalisations; GroupNorm is an affine map from per-channel sums.
* The last layer is pooled before it is normalised (``max_k ReLU(s y + t) = ReLU(|s| max_k(sign(s) y) + t)``),
  so its GroupNorm + ReLU run on ``(B, 2d, M)`` instead of ``(B, 2d, k M)``.
* Edges are neighbour-major, layer 1's rows channels-last (one ``index_select`` per chunk), the
  later maps channels-first (GroupNorm sums and the max reduce along contiguous memory).
* Custom autograd Functions fuse the backward of the moment / max reductions (two memory passes
  instead of five).
* Inference streams the edges a few neighbour ranks at a time, in place (only layer 2's map is
  ever whole); the chunk size is a tuned constant (:data:`STREAM_COLUMNS`).
* Small same-sized clouds are described as one batch of 2B items (half the operator launches).
* h2's BatchNorm folds into its linear layers in eval mode; the bilateral projection and h3's first
  layer compose into one linear map (no ``(B, M, 2d)`` copies).
* The M x N computations share one pair of dual-softmax normalisers and compute distances as single GEMMs
  (of coordinates relative to a centroid: the expansion would cancel far from the origin); no
  ``M x N x d`` tensor is ever built.

Float32 matmul precision: the learned products (h1's edge GEMMs, the descriptor kNN, ``S_hat``, the
linear layers) follow ``torch.set_float32_matmul_precision``; the geometry (3D distances and nearest
neighbours, the Procrustes sums, FOSC) and the GroupNorm statistics always use full float32 products
(:mod:`imatcher_core.precision`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..assignment import DualSoftmax, log_dual_softmax, log_dual_softmax_assignment, pair_mask_or_none
from ..geometry import masked_centroid, procrustes_unchecked
from ..precision import exact_matmul, without_autocast
from . import edgeconv, streaming  # noqa: F401 - the modules (tests patch their constants)
from .edgeconv import (  # re-exported: the fused path's h1 kernels
    FUSED_ADD_RELU,
    EdgeGraph,
    add_relu,
    affine_from_sums,
    affine_relu,
    batched_linear_channels_first,
    channel_major_linear,
    channel_moments,
    edge_sum,
    first_layer_affine,
    forward_full,
    gamma_sign,
    is_channel_major,
    knn_in_feature_space,
    pool_and_project,
    pool_with_moments,
    scale_out_offset,
    sum_of_squares,
)
from .reference import EdgeConvWeights
from .streaming import STREAM_COLUMNS, forward_streaming

__all__ = [
    "FUSED_ADD_RELU",
    "STREAM_COLUMNS",
    "EdgeGraph",
    "add_relu",
    "affine_from_sums",
    "affine_relu",
    "batched_linear_channels_first",
    "bilateral_nearest",
    "centroid",
    "channel_major_linear",
    "channel_moments",
    "describe_pair",
    "edge_sum",
    "encode_compatibility",
    "final_log_scores",
    "first_layer_affine",
    "forward_full",
    "forward_streaming",
    "gamma_sign",
    "gather_rows",
    "guided_procrustes",
    "h2_encode",
    "initial_scores",
    "is_channel_major",
    "knn_in_feature_space",
    "local_consistency",
    "masked_batch_norm",
    "masked_descriptors",
    "matchability_logits",
    "mutual_nearest",
    "pairwise_distance",
    "pool_and_project",
    "pool_with_moments",
    "scale_out_offset",
    "spatial_compatibility",
    "spatial_consistency",
    "squared_distance",
    "sum_of_squares",
    "top1_pairs",
]

# ----------------------------------------------------------------------------------------------
# Gathers and distances (h1's kernels are in .edgeconv)


def gather_rows(x: Tensor, idx: Tensor) -> Tensor:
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


def squared_distance(a: Tensor, b: Tensor, origin: Tensor | None = None) -> Tensor:
    """``||a_i - b_j||^2`` as one GEMM: ``(B, M, 3) x (B, N, 3) -> (B, M, N)``.

    ``[a, |a|^2, 1] . [-2 b, 1, |b|^2]`` of the points relative to a shared ``origin (B, 3)``
    (default: the mean of ``a``'s rows, detached; pass the masked centroid when ``a`` is padded):
    the expansion cancels ``|a|^2 * eps``, so it must see coordinates near the origin; the
    difference is exact in floating point when the offset dominates the spread. With ``b is a``
    the diagonal is exactly 0. The result can be slightly negative from rounding.
    """
    if origin is None:
        origin = a.detach().mean(dim=1)
    shift = origin.detach()[:, None]  # (B, 1, 3)
    same = a is b
    a = a - shift
    b = a if same else b - shift
    one_a = a.new_ones((*a.shape[:-1], 1))
    one_b = b.new_ones((*b.shape[:-1], 1))
    a_aug = torch.cat([a, a.square().sum(-1, keepdim=True), one_a], dim=-1)  # (B, M, 5)
    b_aug = torch.cat([-2 * b, one_b, b.square().sum(-1, keepdim=True)], dim=-1)  # (B, N, 5)
    d2 = exact_matmul(a_aug, b_aug.transpose(1, 2))  # geometry: never TF32/bfloat16
    if same:  # self-distances are exactly 0 (the expansion leaves |a|^2 eps there)
        zero = torch.eye(a.shape[1], dtype=torch.bool, device=a.device)
        d2 = d2.masked_fill(zero, 0.0) if torch.is_grad_enabled() and d2.requires_grad else d2.masked_fill_(zero, 0.0)
    return d2


def pairwise_distance(a: Tensor, b: Tensor) -> Tensor:
    """Euclidean distances ``(B, M, 3) x (B, N, 3) -> (B, M, N)`` with finite gradients at 0 (FOSC's d_ij).

    ``torch.cdist``'s direct kernel (differences, then squares): exact to rounding whatever the
    offset of the clouds and the float32 matmul setting, no faster or slower than the GEMM
    expansion on CPU at M = 512-2048, and within ``1e-5`` of float64 in alpha where the expansion
    (``|a|^2 eps`` of cancellation) is not, for 100 mm objects in mm units. Distances below
    ``sqrt(eps)`` (the dtype's) read as ``sqrt(eps)`` (zero gradient there), as
    :func:`.reference.pairwise_distance`'s clamp of the squares; in place when no gradient is
    recorded.
    """
    with without_autocast(a):
        d = torch.cdist(a, b, compute_mode="donot_use_mm_for_euclid_dist")
    tiny = math.sqrt(torch.finfo(a.dtype).eps)
    if torch.is_grad_enabled():
        return d.clamp_min(tiny)
    return d.clamp_min_(tiny)


def centroid(points: Tensor, mask: Tensor | None) -> Tensor:
    """:func:`~imatcher_core.geometry.masked_centroid` of ``points (B, M, 3)``: ``(B, 3)``; None: every point real.

    Without a mask, the same sum and division as with an all-True one (the same bits).
    """
    if mask is None:
        return points.sum(dim=1) / points.new_full((points.shape[0], 1), points.shape[1])
    return masked_centroid(points, mask)

# ----------------------------------------------------------------------------------------------
# Step 1 (Sec. 4.1): local consistency by graph CNN (EdgeConv) and the initial scores S_hat


def local_consistency(block: EdgeConvWeights, feats: Tensor, mask: Tensor | None) -> Tensor:
    """:func:`.reference.local_consistency`, fused: ``feats (B, M, d)`` -> ``h_hat (B, M, d)`` (view of ``(B, d, M)``).

    Eqs. (3)-(4), h1 and its max-pool. Layout: the ``E = k M`` edges are ordered neighbour-major
    (``e = r M + i`` for the r-th neighbour of point i). Layer 1 is ``ReLU(point_shift_i - table_j)``
    on channels-last rows ``(B, k, M, d)`` gathered by ``index_select`` (:func:`first_layer_affine`);
    layer 2's GEMM reads them as a transposed view and writes channels-first ``(B, C, E)``, so that
    every later GroupNorm statistic reduces along contiguous rows and the max over the k neighbours
    is an element-wise max of k contiguous slices. Padded edges are zeroed before each GEMM (biases
    are folded into the normalisation), so they add nothing to the sums.

    Without autograd the edges stream (:func:`.streaming.forward_streaming`, less memory); with
    autograd, or while ``torch.compile`` traces (its fused kernels replace the hand-managed
    buffers), every map is whole (:func:`.edgeconv.forward_full`). Both compute the same function.
    ``mask`` None: every point real.
    """
    graph = EdgeGraph.build(feats, mask, block.k)
    d = feats.shape[-1]
    w_a, w_b = block.edge1.weight[:, :d], block.edge1.weight[:, d:]
    centre = F.linear(feats, w_a + w_b)  # A, (B, M, d); the bias is folded into the normalisation
    neighbour = F.linear(feats, w_b)  # B, (B, M, d)
    first_layer = first_layer_affine(block, graph, centre, neighbour)
    del centre, neighbour  # (B, M, d) each: not needed by the edge layers
    if torch.is_grad_enabled() or torch.compiler.is_compiling():
        return forward_full(block, graph, *first_layer)
    return forward_streaming(block, graph, *first_layer)


#: Largest number of points (both clouds) that :func:`describe_pair` describes as one batch.
STACKED_POINTS = 2048


def masked_descriptors(x: Tensor, mask: Tensor | None) -> Tensor:
    """``x (B, M, d)`` with padded rows zeroed, contiguous; without autograd written straight into new memory."""
    if mask is None:
        return x.contiguous()
    fmask = mask[..., None].to(x.dtype)
    if torch.is_grad_enabled() or torch.compiler.is_compiling() or x.is_contiguous():
        return (x * fmask).contiguous()
    return torch.mul(x, fmask, out=torch.empty_like(x, memory_format=torch.contiguous_format))


def describe_pair(
    describe: Callable[[Tensor, Tensor], Tensor],
    src_feats: Tensor,
    tgt_feats: Tensor,
    src_mask: Tensor | None,
    tgt_mask: Tensor | None,
) -> tuple[Tensor, Tensor]:
    """Both clouds' descriptors ``(B, M, d), (B, N, d)``; small same-sized clouds as one batch (fewer launches).

    Every statistic of the local-consistency block (kNN graph, GroupNorm moments) is per item, so
    one call on the 2B items is the same function as two calls, with half the operator launches
    (4-12% faster at B = 1, M = 256-768 on a 2-core CPU). Larger inputs (more than
    :data:`STACKED_POINTS` points) gain nothing from it and would double the inference path's peak
    memory, so they are described one cloud at a time.
    """
    if src_feats.shape != tgt_feats.shape or 2 * src_feats.shape[0] * src_feats.shape[1] > STACKED_POINTS:
        return describe(src_feats, src_mask), describe(tgt_feats, tgt_mask)
    masks = None
    if src_mask is not None or tgt_mask is not None:
        ones = src_feats.new_ones(src_feats.shape[:2], dtype=torch.bool)
        masks = torch.cat([ones if src_mask is None else src_mask, ones if tgt_mask is None else tgt_mask])
    both = describe(torch.cat([src_feats, tgt_feats]), masks)
    return both[: src_feats.shape[0]], both[src_feats.shape[0] :]


def initial_scores(src_desc: Tensor, tgt_desc: Tensor, score_scale: str = "none") -> Tensor:
    """:func:`.reference.initial_scores`: ``(B, M, d) x (B, N, d) -> (B, M, N)``; any ``1/sqrt(d)`` on one operand."""
    if score_scale == "sqrt_d":
        src_desc = src_desc / math.sqrt(src_desc.shape[-1])
    return src_desc @ tgt_desc.transpose(1, 2)


# ----------------------------------------------------------------------------------------------
# Step 2 (Sec. 4.2): repositioning by weighted Procrustes and bilateral nearest neighbours


def guided_procrustes(
    src_xyz: Tensor, tgt_xyz: Tensor, dual: DualSoftmax, src_mask: Tensor | None, eps: float
) -> tuple[Tensor, Tensor]:
    """:func:`.reference.guided_procrustes` from the shared normalisers, its sums as one exact GEMM.

    Args:
        src_xyz: :math:`(B, M, 3)`.
        tgt_xyz: :math:`(B, N, 3)`.
        dual: the masked S_hat and its dual-softmax normalisers.
        src_mask: :math:`(B, M)` bool, or None (every point real).
        eps: the Procrustes degeneracy threshold.

    Returns:
        ``(transform (B, 4, 4), valid (B,) bool)``.
    """
    prob = log_dual_softmax(dual.logits, dual.row_lse, dual.col_lse, dual.pair_mask).exp()  # (B, M, N)
    # One GEMM gives sum_j P_ij y_j and sum_j P_ij: P @ [y, 1].
    y_one = torch.cat([tgt_xyz, tgt_xyz.new_ones((*tgt_xyz.shape[:-1], 1))], dim=-1)
    sums = exact_matmul(prob, y_one)  # (B, M, 4)
    # (B, M); contiguous either way (a strided sum reduces in another order: other bits)
    weight = sums[..., 3].contiguous() if src_mask is None else sums[..., 3] * src_mask.to(prob.dtype)
    soft_tgt = sums[..., :3] / sums[..., 3:].clamp_min(torch.finfo(prob.dtype).tiny)
    return procrustes_unchecked(src_xyz, soft_tgt, weight, eps)


def bilateral_nearest(a: Tensor, b: Tensor, a_mask: Tensor | None, b_mask: Tensor | None) -> tuple[Tensor, Tensor]:
    """Bilateral 3D nearest neighbours (Eq. (7) both ways): ``a (B, M, 3)``, ``b (B, N, 3)`` -> ``(B, M)``, ``(B, N)``.

    ``a_to_b[i] = argmin_j ||a_i - b_j||`` over the real ``j`` and ``b_to_a[j]`` likewise; rows
    of padded points hold an arbitrary index. One squared-distance map serves both directions,
    computed relative to ``a``'s masked centroid (translation-invariant in float32). A mask of
    None means every point is real (no masking pass). Each direction on its own: the pairs are
    not mutual. :func:`.reference.bilateral_nearest`; formerly ``mutual_nearest``.
    """
    with torch.no_grad():
        d2 = squared_distance(a, b, centroid(a, a_mask))
        pair_mask = pair_mask_or_none(a_mask, b_mask, d2)
        if pair_mask is not None:
            d2.masked_fill_(~pair_mask, math.inf)
        # ``min(...).indices`` is argmin (first minimum on ties) in a faster kernel.
        return d2.min(dim=2).indices, d2.min(dim=1).indices


def top1_pairs(s_hat: Tensor, dual: DualSoftmax) -> tuple[Tensor, Tensor]:
    """:func:`.reference.top1_pairs` reusing the masked S_hat when nothing is padded: ``(B, M)``, ``(B, N)`` long."""
    with torch.no_grad():
        masked = dual.logits if dual.pair_mask is None else s_hat.masked_fill(~dual.pair_mask, -math.inf)
        return masked.max(dim=2).indices, masked.max(dim=1).indices


# ----------------------------------------------------------------------------------------------
# Step 3 (Sec. 4.2): first-order spatial compatibility alpha and its encoding h2


def spatial_compatibility(points: Tensor, paired_points: Tensor, mask: Tensor | None, sigma: Tensor) -> Tensor:
    """First-order spatial compatibility alpha, Eqs. (10)-(14): :func:`.reference.spatial_compatibility`, fused.

    ``G_ij = | ||x_i - x_j|| - ||y_i~ - y_j~|| |`` and ``alpha_i = mean_j exp(-sigma G_ij)`` over the
    valid ``j`` (``j = i`` included, as in the paper's sum over all M). The distances are direct
    differences (:func:`pairwise_distance`; translation-invariant in float32). Memory
    :math:`O(B M^2)`; in place when no gradient is recorded. Formerly ``spatial_consistency``.

    Args:
        points: :math:`(B, M, 3)` one cloud.
        paired_points: :math:`(B, M, 3)` the partner of each point in the other cloud.
        mask: :math:`(B, M)` bool, or None (every point real).
        sigma: scalar tensor > 0.

    Returns:
        :math:`(B, M)` alpha in (0, 1], 0 on padded points.
    """
    fmask = points.new_ones(points.shape[:2]) if mask is None else mask.to(points.dtype)
    own = pairwise_distance(points, points)
    paired = pairwise_distance(paired_points, paired_points)
    neg_sigma = -sigma.to(points.dtype)
    if torch.is_grad_enabled():
        compat = torch.exp((own - paired).abs() * neg_sigma)
    else:
        compat = own.sub_(paired).abs_().mul_(neg_sigma).exp_()
    total = exact_matmul(compat, fmask[..., None]).squeeze(-1)  # (B, M), sum over the real j
    return total / fmask.sum(-1, keepdim=True) * fmask


def masked_batch_norm(norm: nn.BatchNorm1d, x: Tensor, weight: Tensor) -> Tensor:
    """``norm(x[valid])`` on every row of ``x (L, C)``, statistics from the rows of ``weight (L,)`` = 1 only.

    Training-mode BatchNorm restricted to the real points without selecting them (a boolean
    selection has a data-dependent size: a host read). Batch statistics (biased variance) normalise;
    the running statistics move by ``momentum`` (or the cumulative average when it is None) with
    the unbiased variance, as :func:`torch.nn.functional.batch_norm` does. Rows of weight 0 are
    normalised with the same statistics (finite values the caller discards).
    """
    count = weight.sum()
    w = weight[:, None]
    mean = (x * w).sum(0) / count
    var = ((x - mean).square() * w).sum(0) / count
    y = (x - mean) * torch.rsqrt(var + norm.eps)
    if norm.affine:
        y = y * norm.weight + norm.bias
    if norm.training and norm.track_running_stats and norm.running_mean is not None:
        with torch.no_grad():
            norm.num_batches_tracked.add_(1)
            factor = norm.momentum if norm.momentum is not None else 1.0 / norm.num_batches_tracked
            unbiased = var * (count / (count - 1).clamp_min(1.0))
            norm.running_mean.mul_(1 - factor).add_(mean.detach() * factor)
            norm.running_var.mul_(1 - factor).add_(unbiased.detach() * factor)
    return y


def encode_compatibility(
    linears: Sequence[nn.Linear], norms: Sequence[nn.BatchNorm1d], alpha: Tensor, mask: Tensor | None
) -> Tensor:
    """h2, Eq. (15): :func:`.reference.encode_compatibility` with each eval-mode BatchNorm folded into its linear layer.

    One pass, not two (formerly ``h2_encode``).

    Every point goes through the layers (no boolean selection: no host read); with a mask, the
    training-mode statistics come from the real points only (:func:`masked_batch_norm`) and the
    padded rows are zeroed at the end.

    Args:
        linears: h2's three linear layers.
        norms: their BatchNorms.
        alpha: :math:`(B, M)`.
        mask: :math:`(B, M)` bool, or None (every point real).

    Returns:
        ``v_hat`` :math:`(B, M, d)`, zero on padded points.
    """
    x = alpha.reshape(-1, 1)  # (B M, 1)
    weight = None if mask is None else mask.reshape(-1).to(alpha.dtype)
    for linear, norm in zip(linears, norms, strict=True):
        if norm.training or norm.running_var is None:
            x = F.relu(norm(linear(x)) if weight is None else masked_batch_norm(norm, linear(x), weight))
        else:
            scale = norm.weight * torch.rsqrt(norm.running_var + norm.eps)
            bias = (linear.bias - norm.running_mean) * scale + norm.bias
            x = F.relu(F.linear(x, linear.weight * scale[:, None], bias))
    if weight is not None:
        x = x * weight[:, None]
    return x.reshape(*alpha.shape, x.shape[-1])


# ----------------------------------------------------------------------------------------------
# Steps 4-5 (Sec. 4.2-4.3): the matchability tau and the fusion of the final S


def matchability_logits(
    pair_proj: nn.Linear,
    h3: nn.Sequential,
    src_desc: Tensor,
    tgt_desc: Tensor,
    src_pairs: Tensor,
    tgt_pairs: Tensor,
    v_hat: Tensor | None,
    bilateral: bool,
) -> tuple[Tensor, Tensor]:
    """:func:`.reference.matchability_logits` (Eqs. (8)-(9), (16)-(17)), the bilateral projection composed into h3.

    The bilateral projection (Eq. (9)) and h3's first layer have no activation
    between them, so they compose into one linear map, applied per cloud before the pairs are
    gathered: ``W_1 [v, W_p [h_i, h_i~] + b_p] + b_1 = W_v v + A h_i + C h_i~ + c`` with ``A, C`` of
    shape ``(d/4, d)``: a quarter of the projection's FLOPs and no ``(B, M, 2d)`` copies.

    Args:
        pair_proj: ``Linear(2d, d)`` (``Linear(d, d)`` without bilateral matching).
        h3: the matchability MLP.
        src_desc: :math:`(B, M, d)`.
        tgt_desc: :math:`(B, N, d)`.
        src_pairs: :math:`(B, M)` long.
        tgt_pairs: :math:`(B, N)` long.
        v_hat: :math:`(B, M + N, d)` or None.
        bilateral: whether the paired descriptor enters.

    Returns:
        Logits of tau^X :math:`(B, M)` and tau^Y :math:`(B, N)`.
    """
    d = src_desc.shape[-1]
    first, rest = h3[0], h3[1:]
    w_pair = first.weight if v_hat is None else first.weight[:, d:]  # (d/4, d), acts on W_p [...] + b_p
    w = w_pair @ pair_proj.weight  # (d/4, 2d) bilateral, (d/4, d) ablated
    bias = w_pair @ pair_proj.bias + first.bias
    if bilateral:
        own, paired = w[:, :d], w[:, d:]
        src_pre = F.linear(src_desc, own, bias) + gather_rows(F.linear(tgt_desc, paired), src_pairs)
        tgt_pre = F.linear(tgt_desc, own, bias) + gather_rows(F.linear(src_desc, paired), tgt_pairs)
    else:
        src_pre, tgt_pre = F.linear(src_desc, w, bias), F.linear(tgt_desc, w, bias)
    both = torch.cat([src_pre, tgt_pre], dim=1)  # (B, M + N, d/4): the rest of h3 in one pass
    if v_hat is not None:
        both = both + F.linear(v_hat, first.weight[:, :d])
    logits = rest(both).squeeze(-1)  # (B, M + N)
    return logits[:, : src_desc.shape[1]], logits[:, src_desc.shape[1] :]


def final_log_scores(
    s_hat: Tensor, src_logit: Tensor, tgt_logit: Tensor, src_mask: Tensor | None, tgt_mask: Tensor | None,
    dual: DualSoftmax,
) -> Tensor:
    """:func:`.reference.final_log_scores` (Eqs. (18)-(19)) from the shared dual-softmax normalisers of S_hat.

    Args:
        s_hat: :math:`(B, M, N)`.
        src_logit: :math:`(B, M)` the logit of tau^X.
        tgt_logit: :math:`(B, N)`.
        src_mask: :math:`(B, M)` bool, or None (every point real).
        tgt_mask: :math:`(B, N)` bool, or None.
        dual: the masked S_hat and its normalisers (:func:`~imatcher_core.assignment.masked_dual_softmax`).

    Returns:
        ``log S`` :math:`(B, M, N)`, ``MASKED_LOG_SCORE`` on padded entries.
    """
    return log_dual_softmax_assignment(
        s_hat, F.logsigmoid(src_logit), F.logsigmoid(tgt_logit), src_mask, tgt_mask, normalisers=dual
    )


# The names these functions had before each step took one name on both paths.
mutual_nearest = bilateral_nearest
spatial_consistency = spatial_compatibility
h2_encode = encode_compatibility
