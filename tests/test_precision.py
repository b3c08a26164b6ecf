"""Geometry stays exact under ``torch.set_float32_matmul_precision("medium")``; learned layers follow it."""

from __future__ import annotations

import pytest
import torch

from imatcher_core import IMatcher, IMatcherConfig
from imatcher_core.correspondences import ground_truth_matches
from imatcher_core.geometry import apply_transform, random_transform, rotation_angle, weighted_procrustes
from imatcher_core.matcher import fused, reference
from imatcher_core.precision import exact_cdist, exact_matmul, float32_matmul_is_reduced


@pytest.fixture
def medium_precision():
    """float32 matmuls may use bfloat16 (CPU) / TF32 (CUDA) inside the test; restored after."""
    torch.set_float32_matmul_precision("medium")
    try:
        yield
    finally:
        torch.set_float32_matmul_precision("highest")


def _object_cloud(n: int = 768, seed: int = 0) -> torch.Tensor:
    """An object 0.2 m across, 0.8 m from the camera: the TUD-L scale where cancellation bites."""
    gen = torch.Generator().manual_seed(seed)
    return (torch.rand(1, n, 3, generator=gen) * 0.2 + torch.tensor([0.3, -0.1, 0.8])).contiguous()


def _skip_unless_reduced(a: torch.Tensor, b: torch.Tensor) -> None:
    exact = (a.double() @ b.double()).float()
    if (a @ b - exact).abs().max() < 1e-5 * exact.abs().max():
        pytest.skip("this CPU runs float32 matmuls exactly even at 'medium' (no bfloat16 support)")


def test_reduced_flag_follows_the_settings():
    assert not float32_matmul_is_reduced("cpu")
    torch.set_float32_matmul_precision("medium")
    try:
        assert float32_matmul_is_reduced("cpu")
        assert float32_matmul_is_reduced("cuda")
    finally:
        torch.set_float32_matmul_precision("highest")
    assert not float32_matmul_is_reduced("cpu") and not float32_matmul_is_reduced("cuda")
    torch.set_float32_matmul_precision("high")  # TF32 on CUDA; nothing on CPUs
    try:
        assert float32_matmul_is_reduced("cuda") and not float32_matmul_is_reduced("cpu")
    finally:
        torch.set_float32_matmul_precision("highest")


def test_exact_matmul_and_cdist_under_medium(medium_precision):
    a, b = _object_cloud(seed=1), _object_cloud(seed=2)
    rot = random_transform(1, generator=torch.Generator().manual_seed(3))[:, :3, :3].float()
    _skip_unless_reduced(a, rot)
    ref = a.double() @ rot.double()
    torch.testing.assert_close(exact_matmul(a, rot), ref.float(), atol=1e-6, rtol=0)
    torch.testing.assert_close(exact_cdist(a, b), torch.cdist(a.double(), b.double()).float(), atol=1e-6, rtol=0)
    x = a.clone().requires_grad_(True)
    exact_matmul(x, rot).sum().backward()  # gradient flows through the float64 detour, in float32
    assert x.grad.dtype == torch.float32
    torch.testing.assert_close(x.grad, rot.sum(-1).expand_as(x), atol=1e-6, rtol=0)
    a64 = a.double()
    assert exact_matmul(a64, rot.double()).dtype == torch.float64


def test_geometry_is_exact_under_medium(medium_precision):
    src = _object_cloud(seed=4)
    tgt = src + 0.002 * torch.randn(src.shape, generator=torch.Generator().manual_seed(5))
    _skip_unless_reduced(src, tgt.transpose(1, 2))
    # 3D distances and nearest neighbours: the augmented GEMM would cancel catastrophically.
    ref = torch.cdist(src.double(), tgt.double()).square()
    assert (fused.squared_distance(src, tgt).double() - ref).abs().max() < 1e-6
    mask = torch.ones(1, src.shape[1], dtype=torch.bool)
    a_to_b, b_to_a = fused.mutual_nearest(src, tgt, mask, mask)
    ref_a, ref_b = reference.bilateral_nearest(src.double(), tgt.double(), mask, mask)
    assert torch.equal(a_to_b, ref_a) and torch.equal(b_to_a, ref_b)
    # Rigid motions, Procrustes and ground-truth matches.
    transform = random_transform(1, generator=torch.Generator().manual_seed(6)).float()
    moved = apply_transform(transform, src)
    ref_moved = src.double() @ transform[:, :3, :3].double().transpose(1, 2) + transform[:, None, :3, 3].double()
    assert (moved.double() - ref_moved).abs().max() < 1e-6
    estimate, valid = weighted_procrustes(src, moved, torch.ones(1, src.shape[1]), return_valid=True)
    assert valid.all() and rotation_angle(estimate[:, :3, :3], transform[:, :3, :3]).max() < 1e-3  # degrees
    gt0, gt1 = ground_truth_matches(src, moved, transform, threshold=0.01)
    torch.set_float32_matmul_precision("highest")
    exact0, exact1 = ground_truth_matches(src, moved, transform, threshold=0.01)
    assert torch.equal(gt0, exact0) and torch.equal(gt1, exact1)


