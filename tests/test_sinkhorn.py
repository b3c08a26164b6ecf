"""Tests for imatcher_core.sinkhorn: upstream equality, hand-checked cases, marginals, masks."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from imatcher_core.sinkhorn import LearnableLogOptimalTransport, log_optimal_transport, rpm_sinkhorn

DTYPES = [torch.float32, torch.float64]
TOL = {torch.float32: 1e-5, torch.float64: 1e-10}


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


# --------------------------------------------------------------------------------------------------
# Independent naive references (probability domain, explicit loops)
# --------------------------------------------------------------------------------------------------


def naive_rpm(log_alpha: np.ndarray, n_iters: int, slack: bool) -> np.ndarray:
    """RPMNet Sinkhorn on one (J, K) matrix, in probabilities, with explicit loops."""
    j_n, k_n = log_alpha.shape
    if slack:
        p = np.ones((j_n + 1, k_n + 1))
        p[:j_n, :k_n] = np.exp(log_alpha)
    else:
        p = np.exp(log_alpha).copy()
    n_rows = j_n if slack else p.shape[0]
    n_cols = k_n if slack else p.shape[1]
    for _ in range(n_iters):
        for i in range(n_rows):
            p[i, :] = p[i, :] / sum(p[i, :])
        for j in range(n_cols):
            p[:, j] = p[:, j] / sum(p[:, j])
    return np.log(p[:j_n, :k_n])


def naive_ot(scores: np.ndarray, alpha: float, iters: int) -> np.ndarray:
    """Dustbin optimal transport on one (M, N) matrix by Sinkhorn scaling, in probabilities."""
    m, n = scores.shape
    k = np.full((m + 1, n + 1), math.exp(alpha))
    k[:m, :n] = np.exp(scores)
    mu = np.array([1.0] * m + [float(n)]) / (m + n)
    nu = np.array([1.0] * n + [float(m)]) / (m + n)
    u = np.ones(m + 1)
    v = np.ones(n + 1)
    for _ in range(iters):
        for i in range(m + 1):
            u[i] = mu[i] / sum(k[i, j] * v[j] for j in range(n + 1))
        for j in range(n + 1):
            v[j] = nu[j] / sum(k[i, j] * u[i] for i in range(m + 1))
    p = u[:, None] * k * v[None, :]
    return np.log(p * (m + n))


# --------------------------------------------------------------------------------------------------
# rpm_sinkhorn
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("slack", [True, False])
@pytest.mark.parametrize("n_iters", [1, 5, 20])
@pytest.mark.parametrize("shape", [(1, 1, 1), (2, 5, 7), (3, 16, 12)])
def test_rpm_sinkhorn_equals_learning3d(shape, n_iters, slack, dtype):
    rpmnet = pytest.importorskip("learning3d.models.rpmnet")
    x = (torch.randn(*shape, generator=_gen(sum(shape) + n_iters), dtype=torch.float64) * 3).to(dtype)
    ours = rpm_sinkhorn(x, n_iters=n_iters, slack=slack)
    theirs = rpmnet.sinkhorn(x.clone(), n_iters=n_iters, slack=slack)
    assert ours.shape == shape and ours.dtype == dtype
    torch.testing.assert_close(ours, theirs, rtol=0, atol=TOL[dtype])


def test_rpm_sinkhorn_default_matches_learning3d_default():
    rpmnet = pytest.importorskip("learning3d.models.rpmnet")
    x = torch.randn(2, 6, 4, generator=_gen(3))
    torch.testing.assert_close(rpm_sinkhorn(x), rpmnet.sinkhorn(x.clone()), rtol=0, atol=1e-5)


@pytest.mark.parametrize("a", [-2.0, 0.0, 1.5])
def test_rpm_sinkhorn_1x1_by_hand(a):
    # Padded [[a, 0], [0, 0]]; one row then column pass gives p = e^a / (2 e^a + 1).
    x = torch.tensor([[[a]]], dtype=torch.float64)
    out = rpm_sinkhorn(x, n_iters=1, slack=True)
    assert out.item() == pytest.approx(a - math.log(2 * math.exp(a) + 1), abs=1e-12)
    # Without slack a 1x1 matrix normalises to probability 1.
    assert rpm_sinkhorn(x, n_iters=1, slack=False).item() == pytest.approx(0.0, abs=1e-12)


def test_rpm_sinkhorn_2x2_zero_scores_by_hand():
    # Padded 3x3 of ones: rows 0,1 -> 1/3; cols 0,1 sum 1/3+1/3+1 = 5/3 -> entries 1/5.
    out = rpm_sinkhorn(torch.zeros(1, 2, 2, dtype=torch.float64), n_iters=1, slack=True)
    torch.testing.assert_close(out.exp(), torch.full((1, 2, 2), 0.2, dtype=torch.float64))


@pytest.mark.parametrize("slack", [True, False])
@pytest.mark.parametrize("n_iters", [0, 1, 3, 10])
def test_rpm_sinkhorn_equals_naive_loop(slack, n_iters):
    x = torch.randn(2, 3, 4, generator=_gen(7), dtype=torch.float64) * 2
    out = rpm_sinkhorn(x, n_iters=n_iters, slack=slack)
    for b in range(2):
        expected = naive_rpm(x[b].numpy(), n_iters, slack)
        np.testing.assert_allclose(out[b].numpy(), expected, rtol=0, atol=1e-10)


@pytest.mark.parametrize("dtype", DTYPES)
def test_rpm_sinkhorn_slack_sums_at_most_one(dtype):
    x = (torch.randn(4, 9, 6, generator=_gen(11), dtype=torch.float64) * 4).to(dtype)
    p = rpm_sinkhorn(x, n_iters=5, slack=True).exp()
    tol = 10 * torch.finfo(dtype).eps
    assert bool((p.sum(2) <= 1 + tol).all()) and bool((p.sum(1) <= 1 + tol).all())
    assert bool((p >= 0).all())


def test_rpm_sinkhorn_no_slack_columns_sum_to_one_and_rows_converge():
    x = torch.randn(2, 5, 5, generator=_gen(2), dtype=torch.float64)
    p = rpm_sinkhorn(x, n_iters=200, slack=False).exp()
    torch.testing.assert_close(p.sum(1), torch.ones(2, 5, dtype=torch.float64))
    torch.testing.assert_close(p.sum(2), torch.ones(2, 5, dtype=torch.float64), atol=1e-8, rtol=0)


def test_rpm_sinkhorn_gradients_finite():
    x = torch.randn(2, 4, 3, generator=_gen(5), requires_grad=True)
    rpm_sinkhorn(x, n_iters=5).exp().sum().backward()
    assert x.grad is not None and bool(torch.isfinite(x.grad).all())


@pytest.mark.parametrize(
    ("value", "kwargs", "error", "match"),
    [
        (torch.zeros(3, 4), {}, ValueError, "log_alpha must have shape"),
        (torch.zeros(1, 3, 4, dtype=torch.long), {}, ValueError, "floating-point"),
        (torch.full((1, 2, 2), float("nan")), {}, ValueError, "log_alpha contains NaN"),
        (torch.zeros(1, 0, 2), {}, ValueError, "non-empty"),
        (torch.zeros(1, 2, 2), {"n_iters": -1}, ValueError, "n_iters"),
        (torch.zeros(1, 2, 2), {"n_iters": 2.0}, ValueError, "n_iters"),
        (np.zeros((1, 2, 2)), {}, TypeError, "log_alpha must be a torch.Tensor"),
    ],
)
def test_rpm_sinkhorn_bad_inputs(value, kwargs, error, match):
    with pytest.raises(error, match=match):
        rpm_sinkhorn(value, **kwargs)


# --------------------------------------------------------------------------------------------------
# log_optimal_transport
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("s", "a"), [(0.0, 0.0), (2.0, 1.0), (-1.0, 0.5)])
def test_log_optimal_transport_1x1_converged_by_hand(s, a):
    # [[s, a], [a, a]] with all marginals 1/2: P = [[p, 1/2 - p], [1/2 - p, p]] and the cross ratio
    # p^2 / (1/2 - p)^2 = e^(s - a), so 2p = sigmoid((s - a) / 2).
    out = log_optimal_transport(torch.tensor([[[s]]], dtype=torch.float64), torch.tensor(a), iters=200)
    assert out.shape == (1, 2, 2)
    expected = math.log(1.0 / (1.0 + math.exp(-(s - a) / 2)))
    assert out[0, 0, 0].item() == pytest.approx(expected, abs=1e-9)
    assert out[0, 1, 1].item() == pytest.approx(expected, abs=1e-9)


@pytest.mark.parametrize("iters", [0, 1, 3, 10])
def test_log_optimal_transport_equals_naive_loop(iters):
    scores = torch.randn(2, 3, 4, generator=_gen(1), dtype=torch.float64)
    alpha = 0.7
    out = log_optimal_transport(scores, torch.tensor(alpha), iters)
    for b in range(2):
        np.testing.assert_allclose(out[b].numpy(), naive_ot(scores[b].numpy(), alpha, iters), atol=1e-10)


@pytest.mark.parametrize("dtype", DTYPES)
def test_log_optimal_transport_marginals(dtype):
    m, n = 5, 3
    scores = torch.randn(2, m, n, generator=_gen(4), dtype=torch.float64).to(dtype)
    p = log_optimal_transport(scores, torch.tensor(1.0), iters=300).exp()
    cols = torch.tensor([1.0] * n + [m], dtype=dtype).expand(2, -1)
    rows = torch.tensor([1.0] * m + [n], dtype=dtype).expand(2, -1)
    torch.testing.assert_close(p.sum(1), cols)  # columns are exact after every iteration
    torch.testing.assert_close(p.sum(2), rows, atol=1e-4 if dtype == torch.float32 else 1e-9, rtol=0)


def test_log_optimal_transport_bin_score_gradient_and_float64_cast():
    scores = torch.randn(1, 4, 4, generator=_gen(9), dtype=torch.float64, requires_grad=True)
    bin_score = torch.nn.Parameter(torch.tensor(1.0))  # float32, as in LoGDesc's float64 model
    out = log_optimal_transport(scores, bin_score, iters=20)
    assert out.dtype == torch.float64
    out[:, :-1, -1].sum().backward()
    assert bin_score.grad is not None and torch.isfinite(bin_score.grad)
    assert scores.grad is not None and bool(torch.isfinite(scores.grad).all())


@pytest.mark.parametrize(
    ("scores", "bin_score", "error", "match"),
    [
        (torch.zeros(2, 3), torch.tensor(1.0), ValueError, "scores must have shape"),
        (torch.zeros(1, 2, 2), torch.ones(2), ValueError, "bin_score must hold exactly one value"),
        (torch.zeros(1, 2, 2), 1.0, TypeError, "bin_score must be a torch.Tensor"),
        (torch.zeros(1, 2, 2), torch.tensor(float("inf")), ValueError, "bin_score contains NaN"),
        (torch.full((1, 2, 2), float("inf")), torch.tensor(1.0), ValueError, "scores contains NaN"),
    ],
)
def test_log_optimal_transport_bad_inputs(scores, bin_score, error, match):
    with pytest.raises(error, match=match):
        log_optimal_transport(scores, bin_score, iters=3)


# --------------------------------------------------------------------------------------------------
# LearnableLogOptimalTransport
# --------------------------------------------------------------------------------------------------


def _random_masks(b: int, m: int, n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = _gen(seed)
    rows = torch.rand(b, m, generator=g) > 0.4
    cols = torch.rand(b, n, generator=g) > 0.4
    rows[:, 1] = True
    cols[:, 0] = True
    return rows, cols


def _valid_with_dustbins(rows: torch.Tensor, cols: torch.Tensor) -> torch.Tensor:
    """(B, M+1, N+1) validity of entries given (B, M) row and (B, N) column masks."""
    ones = torch.ones(rows.shape[0], 1, dtype=torch.bool)
    return torch.cat([rows, ones], 1)[:, :, None] & torch.cat([cols, ones], 1)[:, None, :]


def test_learnable_ot_state_dict_and_init():
    ot = LearnableLogOptimalTransport(10)
    assert list(ot.state_dict()) == ["alpha"]
    assert ot.alpha.item() == 1.0 and ot.alpha.requires_grad
    ot.load_state_dict({"alpha": torch.tensor(0.25)})  # a GeoTransformer-style state dict
    assert ot.alpha.item() == 0.25
    assert "num_iterations=10" in repr(ot)


@pytest.mark.parametrize("dtype", DTYPES)
def test_learnable_ot_without_masks_equals_log_optimal_transport(dtype):
    ot = LearnableLogOptimalTransport(15)
    with torch.no_grad():
        ot.alpha.fill_(0.3)
    scores = torch.randn(3, 6, 4, generator=_gen(8), dtype=torch.float64).to(dtype)
    torch.testing.assert_close(ot(scores), log_optimal_transport(scores, ot.alpha, 15), rtol=0, atol=0)
    full = torch.ones(3, 6, dtype=torch.bool), torch.ones(3, 4, dtype=torch.bool)
    torch.testing.assert_close(ot(scores, *full), ot(scores), rtol=0, atol=0)


@pytest.mark.parametrize("dtype", DTYPES)
def test_learnable_ot_masked_equals_cropped(dtype):
    """Masked rows/columns drop out exactly: norm = -log(M_v + N_v) is the cropped problem's norm."""
    ot = LearnableLogOptimalTransport(30).to(dtype)
    scores = (torch.randn(3, 7, 5, generator=_gen(12), dtype=torch.float64) * 2).to(dtype)
    rows, cols = _random_masks(3, 7, 5, seed=13)
    out = ot(scores, rows, cols)
    valid = _valid_with_dustbins(rows, cols)
    for b in range(3):
        ri = torch.cat([rows[b].nonzero().flatten(), torch.tensor([7])])
        ci = torch.cat([cols[b].nonzero().flatten(), torch.tensor([5])])
        cropped = ot(scores[b : b + 1][:, rows[b]][:, :, cols[b]])[0]
        torch.testing.assert_close(out[b][ri][:, ci], cropped, rtol=0, atol=TOL[dtype])
        # Equivalently against the independent naive loop.
        naive = naive_ot(scores[b][rows[b]][:, cols[b]].double().numpy(), 1.0, 30)
        np.testing.assert_allclose(out[b][ri][:, ci].detach().double().numpy(), naive, atol=10 * TOL[dtype])
        assert bool((out[b][~valid[b]] < -1e11).all())


