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
"""

from __future__ import annotations

import itertools
import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ._checks import check, check_finite, check_mask, check_points, check_same_device_dtype, check_shape
from .geometry import apply_transform, procrustes_unchecked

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

#: Value written into log-score entries of padded rows/columns (``exp`` gives exactly 0). Finite, as
#: in GeoTransformer, so that losses and gradients never see ``inf - inf``.
MASKED_LOG_SCORE = -1e12


@dataclass(frozen=True)
class IMatcherConfig:
    """Hyper-parameters of :class:`IMatcher`; defaults are the paper's (TUD-L DCP / 3DMatch row)."""

    feature_dim: int = 256  # d: width of every block (paper Table "Training parameters")
    input_dim: int | None = None  # D: width of the backbone features; None means D == d
    k: int = 12  # neighbours of the descriptor-space graph (12 on TUD-L/3DMatch/MVP, 32 on KITTI)
    use_gcnn: bool = True  # ablation "GCNN": EdgeConv local consistency (else a linear projection)
    use_bilateral: bool = True  # ablation "Bi. Match": paired features [h_i, h_i~] in the matchability
    use_global_consistency: bool = True  # ablation "G.C": first-order spatial compatibility + h2
    use_repositioning: bool = True  # ablation "Rep": weighted-Procrustes warp + 3D NN (else argmax S_hat)
    use_gt_in_training: bool = True  # warp with the GT transform in training when it is given (paper)
    num_groups: int = 8  # GroupNorm groups in h1 (paper: "Group Normalization", count unspecified)
    sigma_init: float = 5.0  # initial FOSC temperature; learned as exp(log_sigma)
    procrustes_eps: float = 1e-6  # degeneracy threshold of the guided Procrustes

    def __post_init__(self) -> None:
        d = self.feature_dim
        if d < 4 or d % 4:
            raise ValueError(f"feature_dim must be a positive multiple of 4 (h2/h3 use d/4, d/2), got {d}")
        if d % self.num_groups or (2 * d) % self.num_groups:
            raise ValueError(f"feature_dim={d} must be divisible by num_groups={self.num_groups}")
        if self.k < 1:
            raise ValueError(f"k must be >= 1, got {self.k}")
        if self.input_dim is not None and self.input_dim < 1:
            raise ValueError(f"input_dim must be positive, got {self.input_dim}")
        if self.sigma_init <= 0:
            raise ValueError(f"sigma_init must be positive, got {self.sigma_init}")

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> IMatcherConfig:
        """A named configuration from the paper's training table, with overrides.

        Raises:
            ValueError: unknown preset (the message lists the valid ones).
        """
        if name not in PRESETS:
            raise ValueError(f"unknown preset {name!r}; valid presets: {sorted(PRESETS)}")
        return cls(**{**PRESETS[name], **overrides})

    @classmethod
    def ablation(cls, row: str, **overrides: Any) -> IMatcherConfig:
        """The configuration of ablation row ``"a"``..``"e"`` (paper Table "Performance on KITTI")."""
        if row not in ABLATIONS:
            raise ValueError(f"unknown ablation row {row!r}; valid rows: {sorted(ABLATIONS)}")
        return cls(**{**overrides, **ABLATIONS[row]})

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def replace(self, **changes: Any) -> IMatcherConfig:
        return replace(self, **changes)


PRESETS: dict[str, dict[str, Any]] = {
    "tudl_dcp": {"feature_dim": 256, "k": 12},
    "tudl_rpmnet": {"feature_dim": 96, "k": 12},
    "mvp_rg": {"feature_dim": 256, "k": 12},
    "3dmatch": {"feature_dim": 256, "k": 12},
    "kitti": {"feature_dim": 256, "k": 32},
}

