"""Stand-in for karim416/LoGDesc ``models/LoGDesc_reg.py`` (own code; contract only).

Reproduced: module-level ``log_optimal_transport(scores, alpha, iters)`` (SuperGlue dustbin OT,
``(B, N+1, M+1)`` log), class ``LoGDesc_reg(config)`` with ``default_config`` /``self.config``
(``descriptor_dim`` 132, ``sinkhorn_iterations`` 50), ``final_proj`` Conv1d(D, D, 1),
``bin_score`` parameter (1.0), float64 inputs (``data['pc0'].double()``), scores
``einsum('bdn,bdm->bnm', mdesc0, mdesc1) / sqrt(D)`` through the module-level function, LoGDesc's
match extraction and output keys. The inputs are upstream's ``MVP_RG`` dataset items: ``pc0``,
``pc1`` (B, K, 3), ``lrfs_i``, ``lrfs_j`` (B, K, 3, 3), ``planarity0/1``, ``omnivariance0/1``,
``anisotropy0/1`` (B, K, 1), all read (a missing key is a KeyError, as upstream) and cast with
``.double()``. The descriptor network is a tiny stand-in on the centred points, the three local
features and the LRF normal axis.
"""

import torch
from torch import nn


def log_sinkhorn_iterations(z, log_mu, log_nu, iters):
    u, v = torch.zeros_like(log_mu), torch.zeros_like(log_nu)
    for _ in range(iters):
        u = log_mu - torch.logsumexp(z + v[:, None, :], dim=2)
        v = log_nu - torch.logsumexp(z + u[:, :, None], dim=1)
    return z + u[:, :, None] + v[:, None, :]


def log_optimal_transport(scores, alpha, iters):
    b, m, n = scores.shape
    ms, ns = scores.new_tensor(float(m)), scores.new_tensor(float(n))
    top = torch.cat([scores, alpha.expand(b, m, 1).to(scores)], -1)
    bottom = alpha.expand(b, 1, n + 1).to(scores)
    couplings = torch.cat([top, bottom], 1)
    norm = -(ms + ns).log()
    log_mu = torch.cat([norm.expand(m), ns.log()[None] + norm])[None].expand(b, -1)
    log_nu = torch.cat([norm.expand(n), ms.log()[None] + norm])[None].expand(b, -1)
    return log_sinkhorn_iterations(couplings, log_mu, log_nu, iters) - norm


class LoGDesc_reg(nn.Module):
    default_config = {"descriptor_dim": 132, "sinkhorn_iterations": 50, "use_kpt": False, "lr": 1e-4}  # noqa: RUF012

    def __init__(self, config):
        super().__init__()
        self.config = {**self.default_config, **config}
        d = self.config["descriptor_dim"]
        self.desc = nn.Sequential(nn.Conv1d(9, 32, 1), nn.ReLU(), nn.Conv1d(32, d, 1))
        self.final_proj = nn.Conv1d(d, d, kernel_size=1, bias=True)
        self.register_parameter("bin_score", nn.Parameter(torch.tensor(1.0)))
        self.device = torch.device("cpu")

    def forward(self, data):
        pc0, pc1 = data["pc0"].double(), data["pc1"].double()
        lrfs0, lrfs1 = data["lrfs_i"].double(), data["lrfs_j"].double()
        var0 = torch.cat([data[k + "0"].double() for k in ("planarity", "omnivariance", "anisotropy")], -1)
        var1 = torch.cat([data[k + "1"].double() for k in ("planarity", "omnivariance", "anisotropy")], -1)
        f0 = torch.cat([pc0 - pc0.mean(1, keepdim=True), var0, lrfs0[..., 2]], -1)
        f1 = torch.cat([pc1 - pc1.mean(1, keepdim=True), var1, lrfs1[..., 2]], -1)
        desc0, desc1 = self.desc(f0.permute(0, 2, 1)), self.desc(f1.permute(0, 2, 1))
        mdesc0, mdesc1 = self.final_proj(desc0), self.final_proj(desc1)
        scores = torch.einsum("bdn,bdm->bnm", mdesc0, mdesc1)
        scores = scores / self.config["descriptor_dim"] ** 0.5
        scores = log_optimal_transport(scores, self.bin_score, iters=self.config["sinkhorn_iterations"])
        max0, max1 = scores[:, :-1, :].max(2), scores[:, :, :-1].max(1)
        indices0, indices1 = max0.indices, max1.indices
        valid0, valid1 = indices0 < scores.size(2) - 1, indices1 < scores.size(1) - 1
        zero = scores.new_tensor(0)
        mscores0 = torch.where(valid0, max0.values.exp(), zero)
        mscores1 = torch.where(valid1, max1.values.exp(), zero)
        return {
            "matches0": torch.where(valid0, indices0, indices0.new_tensor(-1)),
            "matches1": torch.where(valid1, indices1, indices1.new_tensor(-1)),
            "matching_scores0": mscores0,
            "matching_scores1": mscores1,
            "desc0": mdesc0,
            "desc1": mdesc1,
            "scores": scores,
            "keypoints0": pc0,
            "keypoints1": pc1,
        }


def make_batch(seed=0, b=2, n=24, m=20):
    """An MVP-RG-like batch: pc1 = T_gt(pc0 subset) + noise; T_gt maps pc0 onto pc1."""
    g = torch.Generator().manual_seed(seed)
    pc0 = torch.rand(b, n, 3, generator=g) - 0.5
    angle = 0.4
    c, s = torch.cos(torch.tensor(angle)), torch.sin(torch.tensor(angle))
    rot = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    t = torch.tensor([0.1, 0.0, -0.05])
    pc1 = pc0[:, :m] @ rot.T + t + 0.002 * torch.randn(b, m, 3, generator=g, dtype=torch.float64).float()
    gt = torch.eye(4).repeat(b, 1, 1)
    gt[:, :3, :3], gt[:, :3, 3] = rot, t
    batch = {"pc0": pc0.float(), "pc1": pc1.float(), "T_gt": gt, "R_ab": gt[:, :3, :3], "translation_ab": gt[:, :3, 3]}
    frames0 = torch.linalg.qr(torch.randn(b, n, 3, 3, generator=g, dtype=torch.float64))[0].float()
    batch["lrfs_i"], batch["lrfs_j"] = frames0, rot @ frames0[:, :m]  # the target's frames turn with it
    for key in ("planarity", "omnivariance", "anisotropy"):
        batch[key + "0"] = torch.rand(b, n, 1, generator=g, dtype=torch.float64)
        batch[key + "1"] = batch[key + "0"][:, :m].clone()
    return batch
