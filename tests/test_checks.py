"""The input-validation helpers every public function uses."""

from __future__ import annotations

import pytest
import torch

from imatcher_core._checks import check_finite, check_rigid_transform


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


class TestRigidTransform:
    @staticmethod
    def _rigid(dtype=torch.float64):
        from imatcher_core.geometry import random_transform

        return random_transform(3, generator=torch.Generator().manual_seed(0), dtype=dtype)

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_accepts_rigid(self, dtype):
        check_rigid_transform(self._rigid(dtype), "gt_transform", batch=3)
        check_rigid_transform(torch.eye(4, dtype=dtype)[None], "gt_transform")

    @pytest.mark.parametrize(
        ("make", "match"),
        [
            (lambda t: torch.zeros_like(t), "not orthonormal"),
            (lambda t: t * 1000, "not orthonormal"),
            (lambda t: t @ torch.diag(torch.tensor([1.0, 1.0, -1.0, 1.0], dtype=t.dtype)), "det <= 0"),
            (lambda t: torch.randn(t.shape, dtype=t.dtype, generator=torch.Generator().manual_seed(1)), "rigid"),
            (lambda t: t.clone().index_put_((torch.tensor([1]), torch.tensor([3]), torch.tensor([0])),
                                            torch.tensor([0.5], dtype=t.dtype)), "last row"),
            (lambda t: t.clone().index_fill_(0, torch.tensor([2]), float("nan")), "NaN"),
            (lambda t: t.to(torch.int64), "floating-point"),
            (lambda t: t[:, :3], "shape"),
        ],
        ids=["zeros", "x1000", "reflection", "random", "last-row", "nan", "int", "shape"],
    )
    def test_rejects_non_rigid(self, make, match):
        with pytest.raises(ValueError, match=match) as info:
            check_rigid_transform(make(self._rigid()), "gt_transform")
        assert "gt_transform" in str(info.value)

    def test_names_the_item_and_checks_the_batch(self):
        t = self._rigid()
        t[2, :3, :3] *= 2
        with pytest.raises(ValueError, match="batch item 2"):
            check_rigid_transform(t, "gt")
        with pytest.raises(ValueError, match="shape"):
            check_rigid_transform(self._rigid(), "gt", batch=2)
        with pytest.raises(TypeError):
            check_rigid_transform([[1.0]], "gt")

    def test_project_false_checks_but_keeps_a_near_rotation_as_given(self):
        import warnings

        t = self._rigid(torch.float32)
        t[1, 0, 1] += 3e-4  # a rounded published pose: near-rigid, not exact in float32
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # no projection, so no warning that one happened
            kept = check_rigid_transform(t, "gt_as_given", project=False)
        assert kept is t
        from imatcher_core.gt_rotation import RotationProjectedWarning

        with pytest.warns(RotationProjectedWarning):
            projected = check_rigid_transform(t, "gt_projected_here")
        assert not torch.equal(projected, t) and torch.allclose(projected, t, atol=1e-3)
        with pytest.raises(ValueError, match="not orthonormal"):
            check_rigid_transform(t * 2, "gt", project=False)
