"""GeoTransformer's local-to-global registration with upstream's branches, our implementation (pure torch).

Upstream's ``LocalGlobalRegistration.forward`` (``geotransformer/modules/geotransformer/local_global_registration.py``):

1. exponentiates the log scores, keeps the mutual top-``k`` entries above ``confidence_threshold`` inside the
   masks: their union over the patch pairs are the dense correspondences;
2. one weighted Procrustes per patch pair with at least ``correspondence_threshold`` of them; the hypothesis with
   the most correspondences within ``acceptance_radius`` wins;
3. **degenerate input** (no patch pair has enough correspondences): the initial pose is a weighted Procrustes on
   *all* correspondences (not the identity);
4. ``num_refinement_steps`` weighted Procrustes on the correspondences within ``acceptance_radius`` of the
   current pose (scores as weights, zero off the inliers).

Every Procrustes is the project's (:func:`~imatcher_core.geometry.procrustes_unchecked`): where upstream's SVD
returns some rotation for fewer than three non-collinear points, ours returns the identity for that step and
the refinement keeps the pose it has. Without any correspondence the pose is the identity (upstream fails).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from imatcher_core.geometry import apply_transform, procrustes_unchecked

__all__ = ["LocalGlobalRegistration"]


class LocalGlobalRegistration(nn.Module):
    """Fine correspondences and the pose, with upstream's constructor and call contract (module docstring).

    ``forward(ref_knn_points (P, K, 3), src_knn_points (P, K, 3), ref_knn_masks (P, K), src_knn_masks (P, K),
    score_mat (P, K, K) LOG scores (K+1 with use_dustbin), global_scores (P,))`` returns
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

    @classmethod
    def like(cls, module: nn.Module) -> LocalGlobalRegistration:
        """One with the settings of another ``LocalGlobalRegistration`` (ours or upstream's)."""
        names = ("mutual", "confidence_threshold", "use_dustbin", "use_global_score", "correspondence_threshold",
                 "correspondence_limit", "num_refinement_steps")
        return cls(module.k, module.acceptance_radius, **{n: getattr(module, n) for n in names})

    def _corr_mask(self, scores: Tensor, ref_masks: Tensor, src_masks: Tensor) -> Tensor:
        k = min(self.k, scores.shape[1], scores.shape[2])
        kth_row = scores.topk(k, dim=2).values[:, :, -1:]
        kth_col = scores.topk(k, dim=1).values[:, -1:, :]
        row_ok, col_ok = scores >= kth_row, scores >= kth_col
        corr = (row_ok & col_ok) if self.mutual else (row_ok | col_ok)
        return corr & (scores > self.confidence_threshold) & ref_masks[:, :, None] & src_masks[:, None, :]

    def _initial(self, src_knn: Tensor, ref_knn: Tensor, weights: Tensor, corr: Tensor, src_corr: Tensor,
                 ref_corr: Tensor, corr_scores: Tensor) -> Tensor:  # fmt: skip
        """The best patch-pair hypothesis; the degenerate branch: a Procrustes on all correspondences."""
        enough = corr.flatten(1).sum(1) >= self.correspondence_threshold
        p, kr, ks = weights.shape
        src_all = src_knn[:, None, :, :].expand(p, kr, ks, 3).reshape(p, kr * ks, 3)
        ref_all = ref_knn[:, :, None, :].expand(p, kr, ks, 3).reshape(p, kr * ks, 3)
        hyps, valid = procrustes_unchecked(src_all[enough], ref_all[enough], weights[enough].flatten(1))
        hyps = hyps[valid]
        if hyps.shape[0] == 0:  # upstream's degenerate branch
            return procrustes_unchecked(src_corr[None], ref_corr[None], corr_scores[None])[0][0]
        residual = (apply_transform(hyps, src_corr[None].expand(hyps.shape[0], -1, 3)) - ref_corr).norm(dim=-1)
        return hyps[(residual < self.acceptance_radius).sum(1).argmax()]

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
        if corr_scores.numel() == 0:
            return ref_corr, src_corr, corr_scores, eye
        best = self._initial(src_knn_points, ref_knn_points, weights, corr, src_corr, ref_corr, corr_scores)
        for _ in range(self.num_refinement_steps):
            inliers = (apply_transform(best, src_corr) - ref_corr).norm(dim=-1) < self.acceptance_radius
            t, ok = procrustes_unchecked(src_corr[None], ref_corr[None], (corr_scores * inliers)[None])
            best = torch.where(ok[0], t[0], best)
        return ref_corr, src_corr, corr_scores, best
