"""Tests for imatcher_core.correspondences: ground-truth matches and mutual top-k selection."""

from __future__ import annotations

import pytest
import torch

from imatcher_core.correspondences import (
    Correspondences,
    ground_truth_matches,
    mutual_topk,
    topk_correspondences,
)
from imatcher_core.geometry import apply_transform, make_transform, random_transform

DTYPES = [torch.float32, torch.float64]


def _grid(n_side: int, dtype: torch.dtype) -> torch.Tensor:
    """(n_side**3, 3) points on a unit-spacing grid: nearest neighbours are unambiguous."""
    r = torch.arange(n_side, dtype=dtype)
    return torch.stack(torch.meshgrid(r, r, r, indexing="ij"), dim=-1).reshape(-1, 3)


def _identity(b: int, dtype: torch.dtype) -> torch.Tensor:
    return torch.eye(4, dtype=dtype).expand(b, 4, 4).clone()


# ----------------------------------------------------------------------------- ground_truth_matches


@pytest.mark.parametrize("dtype", DTYPES)
def test_gt_recovers_permutation(dtype):
    gen = torch.Generator().manual_seed(0)
    b, n = 2, 27
    src = _grid(3, dtype).expand(b, n, 3).clone() * 0.5
    transform = random_transform(b, dtype=dtype, generator=gen)
    perm = torch.stack([torch.randperm(n, generator=gen) for _ in range(b)])
    moved = apply_transform(transform, src)
    tgt = torch.gather(moved, 1, perm[..., None].expand(-1, -1, 3))  # tgt[j] = moved[perm[j]]
    gt0, gt1 = ground_truth_matches(src, tgt, transform, threshold=0.05)
    assert gt0.dtype == torch.long and gt1.dtype == torch.long
    assert gt0.shape == (b, n) and gt1.shape == (b, n)
    assert torch.equal(gt1, perm)
    inverse = torch.argsort(perm, dim=1)
    assert torch.equal(gt0, inverse)


@pytest.mark.parametrize("dtype", DTYPES)
def test_gt_points_beyond_threshold_are_unmatched(dtype):
    src = _grid(3, dtype)[None]  # spacing 1
    tgt = src.clone()
    tgt[0, 4] += torch.tensor([0.3, 0.0, 0.0], dtype=dtype)  # still nearest to source 4, but too far
    gt0, gt1 = ground_truth_matches(src, tgt, _identity(1, dtype), threshold=0.2)
    expected = torch.arange(27)
    expected[4] = -1
    assert torch.equal(gt0[0], expected)
    assert torch.equal(gt1[0], expected)
    # A larger radius accepts it again.
    gt0, gt1 = ground_truth_matches(src, tgt, _identity(1, dtype), threshold=0.31)
    assert torch.equal(gt0[0], torch.arange(27)) and torch.equal(gt1[0], torch.arange(27))


def test_gt_threshold_is_strict():
    src = torch.zeros(1, 1, 3, dtype=torch.float64)
    tgt = torch.tensor([[[0.25, 0.0, 0.0]]], dtype=torch.float64)
    gt0, _ = ground_truth_matches(src, tgt, _identity(1, torch.float64), threshold=0.25)
    assert gt0.item() == -1
    gt0, _ = ground_truth_matches(src, tgt, _identity(1, torch.float64), threshold=0.2500001)
    assert gt0.item() == 0


def test_gt_masked_points_are_never_matched():
    dtype = torch.float64
    src = _grid(3, dtype)[None]
    tgt = src.clone()
    tgt_mask = torch.ones(1, 27, dtype=torch.bool)
    tgt_mask[0, 5] = False  # the only target near source 5 is padding
    src_mask = torch.ones(1, 27, dtype=torch.bool)
    src_mask[0, 7] = False
    gt0, gt1 = ground_truth_matches(src, tgt, _identity(1, dtype), 0.5, src_mask=src_mask, tgt_mask=tgt_mask)
    assert gt0[0, 5] == -1 and gt1[0, 5] == -1
    assert gt0[0, 7] == -1 and gt1[0, 7] == -1
    assert not bool((gt0 == 5).any()) and not bool((gt1 == 7).any())
    keep = torch.ones(27, dtype=torch.bool)
    keep[[5, 7]] = False
    assert torch.equal(gt0[0, keep], torch.arange(27)[keep])


