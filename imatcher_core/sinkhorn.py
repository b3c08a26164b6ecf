"""Log-domain Sinkhorn normalisations used by the pipelines iMatcher plugs into.

Three variants, each reproducing its upstream numerically (own implementation):

* :func:`rpm_sinkhorn`: RPMNet's slack Sinkhorn (rows and columns sum to at most 1).
* :func:`log_optimal_transport`: SuperGlue / MDGAT / LoGDesc optimal transport with a dustbin
  row and column filled by one scalar score and uniform marginals.
* :class:`LearnableLogOptimalTransport`: GeoTransformer's masked version of the same, with a
  learnable dustbin score ``alpha``.

All functions work in float32 and float64 on whatever device their inputs live on.

References:
    Yew and Lee, "RPM-Net: Robust Point Matching using Learned Features", CVPR 2020.
    Sarlin et al., "SuperGlue: Learning Feature Matching with Graph Neural Networks", CVPR 2020.
    Qin et al., "Geometric Transformer for Fast and Robust Point Cloud Registration", CVPR 2022.
"""

from __future__ import annotations

from typing import cast

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ._checks import check, check_finite, check_mask, check_same_device_dtype, check_shape

__all__ = [
    "LearnableLogOptimalTransport",
    "log_optimal_transport",
    "rpm_sinkhorn",
]


def _check_scores(scores: object, name: str, letters: tuple[str, str]) -> dict[str, int]:
    """Validate a ``(B, R, C)`` finite floating score tensor and return its named sizes."""
    sizes = check_shape(scores, ["B", *letters], name)
    scores = cast(Tensor, scores)
    check(scores.is_floating_point(), f"{name} must be a floating-point tensor, got {scores.dtype}")
    check(scores.shape[1] > 0 and scores.shape[2] > 0, f"{name} must be non-empty, got {tuple(scores.shape)}")
    check_finite(scores, name)
    return sizes


def _check_iterations(n: object, name: str) -> int:
    """Validate a non-negative integer iteration count."""
    check(
        isinstance(n, int) and not isinstance(n, bool) and n >= 0,
        f"{name} must be a non-negative int, got {n!r}",
    )
    return int(n)  # type: ignore[arg-type]


# --------------------------------------------------------------------------------------------------
# RPMNet slack Sinkhorn
# --------------------------------------------------------------------------------------------------


def _rpm_slack_iterations(log_alpha: Tensor, n_iters: int) -> Tensor:
    """Slack Sinkhorn on ``(B, J, K)`` log-scores; returns the ``(B, J, K)`` result, slack stripped.

    A slack row and column of log value 0 are appended. Each iteration normalises the ``J`` real
    rows over all ``K + 1`` columns, then the ``K`` real columns over all ``J + 1`` rows; the slack
    row and column are never normalised themselves.
    """
    x = F.pad(log_alpha, (0, 1, 0, 1), value=0.0)  # (B, J+1, K+1)
    for _ in range(n_iters):
        row_lse = torch.logsumexp(x[:, :-1, :], dim=2, keepdim=True)  # (B, J, 1)
        x = x - F.pad(row_lse, (0, 0, 0, 1), value=0.0)  # slack row: minus 0
        col_lse = torch.logsumexp(x[:, :, :-1], dim=1, keepdim=True)  # (B, 1, K)
        x = x - F.pad(col_lse, (0, 1), value=0.0)  # slack column: minus 0
    return x[:, :-1, :-1]


def _rpm_plain_iterations(log_alpha: Tensor, n_iters: int) -> Tensor:
    """Plain Sinkhorn on ``(B, J, K)`` log-scores: alternate row then column normalisation."""
    x = log_alpha
    for _ in range(n_iters):
        x = x - torch.logsumexp(x, dim=2, keepdim=True)
        x = x - torch.logsumexp(x, dim=1, keepdim=True)
    return x


def rpm_sinkhorn(log_alpha: Tensor, n_iters: int = 5, slack: bool = True) -> Tensor:
    """RPMNet's Sinkhorn normalisation in the log domain.

    With ``slack=True`` a slack row and column (log value 0) absorb the mass of unmatched points:
    each iteration normalises the real rows over all columns (slack included), then the real
    columns over all rows (slack included); the slack entries are never normalised and are
    stripped from the result, so every row and column of ``exp(result)`` sums to at most 1.
    With ``slack=False`` rows and columns are normalised to 1 in turn (the columns exactly, the
    rows approximately after finitely many iterations).

    Equal to ``learning3d.models.rpmnet.sinkhorn(log_alpha, n_iters, slack)`` (eps disabled).

    Args:
        log_alpha: log-affinities, shape ``(B, J, K)``, finite float32 or float64.
        n_iters: number of (row, column) normalisation rounds, ``>= 0``.
        slack: whether to add the slack row and column.

    Returns:
        The log of the (near) doubly stochastic matrix, shape ``(B, J, K)``.

    Raises:
        TypeError: ``log_alpha`` is not a tensor.
        ValueError: wrong shape, non-floating dtype, empty, NaN/Inf, or a bad ``n_iters``.
    """
    _check_scores(log_alpha, "log_alpha", ("J", "K"))
    n_iters = _check_iterations(n_iters, "n_iters")
    if slack:
        return _rpm_slack_iterations(log_alpha, n_iters)
    return _rpm_plain_iterations(log_alpha, n_iters)


