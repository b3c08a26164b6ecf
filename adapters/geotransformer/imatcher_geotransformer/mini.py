"""A small GeoTransformer-shaped model of ours, for CPU runs of ``imatcher compare --adapter geotransformer``.

It has upstream's module layout and call contract, so :func:`imatcher_geotransformer.patch` patches it
unchanged: the children ``backbone`` (called as ``backbone(feats, data_dict)``, returns a list whose item 0
are the fine features, one row per point of the fine level, and whose last item are the coarse
features), ``transformer`` (coarse context), ``coarse_target`` (GT superpoint pairs in training mode),
``coarse_matching``, ``optimal_transport`` (:class:`imatcher_core.sinkhorn.LearnableLogOptimalTransport`)
and ``fine_matching`` (:class:`LocalGlobalRegistration`); ``num_points_in_patch``; a stacked-mode
``data_dict`` (``points`` / ``lengths`` lists of levels, reference first, fine level 1 as on 3DMatch,
``features``, ``transform`` source -> reference); patch points gathered from the fine cloud padded with a
zero sentinel row; ``matching_scores = optimal_transport(einsum(ref_knn_feats, src_knn_feats) / sqrt(C),
ref_masks, src_masks)`` and, under ``no_grad``, ``[:, :-1, :-1]`` handed to ``fine_matching``. The
``output_dict`` keys are upstream's (``ref_feats_c``, ``gt_node_corr_indices``, ``gt_node_corr_overlaps``,
``ref_node_corr_knn_points``, ``..._masks``, ``matching_scores``, ``ref_corr_points``, ``corr_scores``,
``estimated_transform``, ...). Ours, beyond upstream: ``data_dict["coarse_oracle"] = True`` in evaluation mode
replaces the predicted superpoint pairs by the GT pairs of largest overlap (an evaluation of the fine
matching alone; the fine matcher still gets no GT).

What is small: the backbone is KPConv-free (rotation-invariant point-pair features of the k nearest
fine points, two layers, pooled onto grid-subsampled superpoints, decoded back to the fine points), the
transformer is two blocks of self-attention (with a learned bias from the pairwise superpoint distances)
and cross-attention, and the local-to-global registration is a compact re-implementation (one hypothesis
per patch pair, the best by inlier count, then a few inlier re-weighted Procrustes steps). Everything is
ours; nothing is copied from upstream.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from imatcher_core.geometry import apply_transform, procrustes_unchecked
from imatcher_core.sinkhorn import LearnableLogOptimalTransport

__all__ = [
    "LocalGlobalRegistration",
    "MiniConfig",
    "MiniGeoTransformer",
    "SuperPointMatching",
    "SuperPointTargetGenerator",
    "build_data_dict",
    "grid_subsample",
    "node_overlaps",
    "point_to_node_partition",
]


@dataclass(frozen=True)
class MiniConfig:
    """The mini model's settings (upstream's 3DMatch values where they have one).

    Lengths are in metres.
    """

    voxel_size: float = 0.025  # level 0 (the input); level l is grid-subsampled at voxel_size * 2**l
    num_stages: int = 4  # levels 0..3: 2.5, 5, 10, 20 cm (upstream's 3DMatch stages); fine = 1, coarse = last
    fine_level: int = 1
    hidden_dim: int = 64  # backbone / transformer width
    output_dim: int = 64  # fine feature width C (upstream 256)
    num_neighbors: int = 16  # fine k-NN of the point-pair features
    num_heads: int = 4
    sigma_d: float = 0.2  # distance unit of the geometric attention bias (upstream's 3DMatch sigma_d; KITTI 4.8)
    num_points_in_patch: int = 32  # K (upstream 64 on 3DMatch, 128 on KITTI)
    ground_truth_matching_radius: float = 0.05  # GT superpoint overlap radius (upstream 0.05 / KITTI 0.6)
    num_correspondences: int = 64  # superpoint correspondences in evaluation (upstream 256)
    num_targets: int = 64  # GT superpoint correspondences in training (upstream 128)
    overlap_threshold: float = 0.1  # GT superpoint pairs kept in training
    num_sinkhorn_iterations: int = 100
    topk: int = 3  # fine matching: mutual top-k per patch pair
    acceptance_radius: float = 0.1  # fine matching: inlier radius of the hypotheses
    confidence_threshold: float = 0.05
    correspondence_threshold: int = 3
    num_refinement_steps: int = 5


def grid_subsample(points: Tensor, voxel_size: float) -> Tensor:
    """Barycentres of the occupied voxels of a cloud.

    Args:
        points: :math:`(N, 3)` points.
        voxel_size: the voxel edge.

    Returns:
        :math:`(M, 3)` barycentres, ``M <= N``, ordered by voxel (deterministic).
    """
    keys = torch.floor(points.double() / voxel_size).long()
    _, inverse = torch.unique(keys, dim=0, return_inverse=True)
    m = int(inverse.max()) + 1 if len(inverse) else 0
    sums = torch.zeros(m, 3, dtype=torch.float64, device=points.device).index_add_(0, inverse, points.double())
    counts = torch.zeros(m, dtype=torch.float64, device=points.device).index_add_(
        0, inverse, torch.ones_like(inverse, dtype=torch.float64))
    return (sums / counts[:, None]).to(points.dtype)


def build_data_dict(ref: Tensor, src: Tensor, transform: Tensor, config: MiniConfig) -> dict[str, Any]:
    """Upstream's stacked-mode ``data_dict`` of one pair: ``points`` / ``lengths`` per level, reference first.

    Args:
        ref: :math:`(N, 3)` reference cloud (3DMatch ``pcd0``: the dataset items' ``tgt``).
        src: :math:`(M, 3)` source cloud (``pcd1``: the items' ``src``).
        transform: :math:`(4, 4)` source -> reference (only read in training mode).
        config: the levels (``voxel_size``, ``num_stages``).

    Returns:
        ``{"points": [(N_l + M_l, 3)], "lengths": [(2,) long], "features": (N + M, 1) ones, "transform"}``.
    """
    points, lengths = [], []
    r, s = ref, src
    for level in range(config.num_stages):
        if level > 0:
            size = config.voxel_size * 2**level
            r, s = grid_subsample(r, size), grid_subsample(s, size)
        points.append(torch.cat([r, s], dim=0))
        lengths.append(torch.tensor([r.shape[0], s.shape[0]], device=ref.device))
    return {"points": points, "lengths": lengths, "features": ref.new_ones(points[0].shape[0], 1),
            "transform": transform}


def _knn(query: Tensor, support: Tensor, k: int) -> Tensor:
    """:math:`(Q, k)` indices of the ``k`` nearest support points of every query point."""
    d = torch.cdist(query, support)
    return d.topk(k=min(k, support.shape[0]), dim=1, largest=False).indices


@torch.no_grad()
def _local_geometry(points: Tensor, k: int) -> tuple[Tensor, Tensor, Tensor]:
    """Neighbour indices :math:`(N, k)`, PCA normals :math:`(N, 3)` and shape features :math:`(N, 2)`."""
    idx = _knn(points, points, k)
    nb = points[idx] - points[:, None]  # (N, k, 3)
    cov = nb.transpose(1, 2) @ nb / idx.shape[1]
    evals, evecs = torch.linalg.eigh(cov.double())
    normals = evecs[:, :, 0].to(points.dtype)
    evals = evals.clamp_min(0).to(points.dtype)
    total = evals.sum(1, keepdim=True).clamp_min(1e-12)
    shape = torch.stack([evals[:, 0] / total[:, 0], evals[:, 1] / total[:, 0]], dim=1)  # curvature, planarity
    return idx, normals, shape


def _pair_features(points: Tensor, normals: Tensor, idx: Tensor, scale: float) -> Tensor:
    """Rotation-invariant point-pair features :math:`(N, k, 4)`: distance and three absolute cosines."""
    d = points[idx] - points[:, None]
    dist = d.norm(dim=-1, keepdim=True)
    unit = d / dist.clamp_min(1e-9)
    n_i, n_j = normals[:, None].expand_as(d), normals[idx]
    cos = torch.stack([(n_i * unit).sum(-1).abs(), (n_j * unit).sum(-1).abs(), (n_i * n_j).sum(-1).abs()], -1)
    return torch.cat([dist / scale, cos], dim=-1)


def _mlp(dims: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(dims) - 1):
        layers.append(nn.Linear(dims[i], dims[i + 1]))
        if i < len(dims) - 2:
            layers += [nn.LayerNorm(dims[i + 1]), nn.ReLU()]
    return nn.Sequential(*layers)


class MiniBackbone(nn.Module):
    """``(feats, data_dict) -> [fine feats (N_f, C), coarse feats (N_c, H)]``, each cloud on its own.

    Fine: point-pair features of the ``num_neighbors`` nearest fine points, an MLP, max-pooled, plus the
    local shape (PCA eigenvalue ratios); a second layer pools the neighbours' features with the same pair
    features (a wider receptive field). Coarse: the fine features of the nearest fine points of each
    superpoint, max-pooled and mixed. Decoder: each fine point's local feature with its superpoint's,
    to the fine width ``C`` (the last ``nn.Linear`` of the module, which the adapter reads as the width).
    The input ``feats`` (upstream's ones) are accepted for the call contract and not used.
    """

    def __init__(self, config: MiniConfig) -> None:
        super().__init__()
        h = config.hidden_dim
        self.config = config
        self.edge = _mlp([4, h // 2, h])
        self.point = _mlp([h + 2, h, h])
        self.edge2 = _mlp([h + 4, h, h])  # second layer: neighbours' features with the pair geometry
        self.pool = _mlp([h, h, h])
        self.decoder = _mlp([2 * h, h, config.output_dim])

    def _cloud(self, fine: Tensor, coarse: Tensor) -> tuple[Tensor, Tensor]:
        cfg = self.config
        idx, normals, shape = _local_geometry(fine, cfg.num_neighbors)
        scale = cfg.voxel_size * 2 ** (cfg.fine_level + 2)
        pair = _pair_features(fine, normals, idx, scale)
        edge = self.edge(pair).amax(dim=1)  # (N_f, H)
        local = self.point(torch.cat([edge, shape], dim=1))
        local = local + self.edge2(torch.cat([local[idx], pair], dim=-1)).amax(dim=1)  # a wider receptive field
        with torch.no_grad():
            near = _knn(coarse, fine, 2 * cfg.num_points_in_patch)  # (N_c, k) fine points of each superpoint
            owner = _knn(fine, coarse, 1)[:, 0]  # (N_f,) nearest superpoint
        feats_c = self.pool(local[near].amax(dim=1))
        feats_f = self.decoder(torch.cat([local, feats_c[owner]], dim=1))
        return feats_f, feats_c

    def forward(self, feats: Tensor, data_dict: dict[str, Any]) -> list[Tensor]:
        """Fine and coarse features of the stacked pair (reference rows first)."""
        lvl = self.config.fine_level
        fine, coarse = data_dict["points"][lvl], data_dict["points"][-1]
        nf, nc = int(data_dict["lengths"][lvl][0]), int(data_dict["lengths"][-1][0])
        ref_f, ref_c = self._cloud(fine[:nf], coarse[:nc])
        src_f, src_c = self._cloud(fine[nf:], coarse[nc:])
        return [torch.cat([ref_f, src_f]), torch.cat([ref_c, src_c])]


class MiniTransformer(nn.Module):
    """Geometric self-attention and cross-attention over the superpoints of the two clouds (ours, small).

    Self-attention logits get a bias learned from the sinusoidal embedding of the pairwise superpoint
    distances (``sigma_d`` apart per unit; rotation-invariant geometry, in the spirit of upstream's
    geometric structure embedding without its angular part); cross-attention has none (the clouds are not
    aligned). ``num_blocks`` of (self, cross), each with a residual and LayerNorm, then a linear output.
    """

    def __init__(self, hidden_dim: int, output_dim: int, num_heads: int, sigma_d: float = 0.2,
                 num_blocks: int = 2, embed_dim: int = 16) -> None:  # fmt: skip
        super().__init__()
        self.num_heads, self.sigma_d, self.embed_dim = num_heads, sigma_d, embed_dim
        self.geometry = nn.Sequential(nn.Linear(embed_dim, hidden_dim // 2), nn.ReLU(),
                                      nn.Linear(hidden_dim // 2, num_blocks * num_heads))  # fmt: skip
        self.self_attn = nn.ModuleList(nn.MultiheadAttention(hidden_dim, num_heads, batch_first=True)
                                       for _ in range(num_blocks))  # fmt: skip
        self.cross_attn = nn.ModuleList(nn.MultiheadAttention(hidden_dim, num_heads, batch_first=True)
                                        for _ in range(num_blocks))  # fmt: skip
        self.norms = nn.ModuleList(nn.LayerNorm(hidden_dim) for _ in range(2 * num_blocks))
        self.out = nn.Linear(hidden_dim, output_dim)

    def _bias(self, points: Tensor) -> Tensor:
        """:math:`(blocks, heads, N, N)` attention biases from the pairwise distances of :math:`(N, 3)` points."""
        d = torch.cdist(points, points) / self.sigma_d  # (N, N)
        freq = torch.exp(torch.arange(0, self.embed_dim, 2, device=points.device, dtype=points.dtype)
                         * (-math.log(10000.0) / self.embed_dim))  # fmt: skip
        angles = d[..., None] * freq
        emb = torch.cat([angles.sin(), angles.cos()], dim=-1)  # (N, N, E)
        bias = self.geometry(emb)  # (N, N, blocks * heads)
        n = points.shape[0]
        return bias.permute(2, 0, 1).reshape(len(self.self_attn), self.num_heads, n, n)

    def forward(self, ref_points: Tensor, src_points: Tensor, ref_feats: Tensor, src_feats: Tensor
                ) -> tuple[Tensor, Tensor]:  # fmt: skip
        """``(ref points (N, 3), src points (M, 3), ref (N, H), src (M, H)) -> (ref (N, C), src (M, C))``."""
        r, s = ref_feats[None], src_feats[None]
        ref_bias, src_bias = self._bias(ref_points), self._bias(src_points)
        for i, (self_attn, cross_attn) in enumerate(zip(self.self_attn, self.cross_attn)):
            norm_self, norm_cross = self.norms[2 * i], self.norms[2 * i + 1]
            r = norm_self(r + self_attn(r, r, r, attn_mask=ref_bias[i], need_weights=False)[0])
            s = norm_self(s + self_attn(s, s, s, attn_mask=src_bias[i], need_weights=False)[0])
            r, s = (norm_cross(r + cross_attn(r, s, s, need_weights=False)[0]),
                    norm_cross(s + cross_attn(s, r, r, need_weights=False)[0]))  # fmt: skip
        return self.out(r[0]), self.out(s[0])


def point_to_node_partition(points: Tensor, nodes: Tensor, k: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Each point to its nearest node; the ``k`` nearest own points of every node.

    Args:
        points: :math:`(N, 3)` fine points.
        nodes: :math:`(M, 3)` superpoints.
        k: points per patch.

    Returns:
        ``(owner (N,) long, node_masks (M,) bool: nodes owning a point, knn_indices (M, k) long: N for
        empty slots, knn_masks (M, k) bool)``.
    """
    d = torch.cdist(nodes, points)  # (M, N)
    owner = d.argmin(0)
    node_masks = torch.zeros(nodes.shape[0], dtype=torch.bool, device=points.device)
    node_masks[owner] = True
    mine = owner[None, :] == torch.arange(nodes.shape[0], device=points.device)[:, None]
    d = d.masked_fill(~mine, math.inf)
    idx = d.topk(k=min(k, points.shape[0]), dim=1, largest=False).indices
    masks = torch.gather(mine, 1, idx)
    idx = idx.masked_fill(~masks, points.shape[0])
    if idx.shape[1] < k:  # fewer points than k: pad with empty slots
        pad = k - idx.shape[1]
        idx = torch.cat([idx, idx.new_full((idx.shape[0], pad), points.shape[0])], 1)
        masks = torch.cat([masks, masks.new_zeros(masks.shape[0], pad)], 1)
    return owner, node_masks, idx, masks


@torch.no_grad()
def node_overlaps(ref_points: Tensor, src_points: Tensor, ref_owner: Tensor, src_owner: Tensor, num_ref_nodes: int,
                  num_src_nodes: int, transform: Tensor, radius: float) -> tuple[Tensor, Tensor]:  # fmt: skip
    """GT superpoint correspondences and their overlaps (ours).

    The overlap of reference patch ``i`` and source patch ``j`` is the mean of the share of ``i``'s points
    with a GT-moved point of ``j`` within ``radius`` and the share of ``j``'s points with a point of ``i``
    within it.

    Args:
        ref_points: :math:`(N, 3)` reference fine points.
        src_points: :math:`(M, 3)` source fine points.
        ref_owner: :math:`(N,)` their superpoints.
        src_owner: :math:`(M,)`.
        num_ref_nodes: reference superpoints.
        num_src_nodes: source superpoints.
        transform: :math:`(4, 4)` source -> reference.
        radius: the GT matching radius.

    Returns:
        ``(indices (G, 2) long: (reference, source) superpoint, overlaps (G,))`` for the pairs with an overlap > 0.
    """
    moved = apply_transform(transform.to(src_points), src_points)
    close = (torch.cdist(ref_points, moved) < radius).to(ref_points.dtype)  # (N, M)
    ref_hot = F.one_hot(ref_owner, num_ref_nodes).to(close)  # (N, Nc)
    src_hot = F.one_hot(src_owner, num_src_nodes).to(close)  # (M, Mc)
    ref_hit = ((close @ src_hot) > 0).to(close)  # (N, Mc): point a has a partner in patch j
    src_hit = ((close.T @ ref_hot) > 0).to(close)  # (M, Nc)
    ref_share = (ref_hot.T @ ref_hit) / ref_hot.sum(0).clamp_min(1)[:, None]  # (Nc, Mc)
    src_share = (src_hit.T @ src_hot) / src_hot.sum(0).clamp_min(1)[None, :]  # (Nc, Mc)
    overlap = 0.5 * (ref_share + src_share)
    indices = (overlap > 0).nonzero()
    return indices, overlap[indices[:, 0], indices[:, 1]]


class SuperPointMatching(nn.Module):
    """Top superpoint pairs by dual-normalised Gaussian feature similarity (evaluation's coarse matching)."""

    def __init__(self, num_correspondences: int) -> None:
        super().__init__()
        self.num_correspondences = num_correspondences

    def forward(self, ref_feats: Tensor, src_feats: Tensor, ref_masks: Tensor, src_masks: Tensor
                ) -> tuple[Tensor, Tensor, Tensor]:  # fmt: skip
        """``(ref (N, C), src (M, C) normalised, masks) -> (ref index (P,), src index (P,), scores (P,))``."""
        sim = torch.exp(-torch.cdist(ref_feats, src_feats).square())
        sim = sim * (ref_masks[:, None] & src_masks[None, :])
        sim = (sim / sim.sum(1, keepdim=True).clamp_min(1e-12)) * (sim / sim.sum(0, keepdim=True).clamp_min(1e-12))
        top = sim.flatten().topk(min(self.num_correspondences, sim.numel()))
        n = sim.shape[1]
        return top.indices // n, top.indices % n, top.values


class SuperPointTargetGenerator(nn.Module):
    """Training's superpoint pairs: GT pairs above the overlap threshold, a random ``num_targets`` of them."""

    def __init__(self, num_targets: int, overlap_threshold: float) -> None:
        super().__init__()
        self.num_targets = num_targets
        self.overlap_threshold = overlap_threshold

    def forward(self, gt_corr_indices: Tensor, gt_corr_overlaps: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``(indices (G, 2), overlaps (G,)) -> (ref index (P,), src index (P,), overlaps (P,))``."""
        keep = (gt_corr_overlaps > self.overlap_threshold).nonzero()[:, 0]
        if keep.numel() > self.num_targets:
            keep = keep[torch.randperm(keep.numel(), device=keep.device)[: self.num_targets]]
        return gt_corr_indices[keep, 0], gt_corr_indices[keep, 1], gt_corr_overlaps[keep]


class LocalGlobalRegistration(nn.Module):
    """Fine correspondences and the pose, with upstream's constructor and call contract (our implementation).

    ``forward(ref_knn_points (P, K, 3), src_knn_points (P, K, 3), ref_knn_masks (P, K), src_knn_masks (P, K),
    score_mat (P, K, K) LOG scores (K+1 with use_dustbin), global_scores (P,))`` exponentiates ``score_mat``,
    keeps the mutual top-``k`` entries above ``confidence_threshold`` inside the masks (their union over the
    patch pairs are the correspondences), solves one weighted Procrustes per patch pair with at least
    ``correspondence_threshold`` of them, keeps the hypothesis with the most correspondences within
    ``acceptance_radius`` and refines it ``num_refinement_steps`` times on its inliers. Returns
    ``(ref_corr_points (C, 3), src_corr_points (C, 3), corr_scores (C,), estimated_transform (4, 4))``.
    """

    def __init__(self, k: int, acceptance_radius: float, mutual: bool = True, confidence_threshold: float = 0.05,
                 use_dustbin: bool = False, use_global_score: bool = False, correspondence_threshold: int = 3,
                 correspondence_limit: int | None = None, num_refinement_steps: int = 5) -> None:  # fmt: skip
        super().__init__()
        self.k = k
        self.acceptance_radius = acceptance_radius
        self.mutual = mutual
        self.confidence_threshold = confidence_threshold
        self.use_dustbin = use_dustbin
        self.use_global_score = use_global_score
        self.correspondence_threshold = correspondence_threshold
        self.correspondence_limit = correspondence_limit
        self.num_refinement_steps = num_refinement_steps

    def _corr_mask(self, scores: Tensor, ref_masks: Tensor, src_masks: Tensor) -> Tensor:
        k = min(self.k, scores.shape[1], scores.shape[2])
        kth_row = scores.topk(k, dim=2).values[:, :, -1:]
        kth_col = scores.topk(k, dim=1).values[:, -1:, :]
        row_ok, col_ok = scores >= kth_row, scores >= kth_col
        corr = (row_ok & col_ok) if self.mutual else (row_ok | col_ok)
        return corr & (scores > self.confidence_threshold) & ref_masks[:, :, None] & src_masks[:, None, :]

    def forward(self, ref_knn_points: Tensor, src_knn_points: Tensor, ref_knn_masks: Tensor, src_knn_masks: Tensor,
                score_mat: Tensor, global_scores: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:  # fmt: skip
        """See the class docstring."""
        eye = torch.eye(4, dtype=ref_knn_points.dtype, device=ref_knn_points.device)
        scores = torch.exp(score_mat)
        if self.use_dustbin:
            scores = scores[:, :-1, :-1]
        if scores.shape[0] == 0:
            empty = ref_knn_points.new_zeros(0, 3)
            return empty, empty.clone(), ref_knn_points.new_zeros(0), eye
        corr = self._corr_mask(scores, ref_knn_masks, src_knn_masks)
        if self.use_global_score:
            scores = scores * global_scores.view(-1, 1, 1)
        weights = scores * corr
        b, i, j = torch.nonzero(corr, as_tuple=True)
        ref_corr, src_corr, corr_scores = ref_knn_points[b, i], src_knn_points[b, j], scores[b, i, j]
        if corr_scores.numel() < 3:
            return ref_corr, src_corr, corr_scores, eye
        # one hypothesis per patch pair with enough correspondences
        enough = corr.flatten(1).sum(1) >= self.correspondence_threshold
        p, kr, ks = scores.shape
        src_all = src_knn_points[:, None, :, :].expand(p, kr, ks, 3).reshape(p, kr * ks, 3)
        ref_all = ref_knn_points[:, :, None, :].expand(p, kr, ks, 3).reshape(p, kr * ks, 3)
        hyps, valid = procrustes_unchecked(src_all[enough], ref_all[enough], weights[enough].flatten(1))
        hyps = hyps[valid]
        best = eye
        if hyps.shape[0]:
            residual = (apply_transform(hyps, src_corr[None].expand(hyps.shape[0], -1, 3)) - ref_corr).norm(dim=-1)
            best = hyps[(residual < self.acceptance_radius).sum(1).argmax()]
        for _ in range(self.num_refinement_steps):
            inliers = (apply_transform(best, src_corr) - ref_corr).norm(dim=-1) < self.acceptance_radius
            if int(inliers.sum()) < 3:
                break
            t, ok = procrustes_unchecked(src_corr[None], ref_corr[None], (corr_scores * inliers)[None])
            if not bool(ok[0]):
                break
            best = t[0]
        return ref_corr, src_corr, corr_scores, best


class MiniGeoTransformer(nn.Module):
    """The mini model: ``forward(data_dict) -> output_dict`` as upstream's ``GeoTransformer`` (see the module)."""

    def __init__(self, config: MiniConfig | None = None) -> None:
        super().__init__()
        cfg = config or MiniConfig()
        self.config = cfg
        self.num_points_in_patch = cfg.num_points_in_patch
        self.matching_radius = cfg.ground_truth_matching_radius
        self.fine_level = cfg.fine_level
        self.backbone = MiniBackbone(cfg)
        self.transformer = MiniTransformer(cfg.hidden_dim, cfg.output_dim, cfg.num_heads, sigma_d=cfg.sigma_d)
        self.coarse_target = SuperPointTargetGenerator(cfg.num_targets, cfg.overlap_threshold)
        self.coarse_matching = SuperPointMatching(cfg.num_correspondences)
        self.fine_matching = LocalGlobalRegistration(
            cfg.topk, cfg.acceptance_radius, mutual=True, confidence_threshold=cfg.confidence_threshold,
            use_dustbin=False, use_global_score=False, correspondence_threshold=cfg.correspondence_threshold,
            num_refinement_steps=cfg.num_refinement_steps,
        )
        self.optimal_transport = LearnableLogOptimalTransport(cfg.num_sinkhorn_iterations)

    def forward(self, data_dict: dict[str, Any]) -> dict[str, Any]:
        """One pair in upstream's stacked mode (:func:`build_data_dict`) -> upstream's ``output_dict``."""
        output_dict: dict[str, Any] = {}
        feats = data_dict["features"].detach()
        lvl = self.fine_level
        ref_length_c = int(data_dict["lengths"][-1][0])
        ref_length_f = int(data_dict["lengths"][lvl][0])
        points_c = data_dict["points"][-1].detach()
        points_f = data_dict["points"][lvl].detach()
        ref_points_c, src_points_c = points_c[:ref_length_c], points_c[ref_length_c:]
        ref_points_f, src_points_f = points_f[:ref_length_f], points_f[ref_length_f:]
        output_dict.update(ref_points_c=ref_points_c, src_points_c=src_points_c, ref_points_f=ref_points_f,
                           src_points_f=src_points_f)  # fmt: skip

        k = self.num_points_in_patch
        ref_owner, ref_node_masks, ref_node_knn_indices, ref_node_knn_masks = point_to_node_partition(
            ref_points_f, ref_points_c, k)
        src_owner, src_node_masks, src_node_knn_indices, src_node_knn_masks = point_to_node_partition(
            src_points_f, src_points_c, k)
        ref_padded_points_f = torch.cat([ref_points_f, torch.zeros_like(ref_points_f[:1])], dim=0)
        src_padded_points_f = torch.cat([src_points_f, torch.zeros_like(src_points_f[:1])], dim=0)
        ref_node_knn_points = ref_padded_points_f[ref_node_knn_indices]
        src_node_knn_points = src_padded_points_f[src_node_knn_indices]

        oracle = bool(data_dict.get("coarse_oracle", False)) and not self.training  # ours: an evaluation option
        if self.training or oracle:  # the GT is read in training only (and by the oracle-coarse evaluation)
            gt_node_corr_indices, gt_node_corr_overlaps = node_overlaps(
                ref_points_f, src_points_f, ref_owner, src_owner, ref_points_c.shape[0], src_points_c.shape[0],
                data_dict["transform"].detach(), self.matching_radius)
            output_dict.update(gt_node_corr_indices=gt_node_corr_indices, gt_node_corr_overlaps=gt_node_corr_overlaps)

        feats_list = self.backbone(feats, data_dict)
        feats_c, feats_f = feats_list[-1], feats_list[0]
        ref_feats_c, src_feats_c = self.transformer(ref_points_c, src_points_c, feats_c[:ref_length_c],
                                                    feats_c[ref_length_c:])  # fmt: skip
        ref_feats_c_norm, src_feats_c_norm = F.normalize(ref_feats_c, dim=1), F.normalize(src_feats_c, dim=1)
        output_dict.update(ref_feats_c=ref_feats_c_norm, src_feats_c=src_feats_c_norm)
        ref_feats_f, src_feats_f = feats_f[:ref_length_f], feats_f[ref_length_f:]
        output_dict.update(ref_feats_f=ref_feats_f, src_feats_f=src_feats_f)

        with torch.no_grad():
            ref_node_corr_indices, src_node_corr_indices, node_corr_scores = self.coarse_matching(
                ref_feats_c_norm, src_feats_c_norm, ref_node_masks, src_node_masks)
            if oracle:  # the GT superpoint pairs of largest overlap, deterministically
                keep = gt_node_corr_overlaps > self.coarse_target.overlap_threshold
                order = gt_node_corr_overlaps[keep].argsort(descending=True)[: self.coarse_matching.num_correspondences]
                if order.numel():
                    pairs, node_corr_scores = gt_node_corr_indices[keep][order], gt_node_corr_overlaps[keep][order]
                    ref_node_corr_indices, src_node_corr_indices = pairs[:, 0], pairs[:, 1]
            if self.training:
                targets = self.coarse_target(gt_node_corr_indices, gt_node_corr_overlaps)
                if targets[0].numel():  # (ours) a pair without GT superpoint pairs keeps the predicted ones
                    ref_node_corr_indices, src_node_corr_indices, node_corr_scores = targets
        output_dict.update(ref_node_corr_indices=ref_node_corr_indices, src_node_corr_indices=src_node_corr_indices)

        ref_node_corr_knn_indices = ref_node_knn_indices[ref_node_corr_indices]
        src_node_corr_knn_indices = src_node_knn_indices[src_node_corr_indices]
        ref_node_corr_knn_masks = ref_node_knn_masks[ref_node_corr_indices]
        src_node_corr_knn_masks = src_node_knn_masks[src_node_corr_indices]
        ref_node_corr_knn_points = ref_node_knn_points[ref_node_corr_indices]
        src_node_corr_knn_points = src_node_knn_points[src_node_corr_indices]
        ref_padded_feats_f = torch.cat([ref_feats_f, torch.zeros_like(ref_feats_f[:1])], dim=0)
        src_padded_feats_f = torch.cat([src_feats_f, torch.zeros_like(src_feats_f[:1])], dim=0)
        ref_node_corr_knn_feats = ref_padded_feats_f[ref_node_corr_knn_indices]
        src_node_corr_knn_feats = src_padded_feats_f[src_node_corr_knn_indices]
        output_dict.update(
            ref_node_corr_knn_points=ref_node_corr_knn_points, src_node_corr_knn_points=src_node_corr_knn_points,
            ref_node_corr_knn_masks=ref_node_corr_knn_masks, src_node_corr_knn_masks=src_node_corr_knn_masks,
        )

        matching_scores = torch.einsum("bnd,bmd->bnm", ref_node_corr_knn_feats, src_node_corr_knn_feats)
        matching_scores = matching_scores / feats_f.shape[1] ** 0.5
        matching_scores = self.optimal_transport(matching_scores, ref_node_corr_knn_masks, src_node_corr_knn_masks)
        output_dict["matching_scores"] = matching_scores

        with torch.no_grad():
            if not self.fine_matching.use_dustbin:
                matching_scores = matching_scores[:, :-1, :-1]
            ref_corr_points, src_corr_points, corr_scores, estimated_transform = self.fine_matching(
                ref_node_corr_knn_points, src_node_corr_knn_points, ref_node_corr_knn_masks,
                src_node_corr_knn_masks, matching_scores, node_corr_scores)
            output_dict.update(ref_corr_points=ref_corr_points, src_corr_points=src_corr_points,
                               corr_scores=corr_scores, estimated_transform=estimated_transform)
        return output_dict
