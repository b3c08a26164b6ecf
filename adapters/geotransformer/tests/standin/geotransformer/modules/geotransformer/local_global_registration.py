"""Stand-in for ``geotransformer/modules/geotransformer/local_global_registration.py``.

Contract reproduced: ``forward(ref_knn_points (B,K,3), src_knn_points (B,K,3), ref_knn_masks (B,K),
src_knn_masks (B,K), score_mat (B,K,K) LOG scores, global_scores (B,))`` exponentiates
``score_mat`` first, keeps mutual top-k entries above ``confidence_threshold`` inside the masks
(union over patches) and returns ``(ref_corr_points (C,3), src_corr_points (C,3), corr_scores
(C,), estimated_transform (4,4))``. The hypothesis/refinement stage is reduced to one weighted
Procrustes over all correspondences (the adapter does not touch it).
"""

import torch
from torch import nn


def _procrustes(src, ref, w):
    w = w / w.sum().clamp_min(1e-8)
    sc, rc = (w[:, None] * src).sum(0), (w[:, None] * ref).sum(0)
    h = ((src - sc) * w[:, None]).T @ (ref - rc)
    u, _, vt = torch.linalg.svd(h)
    d = torch.sign(torch.det(vt.T @ u.T))
    rot = vt.T @ torch.diag(torch.stack([d.new_tensor(1.0), d.new_tensor(1.0), d])) @ u.T
    out = torch.eye(4, dtype=src.dtype, device=src.device)
    out[:3, :3] = rot
    out[:3, 3] = rc - rot @ sc
    return out


class LocalGlobalRegistration(nn.Module):
    def __init__(self, k, acceptance_radius, mutual=True, confidence_threshold=0.05, use_dustbin=False,
                 use_global_score=False, correspondence_threshold=3, correspondence_limit=None,
                 num_refinement_steps=5):
        super().__init__()
        self.k = k
        self.acceptance_radius = acceptance_radius
        self.mutual = mutual
        self.confidence_threshold = confidence_threshold
        self.use_dustbin = use_dustbin
        self.use_global_score = use_global_score

    def forward(self, ref_knn_points, src_knn_points, ref_knn_masks, src_knn_masks, score_mat, global_scores):
        score_mat = torch.exp(score_mat)
        kth_row = score_mat.topk(self.k, dim=2).values[:, :, -1:]
        kth_col = score_mat.topk(self.k, dim=1).values[:, -1:, :]
        row_ok = (score_mat >= kth_row) & (score_mat > self.confidence_threshold)
        col_ok = (score_mat >= kth_col) & (score_mat > self.confidence_threshold)
        corr = (row_ok & col_ok) if self.mutual else (row_ok | col_ok)
        corr = corr & ref_knn_masks[:, :, None] & src_knn_masks[:, None, :]
        if self.use_global_score:
            score_mat = score_mat * global_scores.view(-1, 1, 1)
        b, i, j = torch.nonzero(corr, as_tuple=True)
        ref_corr, src_corr, scores = ref_knn_points[b, i], src_knn_points[b, j], score_mat[b, i, j]
        if scores.numel() >= 3:
            transform = _procrustes(src_corr, ref_corr, scores)
        else:
            transform = torch.eye(4, dtype=ref_knn_points.dtype, device=ref_knn_points.device)
        return ref_corr, src_corr, scores, transform
