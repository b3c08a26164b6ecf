"""Tests for imatcher_core.losses: the gap loss formula and the dustbin-less adapter."""

from __future__ import annotations

import math

import pytest
import torch

from imatcher_core.assignment import unassigned_log_scores
from imatcher_core.losses import gap_loss
from imatcher_core.sinkhorn import LearnableLogOptimalTransport, rpm_sinkhorn

PAD = -1e12


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _valid_with_dustbins(rows: torch.Tensor, cols: torch.Tensor) -> torch.Tensor:
    """(B, M+1, N+1) validity of entries given (B, M) row and (B, N) column masks."""
    ones = torch.ones(rows.shape[0], 1, dtype=torch.bool)
    return torch.cat([rows, ones], 1)[:, :, None] & torch.cat([cols, ones], 1)[:, None, :]


def loop_gap_loss(s, g0, g1, margin=0.5, src_mask=None, tgt_mask=None):
    """MDGAT gap loss of one item by explicit loops over the formula (lists of python floats)."""
    m, n = len(s) - 1, len(s[0]) - 1
    rows_ok = [True] * m if src_mask is None else list(src_mask)
    cols_ok = [True] * n if tgt_mask is None else list(tgt_mask)
    row_terms = []
    for i in range(m):
        if not rows_ok[i]:
            continue
        p = n if g0[i] == -1 else g0[i]
        total = 0.0
        for j in range(n + 1):
            if j != p and (j == n or cols_ok[j]):
                total += max(0.0, margin + s[i][j] - s[i][p])
        row_terms.append(2 * math.log(1 + total))
    col_terms = []
    for j in range(n):
        if not cols_ok[j]:
            continue
        p = m if g1[j] == -1 else g1[j]
        total = 0.0
        for i in range(m + 1):
            if i != p and (i == m or rows_ok[i]):
                total += max(0.0, margin + s[i][j] - s[p][j])
        col_terms.append(2 * math.log(1 + total))
    return (sum(row_terms) / len(row_terms) + sum(col_terms) / len(col_terms)) / 2


def _random_problem(b, m, n, seed, dtype=torch.float64):
    """Random log-scores with -1e12 padding, masks and GT (-1 allowed) consistent with the masks."""
    g = _gen(seed)
    s = torch.randn(b, m + 1, n + 1, generator=g, dtype=torch.float64).to(dtype)
    src = torch.rand(b, m, generator=g) > 0.3
    tgt = torch.rand(b, n, generator=g) > 0.3
    src[:, 0] = True
    tgt[:, -1] = True
    g0 = torch.full((b, m), -1, dtype=torch.long)
    g1 = torch.full((b, n), -1, dtype=torch.long)
    for k in range(b):
        cols = tgt[k].nonzero().flatten()
        rows = src[k].nonzero().flatten()
        for i in rows.tolist():
            if torch.rand(1, generator=g).item() < 0.7:
                g0[k, i] = cols[torch.randint(len(cols), (1,), generator=g)].item()
        for j in cols.tolist():
            if torch.rand(1, generator=g).item() < 0.7:
                g1[k, j] = rows[torch.randint(len(rows), (1,), generator=g)].item()
    s = s.masked_fill(~_valid_with_dustbins(src, tgt), PAD)
    return s, g0, g1, src, tgt


# --------------------------------------------------------------------------------------------------
# gap_loss
# --------------------------------------------------------------------------------------------------


def test_gap_loss_all_zero_scores_by_hand():
    # Every anchor has 2 negatives each contributing relu(0.5) -> 2 log 2 per anchor.
    s = torch.zeros(1, 3, 3)
    loss = gap_loss(s, torch.tensor([[0, -1]]), torch.tensor([[0, -1]]))
    assert loss.item() == pytest.approx(2 * math.log(2), abs=1e-6)