# --------------------------------------------------------------------------------------------------
# Dustbin optimal transport (SuperGlue, MDGAT, LoGDesc, GeoTransformer)
# --------------------------------------------------------------------------------------------------


def _log_sinkhorn(couplings: Tensor, log_mu: Tensor, log_nu: Tensor, iters: int) -> Tensor:
    """Log-domain Sinkhorn scaling towards the marginals ``log_mu`` (rows) and ``log_nu`` (columns).

    Args:
        couplings: log-kernel, shape ``(B, R, C)``.
        log_mu: log row marginals, shape ``(B, R)``.
        log_nu: log column marginals, shape ``(B, C)``.
        iters: number of (row, column) scaling rounds; the potentials start at 0.

    Returns:
        ``couplings + u[:, :, None] + v[:, None, :]``, shape ``(B, R, C)``.
    """
    u = torch.zeros_like(log_mu)
    v = torch.zeros_like(log_nu)
    for _ in range(iters):
        u = log_mu - torch.logsumexp(couplings + v[:, None, :], dim=2)
        v = log_nu - torch.logsumexp(couplings + u[:, :, None], dim=1)
    return couplings + u[:, :, None] + v[:, None, :]


def _append_dustbins(scores: Tensor, bin_score: Tensor) -> Tensor:
    """Append a dustbin column, a dustbin row and the corner, all equal to ``bin_score``.

    Args:
        scores: shape ``(B, M, N)``.
        bin_score: a one-element tensor.

    Returns:
        Shape ``(B, M + 1, N + 1)``.
    """
    b, m, n = scores.shape
    fill = bin_score.reshape(1, 1, 1).to(scores.dtype)
    out = torch.cat([scores, fill.expand(b, m, 1)], dim=2)
    return torch.cat([out, fill.expand(b, 1, n + 1)], dim=1)


def _check_bin_score(bin_score: object, scores: Tensor, name: str) -> Tensor:
    """Validate a finite one-element floating tensor on the scores' device."""
    if not isinstance(bin_score, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(bin_score).__name__}")
    check(bin_score.numel() == 1, f"{name} must hold exactly one value, got shape {tuple(bin_score.shape)}")
    check(bin_score.is_floating_point(), f"{name} must be a floating-point tensor, got {bin_score.dtype}")
    check_same_device_dtype({"scores": scores, name: bin_score}, dtype=False)
    check_finite(bin_score, name)
    return bin_score


def log_optimal_transport(scores: Tensor, bin_score: Tensor, iters: int) -> Tensor:
    """SuperGlue-style optimal transport with a dustbin, in the log domain.

    The ``(M + 1, N + 1)`` coupling matrix is ``scores`` bordered by a dustbin column, a dustbin
    row and a corner, all equal to ``bin_score``. Sinkhorn scales it towards uniform marginals
    with ``norm = -log(M + N)``: every real row and column has mass ``exp(norm)``, the dustbin
    row ``N * exp(norm)`` and the dustbin column ``M * exp(norm)``. The result is returned
    multiplied by ``M + N`` (``Z - norm``), so after convergence the real rows and columns of
    ``exp(result)`` sum to 1, the dustbin row to ``N`` and the dustbin column to ``M``.

    This is the ``log_optimal_transport`` of SuperGlue, MDGAT and LoGDesc.

    Args:
        scores: matching scores, shape ``(B, M, N)``, finite float32 or float64.
        bin_score: the dustbin score, a one-element tensor (typically an ``nn.Parameter``) on the
            same device; it is cast to the dtype of ``scores``.
        iters: number of Sinkhorn rounds, ``>= 0``.

    Returns:
        Log-assignment scores with dustbins, shape ``(B, M + 1, N + 1)``.

    Raises:
        TypeError: ``scores`` is not a tensor.
        ValueError: bad shapes, dtypes, devices, NaN/Inf, or a bad ``iters``.
    """
    _check_scores(scores, "scores", ("M", "N"))
    _check_bin_score(bin_score, scores, "bin_score")
    iters = _check_iterations(iters, "iters")
    b, m, n = scores.shape
    couplings = _append_dustbins(scores, bin_score)
    norm = -torch.log(torch.tensor(float(m + n), dtype=scores.dtype, device=scores.device))
    log_mu = torch.cat([norm.expand(m), torch.log(norm.new_tensor(float(n))).reshape(1) + norm])
    log_nu = torch.cat([norm.expand(n), torch.log(norm.new_tensor(float(m))).reshape(1) + norm])
    z = _log_sinkhorn(couplings, log_mu.expand(b, m + 1), log_nu.expand(b, n + 1), iters)
    return z - norm


