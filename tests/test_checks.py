"""The input-validation helpers every public function uses."""

from __future__ import annotations

import pytest
import torch

from imatcher_core._checks import check_finite


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_check_finite_rejects_nan_and_inf(bad):
    x = torch.randn(2, 50, 3)
    x[1, 17, 2] = bad
    with pytest.raises(ValueError, match="src_xyz contains NaN or Inf"):
        check_finite(x, "src_xyz")


def test_check_finite_accepts_values_whose_sum_overflows():
    big = torch.full((4, 3), 3e38, dtype=torch.float32)  # finite, but the sum is inf
    assert not torch.isfinite(big.sum())
    check_finite(big, "feats")
    check_finite(torch.full((8,), 60000.0, dtype=torch.float16), "feats")


def test_check_finite_ignores_empty_and_integer_tensors():
    check_finite(torch.empty(0, 3), "x")
    check_finite(torch.tensor([1, 2, 3]), "idx")