def test_gap_loss_tiny_case_by_hand():
    s = [[1.0, 0.8, 0.0], [0.0, 0.0, 0.2], [0.0, 0.0, 0.0]]
    g0, g1 = [0, -1], [0, -1]
    # Rows: row 0 (pos 1.0) -> 2 log 1.3; row 1 (pos dustbin 0.2) -> 2 log 1.6.
    # Cols: col 0 (pos 1.0) -> 0;           col 1 (pos dustbin 0.0) -> 2 log(1 + 1.3 + 0.5).
    expected = (math.log(1.3) + math.log(1.6) + math.log(2.8)) / 2
    assert loop_gap_loss(s, g0, g1) == pytest.approx(expected, abs=1e-12)
    got = gap_loss(torch.tensor([s], dtype=torch.float64), torch.tensor([g0]), torch.tensor([g1]))
    assert got.item() == pytest.approx(expected, abs=1e-12)


@pytest.mark.parametrize("margin", [0.0, 0.5, 2.0])
def test_gap_loss_vectorised_equals_loop(margin):
    s, g0, g1, src, tgt = _random_problem(4, 6, 5, seed=int(10 * margin) + 1)
    got = gap_loss(s, g0, g1, margin=margin, src_mask=src, tgt_mask=tgt, reduction="none")
    for k in range(4):
        expected = loop_gap_loss(
            s[k].tolist(), g0[k].tolist(), g1[k].tolist(), margin, src[k].tolist(), tgt[k].tolist()
        )
        assert got[k].item() == pytest.approx(expected, rel=1e-10, abs=1e-10)
    mean = gap_loss(s, g0, g1, margin=margin, src_mask=src, tgt_mask=tgt)
    total = gap_loss(s, g0, g1, margin=margin, src_mask=src, tgt_mask=tgt, reduction="sum")
    assert mean.dim() == 0 and mean.item() == pytest.approx(got.mean().item(), rel=1e-12)
    assert total.item() == pytest.approx(got.sum().item(), rel=1e-12)


def test_gap_loss_without_masks_equals_loop_float32():
    g = _gen(3)
    s = torch.randn(2, 5, 4, generator=g)
    g0 = torch.tensor([[0, -1, 2, 2], [-1, -1, 1, 0]])
    g1 = torch.tensor([[3, -1, 0], [1, 2, -1]])
    got = gap_loss(s, g0, g1, reduction="none")
    for k in range(2):
        assert got[k].item() == pytest.approx(loop_gap_loss(s[k].tolist(), g0[k].tolist(), g1[k].tolist()), rel=1e-5)


def test_gap_loss_zero_when_positives_beat_negatives_by_margin():
    m, n = 4, 3
    s = torch.zeros(2, m + 1, n + 1, dtype=torch.float64)
    g0 = torch.tensor([[0, 1, 2, -1], [-1, -1, -1, -1]])
    g1 = torch.tensor([[0, 1, 2], [-1, -1, -1]])
    for k in range(2):
        for i in range(m):
            s[k, i, n if g0[k, i] < 0 else g0[k, i]] = 0.5  # exactly the margin: hinge is 0
        for j in range(n):
            s[k, m if g1[k, j] < 0 else g1[k, j], j] = 0.5
    assert gap_loss(s, g0, g1, margin=0.5).item() == 0.0
    assert gap_loss(s, g0, g1, margin=0.6).item() > 0.0


def test_gap_loss_all_unmatched_item():
    # All points unmatched: positives are the dustbins; a high dustbin gives zero loss.
    s = torch.zeros(1, 3, 4, dtype=torch.float64)
    s[0, :, -1] = 3.0
    s[0, -1, :] = 3.0
    g0 = torch.full((1, 2), -1)
    g1 = torch.full((1, 3), -1)
    assert gap_loss(s, g0, g1).item() == 0.0
    r = torch.randn(1, 3, 4, generator=_gen(4), dtype=torch.float64)
    expected = loop_gap_loss(r[0].tolist(), [-1, -1], [-1, -1, -1])
    assert gap_loss(r, g0, g1).item() == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_gap_loss_finite_with_padding(dtype):
    s, g0, g1, src, tgt = _random_problem(3, 5, 6, seed=9, dtype=dtype)
    s.requires_grad_(True)
    loss = gap_loss(s, g0, g1, src_mask=src, tgt_mask=tgt)
    loss.backward()
    assert torch.isfinite(loss) and loss.dtype == dtype
    assert s.grad is not None and bool(torch.isfinite(s.grad).all())
    pad = ~_valid_with_dustbins(src, tgt)
    assert bool((s.grad[pad] == 0).all())


