"""The parameter-holding blocks of :class:`~imatcher_core.IMatcher` (their names and shapes: the checkpoints)."""

from __future__ import annotations

import itertools
import math

import torch
from torch import Tensor, nn

__all__ = ["LocalConsistency", "MatchabilityHead", "SpatialCompatibility"]


class LocalConsistency(nn.Module):
    """GCNN local consistency (Sec. 4.1 "Graph CNN-based local consistency enforcement"): h1 and ``Linear(2d, d)``.

    EdgeConv on the descriptor-space kNN graph: edge input ``[f_i, f_i - f_j]`` (2d), h1 = three
    linear layers of widths d, d, 2d each with GroupNorm and ReLU, max-pool over the k neighbours,
    then ``Linear(2d, d)``. Computed by :func:`.reference.local_consistency` or
    :func:`.fused.local_consistency`.
    """

    def __init__(self, d: int, k: int, num_groups: int) -> None:
        super().__init__()
        self.k = k
        self.edge1 = nn.Linear(2 * d, d)
        self.norm1 = nn.GroupNorm(num_groups, d)
        self.edge2 = nn.Linear(d, d)
        self.norm2 = nn.GroupNorm(num_groups, d)
        self.edge3 = nn.Linear(d, 2 * d)
        self.norm3 = nn.GroupNorm(num_groups, 2 * d)
        self.out = nn.Linear(2 * d, d)


class SpatialCompatibility(nn.Module):
    """The FOSC temperature sigma and the encoder h2 (Sec. 4.2 "1st Order spatial compatibility", Eqs. (12), (15)).

    h2 = 1 -> d/4 -> d/2 -> d, each Linear followed by BatchNorm and ReLU; ``sigma = exp(log_sigma)``.
    """

    def __init__(self, d: int, sigma_init: float) -> None:
        super().__init__()
        self.log_sigma = nn.Parameter(torch.tensor(math.log(sigma_init)))
        widths = [1, d // 4, d // 2, d]
        self.linears = nn.ModuleList(nn.Linear(a, b) for a, b in itertools.pairwise(widths))
        self.norms = nn.ModuleList(nn.BatchNorm1d(b) for b in widths[1:])

    @property
    def sigma(self) -> Tensor:
        """The learned temperature, a positive scalar tensor."""
        return self.log_sigma.exp()


class MatchabilityHead(nn.Module):
    """h3: four linear layers of widths d/4, d/4, d/2, 1 (ReLU between) -> logit of tau (Eq. (17))."""

    def __init__(self, in_dim: int, d: int) -> None:
        super().__init__()
        widths = [in_dim, d // 4, d // 4, d // 2, 1]
        layers: list[nn.Module] = []
        for i, (a, b) in enumerate(itertools.pairwise(widths)):
            layers.append(nn.Linear(a, b))
            if i < len(widths) - 2:
                layers.append(nn.ReLU())
        self.mlp = nn.Sequential(*layers)

    def forward(self, x: Tensor) -> Tensor:
        """``(B, M, in_dim)`` -> ``(B, M)`` logits."""
        return self.mlp(x).squeeze(-1)
