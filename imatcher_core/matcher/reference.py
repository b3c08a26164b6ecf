"""The iMatcher layer as the paper writes it, in plain torch: the definition (paper, Sec. 4 "Proposed Method").

One function per step, each citing the paper's equation numbers (as the compiled paper numbers its
display equations); :mod:`.fused` has the same steps under the same names. Nothing here is tuned for speed: the
edge tensor ``(B, M, k, 2d)`` is built, ``nn.Linear`` / GroupNorm / ReLU are applied literally and
pooled with ``amax``; masks are handled plainly. :mod:`.fused` computes the same functions faster;
``tests/test_matcher.py`` checks that both paths of :class:`~imatcher_core.IMatcher` agree (values
and gradients).

Every product here follows ``torch.set_float32_matmul_precision`` (the fused path keeps the geometry
in full float32 whatever the setting, :mod:`imatcher_core.precision`).

Shapes: ``B`` batch, ``M`` source points, ``N`` target points, ``d`` the matcher width, ``k`` graph
neighbours. Masks are bool, False for padded points.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Protocol

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..assignment import MASKED_LOG_SCORE, log_dual_softmax_assignment
from ..geometry import procrustes_unchecked

__all__ = [
    "EdgeConvWeights",
    "batch_gather",
    "bilateral_nearest",
    "dual_softmax",
    "edge_features",
    "encode_compatibility",
    "final_log_scores",
    "fosc_alpha",
    "gather_rows",
    "guided_procrustes",
    "h2",
    "initial_scores",
    "knn_graph",
    "local_consistency",
    "masked_group_norm",
    "matchability_logits",
    "pairwise_distance",
    "spatial_compatibility",
    "top1_pairs",
]


class EdgeConvWeights(Protocol):
    """The parameters of h1 and its output projection (held by :class:`~.layer.LocalConsistency`)."""

    k: int
    edge1: nn.Linear  # Linear(2d, d)
    norm1: nn.GroupNorm
    edge2: nn.Linear  # Linear(d, d)
    norm2: nn.GroupNorm
    edge3: nn.Linear  # Linear(d, 2d)
    norm3: nn.GroupNorm
    out: nn.Linear  # Linear(2d, d)


def gather_rows(x: Tensor, idx: Tensor) -> Tensor:
    """``out[b, ...] = x[b, idx[b, ...]]``: ``x (B, N, C)``, ``idx (B, ...)`` long -> ``(B, ..., C)``."""
    batch = torch.arange(x.shape[0], device=x.device).view(-1, *([1] * (idx.dim() - 1)))
    return x[batch, idx]


# ----------------------------------------------------------------------------------------------
# Step 1 (Sec. 4.1): local consistency by graph CNN (EdgeConv) and the initial scores S_hat


def knn_graph(feats: Tensor, mask: Tensor, k: int) -> tuple[Tensor, Tensor]:
    """The k nearest neighbours ``P_i`` of each ``f_i`` in descriptor space, itself and padding excluded.

    Args:
        feats: :math:`(B, M, d)`.
        mask: :math:`(B, M)`.
        k: neighbours per point.

    Returns:
        ``idx (B, M, k)`` long and ``valid (B, M, k)`` bool (False for padded points and for
        missing neighbours in clouds with fewer than ``k + 1`` real points).
    """
    with torch.no_grad():
        dist2 = (feats[:, :, None] - feats[:, None]).square().sum(-1)  # (B, M, M)
        eye = torch.eye(feats.shape[1], dtype=torch.bool, device=feats.device)
        dist2 = dist2.masked_fill(eye | ~mask[:, None, :], math.inf)
        best, idx = dist2.topk(k, dim=-1, largest=False)
        return idx, torch.isfinite(best) & mask[..., None]


def edge_features(feats: Tensor, idx: Tensor) -> Tensor:
    """Edge features ``Delta f_i = [delta f_i1, ..., delta f_ik]``, ``delta f_ij = [f_i, f_i - f_j]``.

    Eqs. (3)-(4).

    Args:
        feats: :math:`(B, M, d)`.
        idx: :math:`(B, M, k)` long.

    Returns:
        :math:`(B, M, k, 2d)`.
    """
    f_i = feats[:, :, None].expand(-1, -1, idx.shape[-1], -1)
    return torch.cat([f_i, f_i - gather_rows(feats, idx)], dim=-1)


def masked_group_norm(x: Tensor, valid: Tensor, norm: nn.GroupNorm) -> Tensor:
    """GroupNorm of the edge map of one cloud over its real edges: PyTorch's GroupNorm on ``(C, M, k)``, masked.

    Args:
        x: :math:`(B, M, k, C)`.
        valid: :math:`(B, M, k)` bool, the real edges (the only ones in the statistics).
        norm: holds ``num_groups``, ``eps`` and the affine ``weight``, ``bias``.

    Returns:
        :math:`(B, M, k, C)`.
    """
    b, m, k, c = x.shape
    g = norm.num_groups
    xg = x.reshape(b, m, k, g, c // g)
    w = valid.to(x.dtype)[..., None, None]  # (B, M, k, 1, 1)
    n = (valid.sum((1, 2)) * (c // g)).clamp_min(1).to(x.dtype).view(b, 1, 1, 1, 1)
    mean = (xg * w).sum((1, 2, 4), keepdim=True) / n
    var = ((xg - mean).square() * w).sum((1, 2, 4), keepdim=True) / n
    return ((xg - mean) / torch.sqrt(var + norm.eps)).reshape(b, m, k, c) * norm.weight + norm.bias


def local_consistency(block: EdgeConvWeights, feats: Tensor, mask: Tensor) -> Tensor:
    """EdgeConv: ``h_i = max_k h1(Delta f_i)``, ``h_hat_i = Linear(2d, d)(h_i)`` (Sec. 4.1, Eqs. (3)-(4)).

    h1 = three linear layers of widths d, d, 2d, each followed by GroupNorm and ReLU.

    Args:
        block: the h1 parameters and the output projection.
        feats: :math:`(B, M, d)` the (projected) input features ``f``.
        mask: :math:`(B, M)`.

    Returns:
        ``h_hat`` :math:`(B, M, d)`; a point without any real neighbour pools to 0.
    """
    idx, valid = knn_graph(feats, mask, block.k)
    x = edge_features(feats, idx)  # (B, M, k, 2d)
    for linear, norm in ((block.edge1, block.norm1), (block.edge2, block.norm2), (block.edge3, block.norm3)):
        x = torch.relu(masked_group_norm(linear(x), valid, norm))
    pooled = x.masked_fill(~valid[..., None], -math.inf).amax(dim=2)  # (B, M, 2d)
    pooled = pooled.masked_fill(~valid.any(dim=2)[..., None], 0.0)
    return block.out(pooled)


def initial_scores(src_desc: Tensor, tgt_desc: Tensor, score_scale: str = "none") -> Tensor:
    """``S_hat_ij = (h_hat^X_i)^T h_hat^Y_j`` (Eq. (5)); ``/ sqrt(d)`` with ``"sqrt_d"``.

    Args:
        src_desc: :math:`(B, M, d)`.
        tgt_desc: :math:`(B, N, d)`.
        score_scale: ``"none"`` (the paper) or ``"sqrt_d"`` (ours, ``IMatcherConfig.score_scale``).

    Returns:
        :math:`(B, M, N)`.
    """
    s_hat = torch.einsum("bmd,bnd->bmn", src_desc, tgt_desc)
    return s_hat / math.sqrt(src_desc.shape[-1]) if score_scale == "sqrt_d" else s_hat


def dual_softmax(s_hat: Tensor, src_mask: Tensor, tgt_mask: Tensor) -> Tensor:
    """``Softmax_row(S_hat) o Softmax_col(S_hat)`` over the real pairs (Eq. (19) with S^M = 1).

    Args:
        s_hat: :math:`(B, M, N)`.
        src_mask: :math:`(B, M)`.
        tgt_mask: :math:`(B, N)`.

    Returns:
        :math:`(B, M, N)`, 0 on padded rows and columns.
    """
    pair = src_mask[:, :, None] & tgt_mask[:, None, :]
    logits = s_hat.masked_fill(~pair, MASKED_LOG_SCORE)
    return torch.softmax(logits, dim=2) * torch.softmax(logits, dim=1) * pair


# ----------------------------------------------------------------------------------------------
# Step 2 (Sec. 4.2): repositioning by weighted Procrustes and bilateral nearest neighbours


def guided_procrustes(
    src_xyz: Tensor, tgt_xyz: Tensor, s_hat: Tensor, src_mask: Tensor, tgt_mask: Tensor, eps: float
) -> tuple[Tensor, Tensor]:
    """The weighted-SVD pre-alignment ``x_hat_i = R x_i + t`` guided by S_hat (Eq. (6)).

    With ``P`` the dual softmax of S_hat: soft targets ``y_bar_i = sum_j P_ij y_j / sum_j P_ij``
    and weights ``w_i = sum_j P_ij``.

    Args:
        src_xyz: :math:`(B, M, 3)`.
        tgt_xyz: :math:`(B, N, 3)`.
        s_hat: :math:`(B, M, N)`.
        src_mask: :math:`(B, M)`.
        tgt_mask: :math:`(B, N)`.
        eps: degeneracy threshold of the Procrustes.

    Returns:
        ``(transform (B, 4, 4), valid (B,) bool)``.
    """
    prob = dual_softmax(s_hat, src_mask, tgt_mask)
    weight = prob.sum(dim=2)  # (B, M)
    soft_tgt = (prob @ tgt_xyz) / weight[..., None].clamp_min(torch.finfo(prob.dtype).tiny)
    return procrustes_unchecked(src_xyz, soft_tgt, weight * src_mask.to(prob.dtype), eps)


def bilateral_nearest(warped_src: Tensor, tgt_xyz: Tensor, src_mask: Tensor, tgt_mask: Tensor) -> tuple[Tensor, Tensor]:
    """``i~ = argmin_j ||x_hat_i - y_j||`` and the same for each target point (Eq. (7), both ways).

    Args:
        warped_src: :math:`(B, M, 3)` the pre-aligned source ``X_hat``.
        tgt_xyz: :math:`(B, N, 3)`.
        src_mask: :math:`(B, M)`.
        tgt_mask: :math:`(B, N)`.

    Returns:
        ``src_pairs (B, M)``, ``tgt_pairs (B, N)`` long, over the real points only.
    """
    with torch.no_grad():
        dist = (warped_src[:, :, None] - tgt_xyz[:, None]).norm(dim=-1)  # (B, M, N)
        dist = dist.masked_fill(~(src_mask[:, :, None] & tgt_mask[:, None, :]), math.inf)
        return dist.argmin(dim=2), dist.argmin(dim=1)


def top1_pairs(s_hat: Tensor, src_mask: Tensor, tgt_mask: Tensor) -> tuple[Tensor, Tensor]:
    """Pairs from the top-1 score of S_hat, both ways (the ablation without repositioning).

    Args:
        s_hat: :math:`(B, M, N)`.
        src_mask: :math:`(B, M)`.
        tgt_mask: :math:`(B, N)`.

    Returns:
        ``src_pairs (B, M)``, ``tgt_pairs (B, N)`` long.
    """
    with torch.no_grad():
        masked = s_hat.masked_fill(~(src_mask[:, :, None] & tgt_mask[:, None, :]), -math.inf)
        return masked.argmax(dim=2), masked.argmax(dim=1)


# ----------------------------------------------------------------------------------------------
# Step 3 (Sec. 4.2): first-order spatial compatibility alpha and its encoding h2


def pairwise_distance(points: Tensor) -> Tensor:
    """``d_ij = ||x_i - x_j||``: ``(B, M, 3) -> (B, M, M)``.

    Squares below the dtype's eps are clamped (a finite gradient at 0).
    """
    diff = points[:, :, None] - points[:, None]
    return diff.square().sum(-1).clamp_min(torch.finfo(points.dtype).eps).sqrt()


def spatial_compatibility(points: Tensor, paired_points: Tensor, mask: Tensor, sigma: Tensor) -> Tensor:
    """FOSC: ``alpha_i = sum_j exp(-sigma |d^X_ij - d^Y_i~j~|) / M`` over the real j (Eqs. (10)-(14)).

    Args:
        points: :math:`(B, M, 3)` one cloud.
        paired_points: :math:`(B, M, 3)` the partner of each point in the other cloud.
        mask: :math:`(B, M)`.
        sigma: scalar tensor, the learned temperature.

    Returns:
        :math:`(B, M)` alpha in (0, 1], 0 on padded points.
    """
    fmask = mask.to(points.dtype)
    g = (pairwise_distance(points) - pairwise_distance(paired_points)).abs()  # G, (B, M, M)
    g_tilde = torch.exp(-sigma.to(points.dtype) * g)
    return (g_tilde * fmask[:, None, :]).sum(-1) / fmask.sum(-1, keepdim=True) * fmask


def encode_compatibility(
    linears: Sequence[nn.Linear], norms: Sequence[nn.BatchNorm1d], alpha: Tensor, mask: Tensor
) -> Tensor:
    """h2, the FOSC encoder: ``v_hat_i = h2(alpha_i)`` (Eq. (15)).

    Three linear layers of widths d/4, d/2, d, each followed by BatchNorm and ReLU, on the real points.

    Args:
        linears: the three linear layers.
        norms: their BatchNorms (statistics over the real points passed in).
        alpha: :math:`(B, M)`.
        mask: :math:`(B, M)`.

    Returns:
        :math:`(B, M, d)`, 0 on padded points.
    """
    x = alpha[mask][:, None]  # (real points, 1)
    for linear, norm in zip(linears, norms, strict=True):
        x = torch.relu(norm(linear(x)))
    out = alpha.new_zeros(*alpha.shape, x.shape[-1])
    out[mask] = x
    return out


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
    """``h3(v_i)`` with ``v_i = [v_hat_i, W [h_hat_i, h_hat_i~] + b]``: the logit of tau.

    Eqs. (8), (9), (16) and (17).

    Args:
        pair_proj: ``W, b`` of Eq. (9); ``Linear(d, d)`` on ``h_hat_i`` alone
            without bilateral matching.
        h3: the matchability MLP.
        src_desc: :math:`(B, M, d)` h_hat^X.
        tgt_desc: :math:`(B, N, d)` h_hat^Y.
        src_pairs: :math:`(B, M)` long, ``i~``.
        tgt_pairs: :math:`(B, N)` long.
        v_hat: :math:`(B, M + N, d)` h2 of both clouds' alpha, or None without global consistency.
        bilateral: whether ``h_hat_i~`` enters (Eq. (8)).

    Returns:
        Logits of tau^X :math:`(B, M)` and tau^Y :math:`(B, N)`.
    """

    def one_side(own: Tensor, other: Tensor, pairs: Tensor, v: Tensor | None) -> Tensor:
        h = pair_proj(torch.cat([own, gather_rows(other, pairs)], dim=-1) if bilateral else own)
        return h3(h if v is None else torch.cat([v, h], dim=-1)).squeeze(-1)

    m = src_desc.shape[1]
    src_v, tgt_v = (None, None) if v_hat is None else (v_hat[:, :m], v_hat[:, m:])
    return one_side(src_desc, tgt_desc, src_pairs, src_v), one_side(tgt_desc, src_desc, tgt_pairs, tgt_v)


def final_log_scores(s_hat: Tensor, src_logit: Tensor, tgt_logit: Tensor, src_mask: Tensor, tgt_mask: Tensor) -> Tensor:
    """``log S`` with ``S = (tau^X tau^Y^T) o Softmax_row(S_hat) o Softmax_col(S_hat)``.

    Eqs. (18) and (19), through :func:`~imatcher_core.assignment.log_dual_softmax_assignment`;
    ``tau = Sigmoid(logit)`` (Eq. (17)) enters as ``log tau = logsigmoid(logit)``.

    Args:
        s_hat: :math:`(B, M, N)`.
        src_logit: :math:`(B, M)`.
        tgt_logit: :math:`(B, N)`.
        src_mask: :math:`(B, M)`.
        tgt_mask: :math:`(B, N)`.

    Returns:
        :math:`(B, M, N)`, ``MASKED_LOG_SCORE`` on padded entries.
    """
    return log_dual_softmax_assignment(s_hat, F.logsigmoid(src_logit), F.logsigmoid(tgt_logit), src_mask, tgt_mask)


# The names these functions had before each step took one name on both paths.
batch_gather = gather_rows
fosc_alpha = spatial_compatibility
h2 = encode_compatibility