def test_gap_loss_through_masked_optimal_transport():
    ot = LearnableLogOptimalTransport(20)
    _, g0, g1, src, tgt = _random_problem(2, 5, 4, seed=15, dtype=torch.float32)
    scores = torch.randn(2, 5, 4, generator=_gen(16), requires_grad=True)
    loss = gap_loss(ot(scores, src, tgt), g0, g1, src_mask=src, tgt_mask=tgt)
    loss.backward()
    assert torch.isfinite(loss)
    assert scores.grad is not None and bool(torch.isfinite(scores.grad).all())
    assert ot.alpha.grad is not None and torch.isfinite(ot.alpha.grad)


def test_gap_loss_padding_invariance():
    m, n, pm, pn = 3, 2, 6, 5
    g = _gen(20)
    s = torch.randn(1, m + 1, n + 1, generator=g, dtype=torch.float64)
    g0, g1 = torch.tensor([[1, -1, 0]]), torch.tensor([[2, -1]])
    alone = gap_loss(s, g0, g1)
    # Pad to (pm, pn): valid block first, garbage in padded rows/cols, dustbins moved to the end.
    big = torch.randn(2, pm + 1, pn + 1, generator=g, dtype=torch.float64) * 10
    big[0, :m, :n] = s[0, :m, :n]
    big[0, :m, pn] = s[0, :m, n]
    big[0, pm, :n] = s[0, m, :n]
    big[0, pm, pn] = s[0, m, n]
    src = torch.zeros(2, pm, dtype=torch.bool)
    tgt = torch.zeros(2, pn, dtype=torch.bool)
    src[0, :m] = True
    tgt[0, :n] = True
    src[1], tgt[1] = True, True
    big0 = torch.full((2, pm), -1)
    big1 = torch.full((2, pn), -1)
    big0[0, :m], big1[0, :n] = g0[0], g1[0]
    per_item = gap_loss(big, big0, big1, src_mask=src, tgt_mask=tgt, reduction="none")
    assert per_item[0].item() == pytest.approx(alone.item(), rel=1e-12)
    # -1e12 padding instead of garbage gives the same.
    padded = big.clone()
    padded[0, m:pm] = PAD
    padded[0, :, n:pn] = PAD
    again = gap_loss(padded, big0, big1, src_mask=src, tgt_mask=tgt, reduction="none")
    assert again[0].item() == pytest.approx(alone.item(), rel=1e-12)


