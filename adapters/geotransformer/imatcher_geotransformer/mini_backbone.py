"""The mini model's backbone: a rotation-invariant point-pair-feature convolution over the grid levels (ours).

Each level's points get PCA normals over their ``k`` nearest neighbours, oriented towards the sensor (the
origin of the cloud's frame: a fragment's camera, a scan's LiDAR). A :class:`PairConv` is a KPConv-like
local convolution whose kernel is a function of the point-pair feature of the centre and each neighbour
(distance, the three signed cosines between the normals and the offset: invariant to rotations of the
cloud about the sensor): ``out_i = LN(skip(f_i) + max_j MLP([f_j, ppf(i, j)]))``. The encoder runs two
convolutions at the fine level, then for every coarser level a strided one (centres on the coarser points,
neighbours on the finer) and one within the level, so the coarse features see about a metre of the scene
on 3DMatch. The decoder maps each fine point's features, concatenated with those of its nearest point of
every coarser level, to the fine width ``C`` (the last ``nn.Linear`` of the module, which the adapter
reads as the width).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

__all__ = ["MiniBackbone", "PairConv", "knn", "oriented_normals", "pair_features", "superpoint_histograms"]


def knn(query: Tensor, support: Tensor, k: int) -> Tensor:
    """:math:`(Q, k')` indices of the ``k' = min(k, S)`` nearest of the :math:`(S, 3)` support points of each query."""
    d = torch.cdist(query, support)
    return d.topk(k=min(k, support.shape[0]), dim=1, largest=False).indices


@torch.no_grad()
def oriented_normals(points: Tensor, k: int) -> tuple[Tensor, Tensor, Tensor]:
    """PCA normals towards the origin and local shape of :math:`(N, 3)` points.

    Returns:
        ``(idx (N, k') long: the k nearest neighbours, normals (N, 3), shape (N, 3): the covariance's
        eigenvalues over their sum, ascending: curvature, planarity, linearity-like ratios)``.
    """
    idx = knn(points, points, k)
    nb = points[idx] - points[idx].mean(dim=1, keepdim=True)
    cov = nb.transpose(1, 2) @ nb / idx.shape[1]
    evals, evecs = torch.linalg.eigh(cov.double())
    normals = evecs[:, :, 0].to(points.dtype)
    flip = (normals * points).sum(-1, keepdim=True) > 0  # the sensor is at the origin: normals face it
    normals = torch.where(flip, -normals, normals)
    evals = evals.clamp_min(0).to(points.dtype)
    shape = evals / evals.sum(1, keepdim=True).clamp_min(1e-12)
    return idx, normals, shape


def pair_features(centres: Tensor, centre_normals: Tensor, points: Tensor, normals: Tensor, idx: Tensor,
                  scale: float) -> Tensor:  # fmt: skip
    """Point-pair features :math:`(Q, k, 4)` of each centre and its neighbours ``idx`` :math:`(Q, k)`.

    ``(|d| / scale, n_c . u, n_j . u, n_c . n_j)`` with ``d = p_j - c`` and ``u = d / |d|``.
    """
    d = points[idx] - centres[:, None]
    dist = d.norm(dim=-1, keepdim=True)
    unit = d / dist.clamp_min(1e-9)
    n_c, n_j = centre_normals[:, None].expand_as(d), normals[idx]
    cos = torch.stack([(n_c * unit).sum(-1), (n_j * unit).sum(-1), (n_c * n_j).sum(-1)], dim=-1)
    return torch.cat([dist / scale, cos], dim=-1)


def _soft_histogram(values: Tensor, lo: float, hi: float, weights: Tensor, bins: int) -> Tensor:
    """:math:`(Q, bins)` linearly interpolated histograms of ``values`` :math:`(Q, S)` weighted by ``weights``."""
    pos = ((values - lo) / (hi - lo)).clamp(0, 1) * (bins - 1)
    low = pos.floor().clamp(max=bins - 2)
    frac = pos - low
    out = values.new_zeros(values.shape[0], bins)
    out.scatter_add_(1, low.long(), (1 - frac) * weights)
    out.scatter_add_(1, low.long() + 1, frac * weights)
    return out / out.sum(1, keepdim=True).clamp_min(1e-9)


@torch.no_grad()
def ppf_histograms(centres: Tensor, centre_normals: Tensor, points: Tensor, normals: Tensor,
                   radii: tuple[float, ...], bins: int) -> Tensor:  # fmt: skip
    r"""Multi-scale point-pair-feature histograms of each centre (a rotation-invariant descriptor, FPFH-like).

    For every radius, the histograms of the four point-pair features (:func:`pair_features`) of the centre
    and each of the :math:`(S, 3)` points within the radius.

    Args:
        centres: :math:`(Q, 3)`.
        centre_normals: :math:`(Q, 3)` unit normals.
        points: :math:`(S, 3)`.
        normals: :math:`(S, 3)` unit normals.
        radii: the radii, same unit as the points.
        bins: bins per histogram (>= 2).

    Returns:
        :math:`(Q, 4 \cdot bins \cdot len(radii))`, each histogram summing to one (zeros when empty).
    """
    d = points[None] - centres[:, None]  # (Q, S, 3)
    dist = d.norm(dim=-1)
    unit = d / dist[..., None].clamp_min(1e-9)
    feats = ((centre_normals[:, None] * unit).sum(-1), (normals[None] * unit).sum(-1),
             (centre_normals @ normals.T).clamp(-1, 1))  # fmt: skip
    out = []
    for r in radii:
        inside = (dist < r).to(points.dtype)
        out += [_soft_histogram(f, -1.0, 1.0, inside, bins) for f in feats]
        out.append(_soft_histogram(dist / r, 0.0, 1.0, inside, bins))
    return torch.cat(out, dim=1)