def test_learnable_ot_masked_gradients_finite():
    ot = LearnableLogOptimalTransport(20)
    scores = torch.randn(2, 6, 5, generator=_gen(21), requires_grad=True)
    rows, cols = _random_masks(2, 6, 5, seed=22)
    out = ot(scores, rows, cols)
    assert bool(torch.isfinite(out).all())
    (out * _valid_with_dustbins(rows, cols)).sum().backward()
    assert scores.grad is not None and bool(torch.isfinite(scores.grad).all())
    assert ot.alpha.grad is not None and torch.isfinite(ot.alpha.grad)
    # Scores in padded rows/columns do not influence anything.
    padded = ~(rows[:, :, None] & cols[:, None, :])
    assert bool((scores.grad[padded] == 0).all())


def test_learnable_ot_marginals_with_masks():
    ot = LearnableLogOptimalTransport(300).double()
    scores = torch.randn(2, 6, 5, generator=_gen(31), dtype=torch.float64)
    rows, cols = _random_masks(2, 6, 5, seed=32)
    p = ot(scores, rows, cols).exp()
    for b in range(2):
        m_v, n_v = int(rows[b].sum()), int(cols[b].sum())
        torch.testing.assert_close(p[b, :-1].sum(1)[rows[b]], torch.ones(m_v, dtype=torch.float64))
        torch.testing.assert_close(p[b, :, :-1].sum(0)[cols[b]], torch.ones(n_v, dtype=torch.float64))
        assert p[b, -1].sum().item() == pytest.approx(n_v, abs=1e-8)
        assert p[b, :, -1].sum().item() == pytest.approx(m_v, abs=1e-8)


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"row_masks": torch.ones(2, 3, dtype=torch.bool)}, ValueError, "row_masks must have shape"),
        ({"col_masks": torch.ones(2, 5)}, ValueError, "col_masks must be a bool tensor"),
        ({"row_masks": torch.zeros(2, 4, dtype=torch.bool)}, ValueError, "row_masks marks no valid"),
        ({"col_masks": torch.ones(2, 5, dtype=torch.bool, device="meta")}, ValueError, "col_masks is on meta"),
    ],
)
def test_learnable_ot_bad_masks(kwargs, error, match):
    with pytest.raises(error, match=match):
        LearnableLogOptimalTransport(3)(torch.zeros(2, 4, 5), **kwargs)


def test_learnable_ot_bad_scores_and_args():
    ot = LearnableLogOptimalTransport(3)
    with pytest.raises(ValueError, match="scores contains NaN"):
        ot(torch.full((1, 2, 2), float("nan")))
    with pytest.raises(ValueError, match="scores must have shape"):
        ot(torch.zeros(2, 2))
    with pytest.raises(ValueError, match="num_iterations"):
        LearnableLogOptimalTransport(-1)


def test_learnable_ot_alpha_on_another_device():
    ot = LearnableLogOptimalTransport(3).to("meta")
    with pytest.raises(ValueError, match="alpha is on meta"):
        ot(torch.zeros(1, 2, 2))