def test_gt_padded_source_closer_than_real_one_is_not_chosen():
    dtype = torch.float32
    tgt = torch.tensor([[[0.0, 0.0, 0.0], [5.0, 0.0, 0.0]]], dtype=dtype)
    # Source 0 is padding sitting exactly on target 0; source 1 is real, 0.1 away.
    src = torch.tensor([[[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [5.0, 0.0, 0.0]]], dtype=dtype)
    src_mask = torch.tensor([[False, True, True]])
    gt0, gt1 = ground_truth_matches(src, tgt, _identity(1, dtype), 0.5, src_mask=src_mask)
    assert gt1.tolist() == [[1, 2]]
    assert gt0.tolist() == [[-1, 0, 1]]


def test_gt_not_mutual_by_default_and_mutual_option():
    dtype = torch.float64
    tgt = torch.tensor([[[0.0, 0.0, 0.0], [5.0, 0.0, 0.0]]], dtype=dtype)
    src = torch.tensor([[[0.05, 0.0, 0.0], [0.1, 0.0, 0.0], [9.0, 0.0, 0.0]]], dtype=dtype)
    gt0, gt1 = ground_truth_matches(src, tgt, _identity(1, dtype), 0.5)
    assert gt0.tolist() == [[0, 0, -1]]  # both near sources point at target 0
    assert gt1.tolist() == [[0, -1]]
    gt0, gt1 = ground_truth_matches(src, tgt, _identity(1, dtype), 0.5, mutual=True)
    assert gt0.tolist() == [[0, -1, -1]]
    assert gt1.tolist() == [[0, -1]]


def test_gt_transform_direction_is_src_to_tgt():
    dtype = torch.float64
    src = _grid(2, dtype)[None]
    shift = make_transform(torch.eye(3, dtype=dtype)[None], torch.tensor([[10.0, 0.0, 0.0]], dtype=dtype))
    tgt = src + torch.tensor([10.0, 0.0, 0.0], dtype=dtype)
    gt0, _ = ground_truth_matches(src, tgt, shift, 0.1)
    assert torch.equal(gt0[0], torch.arange(8))
    gt0, _ = ground_truth_matches(src, tgt, torch.linalg.inv(shift), 0.1)
    assert bool((gt0 == -1).all())


@pytest.mark.parametrize("dtype", DTYPES)
def test_gt_batched_equals_loop_and_chunking(dtype):
    gen = torch.Generator().manual_seed(1)
    b, m, n = 3, 40, 30
    src = torch.rand(b, m, 3, generator=gen, dtype=dtype)
    tgt = torch.rand(b, n, 3, generator=gen, dtype=dtype)
    transform = random_transform(b, max_translation=0.1, dtype=dtype, generator=gen)
    src_mask = torch.rand(b, m, generator=gen) > 0.2
    tgt_mask = torch.rand(b, n, generator=gen) > 0.2
    for mutual in (False, True):
        gt0, gt1 = ground_truth_matches(src, tgt, transform, 0.15, src_mask, tgt_mask, mutual=mutual)
        gt0c, gt1c = ground_truth_matches(
            src, tgt, transform, 0.15, src_mask, tgt_mask, mutual=mutual, chunk_size=7
        )
        assert torch.equal(gt0, gt0c) and torch.equal(gt1, gt1c)
        for i in range(b):
            a0, a1 = ground_truth_matches(
                src[i : i + 1], tgt[i : i + 1], transform[i : i + 1], 0.15,
                src_mask[i : i + 1], tgt_mask[i : i + 1], mutual=mutual,
            )
            assert torch.equal(a0[0], gt0[i]) and torch.equal(a1[0], gt1[i])
    assert bool((gt0 >= 0).any())  # the test exercises real matches


def test_gt_matches_brute_force():
    gen = torch.Generator().manual_seed(2)
    src = torch.rand(1, 25, 3, generator=gen, dtype=torch.float64)
    tgt = torch.rand(1, 20, 3, generator=gen, dtype=torch.float64)
    eye = _identity(1, torch.float64)
    gt0, gt1 = ground_truth_matches(src, tgt, eye, 0.2)
    d = ((src[0, :, None] - tgt[0, None]) ** 2).sum(-1).sqrt()
    for i in range(25):
        j = int(d[i].argmin())
        assert gt0[0, i] == (j if d[i, j] < 0.2 else -1)
    for j in range(20):
        i = int(d[:, j].argmin())
        assert gt1[0, j] == (i if d[i, j] < 0.2 else -1)


def test_gt_no_grad():
    src = torch.rand(1, 5, 3, requires_grad=True)
    gt0, gt1 = ground_truth_matches(src, src.detach(), _identity(1, torch.float32), 0.1)
    assert not gt0.requires_grad and not gt1.requires_grad


def test_gt_bad_inputs():
    src = torch.rand(2, 5, 3)
    tgt = torch.rand(2, 6, 3)
    eye = _identity(2, torch.float32)
    with pytest.raises(ValueError, match="threshold"):
        ground_truth_matches(src, tgt, eye, 0.0)
    with pytest.raises(ValueError, match="threshold"):
        ground_truth_matches(src, tgt, eye, float("nan"))
    with pytest.raises(ValueError, match="transform"):
        ground_truth_matches(src, tgt, eye[:, :3], 0.1)
    with pytest.raises(ValueError, match="transform"):
        ground_truth_matches(src, tgt, eye[:1], 0.1)
    with pytest.raises(ValueError, match="tgt_xyz"):
        ground_truth_matches(src, tgt[:1], eye, 0.1)
    with pytest.raises(ValueError, match="dtype"):
        ground_truth_matches(src, tgt.double(), eye, 0.1)
    with pytest.raises(ValueError, match="src_mask"):
        ground_truth_matches(src, tgt, eye, 0.1, src_mask=torch.ones(2, 5))
    with pytest.raises(ValueError, match="tgt_mask"):
        ground_truth_matches(src, tgt, eye, 0.1, tgt_mask=torch.zeros(2, 6, dtype=torch.bool))
    bad = src.clone()
    bad[0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="src_xyz"):
        ground_truth_matches(bad, tgt, eye, 0.1)
    with pytest.raises(TypeError, match="src_xyz"):
        ground_truth_matches(src.numpy(), tgt, eye, 0.1)
    with pytest.raises(ValueError, match="chunk_size"):
        ground_truth_matches(src, tgt, eye, 0.1, chunk_size=0)


# ----------------------------------------------------------------------------- mutual_topk

SCORES = torch.tensor(
    [
        [0.9, 0.1, 0.0],
        [0.8, 0.2, 0.05],
        [0.1, 0.3, 0.6],
    ]
)


def _pairs(corr: Correspondences) -> set[tuple[int, int, int]]:
    return set(zip(corr.batch_idx.tolist(), corr.src_idx.tolist(), corr.tgt_idx.tolist()))


@pytest.mark.parametrize("dtype", DTYPES)
def test_mutual_top1_hand_made(dtype):
    corr = mutual_topk(SCORES[None].to(dtype))
    assert _pairs(corr) == {(0, 0, 0), (0, 2, 2)}
    assert corr.scores.dtype == dtype
    assert torch.allclose(corr.scores, torch.tensor([0.9, 0.6], dtype=dtype))
    assert corr.batch_idx.dtype == torch.long and corr.src_idx.dtype == torch.long
    assert len(corr) == 2
    dense = corr.mask()
    assert dense.shape == (1, 3, 3) and dense.dtype == torch.bool
    assert dense.sum() == 2 and dense[0, 0, 0] and dense[0, 2, 2]
    assert corr.counts().tolist() == [2]


def test_mutual_threshold():
    assert _pairs(mutual_topk(SCORES[None], threshold=0.7)) == {(0, 0, 0)}
    assert _pairs(mutual_topk(SCORES[None], threshold=None)) == {(0, 0, 0), (0, 2, 2)}
    assert _pairs(mutual_topk(SCORES[None], threshold=0.9)) == set()  # strict >
    # Log-scores are all negative: the default threshold 0.0 drops everything, None keeps them.
    logs = SCORES[None].clamp_min(1e-3).log()
    assert len(mutual_topk(logs)) == 0
    assert _pairs(mutual_topk(logs, threshold=None)) == {(0, 0, 0), (0, 2, 2)}


def test_mutual_top2_hand_made():
    corr = mutual_topk(SCORES[None], k=2, threshold=None)
    assert _pairs(corr) == {(0, 0, 0), (0, 1, 0), (0, 1, 1), (0, 2, 1), (0, 2, 2)}
    # k at least the matrix size keeps every entry above the threshold.
    assert len(mutual_topk(SCORES[None], k=5, threshold=None)) == 9
    assert len(mutual_topk(SCORES[None], k=5, threshold=0.0)) == 8


def test_mutual_ties_are_all_kept():
    scores = torch.tensor([[[0.5, 0.5], [0.1, 0.2]]])
    assert _pairs(mutual_topk(scores)) == {(0, 0, 0), (0, 0, 1)}
    # Column tie: both rows are "top-1" of column 0, and each has it as its row maximum.
    scores = torch.tensor([[[0.7, 0.1], [0.7, 0.2]]])
    assert _pairs(mutual_topk(scores)) == {(0, 0, 0), (0, 1, 0)}


def test_mutual_masks():
    tgt_mask = torch.tensor([[False, True, True]])
    assert _pairs(mutual_topk(SCORES[None], tgt_mask=tgt_mask, threshold=None)) == {(0, 2, 2)}
    src_mask = torch.tensor([[True, True, False]])
    corr = mutual_topk(SCORES[None], src_mask=src_mask, tgt_mask=tgt_mask, threshold=None)
    assert _pairs(corr) == {(0, 1, 1)}
    # A fully padded item selects nothing and is not an error.
    corr = mutual_topk(SCORES[None], src_mask=torch.zeros(1, 3, dtype=torch.bool))
    assert len(corr) == 0 and corr.mask().shape == (1, 3, 3)


def test_mutual_neg_inf_never_selected():
    scores = torch.full((1, 2, 2), float("-inf"))
    scores[0, 0, 0] = -1.0
    corr = mutual_topk(scores, k=2, threshold=None)
    assert _pairs(corr) == {(0, 0, 0)}


def _reference_mutual(s: torch.Tensor, k: int, threshold: float | None) -> set[tuple[int, int]]:
    """Brute force for continuous scores: entry kept iff fewer than k strictly larger in row and column."""
    out = set()
    m, n = s.shape
    for i in range(m):
        for j in range(n):
            in_row = int((s[i] > s[i, j]).sum()) < k
            in_col = int((s[:, j] > s[i, j]).sum()) < k
            if in_row and in_col and (threshold is None or s[i, j] > threshold):
                out.add((i, j))
    return out


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("k", [1, 2, 3])
def test_mutual_batched_equals_loop_and_brute_force(dtype, k):
    gen = torch.Generator().manual_seed(k)
    b, m, n = 3, 7, 5
    scores = torch.rand(b, m, n, generator=gen, dtype=dtype)
    corr = mutual_topk(scores, k=k, threshold=0.2)
    for i in range(b):
        item = mutual_topk(scores[i : i + 1], k=k, threshold=0.2)
        sel = corr.batch_idx == i
        assert torch.equal(item.src_idx, corr.src_idx[sel]) and torch.equal(item.tgt_idx, corr.tgt_idx[sel])
        got = {(s, t) for _, s, t in _pairs(item)}
        assert got == _reference_mutual(scores[i], k, 0.2)
    assert torch.equal(corr.scores, scores[corr.batch_idx, corr.src_idx, corr.tgt_idx])
    assert int(corr.mask().sum()) == len(corr)


def test_mutual_top1_is_one_to_one_without_ties():
    scores = torch.rand(2, 30, 20, generator=torch.Generator().manual_seed(5))
    corr = mutual_topk(scores, threshold=None)
    for b in range(2):
        sel = corr.batch_idx == b
        assert corr.src_idx[sel].unique().numel() == int(sel.sum())
        assert corr.tgt_idx[sel].unique().numel() == int(sel.sum())


def test_mutual_bad_inputs():
    with pytest.raises(ValueError, match="scores"):
        mutual_topk(SCORES)
    with pytest.raises(ValueError, match="NaN"):
        mutual_topk(torch.full((1, 2, 2), float("nan")))
    with pytest.raises(ValueError, match="k must"):
        mutual_topk(SCORES[None], k=0)
    with pytest.raises(ValueError, match="src_mask"):
        mutual_topk(SCORES[None], src_mask=torch.ones(1, 3))
    with pytest.raises(ValueError, match="tgt_mask"):
        mutual_topk(SCORES[None], tgt_mask=torch.ones(1, 4, dtype=torch.bool))
    with pytest.raises(ValueError, match="floating"):
        mutual_topk(torch.ones(1, 2, 2, dtype=torch.long))
    with pytest.raises(ValueError, match="threshold"):
        mutual_topk(SCORES[None], threshold=float("nan"))


# ----------------------------------------------------------------------------- topk_correspondences


def test_topk_any_and_mutual():
    corr = topk_correspondences(SCORES[None], 2)
    assert corr.src_idx.tolist() == [0, 1] and corr.tgt_idx.tolist() == [0, 0]
    assert torch.allclose(corr.scores, torch.tensor([0.9, 0.8]))
    corr = topk_correspondences(SCORES[None], 5, mutual=True)
    assert corr.src_idx.tolist() == [0, 2] and corr.tgt_idx.tolist() == [0, 2]  # descending scores
    corr = topk_correspondences(SCORES[None], 1000)  # more than M * N
    assert len(corr) == 9
    assert bool((corr.scores[:-1] >= corr.scores[1:]).all())
    corr = topk_correspondences(SCORES[None], 1000, threshold=0.15)
    assert len(corr) == 5


def test_topk_masks_and_batches():
    gen = torch.Generator().manual_seed(3)
    scores = torch.rand(2, 6, 5, generator=gen)
    src_mask = torch.ones(2, 6, dtype=torch.bool)
    src_mask[1, 3:] = False
    corr = topk_correspondences(scores, 10, src_mask=src_mask)
    assert corr.counts().tolist() == [10, 10]
    assert not bool(((corr.batch_idx == 1) & (corr.src_idx >= 3)).any())
    corr = topk_correspondences(scores, 20, src_mask=src_mask)
    assert corr.counts().tolist() == [20, 15]  # item 1 has only 3 * 5 valid entries
    for b in range(2):
        sel = corr.batch_idx == b
        s = corr.scores[sel]
        assert bool((s[:-1] >= s[1:]).all())
        valid = scores[b][src_mask[b]]
        assert torch.allclose(s, valid.flatten().sort(descending=True).values[: int(sel.sum())])


def test_topk_mutual_equals_sorted_mutual_topk():
    scores = torch.rand(2, 20, 15, generator=torch.Generator().manual_seed(4))
    full = mutual_topk(scores, k=2, threshold=None)
    top = topk_correspondences(scores, 1000, mutual=True, k=2)
    assert _pairs(full) == _pairs(top)
    top3 = topk_correspondences(scores, 3, mutual=True, k=2)
    for b in range(2):
        best = full.scores[full.batch_idx == b].sort(descending=True).values[:3]
        assert torch.equal(top3.scores[top3.batch_idx == b], best)


def test_topk_bad_inputs():
    with pytest.raises(ValueError, match="num"):
        topk_correspondences(SCORES[None], 0)
    with pytest.raises(ValueError, match="scores"):
        topk_correspondences(SCORES, 3)
