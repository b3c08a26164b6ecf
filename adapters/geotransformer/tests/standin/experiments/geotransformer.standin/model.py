"""Stand-in for ``experiments/geotransformer.*/model.py`` (GeoTransformer.forward, model.py:169-196).

What is reproduced exactly (the adapter depends on it): the children ``backbone`` (called as
``backbone(feats, data_dict)``, returns a list whose item 0 are the fine features, one row per
point of the fine level), ``coarse_matching``, ``coarse_target`` (GT superpoint pairs in training
mode), ``fine_matching`` (LocalGlobalRegistration) and ``optimal_transport``
(LearnableLogOptimalTransport); ``num_points_in_patch``; stacked-mode ``data_dict`` with
``points``/``lengths`` lists (fine level 1 on 3DMatch/KITTI, 0 on ModelNet) and ``transform``
(source -> reference; with upstream's ``neighbors`` tables, as the stand-in collate of
``geotransformer/utils/data.py`` gives them, the fine features are of the neighbourhood centroids, gathered
with ``view`` as KPConv does); patch points gathered from the fine cloud padded with a zero sentinel row,
``scores = einsum('bnd,bmd->bnm') / sqrt(C)``, ``self.optimal_transport(scores, ref_masks, src_masks)``
into ``output_dict['matching_scores']``, then under ``no_grad`` ``[:, :-1, :-1]`` (no dustbin) to
``self.fine_matching(...)``. Backbone, transformer and superpoint matching are tiny stand-ins.
"""

import math
from types import SimpleNamespace

import torch
from geotransformer.modules.geotransformer import LocalGlobalRegistration
from geotransformer.modules.sinkhorn import LearnableLogOptimalTransport
from torch import nn
from torch.nn import functional as F


def make_cfg(num_points_in_patch=8, output_dim=16, num_correspondences=6, fine_level=1, iterations=100):
    ns = SimpleNamespace
    return ns(
        model=ns(num_points_in_patch=num_points_in_patch, ground_truth_matching_radius=0.3,
                 num_sinkhorn_iterations=iterations),
        backbone=ns(output_dim=output_dim, fine_level=fine_level),
        coarse_matching=ns(num_correspondences=num_correspondences, num_targets=num_correspondences),
        fine_matching=ns(topk=2, acceptance_radius=0.3, mutual=True, confidence_threshold=0.05, use_dustbin=False,
                         use_global_score=False, correspondence_threshold=3, correspondence_limit=None,
                         num_refinement_steps=5),
        fine_loss=ns(positive_radius=0.1),
    )


def _partition(points, nodes, k):
    """Point-to-node partition: each point to its nearest node, K nearest own points per node."""
    d = torch.cdist(nodes, points) ** 2  # (M, N)
    owner = d.argmin(0)
    node_masks = torch.zeros(nodes.shape[0], dtype=torch.bool, device=points.device)
    node_masks[owner] = True
    mine = owner[None, :] == torch.arange(nodes.shape[0], device=points.device)[:, None]
    d = d.masked_fill(~mine, 1e12)
    idx = d.topk(k=min(k, points.shape[0]), dim=1, largest=False).indices
    masks = torch.gather(mine, 1, idx)
    idx = idx.masked_fill(~masks, points.shape[0])
    return node_masks, idx, masks


class Backbone(nn.Module):
    """(feats, data_dict) -> [fine feats (N_f, C), coarse feats (N_c, C)]."""

    def __init__(self, output_dim, fine_level):
        super().__init__()
        self.fine_level = fine_level
        self.mlp = nn.Sequential(nn.Linear(3, 32), nn.ReLU(), nn.Linear(32, output_dim))

    def forward(self, feats, data_dict):
        points = data_dict["points"][self.fine_level]
        if "neighbors" in data_dict:  # a collated batch: the neighbourhood centroids, gathered as KPConv gathers
            idx = data_dict["neighbors"][self.fine_level]
            padded = torch.cat([points, torch.zeros_like(points[:1])], dim=0)
            nb = padded.index_select(0, idx.view(-1)).view(*idx.shape, 3)  # view: as upstream's index_select
            valid = (idx < points.shape[0]).unsqueeze(-1).to(points.dtype)
            points = (nb * valid).sum(1) / valid.sum(1).clamp_min(1.0)
        fine = self.mlp(points)
        coarse = self.mlp(data_dict["points"][-1])
        return [fine * feats[:1].sum(), coarse]


class SuperPointMatching(nn.Module):
    def __init__(self, num_correspondences):
        super().__init__()
        self.num_correspondences = num_correspondences

    def forward(self, ref_feats, src_feats, ref_masks, src_masks):
        sim = ref_feats @ src_feats.T
        sim = sim.masked_fill(~(ref_masks[:, None] & src_masks[None, :]), -1e9)
        top = sim.flatten().topk(min(self.num_correspondences, sim.numel()))
        n = sim.shape[1]
        return top.indices // n, top.indices % n, torch.sigmoid(top.values)


class SuperPointTargetGenerator(nn.Module):
    def __init__(self, num_targets):
        super().__init__()
        self.num_targets = num_targets

    def forward(self, gt_corr_indices, gt_corr_overlaps):
        keep = gt_corr_overlaps.argsort(descending=True)[: self.num_targets]
        return gt_corr_indices[keep, 0], gt_corr_indices[keep, 1], gt_corr_overlaps[keep]