@pytest.mark.parametrize(
    ("change", "error", "match"),
    [
        ({"log_scores": torch.zeros(3, 4)}, ValueError, "log_scores must have shape"),
        ({"gt_matches0": torch.zeros(1, 3, dtype=torch.long)}, ValueError, "gt_matches0 must have shape"),
        ({"gt_matches1": torch.zeros(2, 3, dtype=torch.long)}, ValueError, "gt_matches1 must have shape"),
        ({"gt_matches0": torch.tensor([[0, 3]])}, ValueError, r"gt_matches0 must hold -1 .* \[0, 2\]"),
        ({"gt_matches0": torch.tensor([[-2, 0]])}, ValueError, "gt_matches0 must hold -1"),
        ({"gt_matches1": torch.tensor([[0, 2, 0]])}, ValueError, r"gt_matches1 must hold -1 .* \[0, 1\]"),
        ({"gt_matches0": torch.tensor([[0.0, 1.0]])}, ValueError, "gt_matches0 must be an integer tensor"),
        ({"log_scores": torch.full((1, 3, 4), float("nan"))}, ValueError, "log_scores contains NaN"),
        ({"log_scores": torch.zeros(1, 3, 4, dtype=torch.long)}, ValueError, "floating-point"),
        ({"src_mask": torch.zeros(1, 2, dtype=torch.bool)}, ValueError, "src_mask marks no valid"),
        ({"tgt_mask": torch.ones(1, 4, dtype=torch.bool)}, ValueError, "tgt_mask must have shape"),
        ({"tgt_mask": torch.tensor([[True, False, True]])}, ValueError, "gt_matches0 matches a valid point"),
        ({"reduction": "max"}, ValueError, "reduction must be one of"),
        ({"margin": float("nan")}, ValueError, "margin must be a finite number"),
        ({"gt_matches1": [0, 1, -1]}, TypeError, "gt_matches1 must be a torch.Tensor"),
    ],
)
def test_gap_loss_bad_inputs(change, error, match):
    kwargs = {
        "log_scores": torch.zeros(1, 3, 4),
        "gt_matches0": torch.tensor([[0, 1]]),
        "gt_matches1": torch.tensor([[0, 1, -1]]),
    }
    kwargs.update(change)
    with pytest.raises(error, match=match):
        gap_loss(**kwargs)


# --------------------------------------------------------------------------------------------------
# unassigned_log_scores
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_unassigned_rows_and_cols_sum_to_one(dtype):
    x = torch.randn(3, 6, 5, generator=_gen(30), dtype=torch.float64).to(dtype) * 2
    s = rpm_sinkhorn(x, n_iters=5)  # row and column sums <= 1
    out = unassigned_log_scores(s)
    assert out.shape == (3, 7, 6) and out.dtype == dtype
    p = out.exp()
    torch.testing.assert_close(p[:, :-1].sum(2), torch.ones(3, 6, dtype=dtype))
    torch.testing.assert_close(p[:, :, :-1].sum(1), torch.ones(3, 5, dtype=dtype))
    torch.testing.assert_close(out[:, :-1, :-1], s, rtol=0, atol=0)
    assert torch.allclose(out[:, -1, -1], torch.tensor(math.log(1e-6), dtype=dtype))


def test_unassigned_equals_rpm_slack_mass():
    # The dustbin column equals the slack column RPMNet's sinkhorn leaves (computed by hand here).
    x = torch.randn(1, 4, 3, generator=_gen(31), dtype=torch.float64)
    s = rpm_sinkhorn(x, n_iters=1)
    padded = torch.nn.functional.pad(x, (0, 1, 0, 1))
    padded[:, :-1] -= torch.logsumexp(padded[:, :-1], dim=2, keepdim=True)
    padded[:, :, :-1] -= torch.logsumexp(padded[:, :, :-1], dim=1, keepdim=True)
    out = unassigned_log_scores(s)
    torch.testing.assert_close(out[:, -1, :-1], padded[:, -1, :-1])  # columns exact after the pass


def test_unassigned_stable_near_one_and_near_zero():
    # Row 0 sums to 1 - 1e-3, row 1 to ~4e-18, row 2 to exactly 1, row 3 to slightly more than 1.
    rows = torch.tensor(
        [
            [math.log((1 - 1e-3) / 4)] * 4,
            [-40.0] * 4,
            [math.log(0.25)] * 4,
            [math.log(0.3)] * 4,
        ],
        dtype=torch.float64,
    )
    s = rows[None].clone().requires_grad_(True)
    out = unassigned_log_scores(s, eps=1e-6)
    bins = out[0, :-1, -1]
    assert bins[0].item() == pytest.approx(math.log(1e-3), rel=1e-9)
    assert bins[1].item() == pytest.approx(-4 * math.exp(-40.0), rel=1e-9)  # log1p-accurate
    assert bins[2].item() == pytest.approx(math.log(1e-6), rel=1e-9)
    assert bins[3].item() == pytest.approx(math.log(1e-6), rel=1e-9)
    bins.sum().backward()
    assert s.grad is not None and bool(torch.isfinite(s.grad).all())
    assert bool((s.grad[0, 2:] == 0).all())  # clamped rows carry no gradient
    # float32: same cases stay finite and close.
    out32 = unassigned_log_scores(rows[None].float())
    assert bool(torch.isfinite(out32).all())
    assert out32[0, 0, -1].item() == pytest.approx(math.log(1e-3), rel=1e-3)
    assert out32[0, 1, -1].item() == pytest.approx(0.0, abs=1e-6)