@torch.no_grad()
def superpoint_histograms(levels: list[Tensor], fine_normals: Tensor, config: Any) -> Tensor:
    r"""The superpoints' descriptor: :func:`ppf_histograms` about the mean normal of their nearest fine points.

    Args:
        levels: one cloud's grid levels, fine first, the superpoints last (each :math:`(N_l, 3)`).
        fine_normals: :math:`(N_0, 3)` unit normals of the fine points (:func:`oriented_normals`).
        config: ``num_neighbors``, ``voxel_size``, ``num_stages``, ``descriptor_radii`` (in coarse voxels) and
            ``descriptor_bins``.

    Returns:
        :math:`(N_{last}, 4 \cdot bins \cdot len(radii))`.
    """
    mean = fine_normals[knn(levels[-1], levels[0], config.num_neighbors)].mean(1)
    mean = mean / mean.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    coarse_voxel = config.voxel_size * 2 ** (config.num_stages - 1)
    return ppf_histograms(levels[-1], mean, levels[0], fine_normals,
                          tuple(r * coarse_voxel for r in config.descriptor_radii), config.descriptor_bins)


def mlp(dims: list[int]) -> nn.Sequential:
    """Linear layers of widths ``dims``, LayerNorm and ReLU between them."""
    layers: list[nn.Module] = []
    for i in range(len(dims) - 1):
        layers.append(nn.Linear(dims[i], dims[i + 1]))
        if i < len(dims) - 2:
            layers += [nn.LayerNorm(dims[i + 1]), nn.ReLU()]
    return nn.Sequential(*layers)


class PairConv(nn.Module):
    """``(feats (S, C_in), pair (Q, k, 4), idx (Q, k), centre feats (Q, C_in) | None) -> (Q, C_out)`` (see module)."""

    def __init__(self, in_dim: int, out_dim: int) -> None:
        super().__init__()
        self.message = mlp([in_dim + 4, out_dim, out_dim])
        self.skip = nn.Linear(in_dim, out_dim)
        self.norm = nn.LayerNorm(out_dim)

    def forward(self, feats: Tensor, pair: Tensor, idx: Tensor, centre: Tensor | None) -> Tensor:
        """See the class docstring; ``centre=None``: no skip term (a strided convolution)."""
        out = self.message(torch.cat([feats[idx], pair], dim=-1)).amax(dim=1)
        if centre is not None:
            out = out + self.skip(centre)
        return torch.relu(self.norm(out))


class MiniBackbone(nn.Module):
    """``(feats, data_dict) -> [fine feats (N_f, C), coarse feats (N_c, H)]``, each cloud on its own (see module).

    The input ``feats`` (upstream's ones) are accepted for the call contract and not used.
    """

    def __init__(self, config: Any) -> None:
        super().__init__()
        h = config.hidden_dim
        self.config = config
        levels = config.num_stages - config.fine_level
        self.stem = PairConv(3, h)
        self.fine = PairConv(h, h)
        self.coarse_stem = PairConv(3, h)
        self.down = nn.ModuleList(PairConv(h, h) for _ in range(levels - 1))
        self.within = nn.ModuleList(PairConv(h, h) for _ in range(levels - 1))
        self.descriptor = mlp([4 * config.descriptor_bins * len(config.descriptor_radii), h, h])
        self.mix = nn.LayerNorm(h)
        self.decoder = mlp([h * levels, h, config.output_dim])

    def _cloud(self, levels: list[Tensor]) -> tuple[Tensor, Tensor]:
        cfg = self.config
        k, kc = cfg.num_neighbors, cfg.coarse_neighbors
        scale = cfg.voxel_size * 2 ** (cfg.fine_level + 2)
        idx, fine_normals, shape = oriented_normals(levels[0], k)
        pair = pair_features(levels[0], fine_normals, levels[0], fine_normals, idx, scale)
        x = self.stem(shape, pair, idx, shape)
        feats, normals = [self.fine(x, pair, idx, x)], fine_normals
        x = self.coarse_stem(shape, pair, idx, shape)  # the coarse branch: its own features from the fine level
        for i, (down, within) in enumerate(zip(self.down, self.within)):
            prev, pts = levels[i], levels[i + 1]
            idx_c, normals_c, _ = oriented_normals(pts, kc)
            scale = scale * 2
            with torch.no_grad():
                near = knn(pts, prev, k)
            x = down(x, pair_features(pts, normals_c, prev, normals, near, scale), near, None)
            x = within(x, pair_features(pts, normals_c, pts, normals_c, idx_c, scale * 2), idx_c, x)
            feats.append(x)
            normals = normals_c
        hist = superpoint_histograms(levels, fine_normals, cfg)
        with torch.no_grad():
            owners = [knn(levels[0], pts, 1)[:, 0] for pts in levels[1:]]
        feats[-1] = self.mix(feats[-1] + self.descriptor(hist))
        context = [f.detach()[o] for f, o in zip(feats[1:], owners)]  # L_m does not train the coarse branch
        fine = self.decoder(torch.cat([feats[0], *context], dim=1))
        return fine, feats[-1]

    def forward(self, feats: Tensor, data_dict: dict[str, Any]) -> list[Tensor]:
        """Fine and coarse features of the stacked pair (reference rows first)."""
        lvl = self.config.fine_level
        points, lengths = data_dict["points"][lvl:], data_dict["lengths"][lvl:]
        ref = [p[: int(n[0])] for p, n in zip(points, lengths)]
        src = [p[int(n[0]):] for p, n in zip(points, lengths)]
        ref_f, ref_c = self._cloud(ref)
        src_f, src_c = self._cloud(src)
        return [torch.cat([ref_f, src_f]), torch.cat([ref_c, src_c])]
