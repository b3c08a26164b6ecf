import math

import pytest
import torch

from imatcher_core.geometry import (
    apply_transform,
    axis_angle_to_matrix,
    compose_transforms,
    invert_transform,
    random_rotation,
    random_transform,
    rotation_angle,
    special_procrustes,
    weighted_procrustes,
)


class TestWeightedProcrustes:
    @pytest.mark.parametrize("batch,m", [(1, 3), (5, 17), (34, 16)])
    def test_recovers_known_transform(self, batch, m, dtype, gen):
        src = torch.randn(batch, m, 3, generator=gen).to(dtype)
        gt = random_transform(batch, dtype=dtype, generator=gen)
        tgt = apply_transform(gt, src)
        weights = torch.rand(batch, m, generator=gen).to(dtype) + 0.1
        est, valid = weighted_procrustes(src, tgt, weights, return_valid=True)
        atol = 1e-4 if dtype == torch.float32 else 1e-9
        assert valid.all()
        torch.testing.assert_close(est, gt, atol=atol, rtol=0)

    def test_weights_select_inliers(self, gen):
        src = torch.randn(1, 30, 3, generator=gen, dtype=torch.float64)
        gt = random_transform(1, dtype=torch.float64, generator=gen)
        tgt = apply_transform(gt, src)
        tgt[:, :10] += 5 * torch.randn(1, 10, 3, generator=gen, dtype=torch.float64)  # outliers
        weights = torch.ones(1, 30, dtype=torch.float64)
        weights[:, :10] = 0
        est = weighted_procrustes(src, tgt, weights)
        torch.testing.assert_close(est, gt, atol=1e-9, rtol=0)
        unweighted = weighted_procrustes(src, tgt)
        assert (unweighted - gt).abs().max() > 1e-2

    def test_weight_scale_invariant(self, gen):
        src = torch.randn(2, 12, 3, generator=gen, dtype=torch.float64)
        tgt = torch.randn(2, 12, 3, generator=gen, dtype=torch.float64)
        w = torch.rand(2, 12, generator=gen, dtype=torch.float64)
        torch.testing.assert_close(weighted_procrustes(src, tgt, w), weighted_procrustes(src, tgt, 7.5 * w))

    def test_reflection_safe(self, gen):
        src = torch.randn(4, 20, 3, generator=gen, dtype=torch.float64)
        mirrored = src * torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64)  # a reflection of src
        est = weighted_procrustes(src, mirrored)
        det = torch.det(est[:, :3, :3])
        torch.testing.assert_close(det, torch.ones_like(det))

    def test_gradcheck(self, gen):
        src = torch.randn(2, 8, 3, generator=gen, dtype=torch.float64, requires_grad=True)
        tgt = torch.randn(2, 8, 3, generator=gen, dtype=torch.float64, requires_grad=True)
        w = torch.rand(2, 8, generator=gen, dtype=torch.float64).add(0.1).requires_grad_()
        assert torch.autograd.gradcheck(lambda a, b, c: weighted_procrustes(a, b, c), (src, tgt, w))

    def test_gradcheck_repeated_singular_values(self, gen):
        # A square in the plane: two equal singular values; the plain SVD backward is infinite here.
        square = torch.tensor([[[1.0, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0]]], dtype=torch.float64)
        gt = random_transform(1, dtype=torch.float64, generator=gen)
        target = apply_transform(gt, square).detach().clone() + 0.01
        src = square.clone().requires_grad_()
        assert torch.autograd.gradcheck(lambda a: weighted_procrustes(a, target), (src,))

    @pytest.mark.parametrize(
        "case", ["zero_weights", "coincident", "collinear", "single_point", "duplicates_on_line"]
    )
    def test_degenerate_gives_identity_and_finite_grads(self, case, dtype):
        m = 10
        src = torch.randn(1, m, 3, dtype=dtype)
        weights = torch.ones(1, m, dtype=dtype)
        if case == "zero_weights":
            weights = torch.zeros(1, m, dtype=dtype)
        elif case == "coincident":
            src = torch.ones(1, m, 3, dtype=dtype)
        elif case == "collinear":
            src = torch.linspace(-1, 1, m, dtype=dtype)[None, :, None] * torch.tensor([1.0, 2.0, 3.0], dtype=dtype)
        elif case == "single_point":
            weights = torch.zeros(1, m, dtype=dtype)
            weights[0, 3] = 1.0
        elif case == "duplicates_on_line":
            src = torch.cat([torch.zeros(1, m // 2, 3), torch.ones(1, m - m // 2, 3)], dim=1).to(dtype)
        src = src.requires_grad_()
        tgt = (src.detach() + torch.tensor([0.3, -0.2, 1.0], dtype=dtype)).requires_grad_()
        weights = weights.requires_grad_()
        est, valid = weighted_procrustes(src, tgt, weights, return_valid=True)
        assert not valid.any()
        torch.testing.assert_close(est, torch.eye(4, dtype=dtype)[None])
        (est.sum() + est.square().sum()).backward()
        for t in (src, tgt, weights):
            assert t.grad is not None and torch.isfinite(t.grad).all()

    def test_mixed_batch_degenerate_and_valid(self, gen):
        src = torch.randn(3, 10, 3, generator=gen, dtype=torch.float64)
        gt = random_transform(3, dtype=torch.float64, generator=gen)
        tgt = apply_transform(gt, src)
        w = torch.ones(3, 10, dtype=torch.float64)
        w[1] = 0
        est, valid = weighted_procrustes(src, tgt, w, return_valid=True)
        assert valid.tolist() == [True, False, True]
        torch.testing.assert_close(est[[0, 2]], gt[[0, 2]], atol=1e-9, rtol=0)

    @pytest.mark.parametrize(
        "kwargs,match",
        [
            ({"src": torch.zeros(2, 5, 2)}, "src"),
            ({"tgt": torch.zeros(2, 4, 3)}, "tgt"),
            ({"weights": torch.ones(2, 4)}, "weights"),
            ({"weights": -torch.ones(2, 5)}, "non-negative"),
            ({"src": torch.full((2, 5, 3), math.nan)}, "src contains NaN"),
            ({"tgt": torch.zeros(2, 5, 3, dtype=torch.float64)}, "dtype"),
        ],
    )
    def test_bad_inputs(self, kwargs, match):
        args = {"src": torch.zeros(2, 5, 3), "tgt": torch.zeros(2, 5, 3), "weights": torch.ones(2, 5)}
        args.update(kwargs)
        with pytest.raises(ValueError, match=match):
            weighted_procrustes(args["src"], args["tgt"], args["weights"])


class TestSpecialProcrustes:
    def test_returns_rotation_and_fixes_rotations(self, gen):
        rot = random_rotation(6, dtype=torch.float64, generator=gen)
        torch.testing.assert_close(special_procrustes(rot), rot)
        noisy = rot + 0.05 * torch.randn(6, 3, 3, generator=gen, dtype=torch.float64)
        out = special_procrustes(noisy)
        eye = torch.eye(3, dtype=torch.float64).expand(6, 3, 3)
        torch.testing.assert_close(out.transpose(1, 2) @ out, eye)
        torch.testing.assert_close(torch.det(out), torch.ones(6, dtype=torch.float64))

    def test_batch_dims(self, gen):
        m = torch.randn(2, 3, 3, 3, generator=gen)
        assert special_procrustes(m).shape == (2, 3, 3, 3)


class TestTransforms:
    def test_invert_compose_apply(self, gen, dtype):
        t1 = random_transform(4, dtype=dtype, generator=gen)
        t2 = random_transform(4, dtype=dtype, generator=gen)
        pts = torch.randn(4, 9, 3, generator=gen).to(dtype)
        both = compose_transforms(t1, t2)
        torch.testing.assert_close(apply_transform(both, pts), apply_transform(t2, apply_transform(t1, pts)))
        eye = torch.eye(4, dtype=dtype).expand(4, 4, 4)
        torch.testing.assert_close(invert_transform(t1) @ t1, eye, atol=1e-5, rtol=0)

    def test_random_rotation_is_rotation_and_respects_max_angle(self, gen):
        rot = random_rotation(200, max_angle=math.radians(30), dtype=torch.float64, generator=gen)
        eye = torch.eye(3, dtype=torch.float64).expand(200, 3, 3)
        torch.testing.assert_close(rot.transpose(1, 2) @ rot, eye)
        angles = rotation_angle(eye, rot)
        assert angles.max() <= 30 + 1e-6 and angles.max() > 20
        haar = random_rotation(2000, dtype=torch.float64, generator=gen)
        # Haar measure: the mean of the angle is pi/2 + 2/pi rad = 126.5 degrees.
        assert abs(rotation_angle(eye[:1], haar).mean().item() - 126.48) < 3.0

    def test_axis_angle(self):
        rot = axis_angle_to_matrix(torch.tensor([0.0, 0.0, math.pi / 2], dtype=torch.float64))
        expected = torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]], dtype=torch.float64)
        torch.testing.assert_close(rot, expected)
        zero = torch.zeros(3, dtype=torch.float64, requires_grad=True)
        axis_angle_to_matrix(zero).sum().backward()
        assert torch.isfinite(zero.grad).all()

    def test_rotation_angle_values(self):
        rz = axis_angle_to_matrix(torch.tensor([0.0, 0.0, math.radians(90)], dtype=torch.float64))
        eye = torch.eye(3, dtype=torch.float64)
        assert rotation_angle(eye, rz).item() == pytest.approx(90.0)
        assert rotation_angle(rz, rz).item() == pytest.approx(0.0, abs=1e-5)
