"""Translation invariance in float32: clouds far from the origin give the outputs of clouds at the origin.

Two kinds of data: metre-scale scenes (0.3 m spacing, a few metres across) and mm-scale objects
(about 100 mm, TUD-L units). Coordinates are multiples of 2**-8 and the offsets integers up to 1e4,
so every shifted cloud is exact in float32 and the only differences come from the computation. The
reference is the same matcher in float64 at offset 0.
"""

from __future__ import annotations

import copy
import math

import pytest
import torch

from imatcher_core import IMatcher, IMatcherConfig
from imatcher_core.correspondences import ground_truth_matches
from imatcher_core.geometry import apply_transform, axis_angle_to_matrix, make_transform
from imatcher_core.matcher import fused
from imatcher_core.precision import exact_cdist

OFFSETS = (0.0, 40.0, 80.0, 1e3, 1e4)
M = 300
STEP = 2.0**-8


def _quantise(x: torch.Tensor) -> torch.Tensor:
    return torch.round(x / STEP) * STEP


def _scene(g: torch.Generator) -> torch.Tensor:
    """A 2.5D scene: 20 x 15 jittered grid, 0.3 m spacing, gentle relief (metres)."""
    u, v = torch.meshgrid(torch.arange(20.0), torch.arange(15.0), indexing="ij")
    xy = torch.stack([u, v], -1).reshape(-1, 2) * 0.3 + 0.05 * torch.randn(300, 2, generator=g, dtype=torch.float64)
    z = 0.4 * torch.sin(xy[:, :1] / 1.3) + 0.3 * torch.cos(xy[:, 1:] / 0.9) + 0.02 * torch.randn(300, 1, generator=g)
    return torch.cat([xy, z], -1)


def _object(g: torch.Generator) -> torch.Tensor:
    """An object about 100 mm across: points on an ellipsoid with radii 50, 35, 25 mm."""
    d = torch.randn(M, 3, generator=g, dtype=torch.float64)
    return d / d.norm(dim=1, keepdim=True) * torch.tensor([50.0, 35.0, 25.0], dtype=torch.float64)


def _pair(kind: str, seed: int = 0):
    """A source, its target (rotated, translated, shuffled), features, and the GT; float64, exact in float32."""
    g = torch.Generator().manual_seed(seed)
    src = _quantise(_scene(g) if kind == "scene" else _object(g))
    scale = 1.0 if kind == "scene" else 30.0
    rot = axis_angle_to_matrix(torch.tensor([0.1, -0.2, 0.35], dtype=torch.float64))
    trans = _quantise(torch.tensor([0.4, -0.3, 0.2], dtype=torch.float64) * scale)
    perm = torch.randperm(M, generator=g)
    tgt = _quantise(src[perm] @ rot.T + trans)
    gt = make_transform(rot, trans)
    feats = torch.randn(M, 32, generator=g, dtype=torch.float64)
    fs, ft = feats, feats[perm] + 0.3 * torch.randn(M, 32, generator=g, dtype=torch.float64)
    return src[None], tgt[None], fs[None], ft[None], gt[None]


def _shift(offset: float) -> torch.Tensor:
    return torch.tensor([1.0, -0.6, 0.8], dtype=torch.float64) * offset


def _translation(v: torch.Tensor) -> torch.Tensor:
    return make_transform(torch.eye(3, dtype=v.dtype).expand(v.shape[0], 3, 3), v)


def _matcher(implementation: str) -> IMatcher:
    torch.manual_seed(0)
    return IMatcher(IMatcherConfig(feature_dim=32, k=8, num_groups=4, implementation=implementation))


def _run(matcher, src, tgt, fs, ft, gt, training, dtype):
    m = copy.deepcopy(matcher).to(dtype).train(training)
    with torch.no_grad():
        return m(src.to(dtype), tgt.to(dtype), fs.to(dtype), ft.to(dtype), gt_transform=gt.to(dtype))


def _agree(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a == b).double().mean())


@pytest.mark.parametrize("kind", ["scene", "object"])
@pytest.mark.parametrize("implementation", ["fused", "reference"])
@pytest.mark.parametrize("training", [True, False], ids=["train", "eval"])
@pytest.mark.parametrize("which", ["both", "target"])
def test_shifted_clouds_give_the_float64_outputs(kind, implementation, training, which):
    src, tgt, fs, ft, gt = _pair(kind)
    matcher = _matcher(implementation)
    want = _run(matcher, src, tgt, fs, ft, gt, training, torch.float64)
    extent = float((src.amax(1) - src.amin(1)).amax())
    for offset in OFFSETS:
        shift = _shift(offset)
        src_o = src if which == "target" else src + shift
        tgt_o = tgt + shift
        # Both shifted: gt' = T(o) gt T(-o); target alone: gt' = T(o) gt.
        undo = _translation(-shift[None]) if which == "both" else torch.eye(4, dtype=torch.float64)
        gt_o = _translation(shift[None]) @ gt @ undo
        got = _run(matcher, src_o, tgt_o, fs, ft, gt_o, training, torch.float32)
        assert torch.isfinite(got.log_scores).all()
        assert _agree(got.src_pairs, want.src_pairs) >= 0.999, offset
        assert _agree(got.tgt_pairs, want.tgt_pairs) >= 0.999, offset
        torch.testing.assert_close(got.scores.double(), want.scores, atol=1e-5, rtol=0, msg=f"S at {offset}")
        torch.testing.assert_close(got.src_consistency.double(), want.src_consistency, atol=1e-5, rtol=0)
        torch.testing.assert_close(got.tgt_consistency.double(), want.tgt_consistency, atol=1e-5, rtol=0)
        # The pre-alignment, mapped back to offset 0, is the reference one.
        back = _translation(-shift[None]) @ got.pre_alignment.double() @ torch.linalg.inv(undo)
        assert got.pre_alignment_valid.all()
        torch.testing.assert_close(back[:, :3, :3], want.pre_alignment[:, :3, :3], atol=1e-5, rtol=0)
        tol = 1e-5 * extent + 8 * torch.finfo(torch.float32).eps * (offset + extent)
        torch.testing.assert_close(back[:, :3, 3], want.pre_alignment[:, :3, 3], atol=tol, rtol=0)
        if training:  # the GT itself comes back
            torch.testing.assert_close(got.pre_alignment, gt_o.float(), atol=0, rtol=0)


