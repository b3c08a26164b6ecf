"""Stand-in for the experiment's ``loss.py`` ``FineMatchingLoss`` (own code, same contract).

GT map = ``||ref - T_gt src||^2 < positive_radius^2`` inside the masks; slack labels for valid rows
/ columns without a positive; loss = ``-mean(matching_scores[labels])`` over ``(P, K+1, K+1)``.
"""

import torch
from torch import nn


class FineMatchingLoss(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.positive_radius = cfg.fine_loss.positive_radius

    def forward(self, output_dict, data_dict):
        ref = output_dict["ref_node_corr_knn_points"]
        src = output_dict["src_node_corr_knn_points"]
        ref_m = output_dict["ref_node_corr_knn_masks"]
        src_m = output_dict["src_node_corr_knn_masks"]
        scores = output_dict["matching_scores"]
        t = data_dict["transform"]
        src = src @ t[:3, :3].T + t[:3, 3]
        d2 = torch.cdist(ref, src) ** 2
        gt = (d2 < self.positive_radius**2) & ref_m[:, :, None] & src_m[:, None, :]
        labels = torch.zeros_like(scores, dtype=torch.bool)
        labels[:, :-1, :-1] = gt
        labels[:, :-1, -1] = (gt.sum(2) == 0) & ref_m
        labels[:, -1, :-1] = (gt.sum(1) == 0) & src_m
        return -scores[labels].mean()


class CoarseMatchingLoss(nn.Module):
    """Hinge on the coarse feature distances: GT superpoint pairs pulled within ``positive_margin``, the other
    pairs pushed beyond ``negative_margin`` (a stand-in for upstream's overlap-aware circle loss)."""

    def __init__(self, cfg):
        super().__init__()
        self.pos, self.neg = cfg.coarse_loss.positive_margin, cfg.coarse_loss.negative_margin

    def forward(self, output_dict):
        d = torch.cdist(output_dict["ref_feats_c"], output_dict["src_feats_c"])
        gt = torch.zeros_like(d, dtype=torch.bool)
        idx = output_dict["gt_node_corr_indices"]
        gt[idx[:, 0], idx[:, 1]] = True
        pos = (d - self.pos).clamp_min(0)[gt]
        neg = (self.neg - d).clamp_min(0)[~gt]
        return (pos.mean() if pos.numel() else d.sum() * 0) + neg.mean()


class OverallLoss(nn.Module):
    """``{"loss": w_c L_c + w_f L_f, "c_loss", "f_loss"}``, as upstream's ``OverallLoss(cfg)(output_dict, data_dict)``.
    """

    def __init__(self, cfg):
        super().__init__()
        self.coarse_loss = CoarseMatchingLoss(cfg)
        self.fine_loss = FineMatchingLoss(cfg)
        self.weight_coarse_loss = cfg.loss.weight_coarse_loss
        self.weight_fine_loss = cfg.loss.weight_fine_loss

    def forward(self, output_dict, data_dict):
        c_loss = self.coarse_loss(output_dict)
        f_loss = self.fine_loss(output_dict, data_dict)
        loss = self.weight_coarse_loss * c_loss + self.weight_fine_loss * f_loss
        return {"loss": loss, "c_loss": c_loss, "f_loss": f_loss}
