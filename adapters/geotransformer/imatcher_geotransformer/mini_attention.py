"""The mini model's coarse context: geometric self-attention and cross-attention over the superpoints (ours).

In the spirit of GeoTransformer's geometric structure embedding, written anew: each pair of superpoints
``(i, j)`` of one cloud gets a rotation-invariant embedding ``r_ij`` from their distance (sinusoids of
``|p_j - p_i| / sigma_d``) and from the angles between ``p_j - p_i`` and the offsets of ``i``'s ``angle_k``
nearest superpoints (sinusoids of ``angle / sigma_a``, each projected, max over the ``k``); self-attention
logits are ``q_i . (k_j + W r_ij) / sqrt(d)``. Cross-attention between the clouds has no geometry (they are
not aligned). A block is (self, cross), each with a residual, LayerNorm and a feed-forward layer.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

__all__ = ["GeometricEmbedding", "GeometricSelfAttention", "MiniTransformer", "sinusoids"]


def sinusoids(x: Tensor, dim: int) -> Tensor:
    """Sinusoidal embedding :math:`(..., dim)` of the values ``x`` :math:`(...)` (``dim`` even)."""
    freq = torch.exp(torch.arange(0, dim, 2, device=x.device, dtype=x.dtype) * (-math.log(10000.0) / dim))
    angles = x[..., None] * freq
    return torch.cat([angles.sin(), angles.cos()], dim=-1)


class GeometricEmbedding(nn.Module):
    """``points (N, 3) -> (N, N, dim)``: the distance and angle embedding of every pair (see the module)."""

    def __init__(self, dim: int, sigma_d: float, sigma_a: float = 15.0, angle_k: int = 3) -> None:
        super().__init__()
        self.dim, self.sigma_d, self.sigma_a, self.angle_k = dim, sigma_d, sigma_a, angle_k
        self.proj_d = nn.Linear(dim, dim)
        self.proj_a = nn.Linear(dim, dim)

    def forward(self, points: Tensor) -> Tensor:
        """See the class docstring."""
        offsets = points[None, :, :] - points[:, None, :]  # (N, N, 3): p_j - p_i
        emb = self.proj_d(sinusoids(offsets.norm(dim=-1) / self.sigma_d, self.dim))
        k = min(self.angle_k, points.shape[0] - 1)
        if k < 1:
            return emb
        with torch.no_grad():
            near = torch.cdist(points, points).topk(k + 1, dim=1, largest=False).indices[:, 1:]  # (N, k)
            anchors = points[near] - points[:, None]  # (N, k, 3)
            a, r = anchors[:, None, :, :], offsets[:, :, None, :]  # (N, 1, k, 3), (N, N, 1, 3)
            angle = torch.atan2(torch.linalg.cross(a.expand(-1, r.shape[1], -1, -1), r.expand(-1, -1, k, -1)).norm(
                dim=-1), (a * r).sum(-1))  # (N, N, k)
        return emb + self.proj_a(sinusoids(angle * (180.0 / math.pi) / self.sigma_a, self.dim)).amax(dim=2)


class GeometricSelfAttention(nn.Module):
    """``(feats (N, H), embedding (N, N, H)) -> (N, H)``: multi-head attention with ``q . (k + W r)`` logits."""

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.heads = num_heads
        self.q, self.k, self.v, self.p = (nn.Linear(dim, dim) for _ in range(4))
        self.out = nn.Linear(dim, dim)

    def forward(self, x: Tensor, emb: Tensor) -> Tensor:
        """See the class docstring."""
        n, dim = x.shape
        dh = dim // self.heads
        q, k, v = (f(x).view(n, self.heads, dh).transpose(0, 1) for f in (self.q, self.k, self.v))  # (h, N, dh)
        p = self.p(emb).view(n, n, self.heads, dh).permute(2, 0, 1, 3)  # (h, N, N, dh)
        logits = (q @ k.transpose(1, 2) + (q[:, :, None, :] * p).sum(-1)) / math.sqrt(dh)
        return self.out((logits.softmax(dim=-1) @ v).transpose(0, 1).reshape(n, dim))


class _Block(nn.Module):
    """A residual sub-layer with LayerNorm and a feed-forward layer."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.norm1, self.norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.ff = nn.Sequential(nn.Linear(dim, 2 * dim), nn.ReLU(), nn.Linear(2 * dim, dim))

    def forward(self, x: Tensor, update: Tensor) -> Tensor:
        x = self.norm1(x + update)
        return self.norm2(x + self.ff(x))


class MiniTransformer(nn.Module):
    """``(ref points (N, 3), src points (M, 3), ref (N, H), src (M, H)) -> (ref (N, C), src (M, C))`` (module)."""

    def __init__(self, hidden_dim: int, output_dim: int, num_heads: int, sigma_d: float = 0.2,
                 num_blocks: int = 2, sigma_a: float = 15.0, angle_k: int = 3) -> None:  # fmt: skip
        super().__init__()
        self.embedding = GeometricEmbedding(hidden_dim, sigma_d, sigma_a, angle_k)
        self.self_attn = nn.ModuleList(GeometricSelfAttention(hidden_dim, num_heads) for _ in range(num_blocks))
        self.cross_attn = nn.ModuleList(nn.MultiheadAttention(hidden_dim, num_heads, batch_first=True)
                                        for _ in range(num_blocks))  # fmt: skip
        self.self_post = nn.ModuleList(_Block(hidden_dim) for _ in range(num_blocks))
        self.cross_post = nn.ModuleList(_Block(hidden_dim) for _ in range(num_blocks))
        self.out = nn.Linear(hidden_dim, output_dim)

    def forward(self, ref_points: Tensor, src_points: Tensor, ref_feats: Tensor, src_feats: Tensor
                ) -> tuple[Tensor, Tensor]:  # fmt: skip
        """See the class docstring."""
        r, s = ref_feats, src_feats
        ref_emb, src_emb = self.embedding(ref_points), self.embedding(src_points)
        for attn, cross, post_s, post_c in zip(self.self_attn, self.cross_attn, self.self_post, self.cross_post):
            r, s = post_s(r, attn(r, ref_emb)), post_s(s, attn(s, src_emb))
            r2 = cross(r[None], s[None], s[None], need_weights=False)[0][0]
            s2 = cross(s[None], r[None], r[None], need_weights=False)[0][0]
            r, s = post_c(r, r2), post_c(s, s2)
        return self.out(r), self.out(s)