@pytest.mark.parametrize("kind", ["scene", "object"])
def test_ground_truth_matches_are_translation_invariant(kind):
    src, tgt, _, _, gt = _pair(kind)
    radius = 0.1 if kind == "scene" else 3.0
    want = ground_truth_matches(src, tgt, gt, radius)
    for offset in OFFSETS:
        shift = _shift(offset)
        gt_o = _translation(shift[None]) @ gt @ _translation(-shift[None])
        got = ground_truth_matches((src + shift).float(), (tgt + shift).float(), gt_o.float(), radius)
        assert _agree(got[0], want[0]) >= 0.999 and _agree(got[1], want[1]) >= 0.999, offset
        gt_t = (_translation(shift[None]) @ gt).float()
        got_t = ground_truth_matches(src.float(), (tgt + shift).float(), gt_t, radius)
        assert _agree(got_t[0], want[0]) >= 0.999 and _agree(got_t[1], want[1]) >= 0.999, offset


@pytest.mark.parametrize("offset", OFFSETS[1:])
def test_distance_kernels_are_translation_invariant(offset):
    src, tgt, _, _, _ = _pair("scene")
    want = torch.cdist(src, tgt)
    a, b = (src + _shift(offset)).float(), (tgt + _shift(offset)).float()
    torch.testing.assert_close(exact_cdist(a, b).double(), want, atol=2e-5, rtol=0)
    torch.testing.assert_close(fused.pairwise_distance(a, b).double(), want, atol=2e-5, rtol=0)
    floor = torch.finfo(torch.float32).eps ** 0.5  # FOSC's clamp of the distances
    own = torch.cdist(src, src).clamp_min(floor)
    torch.testing.assert_close(fused.pairwise_distance(a, a).double(), own, atol=2e-5, rtol=0)
    torch.testing.assert_close(fused.squared_distance(a, a).double(), torch.cdist(src, src).square(), atol=2e-4, rtol=0)
    mask = torch.ones(1, M, dtype=torch.bool)
    i, j = fused.mutual_nearest(a, b, mask, mask)
    assert _agree(i, want.argmin(2)) >= 0.999 and _agree(j, want.argmin(1)) >= 0.999


@pytest.mark.parametrize("scale,match", [(1e20, "src_xyz has coordinates of magnitude"), (1e30, "overflow"),
                                         (1e6, "src_xyz lies 1.*from the origin but spans only")])
def test_meaningless_magnitudes_raise_naming_the_argument(scale, match):
    src, tgt, fs, ft, _ = _pair("scene")
    matcher = _matcher("fused").eval()
    with pytest.raises(ValueError, match=match):
        matcher((src + _shift(scale)).float(), tgt.float(), fs.float(), ft.float())
    with pytest.raises(ValueError, match=match.replace("src_xyz", "tgt_xyz")):
        matcher(tgt.float(), (src + _shift(scale)).float(), fs.float(), ft.float())


def test_padded_points_do_not_move_the_frames():
    """Padding far from the cloud (zeros, garbage) is ignored by the frames and by the checks."""
    src, tgt, fs, ft, _ = _pair("object")
    shift = _shift(1e3)
    src_o, tgt_o = (src + shift).float(), (tgt + shift).float()
    matcher = _matcher("fused").eval()
    want = matcher(src_o, tgt_o, fs.float(), ft.float())
    pad = lambda x, v: torch.cat([x, torch.full((1, 20, x.shape[-1]), v, dtype=x.dtype)], 1)  # noqa: E731
    mask = torch.cat([torch.ones(1, M, dtype=torch.bool), torch.zeros(1, 20, dtype=torch.bool)], 1)
    got = matcher(pad(src_o, 0.0), pad(tgt_o, -5e7), pad(fs.float(), 0.0), pad(ft.float(), 0.0),
                  src_mask=mask, tgt_mask=mask)  # fmt: skip
    assert (got.src_pairs[:, :M] == want.src_pairs).all()
    torch.testing.assert_close(got.scores[:, :M, :M], want.scores, atol=1e-6, rtol=0)
    assert math.isfinite(float(got.scores.detach().sum()))


def test_apply_transform_in_local_frames_matches_float64():
    """The frame change of the GT keeps float32 accuracy relative to the clouds (computed in float64)."""
    from imatcher_core.geometry import recentre_transform

    src, tgt, _, _, gt = _pair("scene")
    shift = _shift(1e4)
    gt_o = (_translation(shift[None]) @ gt @ _translation(-shift[None])).float()
    o_s, o_t = (src + shift).mean(1).float(), (tgt + shift).mean(1).float()
    local = recentre_transform(gt_o, o_s, o_t)
    moved = apply_transform(local, (src + shift).float() - o_s[:, None])
    want = apply_transform(gt, src) + shift - o_t.double()[:, None]
    assert (moved.double() - want).abs().max() < 1e-3  # float32 step of the GT's translation at 1e4
