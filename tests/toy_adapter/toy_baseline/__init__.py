"""A toy registration baseline, standing in for a third party's code (the fifth adapter patches it, unchanged).

``ToyRegNet``: a per-point descriptor network, its own Sinkhorn on the descriptors' similarities, and a weighted
Procrustes on the soft correspondences. Its three steps are methods, so an adapter can swap the matching one.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn


def log_sinkhorn(logits: Tensor, iters: int) -> Tensor:
    """(B, M, N) log of a doubly-normalised assignment (no slack), by alternate row / column normalisation."""
    log_p = logits
    for _ in range(iters):
        log_p = log_p - torch.logsumexp(log_p, dim=2, keepdim=True)
        log_p = log_p - torch.logsumexp(log_p, dim=1, keepdim=True)
    return log_p


def procrustes(src: Tensor, tgt: Tensor, weights: Tensor) -> Tensor:
    """(B, 4, 4) the rigid transform moving (B, M, 3) ``src`` onto ``tgt``, rows weighted by (B, M) ``weights``."""
    w = weights / weights.sum(dim=1, keepdim=True).clamp_min(1e-9)
    src_c = (w[..., None] * src).sum(1, keepdim=True)
    tgt_c = (w[..., None] * tgt).sum(1, keepdim=True)
    cov = ((src - src_c) * w[..., None]).transpose(1, 2) @ (tgt - tgt_c)
    u, _, vt = torch.linalg.svd(cov)
    fix = torch.ones_like(cov[:, 0])
    fix[:, 2] = torch.sign(torch.linalg.det(vt.transpose(1, 2) @ u.transpose(1, 2)))
    rot = vt.transpose(1, 2) @ torch.diag_embed(fix) @ u.transpose(1, 2)
    out = torch.eye(4, dtype=src.dtype, device=src.device).repeat(src.shape[0], 1, 1)
    out[:, :3, :3] = rot
    out[:, :3, 3] = tgt_c[:, 0] - (rot @ src_c[:, 0, :, None])[..., 0]
    return out


class ToyRegNet(nn.Module):
    """Descriptors -> Sinkhorn -> weighted Procrustes.

    Args:
        width: the descriptors' width.
        iters: Sinkhorn iterations.
    """

    def __init__(self, width: int = 16, iters: int = 5) -> None:
        super().__init__()
        self.width, self.iters = width, iters
        self.encoder = nn.Sequential(nn.Linear(3, width), nn.ReLU(), nn.Linear(width, width))

    def describe(self, points: Tensor) -> Tensor:
        """(B, N, width) descriptors of (B, N, 3) points (of their centred coordinates)."""
        return self.encoder(points - points.mean(dim=1, keepdim=True))

    def match(self, src: Tensor, tgt: Tensor, src_feats: Tensor, tgt_feats: Tensor) -> Tensor:
        """(B, M, N) the soft assignment: Sinkhorn on the descriptors' scaled dot products."""
        logits = src_feats @ tgt_feats.transpose(1, 2) / math.sqrt(self.width)
        return log_sinkhorn(logits, self.iters).exp()

    def solve(self, scores: Tensor, src: Tensor, tgt: Tensor) -> Tensor:
        """(B, 4, 4) the pose from the soft correspondences ``scores @ tgt / rowsum``, weights ``rowsum``."""
        rowsum = scores.sum(dim=2)
        corr = scores @ tgt / rowsum[..., None].clamp_min(1e-9)
        return procrustes(src, corr, rowsum)

    def forward(self, src: Tensor, tgt: Tensor) -> Tensor:
        """(B, 4, 4) the pose of (B, M, 3) ``src`` onto (B, N, 3) ``tgt``."""
        src_feats, tgt_feats = self.describe(src), self.describe(tgt)
        return self.solve(self.match(src, tgt, src_feats, tgt_feats), src, tgt)
