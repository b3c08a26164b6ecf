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