def test_unassigned_masks():
    g = _gen(40)
    s = torch.rand(2, 5, 4, generator=g, dtype=torch.float64).log() - 2.0
    src = torch.tensor([[True, True, False, True, False], [True] * 5])
    tgt = torch.tensor([[True, False, True, True], [False, True, True, True]])
    garbage = s.masked_fill(~(src[:, :, None] & tgt[:, None, :]), 50.0)  # padded values are ignored
    out = unassigned_log_scores(garbage, src_mask=src, tgt_mask=tgt)
    pad = ~_valid_with_dustbins(src, tgt)
    assert bool((out[pad] == PAD).all())
    p = out.exp()
    torch.testing.assert_close(p[:, :-1].sum(2)[src], torch.ones(int(src.sum()), dtype=torch.float64))
    torch.testing.assert_close(p[:, :, :-1].sum(1)[tgt], torch.ones(int(tgt.sum()), dtype=torch.float64))
    for k in range(2):  # same as running the cropped item alone
        crop = s[k][src[k]][:, tgt[k]][None]
        ri = torch.cat([src[k].nonzero().flatten(), torch.tensor([5])])
        ci = torch.cat([tgt[k].nonzero().flatten(), torch.tensor([4])])
        torch.testing.assert_close(out[k][ri][:, ci], unassigned_log_scores(crop)[0])


def test_unassigned_then_gap_loss_trains():
    x = torch.randn(2, 5, 4, generator=_gen(50), requires_grad=True)
    src = torch.tensor([[True] * 5, [True, True, True, False, False]])
    tgt = torch.tensor([[True] * 4, [True, True, False, True]])
    s = rpm_sinkhorn(x.masked_fill(~(src[:, :, None] & tgt[:, None, :]), PAD), n_iters=5)
    scores = unassigned_log_scores(s, src_mask=src, tgt_mask=tgt)
    g0 = torch.tensor([[0, 1, 2, -1, -1], [3, -1, 0, -1, -1]])
    g1 = torch.tensor([[0, 1, 2, -1], [2, -1, -1, 0]])
    loss = gap_loss(scores, g0, g1, src_mask=src, tgt_mask=tgt)
    loss.backward()
    assert torch.isfinite(loss) and x.grad is not None and bool(torch.isfinite(x.grad).all())


@pytest.mark.parametrize(
    ("args", "kwargs", "error", "match"),
    [
        ((torch.zeros(3, 4),), {}, ValueError, "log_scores must have shape"),
        ((torch.zeros(1, 3, 4),), {"eps": 0.0}, ValueError, "eps must be a number in"),
        ((torch.zeros(1, 3, 4),), {"eps": 1.0}, ValueError, "eps must be a number in"),
        ((torch.full((1, 3, 4), float("-inf")),), {}, ValueError, "log_scores contains NaN"),
        ((torch.zeros(1, 3, 4),), {"src_mask": torch.ones(1, 4, dtype=torch.bool)}, ValueError, "src_mask"),
    ],
)
def test_unassigned_bad_inputs(args, kwargs, error, match):
    with pytest.raises(error, match=match):
        unassigned_log_scores(*args, **kwargs)