class GeoTransformer(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.num_points_in_patch = cfg.model.num_points_in_patch
        self.matching_radius = cfg.model.ground_truth_matching_radius
        self.fine_level = cfg.backbone.fine_level
        self.backbone = Backbone(cfg.backbone.output_dim, cfg.backbone.fine_level)
        self.coarse_target = SuperPointTargetGenerator(cfg.coarse_matching.num_targets)
        self.coarse_matching = SuperPointMatching(cfg.coarse_matching.num_correspondences)
        fm = cfg.fine_matching
        self.fine_matching = LocalGlobalRegistration(
            fm.topk, fm.acceptance_radius, mutual=fm.mutual, confidence_threshold=fm.confidence_threshold,
            use_dustbin=fm.use_dustbin, use_global_score=fm.use_global_score,
        )
        self.optimal_transport = LearnableLogOptimalTransport(cfg.model.num_sinkhorn_iterations)

    def forward(self, data_dict):
        output_dict = {}
        feats = data_dict["features"].detach()
        transform = data_dict["transform"].detach()
        lvl = self.fine_level
        ref_length_c = data_dict["lengths"][-1][0].item()
        ref_length_f = data_dict["lengths"][lvl][0].item()
        points_c = data_dict["points"][-1].detach()
        points_f = data_dict["points"][lvl].detach()
        ref_points_c, src_points_c = points_c[:ref_length_c], points_c[ref_length_c:]
        ref_points_f, src_points_f = points_f[:ref_length_f], points_f[ref_length_f:]
        output_dict.update(ref_points_c=ref_points_c, src_points_c=src_points_c, ref_points_f=ref_points_f,
                           src_points_f=src_points_f)

        ref_node_masks, ref_node_knn_indices, ref_node_knn_masks = _partition(
            ref_points_f, ref_points_c, self.num_points_in_patch)
        src_node_masks, src_node_knn_indices, src_node_knn_masks = _partition(
            src_points_f, src_points_c, self.num_points_in_patch)
        ref_padded_points_f = torch.cat([ref_points_f, torch.zeros_like(ref_points_f[:1])], dim=0)
        src_padded_points_f = torch.cat([src_points_f, torch.zeros_like(src_points_f[:1])], dim=0)
        ref_node_knn_points = ref_padded_points_f[ref_node_knn_indices]
        src_node_knn_points = src_padded_points_f[src_node_knn_indices]

        # GT superpoint pairs: nodes closer than the matching radius under the GT pose.
        moved_c = src_points_c @ transform[:3, :3].T + transform[:3, 3]
        close = (torch.cdist(ref_points_c, moved_c) < self.matching_radius) & ref_node_masks[:, None]
        close = close & src_node_masks[None, :]
        gt_node_corr_indices = close.nonzero()
        gt_node_corr_overlaps = torch.ones(gt_node_corr_indices.shape[0], device=points_f.device)

        feats_list = self.backbone(feats, data_dict)
        feats_c, feats_f = feats_list[-1], feats_list[0]
        ref_feats_c = F.normalize(feats_c[:ref_length_c], dim=1)
        src_feats_c = F.normalize(feats_c[ref_length_c:], dim=1)
        ref_feats_f, src_feats_f = feats_f[:ref_length_f], feats_f[ref_length_f:]
        output_dict.update(ref_feats_f=ref_feats_f, src_feats_f=src_feats_f, ref_feats_c=ref_feats_c,
                           src_feats_c=src_feats_c, gt_node_corr_indices=gt_node_corr_indices,
                           gt_node_corr_overlaps=gt_node_corr_overlaps)

        with torch.no_grad():
            ref_node_corr_indices, src_node_corr_indices, node_corr_scores = self.coarse_matching(
                ref_feats_c, src_feats_c, ref_node_masks, src_node_masks)
            if self.training:
                ref_node_corr_indices, src_node_corr_indices, node_corr_scores = self.coarse_target(
                    gt_node_corr_indices, gt_node_corr_overlaps)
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
            # test-only extras (not in the real model): what the adapter must recover
            standin_ref_knn_feats=ref_node_corr_knn_feats, standin_src_knn_feats=src_node_corr_knn_feats,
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


def create_model(cfg):
    return GeoTransformer(cfg)


def make_batch(seed=0, n_ref=48, n_src=40, fine_level=1, device="cpu"):
    """A stacked-mode pair: levels [raw, fine, coarse] (fine_level=1) or [fine, coarse] (0)."""
    g = torch.Generator().manual_seed(seed)
    ref_f = torch.rand(n_ref, 3, generator=g) * 2.0
    angle = 0.3
    rot = torch.tensor([[math.cos(angle), -math.sin(angle), 0.0], [math.sin(angle), math.cos(angle), 0.0],
                        [0.0, 0.0, 1.0]])
    t = torch.tensor([0.2, -0.1, 0.05])
    # src = R^T (ref - t) (+ noise): the GT transform (src -> ref) is [R | t].
    src_f = (ref_f[:n_src] - t) @ rot + 0.005 * torch.randn(n_src, 3, generator=g, dtype=torch.float64).float()
    transform = torch.eye(4)
    transform[:3, :3], transform[:3, 3] = rot, t
    ref_c, src_c = ref_f[::6], src_f[::6]
    levels = [(ref_f, src_f), (ref_c, src_c)]
    if fine_level == 1:
        levels.insert(0, (torch.cat([ref_f, ref_f + 0.003]), torch.cat([src_f, src_f + 0.003])))
    points = [torch.cat(pair).to(device) for pair in levels]
    lengths = [torch.tensor([pair[0].shape[0], pair[1].shape[0]], device=device) for pair in levels]
    return {"points": points, "lengths": lengths, "features": torch.ones(points[0].shape[0], 1, device=device),
            "transform": transform.to(device)}