def _with_dustbin(mask: Tensor) -> Tensor:
    """Append an always-valid dustbin entry to a ``(B, L)`` mask, giving ``(B, L + 1)``."""
    return torch.cat([mask, mask.new_ones(mask.shape[0], 1)], dim=1)


def _masked_marginals(valid: Tensor, n_other: Tensor, norm: Tensor, inf: float) -> Tensor:
    """Log marginals ``(B, L + 1)`` for ``L`` entries plus a dustbin, with masked entries at ``-inf``.

    Args:
        valid: validity mask, shape ``(B, L)``.
        n_other: number of valid entries along the other axis, shape ``(B,)`` (the dustbin mass).
        norm: ``-log(M_valid + N_valid)``, shape ``(B,)``.
        inf: the large value standing for infinity.
    """
    real = norm[:, None].expand_as(valid).masked_fill(~valid, -inf)
    return torch.cat([real, (torch.log(n_other) + norm)[:, None]], dim=1)


class LearnableLogOptimalTransport(nn.Module):
    """GeoTransformer's masked dustbin optimal transport with a learnable dustbin score.

    The dustbin row, column and corner hold the learnable scalar ``alpha`` (init 1.0; same
    parameter name as GeoTransformer, so its state dicts load). Entries in a masked row or column
    (including that row's or column's dustbin entry) are set to ``-inf`` (``-self.inf``) and the
    masked rows and columns get marginal ``-inf``. With ``M_v`` valid rows and ``N_v`` valid
    columns, ``norm = -log(M_v + N_v)``; each valid row and column has mass ``exp(norm)``, the
    dustbin row ``N_v * exp(norm)`` and the dustbin column ``M_v * exp(norm)``. The result is
    ``Z - norm``. Restricted to the valid rows, valid columns and dustbins it therefore equals the
    unmasked transport of the cropped valid sub-matrix (which has the same ``norm``); without
    masks it equals :func:`log_optimal_transport` with ``bin_score = alpha``.

    Args:
        num_iterations: number of Sinkhorn rounds (GeoTransformer uses 100).
        inf: the large value used for masked entries (default ``1e12``).
    """

    def __init__(self, num_iterations: int, inf: float = 1e12) -> None:
        super().__init__()
        self.num_iterations = _check_iterations(num_iterations, "num_iterations")
        check(inf > 0, f"inf must be positive, got {inf!r}")
        self.inf = float(inf)
        self.alpha = nn.Parameter(torch.tensor(1.0))

    def forward(self, scores: Tensor, row_masks: Tensor | None = None, col_masks: Tensor | None = None) -> Tensor:
        """Run the masked optimal transport.

        Args:
            scores: matching scores, shape ``(B, M, N)``, finite float32 or float64.
            row_masks: bool validity of the rows, shape ``(B, M)``; ``None`` means all valid.
            col_masks: bool validity of the columns, shape ``(B, N)``; ``None`` means all valid.

        Returns:
            Log-assignment scores with dustbins, shape ``(B, M + 1, N + 1)``; entries in masked
            rows or columns are about ``-inf`` (``-1e12`` by default).

        Raises:
            TypeError: ``scores`` is not a tensor.
            ValueError: bad shapes, dtypes or devices, NaN/Inf, or a mask with no valid entry.
        """
        sizes = _check_scores(scores, "scores", ("M", "N"))
        row_masks = check_mask(row_masks, sizes["B"], sizes["M"], "row_masks", scores.device)
        col_masks = check_mask(col_masks, sizes["B"], sizes["N"], "col_masks", scores.device)
        _check_bin_score(self.alpha, scores, "alpha")

        couplings = _append_dustbins(scores, self.alpha)
        invalid = ~_with_dustbin(row_masks)[:, :, None] | ~_with_dustbin(col_masks)[:, None, :]
        couplings = couplings.masked_fill(invalid, -self.inf)  # (B, M+1, N+1)

        n_rows = row_masks.to(scores.dtype).sum(1)
        n_cols = col_masks.to(scores.dtype).sum(1)
        norm = -torch.log(n_rows + n_cols)  # (B,)
        log_mu = _masked_marginals(row_masks, n_cols, norm, self.inf)
        log_nu = _masked_marginals(col_masks, n_rows, norm, self.inf)
        z = _log_sinkhorn(couplings, log_mu, log_nu, self.num_iterations)
        return z - norm[:, None, None]

    def extra_repr(self) -> str:
        """Show the iteration count in ``repr``."""
        return f"num_iterations={self.num_iterations}, inf={self.inf:g}"
