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



def _with_outliers(batch: int = 2, m: int = 20, outliers: int = 6):
    """The exact problem with ``outliers`` target points moved away and every kept pair scored differently."""
    src, tgt, gt, scores = _problem(batch, m)
    gen = torch.Generator().manual_seed(3)
    tgt = tgt.clone()
    tgt[:, :outliers] += torch.randn(batch, outliers, 3, generator=gen, dtype=torch.float64)
    scores = scores * (0.1 + torch.rand(batch, m, m, generator=gen, dtype=torch.float64))
    return src, tgt, gt, scores


def test_binarize_weights_every_kept_pair_one():
    """binarize=True (the paper's 0/1 S): Procrustes with unit weights over the mutual pairs, whatever the scores."""
    from imatcher_core.geometry import weighted_procrustes

    src, tgt, _, scores = _with_outliers()
    keep = scores > 0  # one entry per row and column: every pair is mutual top-1
    rows = keep.float().argmax(1)  # (B, N): the source row of column j
    ref = weighted_procrustes(torch.gather(src, 1, rows[..., None].expand(-1, -1, 3)), tgt,
                              torch.ones(rows.shape, dtype=torch.float64))
    binary, valid, pairs = mutual_top1_procrustes(scores, src, tgt, binarize=True)
    assert valid.all() and pairs.tolist() == [20, 20]
    assert torch.allclose(binary, ref, atol=1e-10)
    rescaled, _, _ = mutual_top1_procrustes(scores * 7.0 + keep * 0.5, src, tgt, binarize=True)
    assert torch.allclose(rescaled, binary, atol=1e-12)  # the score values do not matter, only the selection
    weighted, _, _ = mutual_top1_procrustes(scores, src, tgt)  # the default (ours): score weights
    assert not torch.allclose(weighted, binary, atol=1e-3)


def test_binarize_keeps_the_fallback_and_the_selection_threshold():
    src, tgt, _, scores = _problem(batch=2)
    scores[1] = 0.0
    scores[1, 0, 0] = scores[1, 1, 1] = 0.5
    transform, valid, pairs = mutual_top1_procrustes(scores, src, tgt, binarize=True)
    assert valid.tolist() == [True, False] and pairs.tolist() == [20, 2]
    assert torch.equal(transform[1], torch.eye(4, dtype=torch.float64))
    _, _, few = mutual_top1_procrustes(scores, src, tgt, threshold=0.6, binarize=True)
    assert few.tolist() == [20, 0]