@pytest.mark.parametrize("implementation", ["fused", "reference"])
def test_matcher_pairs_are_exact_nearest_neighbours_under_medium(medium_precision, implementation):
    """The learned scores follow the setting; the bilateral 3D pairs stay exact for the warp used."""
    torch.manual_seed(7)
    src = _object_cloud(96, seed=8)
    tgt = src + 0.002 * torch.randn_like(src)
    matcher = IMatcher(IMatcherConfig(feature_dim=32, k=6, implementation=implementation)).eval()
    feats = torch.randn(1, 96, 32)
    with torch.no_grad():
        out = matcher(src, tgt, feats, feats + 0.01 * torch.randn_like(feats))
    warped = src.double() @ out.pre_alignment[:, :3, :3].double().transpose(1, 2)
    warped = warped + out.pre_alignment[:, None, :3, 3].double()
    dist = torch.cdist(warped, tgt.double())
    assert torch.equal(out.src_pairs, dist.argmin(2)) and torch.equal(out.tgt_pairs, dist.argmin(1))
    assert torch.isfinite(out.log_scores).all()


@pytest.mark.parametrize("implementation", ["fused", "reference"])
@pytest.mark.parametrize("training", [False, True])
def test_matcher_steps_out_of_autocast(training, implementation):
    """Under torch.autocast the matcher runs in float32 and gives the float32 result."""
    torch.manual_seed(10)
    matcher = IMatcher(IMatcherConfig(feature_dim=32, k=6, implementation=implementation)).train(training)
    src, tgt = _object_cloud(50, seed=11), _object_cloud(60, seed=12)
    f_src, f_tgt = torch.randn(1, 50, 32, requires_grad=True), torch.randn(1, 60, 32)
    ref = matcher(src, tgt, f_src, f_tgt).log_scores
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = matcher(src, tgt, f_src, f_tgt).log_scores
        half = matcher(src, tgt, f_src.detach().bfloat16(), f_tgt.bfloat16()).log_scores  # autocast backbone output
    assert out.dtype == torch.float32 and half.dtype == torch.float32
    torch.testing.assert_close(out, ref)
    assert torch.isfinite(half).all()
    if training:
        out.sum().backward()
        assert torch.isfinite(f_src.grad).all()


@pytest.mark.cuda
@pytest.mark.parametrize("implementation", ["fused", "reference"])
@pytest.mark.parametrize("half", [torch.float16, torch.bfloat16], ids=["f16", "bf16"])
def test_autocast_backbone_on_device(device, half, implementation):
    """``torch.autocast(device, half)`` around a backbone and the matcher, forward and backward.

    The matcher steps out of autocast: its output is float32, equals the float32 run on the same
    (half-rounded) features, stays close to the run on the backbone's float32 features, and the
    gradients reach the backbone finite.
    """
    torch.manual_seed(20)
    backbone = torch.nn.Linear(3, 32).to(device)
    matcher = IMatcher(IMatcherConfig(feature_dim=32, k=6, implementation=implementation)).to(device).train()
    src, tgt = _object_cloud(120, seed=21).to(device), _object_cloud(140, seed=22).to(device)
    with torch.autocast(device.type, dtype=half):
        f_src, f_tgt = backbone(src), backbone(tgt)
        assert f_src.dtype == half  # what an autocast backbone hands over
        out = matcher(src, tgt, f_src, f_tgt)
    assert out.log_scores.dtype == torch.float32 and torch.isfinite(out.log_scores).all()
    out.log_scores.clamp_min(-50).sum().backward()
    assert all(torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0 for p in backbone.parameters())
    matcher.eval()
    with torch.no_grad():
        with torch.autocast(device.type, dtype=half):
            f_src, f_tgt = backbone(src), backbone(tgt)
            scores = matcher(src, tgt, f_src, f_tgt).scores
        same_inputs = matcher(src, tgt, f_src.float(), f_tgt.float()).scores
        full = matcher(src, tgt, backbone(src), backbone(tgt)).scores
    torch.testing.assert_close(scores, same_inputs, rtol=1e-5, atol=1e-6 * float(full.max()))
    # Against the float32 features: only their half rounding differs (on the CPU 9 % of the peak score for
    # float16, 16 % for bfloat16 with this untrained matcher); a matcher running in half precision is far off.
    err = float((scores - full).abs().max() / full.max())
    assert err < (0.2 if half == torch.float16 else 0.4), err


def test_exact_matmul_ignores_autocast():
    a, b = _object_cloud(seed=13), _object_cloud(seed=14)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert (a @ b.transpose(1, 2)).dtype == torch.bfloat16  # what autocast would do
        prod = exact_matmul(a, b.transpose(1, 2))
        dist = exact_cdist(a, b)
    assert prod.dtype == torch.float32 and dist.dtype == torch.float32
    torch.testing.assert_close(prod, a @ b.transpose(1, 2))
