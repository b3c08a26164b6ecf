"""Stand-in for ``geotransformer/modules/sinkhorn/learnable_sinkhorn.py``.

Contract reproduced: ``LearnableLogOptimalTransport(num_iterations, inf=1e12)`` with a learnable
scalar ``alpha`` (init 1.0); ``forward(scores (B,M,N), row_masks (B,M), col_masks (B,N))`` returns
``(B, M+1, N+1)`` log scores: dustbins filled with ``alpha``, masked rows/columns ``-inf``,
marginals ``norm = -log(M_valid + N_valid)``, dustbin marginals ``log(N_valid|M_valid) + norm``,
result ``Z - norm``. The real module calls ``.cuda()``; this one follows the input's device.
"""

import torch
from torch import nn


class LearnableLogOptimalTransport(nn.Module):
    def __init__(self, num_iterations, inf=1e12):
        super().__init__()
        self.num_iterations = num_iterations
        self.register_parameter("alpha", nn.Parameter(torch.tensor(1.0)))
        self.inf = inf

    def forward(self, scores, row_masks=None, col_masks=None):
        b, m, n = scores.shape
        dev = scores.device
        if row_masks is None:
            row_masks = torch.ones(b, m, dtype=torch.bool, device=dev)
        if col_masks is None:
            col_masks = torch.ones(b, n, dtype=torch.bool, device=dev)
        bad_rows = torch.cat([~row_masks, torch.zeros(b, 1, dtype=torch.bool, device=dev)], 1)
        bad_cols = torch.cat([~col_masks, torch.zeros(b, 1, dtype=torch.bool, device=dev)], 1)
        z = torch.cat([scores, self.alpha.expand(b, m, 1)], 2)
        z = torch.cat([z, self.alpha.expand(b, 1, n + 1)], 1)
        z = z.masked_fill(bad_rows[:, :, None] | bad_cols[:, None, :], -self.inf)
        rows = row_masks.float().sum(1)
        cols = col_masks.float().sum(1)
        norm = -torch.log(rows + cols)
        mu = torch.cat([norm[:, None].expand(b, m), (torch.log(cols) + norm)[:, None]], 1)
        nu = torch.cat([norm[:, None].expand(b, n), (torch.log(rows) + norm)[:, None]], 1)
        mu = mu.masked_fill(bad_rows, -self.inf)
        nu = nu.masked_fill(bad_cols, -self.inf)
        u, v = torch.zeros_like(mu), torch.zeros_like(nu)
        for _ in range(self.num_iterations):
            u = mu - torch.logsumexp(z + v[:, None, :], dim=2)
            v = nu - torch.logsumexp(z + u[:, :, None], dim=1)
        return z + u[:, :, None] + v[:, None, :] - norm[:, None, None]
