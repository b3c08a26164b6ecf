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

What is small: the backbone is KPConv-free (:mod:`.mini_backbone`: rotation-invariant point-pair-feature
convolutions over the grid levels, decoded back to the fine points), the transformer
(:mod:`.mini_attention`) has ``num_blocks`` blocks of geometric self-attention (distance and angular
embedding, as upstream's) and cross-attention, and the local-to-global registration is a compact
re-implementation (one hypothesis per patch pair, the best by inlier count, then a few inlier re-weighted
Procrustes steps). Everything is ours; nothing is copied from upstream.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from imatcher_core.geometry import apply_transform
from imatcher_core.sinkhorn import LearnableLogOptimalTransport

from .mini_attention import MiniTransformer
from .mini_backbone import MiniBackbone
from .registration import LocalGlobalRegistration

__all__ = [
    "LocalGlobalRegistration",
    "MiniBackbone",
    "MiniConfig",
    "MiniGeoTransformer",
    "MiniTransformer",
    "SuperPointMatching",
    "SuperPointTargetGenerator",
    "build_data_dict",
    "grid_subsample",
    "node_overlaps",
    "point_to_node_partition",
    "superpoint_overlaps",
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
    num_neighbors: int = 16  # k-NN of the point-pair convolutions at the fine level (and of the strided ones)
    coarse_neighbors: int = 12  # k-NN of the point-pair convolutions within the coarser levels
    descriptor_radii: tuple[float, ...] = (1.25, 2.5, 3.75)  # the superpoints' PPF histograms, in coarse voxels
    descriptor_bins: int = 6
    num_heads: int = 4
    num_blocks: int = 2  # (geometric self-attention, cross-attention) blocks
    sigma_d: float = 0.2  # distance unit of the geometric embedding (upstream's 3DMatch sigma_d; KITTI 4.8)
    sigma_a: float = 15.0  # angle unit of the geometric embedding, degrees (upstream's)
    angle_k: int = 3  # nearest superpoints of the angular embedding (upstream's)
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


def superpoint_overlaps(ref_points: Tensor, src_points: Tensor, ref_nodes: Tensor, src_nodes: Tensor,
                        transform: Tensor, radius: float) -> tuple[Tensor, Tensor]:  # fmt: skip
    """:func:`node_overlaps` of two clouds' patches, each fine point owned by its nearest superpoint.

    Args:
        ref_points: :math:`(N, 3)` reference fine points.
        src_points: :math:`(M, 3)` source fine points.
        ref_nodes: :math:`(N_c, 3)` reference superpoints.
        src_nodes: :math:`(M_c, 3)` source superpoints.
        transform: :math:`(4, 4)` source -> reference.
        radius: the GT matching radius.

    Returns:
        ``(indices (G, 2) long, overlaps (G,))`` as :func:`node_overlaps`.
    """
    ref_owner = point_to_node_partition(ref_points, ref_nodes, 1)[0]
    src_owner = point_to_node_partition(src_points, src_nodes, 1)[0]
    return node_overlaps(ref_points, src_points, ref_owner, src_owner, ref_nodes.shape[0], src_nodes.shape[0],
                         transform, radius)  # fmt: skip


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
        self.transformer = MiniTransformer(cfg.hidden_dim, cfg.output_dim, cfg.num_heads, sigma_d=cfg.sigma_d,
                                           num_blocks=cfg.num_blocks, sigma_a=cfg.sigma_a, angle_k=cfg.angle_k)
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
        out: dict[str, Any] = {}
        lvl = self.fine_level
        n_c, n_f = int(data_dict["lengths"][-1][0]), int(data_dict["lengths"][lvl][0])
        points_c, points_f = data_dict["points"][-1].detach(), data_dict["points"][lvl].detach()
        out.update(ref_points_c=points_c[:n_c], src_points_c=points_c[n_c:], ref_points_f=points_f[:n_f],
                   src_points_f=points_f[n_f:])  # fmt: skip
        ref = point_to_node_partition(out["ref_points_f"], out["ref_points_c"], self.num_points_in_patch)
        src = point_to_node_partition(out["src_points_f"], out["src_points_c"], self.num_points_in_patch)
        oracle = bool(data_dict.get("coarse_oracle", False)) and not self.training  # ours: an evaluation option
        if self.training or oracle:  # the GT is read in training only (and by the oracle-coarse evaluation)
            indices, overlaps = node_overlaps(out["ref_points_f"], out["src_points_f"], ref[0], src[0], n_c,
                                              points_c.shape[0] - n_c, data_dict["transform"].detach(),
                                              self.matching_radius)  # fmt: skip
            out.update(gt_node_corr_indices=indices, gt_node_corr_overlaps=overlaps)
        feats_list = self.backbone(data_dict["features"].detach(), data_dict)
        feats_c, feats_f = feats_list[-1], feats_list[0]
        ref_c, src_c = self.transformer(out["ref_points_c"], out["src_points_c"], feats_c[:n_c], feats_c[n_c:])
        out.update(ref_feats_c=F.normalize(ref_c, dim=1), src_feats_c=F.normalize(src_c, dim=1),
                   ref_feats_f=feats_f[:n_f], src_feats_f=feats_f[n_f:])  # fmt: skip
        node_corr_scores = self._node_correspondences(out, ref[1], src[1], oracle)
        self._fine(out, ref, src, node_corr_scores)
        return out

    @torch.no_grad()
    def _node_correspondences(self, out: dict[str, Any], ref_node_masks: Tensor, src_node_masks: Tensor,
                              oracle: bool) -> Tensor:  # fmt: skip
        """The superpoint pairs (into ``out``): predicted, the GT's best (oracle) or training's targets; scores."""
        ref_idx, src_idx, scores = self.coarse_matching(out["ref_feats_c"], out["src_feats_c"], ref_node_masks,
                                                        src_node_masks)  # fmt: skip
        if oracle:  # the GT superpoint pairs of largest overlap, deterministically
            overlaps = out["gt_node_corr_overlaps"]
            keep = overlaps > self.coarse_target.overlap_threshold
            order = overlaps[keep].argsort(descending=True)[: self.coarse_matching.num_correspondences]
            if order.numel():
                pairs, scores = out["gt_node_corr_indices"][keep][order], overlaps[keep][order]
                ref_idx, src_idx = pairs[:, 0], pairs[:, 1]
        if self.training:
            targets = self.coarse_target(out["gt_node_corr_indices"], out["gt_node_corr_overlaps"])
            if targets[0].numel():  # (ours) a pair without GT superpoint pairs keeps the predicted ones
                ref_idx, src_idx, scores = targets
        out.update(ref_node_corr_indices=ref_idx, src_node_corr_indices=src_idx)
        return scores

    def _fine(self, out: dict[str, Any], ref: tuple[Tensor, ...], src: tuple[Tensor, ...], node_corr_scores: Tensor
              ) -> None:  # fmt: skip
        """Patch gathering, the optimal transport's ``matching_scores`` and the fine matching (into ``out``).

        ``ref`` / ``src``: :func:`point_to_node_partition` of each cloud.
        """
        ref_i, src_i = out["ref_node_corr_indices"], out["src_node_corr_indices"]
        ref_knn, src_knn = ref[2][ref_i], src[2][src_i]  # (P, K) indices into the padded fine clouds
        ref_masks, src_masks = ref[3][ref_i], src[3][src_i]

        def padded(x: Tensor) -> Tensor:  # the zero sentinel row of the empty slots
            return torch.cat([x, torch.zeros_like(x[:1])], dim=0)

        ref_points, src_points = padded(out["ref_points_f"])[ref_knn], padded(out["src_points_f"])[src_knn]
        ref_feats, src_feats = padded(out["ref_feats_f"])[ref_knn], padded(out["src_feats_f"])[src_knn]
        out.update(ref_node_corr_knn_points=ref_points, src_node_corr_knn_points=src_points,
                   ref_node_corr_knn_masks=ref_masks, src_node_corr_knn_masks=src_masks)  # fmt: skip
        matching_scores = torch.einsum("bnd,bmd->bnm", ref_feats, src_feats) / ref_feats.shape[-1] ** 0.5
        matching_scores = self.optimal_transport(matching_scores, ref_masks, src_masks)
        out["matching_scores"] = matching_scores
        with torch.no_grad():
            if not self.fine_matching.use_dustbin:
                matching_scores = matching_scores[:, :-1, :-1]
            ref_corr, src_corr, corr_scores, transform = self.fine_matching(
                ref_points, src_points, ref_masks, src_masks, matching_scores, node_corr_scores)
        out.update(ref_corr_points=ref_corr, src_corr_points=src_corr, corr_scores=corr_scores,
                   estimated_transform=transform)
