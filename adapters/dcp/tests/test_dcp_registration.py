"""imatcher_core.pose: the shared pose-from-scores solves of the DCP and RPMNet adapters."""

from __future__ import annotations

import torch

from imatcher_core.geometry import apply_transform, random_transform
from imatcher_core.pose import mutual_top1_procrustes, soft_procrustes


def _problem(batch: int = 3, m: int = 20):
    gen = torch.Generator().manual_seed(0)
    src = torch.randn(batch, m, 3, generator=gen, dtype=torch.float64)
    gt = random_transform(batch, dtype=torch.float64, generator=gen)
    perm = torch.randperm(m, generator=gen)
    tgt = apply_transform(gt, src)[:, perm]
    scores = torch.zeros(batch, m, m, dtype=torch.float64)
    scores[:, perm, torch.arange(m)] = 0.9  # row perm[j] matches column j
    return src, tgt, gt, scores


def test_soft_and_mutual_recover_ground_truth():
    src, tgt, gt, scores = _problem()
    for transform, valid in (soft_procrustes(scores, src, tgt), mutual_top1_procrustes(scores, src, tgt)[:2]):
        assert valid.all()
        assert torch.allclose(transform, gt, atol=1e-9)


def test_mutual_top1_falls_back_below_three_pairs():
    src, tgt, _, scores = _problem(batch=2)
    scores[1] = 0.0
    scores[1, 0, 0] = scores[1, 1, 1] = 0.5  # two pairs only
    scores = scores.requires_grad_()
    transform, valid, pairs = mutual_top1_procrustes(scores, src, tgt)
    assert valid.tolist() == [True, False] and pairs.tolist() == [20, 2]
    assert torch.equal(transform[1], torch.eye(4, dtype=torch.float64))
    transform.sum().backward()
    assert torch.isfinite(scores.grad).all()


def test_soft_procrustes_zero_scores_is_identity_not_an_error():
    src, tgt, _, scores = _problem(batch=1)
    transform, valid = soft_procrustes(torch.zeros_like(scores), src, tgt)
    assert not valid.any() and torch.equal(transform[0], torch.eye(4, dtype=torch.float64))