# Rows of the paper's ablation table: GCNN, Bi. Match, G.C, Rep.
ABLATIONS: dict[str, dict[str, bool]] = {
    "a": {"use_gcnn": False, "use_bilateral": False, "use_global_consistency": False, "use_repositioning": False},
    "b": {"use_gcnn": True, "use_bilateral": False, "use_global_consistency": False, "use_repositioning": False},
    "c": {"use_gcnn": True, "use_bilateral": True, "use_global_consistency": False, "use_repositioning": False},
    "d": {"use_gcnn": True, "use_bilateral": True, "use_global_consistency": True, "use_repositioning": False},
    "e": {"use_gcnn": True, "use_bilateral": True, "use_global_consistency": True, "use_repositioning": True},
}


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

        See :func:`imatcher_core.losses.unassigned_log_scores`.
        """
        from .losses import unassigned_log_scores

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


def _sum_of_squares(flat: Tensor, rows_per_chunk: int = 2048) -> Tensor:
    """``(flat ** 2).sum(1)`` for ``flat (B, L, C)``, squaring a few rows at a time.

    Squaring the whole edge map would allocate (and page in) a second map of its size on every
    call; row chunks keep the temporary small. Differentiable like the plain expression.
    """
    if flat.shape[1] <= rows_per_chunk:
        return (flat * flat).sum(1)
    parts = [(chunk * chunk).sum(1) for chunk in flat.split(rows_per_chunk, dim=1)]
    return torch.stack(parts, dim=0).sum(0)


def _edge_sums(x: Tensor, valid: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
    """Per-channel sum, sum of squares and count over the valid edges of ``x (B, M, k, C)``."""
    b, m, k, c = x.shape
    flat = x.reshape(b, m * k, c)
    if valid is None:
        return flat.sum(1), _sum_of_squares(flat), x.new_full((b, 1), float(m * k))
    w = valid.reshape(b, m * k, 1).to(x.dtype)
    weighted = flat * w
    return weighted.sum(1), (weighted * flat).sum(1), w.sum(1)


def _group_norm_affine(
    x: Tensor, valid: Tensor | None, norm: nn.GroupNorm, bias: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """Per-channel ``(scale, shift)``, :math:`(B, C)`, with ``GroupNorm(x + bias) = x * scale + shift``.

    Statistics per batch item and channel group over every valid ``(point, neighbour)`` edge:
    what ``nn.GroupNorm`` computes on the ``(B, C, M, k)`` map with the padding removed. The
    reductions run over the leading dimensions of a channels-last tensor (vectorised along C).

    Args:
        x: :math:`(B, M, k, C)` edge features (channels last).
        valid: :math:`(B, M, k)` bool, True for real edges, or ``None`` when all are real.
        norm: the module holding ``num_groups``, ``eps``, ``weight`` and ``bias``.
        bias: :math:`(C,)` optional bias not yet added to ``x``.
    """
    s1, s2, count = _edge_sums(x, valid)
    return _affine_from_sums(s1, s2, count, norm, bias)


def _group_norm_relu(x: Tensor, valid: Tensor | None, norm: nn.GroupNorm, bias: Tensor | None = None) -> Tensor:
    """ReLU(GroupNorm(x + bias)) over valid edges, ``(B, M, k, C) -> (B, M, k, C)``."""
    scale, shift = _group_norm_affine(x, valid, norm, bias)
    return _affine_relu(x, scale[:, None, None], shift[:, None, None])


def _affine_relu(x: Tensor, scale: Tensor, shift: Tensor) -> Tensor:
    """``ReLU(x * scale + shift)``; in place on ``x`` when no gradient is recorded (no new edge map)."""
    if torch.is_grad_enabled():
        return torch.addcmul(shift, x, scale).relu_()
    return x.mul_(scale).add_(shift).relu_()


def _knn_in_feature_space(feats: Tensor, mask: Tensor, k: int) -> tuple[Tensor, Tensor]:
    """k nearest neighbours of each point in descriptor space, excluding itself and padding.

    Args:
        feats: :math:`(B, M, d)`; mask: :math:`(B, M)` bool.

    Returns:
        ``idx (B, M, k)`` long and ``valid (B, M, k)`` bool (False where a cloud has fewer than
        ``k + 1`` real points, or for padded query points).
    """
    with torch.no_grad():
        sq = feats.square().sum(-1)
        dist = sq[:, :, None] + sq[:, None, :] - 2 * feats @ feats.transpose(1, 2)  # (B, M, M)
        blocked = ~mask[:, None, :] | torch.eye(feats.shape[1], dtype=torch.bool, device=feats.device)
        dist = dist.masked_fill(blocked, math.inf)
        best, idx = dist.topk(k, dim=-1, largest=False)
        valid = torch.isfinite(best) & mask[:, :, None]
    return idx, valid


def _gather_rows(x: Tensor, idx: Tensor) -> Tensor:
    """``x (B, N, C)``, ``idx (B, ...)`` long -> ``(B, ..., C)`` with ``out[b, ...] = x[b, idx[b, ...]]``."""
    b = x.shape[0]
    flat = idx.reshape(b, -1)
    out = x.gather(1, flat[..., None].expand(-1, -1, x.shape[-1]))
    return out.reshape(*idx.shape, x.shape[-1])


def _pairwise_distance(a: Tensor, b: Tensor) -> Tensor:
    """Euclidean distances ``(B, M, 3) x (B, N, 3) -> (B, M, N)`` with finite gradients at 0."""
    d2 = a.square().sum(-1)[:, :, None] + b.square().sum(-1)[:, None, :] - 2 * a @ b.transpose(1, 2)
    tiny = torch.finfo(a.dtype).eps
    d2 = torch.where(d2 > tiny, d2, torch.full_like(d2, tiny))
    return d2.sqrt()


def log_dual_softmax_assignment(
    initial_scores: Tensor,
    log_src_matchability: Tensor,
    log_tgt_matchability: Tensor,
    src_mask: Tensor,
    tgt_mask: Tensor,
) -> Tensor:
    """log S = log tau^X_i + log tau^Y_j + log softmax_row(S_hat)_ij + log softmax_col(S_hat)_ij.

    The log of Eq. (imatcher_eq_softmax) with the matchability matrix of Eq.
    (imatcher_eq_tau_matrice); padded rows/columns neither receive nor contribute mass.

    Args:
        initial_scores: :math:`(B, M, N)` S_hat.
        log_src_matchability: :math:`(B, M)` log tau^X. log_tgt_matchability: :math:`(B, N)`.
        src_mask: :math:`(B, M)` bool. tgt_mask: :math:`(B, N)` bool.

    Returns:
        :math:`(B, M, N)` log-scores, ``MASKED_LOG_SCORE`` on padded entries.
    """
    pair_mask = src_mask[:, :, None] & tgt_mask[:, None, :]
    logits = initial_scores.masked_fill(~pair_mask, MASKED_LOG_SCORE)
    log_s = (
        logits.log_softmax(dim=2)
        + logits.log_softmax(dim=1)
        + log_src_matchability[:, :, None]
        + log_tgt_matchability[:, None, :]
    )
    return log_s.masked_fill(~pair_mask, MASKED_LOG_SCORE)


def spatial_consistency(points: Tensor, paired_points: Tensor, mask: Tensor, sigma: Tensor) -> Tensor:
    """First-order spatial compatibility score of each correspondence (Eq. imatcher_alpha_mean).

    ``G_ij = | ||x_i - x_j|| - ||y_i~ - y_j~|| |`` and ``alpha_i = mean_j exp(-sigma G_ij)`` over the
    valid ``j`` (``j = i`` included, as in the paper's sum over all M). Memory :math:`O(B M^2)`.

    Args:
        points: :math:`(B, M, 3)` one cloud. paired_points: :math:`(B, M, 3)` the partner of each
            point in the other cloud. mask: :math:`(B, M)` bool. sigma: scalar tensor > 0.

    Returns:
        :math:`(B, M)` alpha in (0, 1], 0 on padded points.
    """
    fmask = mask.to(points.dtype)
    g = (_pairwise_distance(points, points) - _pairwise_distance(paired_points, paired_points)).abs()
    compat = torch.exp(-sigma.to(points.dtype) * g) * fmask[:, None, :]
    return compat.sum(-1) / fmask.sum(-1, keepdim=True) * fmask


# ----------------------------------------------------------------------------------------------
# Blocks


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
        """``feats (B, M, d)``, ``mask (B, M)`` -> local descriptors ``h_hat (B, M, d)``.

        Edge maps are channels-last ``(B, M, k, C)`` so every layer is one GEMM. The last layer
        is never normalised edge by edge: ``max_k ReLU(s y + t) = ReLU(|s| max_k(sign(s) y) + t)``,
        so GroupNorm and ReLU run on the pooled ``(B, M, 2d)`` map only, with the same value and
        gradient.
        """
        b, m, d = feats.shape
        k = self.k
        idx, valid = _knn_in_feature_space(feats, mask, k)
        all_valid = bool(valid.all())
        edge_mask = None if all_valid else valid

        # Layer 1 per point: e_ij = A_i - B_j with A = (W_a + W_b) f + b, B = W_b f. Its GroupNorm
        # statistics come from per-point sums, so the edge map is written once, already normalised.
        w_a, w_b = self.edge1.weight[:, :d], self.edge1.weight[:, d:]
        centre = F.linear(feats, w_a + w_b, self.edge1.bias)  # (B, M, d)
        neighbour = F.linear(feats, w_b)  # (B, M, d)
        gathered = _gather_rows(neighbour, idx)  # (B, M, k, d), B_j for each edge
        if all_valid:
            degree = torch.full((b, m, 1), float(k), dtype=feats.dtype, device=feats.device)
            nbr_sum = gathered.sum(dim=2)  # (B, M, d)
            in_degree = torch.zeros(b, m, dtype=feats.dtype, device=feats.device)
            in_degree.scatter_add_(1, idx.reshape(b, -1), torch.ones_like(idx, dtype=feats.dtype).reshape(b, -1))
        else:
            vf = valid.to(feats.dtype)
            degree = vf.sum(dim=2, keepdim=True)
            nbr_sum = (gathered * vf[..., None]).sum(dim=2)
            in_degree = torch.zeros(b, m, dtype=feats.dtype, device=feats.device)
            in_degree.scatter_add_(1, idx.reshape(b, -1), vf.reshape(b, -1))
        s1 = (degree * centre).sum(1) - nbr_sum.sum(1)
        s2 = (
            (degree * centre.square()).sum(1)
            - 2 * (centre * nbr_sum).sum(1)
            + (in_degree[..., None] * neighbour.square()).sum(1)
        )
        scale, shift = _affine_from_sums(s1, s2, degree.sum(1), self.norm1)
        # ReLU(GroupNorm(e)) = ReLU((A_i s + t) - B_j s): written over the gathered map when possible.
        x = _affine_relu(gathered, -scale[:, None, None], (centre * scale[:, None] + shift[:, None])[:, :, None])

        # Layers 2 and 3: one GEMM each (biases folded into the normalisation).
        x = _group_norm_relu(F.linear(x, self.edge2.weight), edge_mask, self.norm2, self.edge2.bias)
        # Layer 3 is pooled before it is normalised: GroupNorm's per-channel scale s has the sign of
        # its weight gamma, so max_k ReLU(s y + t) = ReLU(|s| max_k(sign(gamma) y) + t). The sign is
        # folded into the GEMM weights, leaving one max-reduction (index backward) per channel.
        sign = torch.where(self.norm3.weight < 0, -1.0, 1.0).to(x.dtype)  # (2d,)
        y_signed = F.linear(x, self.edge3.weight * sign[:, None])  # (B, M, k, 2d) = sign * (W x)
        s1, s2, count = _edge_sums(y_signed, edge_mask)
        scale, shift = _affine_from_sums(s1 * sign, s2, count, self.norm3, self.edge3.bias)
        if not all_valid:
            lonely = ~valid.any(dim=2, keepdim=True)  # a point without any real neighbour
            y_signed = y_signed.masked_fill(~valid[..., None], -math.inf)
        # amax is the faster forward; max(dim) keeps indices, whose backward is a scatter rather
        # than amax's comparison over the whole edge map.
        y_max = y_signed.max(dim=2).values if torch.is_grad_enabled() else y_signed.amax(dim=2)
        if not all_valid:
            y_max = y_max.masked_fill(lonely, 0.0)
        pooled = F.relu(y_max * scale.abs()[:, None] + shift[:, None])  # (B, M, 2d)
        if not all_valid:
            pooled = pooled.masked_fill(lonely, 0.0)
        return self.out(pooled)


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
        """h2 on the valid points: ``alpha (B, M)``, ``mask (B, M)`` -> ``v_hat (B, M, d)``."""
        x = alpha[mask][:, None]  # (valid, 1)
        for linear, norm in zip(self.linears, self.norms):
            x = F.relu(norm(linear(x)))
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
        self.input_proj: nn.Module = (
            nn.Linear(in_dim, d) if (in_dim != d or not config.use_gcnn) else nn.Identity()
        )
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
            {"src_xyz": src_xyz, "tgt_xyz": tgt_xyz, "src_feats": src_feats, "tgt_feats": tgt_feats,
             "gt_transform": gt_transform}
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
        """Local descriptors h_hat: ``(B, M, D)`` features -> ``(B, M, d)`` (zeros on padding)."""
        x = self.input_proj(feats)
        if self.local is not None:
            x = self.local(x, mask)
        return x * mask[..., None].to(x.dtype)

    def initial_scores(self, src_desc: Tensor, tgt_desc: Tensor) -> Tensor:
        """S_hat = <h_hat^X_i, h_hat^Y_j> / sqrt(d): ``(B, M, d) x (B, N, d) -> (B, M, N)``."""
        return src_desc @ tgt_desc.transpose(1, 2) / math.sqrt(src_desc.shape[-1])

    def reposition(
        self, src_xyz: Tensor, tgt_xyz: Tensor, log_dual: Tensor, src_mask: Tensor, tgt_mask: Tensor
    ) -> tuple[Tensor, Tensor]:
        """Pre-alignment by weighted Procrustes guided by S_hat (Eq. imatcher_equation_warping).

        Soft targets ``y_bar_i = sum_j P_ij y_j / sum_j P_ij`` and weights ``w_i = sum_j P_ij`` with
        ``P = exp(log_dual)`` the dual softmax of S_hat (the paper leaves the weighting open).

        Returns:
            ``(transform (B, 4, 4), valid (B,) bool)``.
        """
        prob = log_dual.exp() * src_mask[:, :, None].to(log_dual.dtype)
        weight = prob.sum(-1)  # (B, M)
        soft_tgt = prob @ tgt_xyz / weight.clamp_min(torch.finfo(prob.dtype).tiny)[..., None]
        return procrustes_unchecked(src_xyz, soft_tgt, weight, self.config.procrustes_eps)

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
        """
        src_mask, tgt_mask = self._validate(src_xyz, tgt_xyz, src_feats, tgt_feats, src_mask, tgt_mask, gt_transform)
        cfg = self.config
        fmask_src = src_mask.to(src_xyz.dtype)
        fmask_tgt = tgt_mask.to(src_xyz.dtype)

        # 1. Local consistency -> S_hat.
        src_desc = self.describe(src_feats, src_mask)
        tgt_desc = self.describe(tgt_feats, tgt_mask)
        s_hat = self.initial_scores(src_desc, tgt_desc)
        pair_mask = src_mask[:, :, None] & tgt_mask[:, None, :]

        # 2. Bilateral pairs: repositioning + 3D nearest neighbours, or the best rows/columns of S_hat.
        valid_transform = torch.ones(src_xyz.shape[0], dtype=torch.bool, device=src_xyz.device)
        if cfg.use_repositioning:
            if self.training and gt_transform is not None and cfg.use_gt_in_training:
                transform = gt_transform
            else:
                log_dual = log_dual_softmax_assignment(
                    s_hat, s_hat.new_zeros(src_mask.shape), s_hat.new_zeros(tgt_mask.shape), src_mask, tgt_mask
                )
                transform, valid_transform = self.reposition(src_xyz, tgt_xyz, log_dual, src_mask, tgt_mask)
            with torch.no_grad():
                dist = _pairwise_distance(apply_transform(transform, src_xyz), tgt_xyz)
                src_pairs = dist.masked_fill(~tgt_mask[:, None, :], math.inf).argmin(dim=2)
                tgt_pairs = dist.masked_fill(~src_mask[:, :, None], math.inf).argmin(dim=1)
        else:
            transform = torch.eye(4, dtype=src_xyz.dtype, device=src_xyz.device).repeat(src_xyz.shape[0], 1, 1)
            with torch.no_grad():
                masked = s_hat.masked_fill(~pair_mask, -math.inf)
                src_pairs = masked.argmax(dim=2)
                tgt_pairs = masked.argmax(dim=1)

        # 3. Global consistency (FOSC) alpha, always reported; encoded by h2 when enabled.
        paired_tgt_xyz = _gather_rows(tgt_xyz, src_pairs)  # (B, M, 3)
        paired_src_xyz = _gather_rows(src_xyz, tgt_pairs)  # (B, N, 3)
        compat = self.compat
        sigma = compat.sigma if compat is not None else torch.tensor(cfg.sigma_init)
        with torch.set_grad_enabled(torch.is_grad_enabled() and compat is not None):
            src_alpha = spatial_consistency(src_xyz, paired_tgt_xyz, src_mask, sigma)
            tgt_alpha = spatial_consistency(tgt_xyz, paired_src_xyz, tgt_mask, sigma)

        # 4. Matchability tau from [v_hat, h^{X<-Y}] (Eq. imatcher_eq_tau).
        if cfg.use_bilateral:
            src_pair_feat = self.pair_proj(torch.cat([src_desc, _gather_rows(tgt_desc, src_pairs)], dim=-1))
            tgt_pair_feat = self.pair_proj(torch.cat([tgt_desc, _gather_rows(src_desc, tgt_pairs)], dim=-1))
        else:
            src_pair_feat = self.pair_proj(src_desc)
            tgt_pair_feat = self.pair_proj(tgt_desc)
        if compat is not None:
            both_alpha = torch.cat([src_alpha, tgt_alpha], dim=1)
            both_mask = torch.cat([src_mask, tgt_mask], dim=1)
            v_hat = compat.encode(both_alpha, both_mask)
            src_in = torch.cat([v_hat[:, : src_alpha.shape[1]], src_pair_feat], dim=-1)
            tgt_in = torch.cat([v_hat[:, src_alpha.shape[1] :], tgt_pair_feat], dim=-1)
        else:
            src_in, tgt_in = src_pair_feat, tgt_pair_feat
        src_logit = self.matchability(src_in)
        tgt_logit = self.matchability(tgt_in)

        # 5. Fusion: S = (tau^X tau^Y^T) o softmax_row(S_hat) o softmax_col(S_hat).
        log_scores = log_dual_softmax_assignment(
            s_hat, F.logsigmoid(src_logit), F.logsigmoid(tgt_logit), src_mask, tgt_mask
        )
        scores = log_scores.exp()
        return MatchResult(
            scores=scores,
            log_scores=log_scores,
            initial_scores=s_hat.masked_fill(~pair_mask, 0.0),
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

