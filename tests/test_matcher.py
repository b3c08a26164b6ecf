"""IMatcher: shapes, paper semantics, invariances, masks, ablations, gradients, validation."""

from __future__ import annotations

import copy
import math

import pytest
import torch

from imatcher_core import ABLATIONS, IMatcher, IMatcherConfig, MatchResult
from imatcher_core.geometry import apply_transform, invert_transform, random_transform
from imatcher_core.matcher import MASKED_LOG_SCORE, log_dual_softmax_assignment, spatial_consistency


def make_pair(b=2, m=40, n=50, d=32, dtype=torch.float32, seed=0, overlap=True):
    """Target = a rigid motion of (a superset of) the source; features shared by true pairs."""
    g = torch.Generator().manual_seed(seed)
    tgt = torch.randn(b, n, 3, generator=g, dtype=torch.float64)
    tgt_feats = torch.randn(b, n, d, generator=g, dtype=torch.float64)
    gt = random_transform(b, dtype=torch.float64, generator=g)  # src -> tgt
    perm = torch.stack([torch.randperm(n, generator=g)[:m] for _ in range(b)])
    src = apply_transform(invert_transform(gt), torch.gather(tgt, 1, perm[..., None].expand(-1, -1, 3)))
    src_feats = torch.gather(tgt_feats, 1, perm[..., None].expand(-1, -1, d))
    src_feats = src_feats + 0.1 * torch.randn(b, m, d, generator=g, dtype=torch.float64)
    return [x.to(dtype) for x in (src, tgt, src_feats, tgt_feats, gt)] + [perm]


@pytest.fixture
def small_matcher():
    torch.manual_seed(0)
    return IMatcher(IMatcherConfig(feature_dim=32, k=4))


class TestConfig:
    def test_paper_defaults(self):
        cfg = IMatcherConfig()
        assert (cfg.feature_dim, cfg.k) == (256, 12)
        assert cfg.use_gcnn and cfg.use_bilateral and cfg.use_global_consistency and cfg.use_repositioning

    def test_presets_and_ablations(self):
        assert IMatcherConfig.preset("tudl_rpmnet").feature_dim == 96
        assert IMatcherConfig.preset("kitti").k == 32
        with pytest.raises(ValueError, match="valid presets"):
            IMatcherConfig.preset("nope")
        assert not IMatcherConfig.ablation("a").use_gcnn
        assert IMatcherConfig.ablation("e") == IMatcherConfig()
        with pytest.raises(ValueError, match="valid rows"):
            IMatcherConfig.ablation("z")

    @pytest.mark.parametrize("kwargs", [{"feature_dim": 30}, {"k": 0}, {"num_groups": 7}, {"sigma_init": 0.0}])
    def test_invalid_config(self, kwargs):
        with pytest.raises(ValueError):
            IMatcherConfig(**kwargs)

    def test_layer_sizes_follow_paper(self):
        d = 64
        m = IMatcher(IMatcherConfig(feature_dim=d, k=4))
        assert m.local.edge1.weight.shape == (d, 2 * d)
        assert m.local.edge2.weight.shape == (d, d)
        assert m.local.edge3.weight.shape == (2 * d, d)
        assert m.local.out.weight.shape == (d, 2 * d)
        assert m.pair_proj.weight.shape == (d, 2 * d)
        assert [lin.out_features for lin in m.compat.linears] == [d // 4, d // 2, d]
        linears = [mod for mod in m.matchability.mlp if isinstance(mod, torch.nn.Linear)]
        assert next(lin.in_features for lin in linears) == 2 * d
        assert [lin.out_features for lin in linears] == [d // 4, d // 4, d // 2, 1]
        assert isinstance(m.input_proj, torch.nn.Identity)
        assert IMatcher(IMatcherConfig(feature_dim=d, input_dim=96)).input_proj.weight.shape == (d, 96)


class TestForward:
    def test_shapes_and_ranges(self, small_matcher):
        src, tgt, fs, ft, gt, _ = make_pair()
        out = small_matcher(src, tgt, fs, ft)
        assert isinstance(out, MatchResult)
        assert out.scores.shape == (2, 40, 50) and out.log_scores.shape == (2, 40, 50)
        assert out.src_matchability.shape == (2, 40) and out.tgt_matchability.shape == (2, 50)
        assert out.pre_alignment.shape == (2, 4, 4)
        assert ((out.scores >= 0) & (out.scores <= 1)).all()
        # S = tau tau^T o softmax_row o softmax_col: rows sum to at most tau_i, columns to tau_j.
        assert (out.scores.sum(2) <= out.src_matchability + 1e-6).all()
        assert (out.scores.sum(1) <= out.tgt_matchability + 1e-6).all()
        torch.testing.assert_close(out.scores, out.log_scores.exp())

    def test_fusion_equation(self, small_matcher):
        src, tgt, fs, ft, gt, _ = make_pair(dtype=torch.float64)
        out = small_matcher.double()(src, tgt, fs, ft)
        s_hat = out.initial_scores
        expected = (
            out.src_matchability[:, :, None]
            * out.tgt_matchability[:, None, :]
            * torch.softmax(s_hat, 2)
            * torch.softmax(s_hat, 1)
        )
        torch.testing.assert_close(out.scores, expected)

    def test_float64_and_float32(self, dtype):
        torch.manual_seed(0)
        m = IMatcher(IMatcherConfig(feature_dim=32, k=4)).to(dtype)
        src, tgt, fs, ft, gt, _ = make_pair(dtype=dtype)
        out = m(src, tgt, fs, ft)
        assert out.scores.dtype == dtype and torch.isfinite(out.log_scores).all()

    def test_repositioning_recovers_pose_on_good_features(self):
        # With informative features, the guided Procrustes must find the true pose and the
        # bilateral pairs must be the true correspondences.
        torch.manual_seed(0)
        m = IMatcher(IMatcherConfig(feature_dim=32, k=4, use_gcnn=False)).double().eval()
        m.input_proj.weight.data = 3 * torch.eye(32, dtype=torch.float64)
        m.input_proj.bias.data.zero_()
        src, tgt, fs, ft, gt, perm = make_pair(b=2, m=40, n=50, dtype=torch.float64)
        out = m(src, tgt, fs, ft)
        assert out.pre_alignment_valid.all()
        torch.testing.assert_close(out.pre_alignment, gt, atol=1e-3, rtol=0)
        assert (out.src_pairs == perm).all()

    def test_gt_transform_warps_in_training_only(self, small_matcher):
        src, tgt, fs, ft, gt, perm = make_pair()
        small_matcher.train()
        out = small_matcher(src, tgt, fs, ft, gt_transform=gt)
        torch.testing.assert_close(out.pre_alignment, gt)
        assert (out.src_pairs == perm).all()  # GT warp + NN = the true pairs
        small_matcher.eval()
        out = small_matcher(src, tgt, fs, ft, gt_transform=gt)
        assert not torch.allclose(out.pre_alignment, gt)

    def test_no_md_by_md_by_d_tensor(self, small_matcher, monkeypatch):
        """No tensor of size M x N x d is ever built (the largest is M x k x 2d or M x N)."""
        src, tgt, fs, ft, _, _ = make_pair(b=1, m=64, n=64, d=32)
        biggest = []
        import torch.nn.functional as functional

        def watch(fn):
            def wrapped(*args, **kwargs):
                out = fn(*args, **kwargs)
                if isinstance(out, torch.Tensor):
                    biggest.append(out.numel())
                return out

            return wrapped

        for name in ("linear", "conv2d", "relu", "group_norm"):
            monkeypatch.setattr(functional, name, watch(getattr(functional, name)))
        small_matcher(src, tgt, fs, ft)
        assert max(biggest) < 64 * 64 * 32


class TestInvariances:
    def test_source_permutation_permutes_rows(self, small_matcher):
        small_matcher.eval()
        src, tgt, fs, ft, _, _ = make_pair(dtype=torch.float64)
        small_matcher.double()
        out = small_matcher(src, tgt, fs, ft)
        perm = torch.randperm(40, generator=torch.Generator().manual_seed(3))
        out_p = small_matcher(src[:, perm], tgt, fs[:, perm], ft)
        torch.testing.assert_close(out_p.scores, out.scores[:, perm], atol=1e-10, rtol=1e-8)
        torch.testing.assert_close(out_p.src_matchability, out.src_matchability[:, perm])

    def test_rigid_motion_of_target_leaves_scores_unchanged(self, small_matcher):
        small_matcher.double().eval()
        src, tgt, fs, ft, _, _ = make_pair(dtype=torch.float64)
        out = small_matcher(src, tgt, fs, ft)
        motion = random_transform(2, dtype=torch.float64, generator=torch.Generator().manual_seed(9))
        out_moved = small_matcher(src, apply_transform(motion, tgt), fs, ft)
        torch.testing.assert_close(out_moved.scores, out.scores, atol=1e-10, rtol=1e-7)
        torch.testing.assert_close(out_moved.pre_alignment, motion @ out.pre_alignment, atol=1e-8, rtol=0)

    def test_outlier_gets_lower_consistency(self):
        g = torch.Generator().manual_seed(0)
        x = torch.randn(1, 12, 3, generator=g, dtype=torch.float64)
        y = apply_transform(random_transform(1, dtype=torch.float64, generator=g), x)
        y[0, 4] += torch.tensor([2.0, -1.5, 1.0], dtype=torch.float64)  # pair 4 is an outlier
        alpha = spatial_consistency(x, y, torch.ones(1, 12, dtype=torch.bool), torch.tensor(2.0))
        inliers = torch.cat([alpha[0, :4], alpha[0, 5:]])
        assert alpha[0, 4] < inliers.min()
        assert inliers.min() > 0.5 and alpha[0, 4] < 0.5


class TestMasks:
    @pytest.mark.parametrize("training", [False, True])
    def test_padding_changes_nothing_for_real_points(self, training):
        torch.manual_seed(0)
        m = IMatcher(IMatcherConfig(feature_dim=32, k=4)).double().train(training)
        src, tgt, fs, ft, gt, _ = make_pair(b=2, m=30, n=36, dtype=torch.float64)
        ref = m(src, tgt, fs, ft, gt_transform=gt)
        pad_m, pad_n = 7, 5
        g = torch.Generator().manual_seed(5)

        def pad(x, extra):
            junk = 100 * torch.randn(x.shape[0], extra, x.shape[2], generator=g, dtype=x.dtype)
            return torch.cat([x, junk], dim=1)

        src_mask = torch.ones(2, 30 + pad_m, dtype=torch.bool)
        src_mask[:, 30:] = False
        tgt_mask = torch.ones(2, 36 + pad_n, dtype=torch.bool)
        tgt_mask[:, 36:] = False
        out = m(
            pad(src, pad_m),
            pad(tgt, pad_n),
            pad(fs, pad_m),
            pad(ft, pad_n),
            src_mask=src_mask,
            tgt_mask=tgt_mask,
            gt_transform=gt,
        )
        torch.testing.assert_close(out.scores[:, :30, :36], ref.scores, atol=1e-10, rtol=1e-7)
        torch.testing.assert_close(out.src_matchability[:, :30], ref.src_matchability, atol=1e-10, rtol=1e-7)
        assert (out.scores[:, 30:] == 0).all() and (out.scores[:, :, 36:] == 0).all()
        assert (out.log_scores[:, 30:] == MASKED_LOG_SCORE).all()
        assert (out.src_pairs[:, :30] < 36).all() and (out.src_pairs[:, 30:] == -1).all()

    def test_items_of_different_sizes_in_one_batch(self):
        torch.manual_seed(0)
        m = IMatcher(IMatcherConfig(feature_dim=32, k=4)).double().eval()
        src, tgt, fs, ft, _, _ = make_pair(b=2, m=30, n=36, dtype=torch.float64)
        src_mask = torch.ones(2, 30, dtype=torch.bool)
        src_mask[1, 20:] = False
        out = m(src, tgt, fs, ft, src_mask=src_mask)
        single = m(src[1:, :20], tgt[1:], fs[1:, :20], ft[1:])
        torch.testing.assert_close(out.scores[1, :20], single.scores[0], atol=1e-10, rtol=1e-7)

    def test_cloud_smaller_than_k_after_masking(self):
        # An item with fewer real points than k + 1: missing neighbours are dropped, no crash/NaN.
        torch.manual_seed(0)
        m = IMatcher(IMatcherConfig(feature_dim=32, k=6))
        src, tgt, fs, ft, _, _ = make_pair(b=2, m=20, n=20)
        src_mask = torch.zeros(2, 20, dtype=torch.bool)
        src_mask[:, :3] = True
        out = m(src, tgt, fs, ft, src_mask=src_mask)
        out.scores.sum().backward()
        assert torch.isfinite(out.log_scores).all()
        assert all(p.grad is None or torch.isfinite(p.grad).all() for p in m.parameters())


class TestAblations:
    @pytest.mark.parametrize("row", sorted(ABLATIONS))
    def test_each_row_runs_and_trains(self, row):
        torch.manual_seed(0)
        m = IMatcher(IMatcherConfig.ablation(row, feature_dim=32, k=4))
        src, tgt, fs, ft, gt, _ = make_pair()
        out = m(src, tgt, fs, ft, gt_transform=gt)
        assert out.scores.shape == (2, 40, 50)
        (-out.log_scores.clamp_min(-30).mean()).backward()
        grads = [p.grad for p in m.parameters() if p.requires_grad]
        assert all(gr is not None and torch.isfinite(gr).all() for gr in grads)
        assert (m.local is None) == (row == "a")
        assert (m.compat is None) == (row in "abc")

    def test_without_repositioning_pairs_come_from_scores(self):
        torch.manual_seed(0)
        m = IMatcher(IMatcherConfig.ablation("d", feature_dim=32, k=4)).eval()
        src, tgt, fs, ft, _, _ = make_pair()
        out = m(src, tgt, fs, ft)
        assert (out.src_pairs == out.initial_scores.argmax(2)).all()
        assert (out.tgt_pairs == out.initial_scores.argmax(1)).all()
        torch.testing.assert_close(out.pre_alignment, torch.eye(4).expand(2, 4, 4))


class TestGradients:
    def test_gradcheck_whole_layer(self):
        torch.manual_seed(0)
        m = IMatcher(IMatcherConfig(feature_dim=8, k=3, num_groups=2)).double().eval()
        src, tgt, fs, ft, _, _ = make_pair(b=1, m=7, n=8, d=8, dtype=torch.float64)
        fs.requires_grad_()
        ft.requires_grad_()

        def fn(a, b):
            return m(src, tgt, a, b).log_scores

        assert torch.autograd.gradcheck(fn, (fs, ft), eps=1e-6, atol=1e-5)

    def test_gradcheck_training_mode_with_gt(self):
        torch.manual_seed(0)
        m = IMatcher(IMatcherConfig(feature_dim=8, k=3, num_groups=2)).double().train()
        src, tgt, fs, ft, gt, _ = make_pair(b=2, m=7, n=8, d=8, dtype=torch.float64)
        fs.requires_grad_()

        def fn(a):
            return m(src, tgt, a, ft, gt_transform=gt).log_scores

        assert torch.autograd.gradcheck(fn, (fs,), eps=1e-6, atol=1e-5)

    @pytest.mark.parametrize("case", ["duplicates", "collinear", "all_same_features"])
    def test_degenerate_inputs_finite(self, case):
        torch.manual_seed(0)
        m = IMatcher(IMatcherConfig(feature_dim=16, k=4))
        src, tgt, fs, ft, _, _ = make_pair(b=1, m=12, n=12, d=16)
        if case == "duplicates":
            src = src[:, :1].expand(-1, 12, -1).clone()
            tgt = tgt[:, :1].expand(-1, 12, -1).clone()
        elif case == "collinear":
            line = torch.linspace(0, 1, 12)[None, :, None] * torch.tensor([1.0, 2.0, -1.0])
            src, tgt = line.clone(), line.clone() + 1
        else:
            fs = torch.ones_like(fs)
            ft = torch.ones_like(ft)
        src.requires_grad_()
        fs.requires_grad_()
        out = m(src, tgt, fs, ft)
        out.log_scores.clamp_min(-50).sum().backward()
        assert torch.isfinite(out.log_scores).all()
        assert torch.isfinite(src.grad).all() and torch.isfinite(fs.grad).all()


class TestValidation:
    def _args(self):
        src, tgt, fs, ft, _, _ = make_pair(b=2, m=10, n=12, d=32)
        return {"src_xyz": src, "tgt_xyz": tgt, "src_feats": fs, "tgt_feats": ft}

    @pytest.mark.parametrize(
        "change,match",
        [
            (lambda a: a.update(src_xyz=a["src_xyz"][..., :2]), "src_xyz"),
            (lambda a: a.update(tgt_feats=a["tgt_feats"][:, :5]), "tgt_feats"),
            (lambda a: a.update(src_feats=a["src_feats"][:1]), "src_feats"),
            (lambda a: a.update(src_feats=a["src_feats"][..., :16], tgt_feats=a["tgt_feats"][..., :16]), "width"),
            (lambda a: a["src_xyz"].__setitem__((0, 0, 0), math.nan), "src_xyz contains NaN"),
            (lambda a: a["tgt_feats"].__setitem__((0, 0, 0), math.inf), "tgt_feats contains NaN or Inf"),
            (lambda a: a.update(src_xyz=a["src_xyz"][:, :0], src_feats=a["src_feats"][:, :0]), "empty"),
            (lambda a: a.update(src_xyz=a["src_xyz"][:, :4], src_feats=a["src_feats"][:, :4]), "k=4"),
            (lambda a: a.update(tgt_xyz=a["tgt_xyz"].double()), "dtype"),
            (lambda a: a.update(tgt_xyz=a["tgt_xyz"].to("meta")), "device"),
            (lambda a: a.update(src_xyz=a["src_xyz"].to("meta")), "device"),  # autocast knows no "meta"
            (lambda a: a.update(src_mask=torch.zeros(2, 10, dtype=torch.bool)), "empty cloud"),
            (lambda a: a.update(src_mask=torch.ones(2, 10)), "bool"),
            (lambda a: a.update(gt_transform=torch.eye(3).expand(2, 3, 3)), "gt_transform"),
        ],
    )
    def test_bad_inputs_name_the_argument(self, small_matcher, change, match):
        args = self._args()
        change(args)
        with pytest.raises((ValueError, TypeError), match=match):
            small_matcher(**args)

    def test_module_dtype_mismatch(self, small_matcher):
        args = {k: v.double() for k, v in self._args().items()}
        with pytest.raises(ValueError, match="parameters"):
            small_matcher(**args)


def _randomised(cfg, dtype, seed=0):
    """Reference and fused IMatchers sharing one randomised state_dict (negative GroupNorm gammas included)."""
    torch.manual_seed(seed)
    fused_matcher = IMatcher(cfg.replace(implementation="fused")).to(dtype)
    with torch.no_grad():
        for p in fused_matcher.parameters():
            p.add_(0.3 * torch.randn_like(p))
        for name, buf in fused_matcher.named_buffers():
            if name.endswith("running_mean"):
                buf.normal_()
            elif name.endswith("running_var"):
                buf.uniform_(0.2, 3.0)
        if cfg.score_scale == "none":
            # These perturbed weights give |S_hat| ~ 150 without the 1/sqrt(d): a dual softmax that is
            # one-hot to float32 precision and a guided Procrustes on the edge of degeneracy, where the
            # two implementations' roundings legitimately take different branches. Scaling the
            # descriptors by d^(-1/4) keeps S_hat in the range these tests had with the 1/sqrt(d) scaling.
            last = fused_matcher.local.out if fused_matcher.local is not None else fused_matcher.input_proj
            last.weight.mul_(cfg.feature_dim**-0.25)
            last.bias.mul_(cfg.feature_dim**-0.25)
    reference_matcher = IMatcher(cfg.replace(implementation="reference")).to(dtype)
    reference_matcher.load_state_dict(fused_matcher.state_dict())
    return reference_matcher, fused_matcher


def _grid_pair(b, m, n, d, dtype, seed):
    """Clouds on a dyadic grid (multiples of 1/32 in [0, 1]^3) and Gaussian features.

    On the grid both distance formulas are exact: the fused GEMM expansion ``|a|^2 + |b|^2 - 2 a.b``
    and the reference's ``|a - b|^2``. Off the grid they differ by the expansion's rounding, up to
    ``sqrt(eps)`` on the diagonal (``sqrt`` of a rounding residue instead of the clamp), which the
    FOSC exponent passes on to alpha (~1e-9 in float64).
    """
    g = torch.Generator().manual_seed(seed)
    src = torch.randint(0, 33, (b, m, 3), generator=g).to(dtype) / 32
    tgt = torch.randint(0, 33, (b, n, 3), generator=g).to(dtype) / 32
    src_feats = torch.randn(b, m, d, generator=g, dtype=dtype)
    tgt_feats = torch.randn(b, n, d, generator=g, dtype=dtype)
    return src, tgt, src_feats, tgt_feats


def _run(matcher, inputs, masks, training, gt=None):
    """Every MatchResult field and, in training, the gradients of a loss on all outputs (inputs and parameters)."""
    src, tgt, fs, ft = (t.clone().requires_grad_(training) for t in inputs)
    matcher.train(training)
    with torch.set_grad_enabled(training):
        out = matcher(src, tgt, fs, ft, src_mask=masks[0], tgt_mask=masks[1], gt_transform=gt)
    values = {k: v for k, v in out.to_dict().items() if k not in ("src_mask", "tgt_mask")}
    if training:
        weights = torch.linspace(0.5, 1.5, out.scores.numel(), dtype=src.dtype, device=src.device).view_as(out.scores)
        loss = (out.log_scores.clamp_min(-50) * weights).sum() + out.src_matchability.sum()
        loss = loss + out.tgt_matchability.square().sum() + out.src_consistency.sum() + out.pre_alignment.sum()
        loss = loss + out.src_descriptors.sum()
        loss.backward()
        values.update({f"grad/{name}": t.grad for name, t in zip(("src", "tgt", "fs", "ft"), (src, tgt, fs, ft))})
        values.update({f"grad/{name}": p.grad for name, p in matcher.named_parameters()})
        values.update({f"buffer/{name}": b for name, b in matcher.named_buffers()})
    return values


def _assert_same(got, want, tol):
    """Every entry within ``tol`` relative to the entry's scale (gradients of a sum reach ~1e3)."""
    assert got.keys() == want.keys()
    for key in want:
        a, b = got[key], want[key]
        if a is None or b is None:
            assert a is None and b is None, key
            continue
        assert a.shape == b.shape and a.dtype == b.dtype, key
        if not a.is_floating_point():
            assert torch.equal(a, b), key
            continue
        scale = max(1.0, b.abs().max().item())
        if key.startswith("grad/compat.linears.") and key.endswith(".bias") and key.replace("bias", "weight") in want:
            # The bias before a training-mode BatchNorm cancels: its gradient is 0 up to the rounding of
            # sums of terms at the scale of its layer's weight gradient. Both sides must be that zero
            # (comparing their rounding noise with each other would be meaningless).
            noise = 10 * tol * max(scale, want[key.replace("bias", "weight")].abs().max().item())
            peak = max(a.abs().max().item(), b.abs().max().item())
            assert peak <= noise, f"{key}: |gradient| = {peak:.3g} > {noise:.3g} (should cancel)"
            continue
        err = (a - b).abs().max().item()
        assert err <= tol * scale, f"{key}: |fused - reference| = {err:.3g} > {tol * scale:.3g}"


_TOLERANCE = {torch.float64: 1e-10, torch.float32: 1e-3}


class TestReferenceEqualsFused:
    """The plain definition (``implementation="reference"``) and the fused kernels are the same function."""

    @pytest.mark.parametrize("row", sorted(ABLATIONS))
    @pytest.mark.parametrize("training", [False, True], ids=["eval", "train"])
    @pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["f64", "f32"])
    @pytest.mark.parametrize("padded", [False, True], ids=["full", "padded"])
    def test_values_and_gradients(self, row, training, dtype, padded):
        cfg = IMatcherConfig.ablation(row, feature_dim=16, k=5, num_groups=4)
        reference_matcher, fused_matcher = _randomised(cfg, dtype)
        inputs = _grid_pair(2, 30, 26, 16, dtype, seed=1)
        src_mask, tgt_mask = torch.ones(2, 30, dtype=torch.bool), torch.ones(2, 26, dtype=torch.bool)
        if padded:  # different real sizes per item
            src_mask[1, 21:] = False
            tgt_mask[0, 17:] = False
        masks = (src_mask, tgt_mask)
        if not padded and dtype == torch.float32:
            # No masks: the unpadded path. All-True masks take the masked one (the same function; checked
            # in float64): in float32 h2's first-layer gradients, which its BatchNorm cancels analytically,
            # are rounding noise of the order of the tolerance, so one float32 comparison per path is enough.
            masks = (None, None)
        want = _run(reference_matcher, inputs, masks, training)
        got = _run(fused_matcher, inputs, masks, training)
        _assert_same(got, want, _TOLERANCE[dtype])
        if training:
            assert want["grad/fs"].abs().sum() > 0  # the comparison covers non-trivial gradients

    @pytest.mark.parametrize("training", [False, True], ids=["eval", "train"])
    @pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["f64", "f32"])
    def test_k_close_to_m_and_tiny_clouds(self, training, dtype):
        """k = M - 1 (every other point is a neighbour); a padded item with fewer than k + 1 real points."""
        cfg = IMatcherConfig(feature_dim=16, k=17, num_groups=4)
        reference_matcher, fused_matcher = _randomised(cfg, dtype, seed=2)
        inputs = _grid_pair(2, 18, 20, 16, dtype, seed=3)
        src_mask, tgt_mask = torch.ones(2, 18, dtype=torch.bool), torch.ones(2, 20, dtype=torch.bool)
        src_mask[1, 6:] = False  # 6 real points, k = 17: most neighbours are missing
        tgt_mask[1, 11:] = False
        want = _run(reference_matcher, inputs, (src_mask, tgt_mask), training)
        got = _run(fused_matcher, inputs, (src_mask, tgt_mask), training)
        _assert_same(got, want, _TOLERANCE[dtype])

    def test_training_with_gt_transform(self):
        cfg = IMatcherConfig(feature_dim=16, k=4, num_groups=4)
        reference_matcher, fused_matcher = _randomised(cfg, torch.float64, seed=4)
        inputs = _grid_pair(2, 24, 22, 16, torch.float64, seed=5)
        gt = random_transform(2, dtype=torch.float64, generator=torch.Generator().manual_seed(6))
        masks = (torch.ones(2, 24, dtype=torch.bool), torch.ones(2, 22, dtype=torch.bool))
        want = _run(reference_matcher, inputs, masks, True, gt)
        _assert_same(_run(fused_matcher, inputs, masks, True, gt), want, 1e-10)
        torch.testing.assert_close(want["pre_alignment"], gt, rtol=0, atol=0)

    def test_off_grid_clouds_agree_to_distance_rounding(self):
        """Off the grid the two distance formulas round differently (see :func:`_grid_pair`); nothing more."""
        reference_matcher, fused_matcher = _randomised(IMatcherConfig(feature_dim=16, k=4, num_groups=4), torch.float64)
        g = torch.Generator().manual_seed(7)
        inputs = [
            torch.rand(2, 30, 3, generator=g, dtype=torch.float64),
            torch.rand(2, 26, 3, generator=g, dtype=torch.float64),
        ]
        inputs += [
            torch.randn(2, 30, 16, generator=g, dtype=torch.float64),
            torch.randn(2, 26, 16, generator=g, dtype=torch.float64),
        ]
        masks = (torch.ones(2, 30, dtype=torch.bool), torch.ones(2, 26, dtype=torch.bool))
        _assert_same(_run(fused_matcher, inputs, masks, False), _run(reference_matcher, inputs, masks, False), 1e-7)

    def test_the_comparison_can_fail(self):
        """A perturbed parameter on one side is caught (the check is not vacuous)."""
        reference_matcher, fused_matcher = _randomised(IMatcherConfig(feature_dim=16, k=4, num_groups=4), torch.float64)
        with torch.no_grad():
            fused_matcher.local.norm3.bias[0] += 1e-6
        inputs = _grid_pair(1, 20, 20, 16, torch.float64, seed=8)
        masks = (torch.ones(1, 20, dtype=torch.bool), torch.ones(1, 20, dtype=torch.bool))
        with pytest.raises(AssertionError):
            _assert_same(
                _run(fused_matcher, inputs, masks, False), _run(reference_matcher, inputs, masks, False), 1e-10
            )

    def test_default_is_fused_and_unknown_is_rejected(self):
        assert IMatcherConfig().implementation == "fused"
        with pytest.raises(ValueError, match="implementation"):
            IMatcherConfig(implementation="naive")


@pytest.mark.cuda
class TestOnDevice:
    """The matcher on ``IMATCHER_TEST_DEVICE`` (default CUDA) equals its CPU run: values and gradients.

    Padded batches (different real sizes per item), both implementations, float32 and float64, eval and
    training (BatchNorm batch statistics, gradients of every output with respect to inputs and parameters).
    """

    @pytest.mark.parametrize("implementation", ["fused", "reference"])
    @pytest.mark.parametrize("training", [False, True], ids=["eval", "train"])
    @pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["f64", "f32"])
    def test_values_and_gradients_equal_the_cpu(self, device, implementation, training, dtype):
        cfg = IMatcherConfig(feature_dim=16, k=5, num_groups=4, implementation=implementation)
        cpu_matcher = _randomised(cfg, dtype)[1 if implementation == "fused" else 0]
        inputs = _grid_pair(2, 30, 26, 16, dtype, seed=1)
        masks = (torch.ones(2, 30, dtype=torch.bool), torch.ones(2, 26, dtype=torch.bool))
        masks[0][1, 21:] = False
        masks[1][0, 17:] = False
        dev_matcher = copy.deepcopy(cpu_matcher).to(device)  # before the CPU run updates the running statistics
        want = _run(cpu_matcher, inputs, masks, training)
        got = _run(dev_matcher, [t.to(device) for t in inputs], [m.to(device) for m in masks], training)
        assert got["scores"].device.type == device.type
        _assert_same({k: None if v is None else v.cpu() for k, v in got.items()}, want, _TOLERANCE[dtype])
        if training:
            assert want["grad/fs"].abs().sum() > 0

    @pytest.mark.parametrize("implementation", ["fused", "reference"])
    def test_ground_truth_transform_and_chunked_forward(self, device, implementation):
        """``gt_transform`` (the training pre-alignment) and :meth:`IMatcher.forward_chunked` on the device."""
        cfg = IMatcherConfig(feature_dim=16, k=4, num_groups=4, implementation=implementation)
        cpu_matcher = _randomised(cfg, torch.float64, seed=4)[1 if implementation == "fused" else 0]
        inputs = _grid_pair(3, 24, 22, 16, torch.float64, seed=5)
        gt = random_transform(3, dtype=torch.float64, generator=torch.Generator().manual_seed(6))
        masks = (torch.ones(3, 24, dtype=torch.bool), torch.ones(3, 22, dtype=torch.bool))
        masks[0][2, 15:] = False
        dev_matcher = copy.deepcopy(cpu_matcher).to(device)
        want = _run(cpu_matcher, inputs, masks, True, gt)
        dev = [t.to(device) for t in inputs]
        got = _run(dev_matcher, dev, [m.to(device) for m in masks], True, gt.to(device))
        _assert_same({k: None if v is None else v.cpu() for k, v in got.items()}, want, 1e-10)
        with torch.no_grad():
            dev_matcher.eval()
            chunked = dev_matcher.forward_chunked(*dev, src_mask=masks[0].to(device), tgt_mask=masks[1].to(device),
                                                  chunk_size=2)
            whole = dev_matcher(*dev, src_mask=masks[0].to(device), tgt_mask=masks[1].to(device))
        assert len(chunked) == 2
        torch.testing.assert_close(torch.cat([c.log_scores for c in chunked]), whole.log_scores, rtol=1e-10, atol=1e-10)


def _edge_block(d, k, groups, seed, dtype=torch.float64, shift_std=1.0):
    """A LocalConsistency block with non-trivial GroupNorm affines (negative scales too)."""
    from imatcher_core.matcher.layer import LocalConsistency

    torch.manual_seed(seed)
    block = LocalConsistency(d, k, groups).to(dtype)
    for norm in (block.norm1, block.norm2, block.norm3):
        norm.weight.data.normal_()
        norm.bias.data.normal_(std=shift_std)
    return block


class TestLocalConsistencyKernels:
    """:func:`fused.local_consistency` (both its autograd and streaming paths) equals the reference EdgeConv."""

    def test_reference_is_torch_group_norm_on_the_edge_map(self):
        """Unpadded, the reference's masked GroupNorm is PyTorch's GroupNorm on the ``(C, M, k)`` edge map."""
        from imatcher_core.matcher import reference

        block = _edge_block(16, 5, 4, seed=0)
        feats = torch.randn(2, 20, 16, dtype=torch.float64)
        mask = torch.ones(2, 20, dtype=torch.bool)
        idx, valid = reference.knn_graph(feats, mask, 5)
        assert valid.all() and not (idx == torch.arange(20)[None, :, None]).any()  # self is not a neighbour
        x = reference.edge_features(feats, idx)
        for linear, norm in ((block.edge1, block.norm1), (block.edge2, block.norm2), (block.edge3, block.norm3)):
            x = torch.relu(norm(linear(x).permute(0, 3, 1, 2)).permute(0, 2, 3, 1))
        torch.testing.assert_close(reference.local_consistency(block, feats, mask), block.out(x.amax(dim=2)))

    @pytest.mark.parametrize("grad", [True, False], ids=["autograd", "streaming"])
    @pytest.mark.parametrize("real", [20, 13, 4, 1], ids=["full", "padded", "fewer_than_k", "lonely"])
    def test_equals_reference(self, grad, real):
        from imatcher_core.matcher import fused, reference

        block = _edge_block(16, 5, 4, seed=1)
        feats = torch.randn(2, 20, 16, dtype=torch.float64, requires_grad=grad)
        mask = torch.ones(2, 20, dtype=torch.bool)
        mask[1, real:] = False
        with torch.set_grad_enabled(grad):
            got = fused.local_consistency(block, feats, mask)
            want = reference.local_consistency(block, feats, mask)
        torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-10)
        assert torch.isfinite(got).all()
        if grad:
            weights = torch.randn_like(want)
            params = [feats, *block.parameters()]
            for a, b in zip(torch.autograd.grad(got, params, weights), torch.autograd.grad(want, params, weights)):
                torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9)

    @pytest.mark.parametrize("columns", [1, 50, 10_000])  # one rank per chunk, a few ranks, everything at once
    def test_streaming_chunk_sizes(self, monkeypatch, columns):
        from imatcher_core.matcher import fused, reference

        monkeypatch.setattr(fused.streaming, "STREAM_COLUMNS", columns)
        block = _edge_block(16, 5, 4, seed=4)
        feats = torch.randn(2, 20, 16, dtype=torch.float64)
        for real in (20, 4, 1):
            mask = torch.arange(20).expand(2, 20) < torch.tensor([[20], [real]])
            with torch.no_grad():
                got = fused.local_consistency(block, feats, mask)
            torch.testing.assert_close(got, reference.local_consistency(block, feats, mask), rtol=1e-10, atol=1e-10)

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    @pytest.mark.parametrize("d, layout", [(16, "channel-major"), (8, "batch-major")])
    def test_streaming_layouts(self, monkeypatch, dtype, d, layout):
        """Many small items with shared weights stream channel-major (one GEMM over the batch), per-item
        weights (the fold: 8 d <= k M) batch-major; either way each item equals its own B = 1 call."""
        from imatcher_core.matcher import fused, reference

        calls, original = [], fused.channel_major_linear

        def spy(*args, **kwargs):
            calls.append(args[1].shape)
            return original(*args, **kwargs)

        monkeypatch.setattr(fused.streaming, "channel_major_linear", spy)
        block = _edge_block(d, 5, 4 if d == 16 else 2, seed=5).to(dtype)
        feats = torch.randn(3, 20, d, dtype=dtype)
        mask = torch.arange(20).expand(3, 20) < torch.tensor([[20], [13], [4]])  # full, padded, fewer than k
        with torch.no_grad():
            batched = fused.local_consistency(block, feats, mask)
            assert bool(calls) == (layout == "channel-major")
            calls.clear()
            alone = torch.cat([fused.local_consistency(block, feats[i : i + 1], mask[i : i + 1]) for i in range(3)])
            assert not calls  # B = 1 is always batch-major
            want = reference.local_consistency(block, feats, mask)
        tol = {"rtol": 1e-10, "atol": 1e-10} if dtype == torch.float64 else {"rtol": 1e-4, "atol": 1e-5}
        torch.testing.assert_close(batched, alone, **tol)
        torch.testing.assert_close(batched, want, **tol)

    @pytest.mark.parametrize("zero_channel", [False, True])
    def test_streaming_with_degenerate_layer2_scales(self, monkeypatch, zero_channel):
        """Layer 2's scale goes into layer 3's weights only where it is positive; a zero gamma falls back."""
        from imatcher_core.matcher import fused, reference

        offsets, original = [], fused.scale_out_offset

        def spy(scale, shift):
            offsets.append(original(scale, shift))
            return offsets[-1]

        monkeypatch.setattr(fused.streaming, "scale_out_offset", spy)
        block = _edge_block(8, 5, 2, seed=8, shift_std=3.0)  # 8 d <= k M: worth folding; large shifts
        if zero_channel:
            block.norm2.weight.data[3] = 0.0  # a constant channel: ReLU(t)
        feats = torch.randn(2, 20, 8, dtype=torch.float64)
        mask = torch.ones(2, 20, dtype=torch.bool)
        with torch.no_grad():
            got = fused.local_consistency(block, feats, mask)
        torch.testing.assert_close(got, reference.local_consistency(block, feats, mask), rtol=1e-10, atol=1e-10)
        assert len(offsets) == 1 and (offsets[0] is None) == zero_channel  # the path under test ran

    @pytest.mark.parametrize("grad", [True, False])
    def test_padded_cloud_equals_cropped(self, grad):
        """Padding: the real points' descriptors are those of the cloud without its padding."""
        from imatcher_core.matcher import fused

        block = _edge_block(16, 5, 4, seed=1)
        feats = torch.randn(2, 20, 16, dtype=torch.float64)
        mask = torch.ones(2, 20, dtype=torch.bool)
        mask[1, 13:] = False
        with torch.set_grad_enabled(grad):
            out = fused.local_consistency(block, feats, mask)
            cropped = fused.local_consistency(block, feats[1:, :13], mask[1:, :13])
            alone = fused.local_consistency(block, feats[:1], mask[:1])
        torch.testing.assert_close(out[1, :13], cropped[0])
        torch.testing.assert_close(out[0], alone[0])

    def test_group_norm_from_channel_moments(self):
        from imatcher_core.matcher import fused, reference

        norm = torch.nn.GroupNorm(4, 16).double()
        norm.weight.data.normal_()
        norm.bias.data.normal_()
        y = torch.randn(2, 16, 30, dtype=torch.float64)  # (B, C, E) channels-first edge map
        bias = torch.randn(16, dtype=torch.float64)
        s1, s2 = fused.channel_moments(y)
        scale, shift = fused.affine_from_sums(s1, s2, torch.full((2, 1), 30.0, dtype=torch.float64), norm, bias)
        edges = (y + bias[:, None]).transpose(1, 2)[:, :, None]  # (B, E, 1, C): one neighbour per "point"
        ref = reference.masked_group_norm(edges, torch.ones(2, 30, 1, dtype=torch.bool), norm)[:, :, 0].transpose(1, 2)
        torch.testing.assert_close(y * scale[..., None] + shift[..., None], ref)

    def test_channel_moments_gradient(self):
        from imatcher_core.matcher import fused

        y = torch.randn(2, 3, 5, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(fused.channel_moments, (y,))

    @pytest.mark.parametrize("with_padding", [False, True])
    def test_pool_with_moments_matches_autograd(self, with_padding):
        from imatcher_core.matcher import fused

        torch.manual_seed(3)
        y = torch.randn(2, 3, 4, 5, dtype=torch.float64)
        y[:, :, 1] = y[:, :, 0]  # exact ties (duplicate neighbours)
        blocked = None
        if with_padding:
            blocked = torch.zeros(2, 1, 4, 5, dtype=torch.bool)
            blocked[1, :, 2:] = True  # two padded neighbours per point
            y = y.masked_fill(blocked, 0.0)  # padded edges are zero, as in the block
        a = y.clone().requires_grad_(True)
        b = y.clone().requires_grad_(True)
        g_sq, g_max = torch.randn(2, 3, dtype=torch.float64), torch.randn(2, 3, 5, dtype=torch.float64)
        sq, peak = fused.pool_with_moments(a, blocked)
        candidates = b if blocked is None else b.masked_fill(blocked, -math.inf)
        ref_sq, ref_peak = b.square().sum((2, 3)), candidates.amax(dim=2)
        torch.testing.assert_close((sq, peak), (ref_sq, ref_peak))
        ((sq * g_sq).sum() + (peak * g_max).sum()).backward()
        ((ref_sq * g_sq).sum() + (ref_peak * g_max).sum()).backward()
        torch.testing.assert_close(a.grad, b.grad)
        with torch.no_grad():
            torch.testing.assert_close(fused.pool_with_moments(y, blocked), (ref_sq, ref_peak))
        x = torch.randn(1, 2, 3, 4, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(lambda t: fused.pool_with_moments(t), (x,))

    def test_knn_equals_reference(self):
        from imatcher_core.matcher import fused, reference

        torch.manual_seed(2)
        feats = torch.randn(3, 40, 8, dtype=torch.float64)
        mask = torch.ones(3, 40, dtype=torch.bool)
        mask[2, 30:] = False
        mask[1, 5:] = False  # 5 real points for k = 6: one missing neighbour each
        idx, valid = fused.knn_in_feature_space(feats, mask, 6)
        ref_idx, ref_valid = reference.knn_graph(feats, mask, 6)
        assert torch.equal(valid, ref_valid) and valid[0].all() and not valid[2, 30:].any()
        assert torch.equal(idx.masked_fill(~valid, -1).sort(-1).values, ref_idx.masked_fill(~valid, -1).sort(-1).values)

    def test_knn_survives_a_large_common_offset(self):
        """float32 kNN of descriptors sharing a large component equals the float64 reference."""
        from imatcher_core.matcher import fused, reference

        torch.manual_seed(9)
        feats = torch.randn(2, 60, 16, dtype=torch.float64) * 0.1 + 300.0  # |f|^2 ~ 1e6, distances ~ 0.1
        mask = torch.ones(2, 60, dtype=torch.bool)
        mask[1, 45:] = False
        idx, _ = fused.knn_in_feature_space(feats.float(), mask, 5)
        ref, _ = reference.knn_graph(feats, mask, 5)
        for b, n in ((0, 60), (1, 45)):
            agree = (idx[b, :n].sort(-1).values == ref[b, :n].sort(-1).values).float().mean()
            assert agree > 0.97  # float32 rounding of the centred values can swap near-ties only

    def test_neighbour_sum_matches_brute_force(self):
        from imatcher_core.matcher import fused

        torch.manual_seed(3)
        feats = torch.randn(3, 12, 8, dtype=torch.float64)
        mask = torch.ones(3, 12, dtype=torch.bool)
        mask[1, 9:] = False
        mask[2, 4:] = False  # 4 real points, k = 5: every point has padded edges
        graph = fused.EdgeGraph.build(feats, mask, 5)
        point_map = torch.randn(3, 12, 6, dtype=torch.float64, requires_grad=True)  # (B, M, C)
        summed = graph.neighbour_sum(point_map)
        ref = torch.zeros_like(summed)
        for b in range(3):
            for r in range(5):
                for i in range(12):
                    if graph.valid[b, r, i]:
                        ref[b, i] = ref[b, i] + point_map[b, graph.idx[b, r, i]]
        torch.testing.assert_close(summed, ref)
        grad = torch.randn_like(summed)
        (got,) = torch.autograd.grad(summed, point_map, grad)
        (want,) = torch.autograd.grad(ref, point_map, grad)
        torch.testing.assert_close(got, want)

    @pytest.mark.parametrize("fused_kernel", [True, False])
    def test_add_relu_in_place_and_aliased(self, fused_kernel, monkeypatch):
        from imatcher_core.matcher import fused

        monkeypatch.setattr(fused.edgeconv, "FUSED_ADD_RELU", fused_kernel)
        torch.manual_seed(2)
        x, other = torch.randn(2, 3, 5, 4), torch.randn(2, 1, 5, 4)
        ref_sub = torch.relu(other - x)
        out = fused.add_relu(other, x, alpha=-1.0, out=x)  # the layer-1 form: out aliases x
        assert out.data_ptr() == x.data_ptr()
        torch.testing.assert_close(x, ref_sub)
        y, offset = torch.randn(2, 6, 7, dtype=torch.float64), torch.randn(2, 6, 1, dtype=torch.float64)
        ref_add = torch.relu(y + offset)
        fused.add_relu(y, offset, out=y)  # the layer-3 form: in place with a broadcast add
        torch.testing.assert_close(y, ref_add)


class TestHeadKernels:
    """h2 (eval-mode BatchNorm folded) and h3 (projection composed into its first layer) equal the reference."""

    @pytest.mark.parametrize("training", [True, False])
    def test_h2_equals_reference(self, training):
        from imatcher_core.matcher import fused, reference
        from imatcher_core.matcher.layer import SpatialCompatibility

        torch.manual_seed(4)
        compat = SpatialCompatibility(16, 5.0).double()
        for norm in compat.norms:  # non-trivial running statistics and affine parameters
            norm.running_mean.normal_()
            norm.running_var.uniform_(0.2, 3.0)
            norm.weight.data.normal_()
            norm.bias.data.normal_()
        compat.train(training)
        alpha = torch.rand(2, 9, dtype=torch.float64)
        mask = torch.ones(2, 9, dtype=torch.bool)
        mask[1, 6:] = False
        out = fused.encode_compatibility(compat.linears, compat.norms, alpha, mask)
        torch.testing.assert_close(out, reference.encode_compatibility(compat.linears, compat.norms, alpha, mask))
        assert (out[~mask] == 0).all() and (out[mask] != 0).any()

    @pytest.mark.parametrize("momentum", [0.1, None])
    def test_masked_batch_norm_equals_batch_norm_of_the_real_rows(self, momentum):
        """Statistics, running update and gradients of BatchNorm over the selected rows, without selecting them."""
        from imatcher_core.matcher import fused

        torch.manual_seed(5)
        x = torch.randn(11, 6, dtype=torch.float64, requires_grad=True)
        keep = torch.tensor([1, 1, 0, 1, 1, 1, 0, 1, 1, 0, 1], dtype=torch.bool)
        norms = [torch.nn.BatchNorm1d(6, momentum=momentum).double() for _ in range(2)]
        for norm in norms:
            norm.weight.data.normal_()
            norm.bias.data.normal_()
        norms[1].load_state_dict(norms[0].state_dict())
        want = norms[0](x[keep])
        got = fused.masked_batch_norm(norms[1], x, keep.double())
        torch.testing.assert_close(got[keep], want)
        (g_want,) = torch.autograd.grad(want.square().sum(), x)
        (g_got,) = torch.autograd.grad(got[keep].square().sum(), x)
        torch.testing.assert_close(g_got, g_want)
        for name, buf in norms[0].named_buffers():
            torch.testing.assert_close(dict(norms[1].named_buffers())[name], buf, msg=name)

    @pytest.mark.parametrize("bilateral", [True, False])
    @pytest.mark.parametrize("global_consistency", [True, False])
    def test_h3_equals_reference(self, bilateral, global_consistency):
        from imatcher_core.matcher import fused, reference

        torch.manual_seed(11)
        d, m, n = 16, 9, 7
        cfg = IMatcherConfig(feature_dim=d, k=3, use_bilateral=bilateral, use_global_consistency=global_consistency)
        matcher = IMatcher(cfg).double()
        src, tgt = torch.randn(2, m, d, dtype=torch.float64), torch.randn(2, n, d, dtype=torch.float64)
        src_pairs, tgt_pairs = torch.randint(0, n, (2, m)), torch.randint(0, m, (2, n))
        v_hat = torch.randn(2, m + n, d, dtype=torch.float64) if global_consistency else None
        args = (matcher.pair_proj, matcher.matchability.mlp, src, tgt, src_pairs, tgt_pairs, v_hat, bilateral)
        torch.testing.assert_close(fused.matchability_logits(*args), reference.matchability_logits(*args))


class TestGeometryKernels:
    """The M x N geometry kernels equal the reference's plain differences."""

    def test_pairwise_distance_equals_reference_with_finite_gradients(self):
        from imatcher_core.matcher import fused, reference

        torch.manual_seed(5)
        a = torch.randn(2, 7, 3, dtype=torch.float64)
        a = torch.cat([a, a[:, :2]], dim=1).requires_grad_(True)  # coincident points
        dist = fused.pairwise_distance(a, a)
        torch.testing.assert_close(dist, reference.pairwise_distance(a), atol=1e-7, rtol=1e-7)
        dist.sum().backward()
        assert torch.isfinite(a.grad).all()
        with torch.no_grad():  # the in-place path
            torch.testing.assert_close(fused.pairwise_distance(a, a), torch.cdist(a, a), atol=1e-7, rtol=1e-7)

    def test_spatial_consistency_equals_reference(self):
        from imatcher_core.matcher import fused, reference

        assert spatial_consistency is fused.spatial_consistency
        g = torch.Generator().manual_seed(5)
        pts = torch.randint(0, 33, (2, 12, 3), generator=g).double() / 32  # exact distances (see _grid_pair)
        paired = torch.randint(0, 33, (2, 12, 3), generator=g).double() / 32
        mask = torch.ones(2, 12, dtype=torch.bool)
        mask[1, 8:] = False
        sigma = torch.tensor(3.0, dtype=torch.float64, requires_grad=True)
        got = spatial_consistency(pts, paired, mask, sigma)
        want = reference.spatial_compatibility(pts, paired, mask, sigma)
        torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
        (g_got,), (g_want,) = torch.autograd.grad(got.sum(), sigma), torch.autograd.grad(want.sum(), sigma)
        torch.testing.assert_close(g_got, g_want, rtol=1e-12, atol=1e-12)
        assert (want[~mask] == 0).all() and (want[mask] > 0).all()

    def test_bilateral_nearest_equals_reference_and_respects_masks(self):
        from imatcher_core.matcher import fused, reference

        torch.manual_seed(6)
        a, b = torch.randn(2, 9, 3), torch.randn(2, 11, 3)
        a_mask = torch.ones(2, 9, dtype=torch.bool)
        b_mask = torch.ones(2, 11, dtype=torch.bool)
        b_mask[1, 6:] = False
        a_mask[1, 5:] = False
        b[1, 6:] = a[1, :5].mean(0)  # padded targets sit where they would win if not masked
        a_to_b, b_to_a = fused.bilateral_nearest(a, b, a_mask, b_mask)
        ref_a, ref_b = reference.bilateral_nearest(a, b, a_mask, b_mask)
        assert torch.equal(a_to_b[a_mask], ref_a[a_mask]) and torch.equal(b_to_a[b_mask], ref_b[b_mask])
        assert (a_to_b[1, :5] < 6).all()


class TestDescribePair:
    """Both clouds described in one batch equal two separate calls (every statistic is per item)."""

    @pytest.mark.parametrize("grad", [True, False])
    @pytest.mark.parametrize("padded", [False, True])
    def test_same_sized_clouds_in_one_batch(self, grad, padded):
        torch.manual_seed(5)
        matcher = IMatcher(IMatcherConfig(feature_dim=16, k=4)).double()
        for norm in (matcher.local.norm1, matcher.local.norm2, matcher.local.norm3):
            norm.weight.data.normal_()
            norm.bias.data.normal_()
        src, tgt = torch.randn(2, 30, 16, dtype=torch.float64), torch.randn(2, 30, 16, dtype=torch.float64)
        src_mask, tgt_mask = torch.ones(2, 30, dtype=torch.bool), torch.ones(2, 30, dtype=torch.bool)
        if padded:
            tgt_mask[1, 21:] = False
        calls = []
        original = matcher.describe

        def counting(feats, mask):
            calls.append(feats.shape[0])
            return original(feats, mask)

        matcher.describe = counting
        with torch.set_grad_enabled(grad):
            src_desc, tgt_desc = matcher.describe_pair(src, tgt, src_mask, tgt_mask)
            assert calls == [4]  # one batched call
            torch.testing.assert_close(src_desc, original(src, src_mask))
            torch.testing.assert_close(tgt_desc, original(tgt, tgt_mask))
            _, uneven = matcher.describe_pair(src, tgt[:, :25], src_mask, tgt_mask[:, :25])
            assert calls == [4, 2, 2]  # different sizes: one call per cloud
            torch.testing.assert_close(uneven, original(tgt[:, :25], tgt_mask[:, :25]))
            big = torch.randn(2, 520, 16, dtype=torch.float64)
            matcher.describe_pair(big, big, torch.ones(2, 520, dtype=torch.bool), torch.ones(2, 520, dtype=torch.bool))
            assert calls == [4, 2, 2, 2, 2]  # 2080 points: one cloud at a time
        if grad:
            (src_desc.sum() + tgt_desc.square().sum()).backward()
            assert all(torch.isfinite(p.grad).all() for p in matcher.local.parameters())


class TestAssignment:
    """The dual-softmax assignment of :mod:`imatcher_core.assignment` equals its definition."""

    @pytest.mark.parametrize("padded", [False, True])
    def test_shared_normalisers_give_the_same_scores(self, padded):
        """``normalisers=masked_dual_softmax(...)`` (the fused path's sharing) changes no bit of log S."""
        from imatcher_core.assignment import masked_dual_softmax

        torch.manual_seed(8)
        s = torch.randn(2, 5, 6, dtype=torch.float64) * 3
        lt_x, lt_y = -torch.rand(2, 5, dtype=torch.float64), -torch.rand(2, 6, dtype=torch.float64)
        src_mask, tgt_mask = torch.ones(2, 5, dtype=torch.bool), torch.ones(2, 6, dtype=torch.bool)
        if padded:
            src_mask[0, 3:] = False
            tgt_mask[1, 4:] = False
        shared = masked_dual_softmax(s, src_mask, tgt_mask)
        assert shared.pair_mask is not None  # decided from what was passed, never by reading the masks
        plain = log_dual_softmax_assignment(s, lt_x, lt_y, src_mask, tgt_mask)
        assert torch.equal(log_dual_softmax_assignment(s, lt_x, lt_y, src_mask, tgt_mask, normalisers=shared), plain)
        assert (plain == MASKED_LOG_SCORE).any() == padded
        if not padded:  # no masks at all: no pair mask, the same bits
            unmasked = masked_dual_softmax(s, None, None)
            assert unmasked.pair_mask is None
            assert torch.equal(log_dual_softmax_assignment(s, lt_x, lt_y, None, None, normalisers=unmasked), plain)

    def test_log_dual_softmax_matches_the_definition(self):
        torch.manual_seed(7)
        s = torch.randn(2, 5, 6, dtype=torch.float64) * 3
        lt_x, lt_y = -torch.rand(2, 5, dtype=torch.float64), -torch.rand(2, 6, dtype=torch.float64)
        src_mask = torch.ones(2, 5, dtype=torch.bool)
        tgt_mask = torch.ones(2, 6, dtype=torch.bool)
        tgt_mask[1, 4:] = False
        out = log_dual_softmax_assignment(s, lt_x, lt_y, src_mask, tgt_mask)
        ref = s.log_softmax(2) + s.log_softmax(1) + lt_x[..., None] + lt_y[:, None]
        torch.testing.assert_close(out[0], ref[0])
        cropped = s[1:, :, :4]
        ref1 = cropped.log_softmax(2) + cropped.log_softmax(1) + lt_x[1:, :, None] + lt_y[1:, None, :4]
        torch.testing.assert_close(out[1, :, :4], ref1[0])
        assert (out[1, :, 4:] == MASKED_LOG_SCORE).all()

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def testdual_softmax_normalisers_equal_logsumexp(self, dtype, monkeypatch):
        """One shared exponential map gives both logsumexps, also where column sums underflow."""
        from imatcher_core.assignment import dual_softmax_normalisers

        torch.manual_seed(3)
        x = torch.randn(3, 40, 50, dtype=dtype) * 5
        x[1, :, 45:] = MASKED_LOG_SCORE  # padded columns and rows
        x[1, 30:, :] = MASKED_LOG_SCORE
        x[2, :5] += 500.0  # rows far above the rest: exp(m_i - t) underflows for the others
        x[2, 20:, 7] += 480.0  # ... and column 7's mass sits in such rows
        calls = []
        original = torch.Tensor.logsumexp
        monkeypatch.setattr(torch.Tensor, "logsumexp", lambda t, dim: calls.append(dim) or original(t, dim))
        row, col = dual_softmax_normalisers(x[:1])
        assert calls == [1]  # branch-free: the fallback runs on every call (no host read), selected per column
        torch.testing.assert_close(row, original(x[:1], 2))
        torch.testing.assert_close(col, original(x[:1], 1))
        row, col = dual_softmax_normalisers(x)
        assert calls == [1, 1]  # the padded / underflowing columns are recomputed
        torch.testing.assert_close(row, original(x, 2))
        torch.testing.assert_close(col, original(x, 1))
        if dtype == torch.float64:
            y = (torch.randn(2, 6, 7, dtype=dtype) * 4).requires_grad_()
            assert torch.autograd.gradcheck(dual_softmax_normalisers, (y,))


class TestReducedPrecisionAndEmptyBatches:
    """``.half()`` / ``.bfloat16()`` raise one clear error; a batch of 0 pairs gives an empty result."""

    @pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
    @pytest.mark.parametrize("implementation", ["fused", "reference"])
    def test_half_precision_module_names_the_dtype(self, dtype, implementation):
        m = IMatcher(IMatcherConfig(feature_dim=16, k=4, implementation=implementation)).to(dtype)
        src, tgt, fs, ft, _, _ = make_pair(b=1, m=10, n=12, d=16)
        with pytest.raises(ValueError, match=f"parameters are {dtype}.*float32 or float64.*autocast"):
            m(src.to(dtype), tgt.to(dtype), fs.to(dtype), ft.to(dtype))
        with pytest.raises(ValueError, match=f"parameters are {dtype}"):  # float32 inputs too
            m(src, tgt, fs, ft)

    def test_autocast_still_runs_in_float32(self):
        m = IMatcher(IMatcherConfig(feature_dim=16, k=4)).eval()
        src, tgt, fs, ft, _, _ = make_pair(b=1, m=10, n=12, d=16)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out = m(src, tgt, fs.bfloat16(), ft.bfloat16())
        assert out.scores.dtype == torch.float32 and torch.isfinite(out.log_scores).all()

    @pytest.mark.parametrize("implementation", ["fused", "reference"])
    @pytest.mark.parametrize("training", [True, False])
    def test_empty_batch_gives_empty_result(self, implementation, training):
        m = IMatcher(IMatcherConfig(feature_dim=16, k=4, implementation=implementation)).train(training)
        fs = torch.randn(0, 10, 16, requires_grad=True)
        gt = torch.eye(4).expand(0, 4, 4)
        out = m(torch.randn(0, 10, 3), torch.randn(0, 12, 3), fs, torch.randn(0, 12, 16), gt_transform=gt)
        want = {"scores": (0, 10, 12), "log_scores": (0, 10, 12), "src_matchability": (0, 10),
                "tgt_consistency": (0, 12), "pre_alignment": (0, 4, 4), "src_pairs": (0, 10),
                "src_descriptors": (0, 10, 16), "src_mask": (0, 10)}  # fmt: skip
        for name, shape in want.items():
            assert tuple(getattr(out, name).shape) == shape, name
        assert out.with_dustbin().shape == (0, 11, 13)
        (out.log_scores.sum() + out.src_matchability.sum()).backward()  # a loss over no pair backpropagates
        assert fs.grad is not None and fs.grad.shape == fs.shape
        assert all(p.grad is not None and not p.grad.any() for p in m.parameters())


class TestScoreScale:
    """S_hat is the paper's ``(h_i)^T h_j`` by default; ``score_scale="sqrt_d"`` (ours) divides by sqrt(d)."""

    def test_default_is_the_paper_and_unknown_is_rejected(self):
        from imatcher_core.matcher.config import SCORE_SCALES

        assert IMatcherConfig().score_scale == "none"
        assert SCORE_SCALES == ("none", "sqrt_d")
        for bad in ("sqrt", "1/sqrt(d)", 16.0, None):
            with pytest.raises(ValueError, match="score_scale"):
                IMatcherConfig(score_scale=bad)

    def test_presets_ablations_and_adapters_get_the_default(self):
        import imatcher_dcp
        import imatcher_rpmnet

        from imatcher_core.matcher import PRESETS
        from imatcher_core.plugin import matcher_config

        configs = [IMatcherConfig.preset(name) for name in PRESETS]
        configs += [IMatcherConfig.ablation(row) for row in ABLATIONS]
        configs += [p.matcher for adapter in (imatcher_dcp, imatcher_rpmnet) for p in adapter.PRESETS.values()]
        configs += [matcher_config(None, name, k=None, width=132) for name in ("3dmatch", "kitti", "mvp_rg")]
        assert configs and all(cfg.score_scale == "none" for cfg in configs)
        assert IMatcherConfig.preset("kitti", score_scale="sqrt_d").score_scale == "sqrt_d"

    def test_cli_flag_reaches_the_matcher_options(self):
        import argparse

        from imatcher_core.experiments.train.command import add_arguments, config_from_args
        from imatcher_core.experiments.train.config import matcher_options

        parser = argparse.ArgumentParser()
        add_arguments(parser)
        assert "score_scale" not in matcher_options(config_from_args(parser.parse_args(["--quick"])))
        cfg = config_from_args(parser.parse_args(["--quick", "--score-scale", "sqrt_d"]))
        assert matcher_options(cfg)["score_scale"] == "sqrt_d"
        with pytest.raises(SystemExit):
            parser.parse_args(["--score-scale", "16"])

    @pytest.mark.parametrize("implementation", ["reference", "fused"])
    @pytest.mark.parametrize("score_scale", ["none", "sqrt_d"])
    def test_initial_scores_are_the_inner_products(self, implementation, score_scale):
        d = 16
        cfg = IMatcherConfig(feature_dim=d, k=4, num_groups=4, implementation=implementation, score_scale=score_scale)
        torch.manual_seed(0)
        matcher = IMatcher(cfg).double().eval()
        src, tgt, fs, ft = _grid_pair(2, 20, 18, d, torch.float64, seed=9)
        out = matcher(src, tgt, fs, ft)
        inner = torch.einsum("bmd,bnd->bmn", out.src_descriptors, out.tgt_descriptors)
        want = inner / math.sqrt(d) if score_scale == "sqrt_d" else inner
        torch.testing.assert_close(out.initial_scores, want, rtol=1e-12, atol=1e-12)
        # the final S is the dual softmax of that S_hat, weighted by tau (Eq. (19))
        dual = torch.softmax(want, dim=2) * torch.softmax(want, dim=1)
        tau = out.src_matchability[:, :, None] * out.tgt_matchability[:, None, :]
        torch.testing.assert_close(out.scores, tau * dual, rtol=1e-9, atol=1e-12)

    @pytest.mark.parametrize("score_scale", ["none", "sqrt_d"])
    @pytest.mark.parametrize("training", [False, True], ids=["eval", "train"])
    @pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["f64", "f32"])
    def test_reference_equals_fused(self, score_scale, training, dtype):
        cfg = IMatcherConfig(feature_dim=16, k=5, num_groups=4, score_scale=score_scale)
        reference_matcher, fused_matcher = _randomised(cfg, dtype, seed=10)
        inputs = _grid_pair(2, 30, 26, 16, dtype, seed=11)
        src_mask, tgt_mask = torch.ones(2, 30, dtype=torch.bool), torch.ones(2, 26, dtype=torch.bool)
        src_mask[1, 21:] = False
        masks = (src_mask, tgt_mask)
        _assert_same(_run(fused_matcher, inputs, masks, training), _run(reference_matcher, inputs, masks, training),
                     _TOLERANCE[dtype])

    def test_the_two_settings_differ(self):
        torch.manual_seed(0)
        paper = IMatcher(IMatcherConfig(feature_dim=16, k=4, num_groups=4)).double().eval()
        ours = IMatcher(paper.config.replace(score_scale="sqrt_d")).double().eval()
        ours.load_state_dict(paper.state_dict())
        inputs = _grid_pair(1, 20, 18, 16, torch.float64, seed=12)
        a, b = paper(*inputs), ours(*inputs)
        torch.testing.assert_close(a.initial_scores, 4.0 * b.initial_scores, rtol=1e-12, atol=1e-12)
        assert (a.scores - b.scores).abs().max() > 1e-3

    def test_widely_spread_scores_have_finite_gradients_in_float32(self):
        """Unscaled S_hat spreads over more than float32's ~87 nats: the column normalisers' fallback stays finite."""
        logits = torch.tensor([[[100.0, -100.0, 3.0], [-100.0, -150.0, 2.0]]], requires_grad=True)
        masks = torch.ones(1, 2, dtype=torch.bool), torch.ones(1, 3, dtype=torch.bool)
        zeros = torch.zeros(1, 2), torch.zeros(1, 3)
        log_s = log_dual_softmax_assignment(logits, *zeros, *masks)
        (log_s * torch.linspace(0.5, 1.5, 6).view(1, 2, 3)).sum().backward()
        assert torch.isfinite(logits.grad).all()
        wide = logits.detach().double().requires_grad_(True)
        want = log_dual_softmax_assignment(wide, *(z.double() for z in zeros), *masks)
        (want * torch.linspace(0.5, 1.5, 6, dtype=torch.float64).view(1, 2, 3)).sum().backward()
        torch.testing.assert_close(log_s.double(), want, rtol=1e-6, atol=1e-4)
        torch.testing.assert_close(logits.grad.double(), wide.grad, rtol=1e-6, atol=1e-6)


class TestForwardChunked:
    """``IMatcher.forward_chunked``: slices of a batch processed as one batch (h2's BatchNorm pools them all)."""

    @staticmethod
    def _inputs(dtype=torch.float64):
        src, tgt, fs, ft = _grid_pair(5, 20, 18, 16, dtype, seed=13)
        src_mask, tgt_mask = torch.ones(5, 20, dtype=torch.bool), torch.ones(5, 18, dtype=torch.bool)
        src_mask[1, 14:] = False
        tgt_mask[3, 11:] = False
        gt = random_transform(5, dtype=dtype, generator=torch.Generator().manual_seed(14))
        return (src, tgt, fs, ft), (src_mask, tgt_mask), gt

    @staticmethod
    def _train(matcher, inputs, masks, gt, chunk_size):
        """Concatenated fields, gradients (inputs, parameters) and buffers after one training forward."""
        import copy

        matcher = copy.deepcopy(matcher).train()
        src, tgt, fs, ft = (t.clone().requires_grad_(True) for t in inputs)
        if chunk_size is None:
            outs = [matcher(src, tgt, fs, ft, src_mask=masks[0], tgt_mask=masks[1], gt_transform=gt)]
        else:
            outs = matcher.forward_chunked(src, tgt, fs, ft, src_mask=masks[0], tgt_mask=masks[1], gt_transform=gt,
                                           chunk_size=chunk_size)
        fields = ("log_scores", "src_matchability", "tgt_consistency", "pre_alignment", "src_pairs")
        values = {f: torch.cat([getattr(o, f) for o in outs]) for f in fields}
        log_s = values["log_scores"]
        weights = torch.linspace(0.5, 1.5, log_s.numel(), dtype=log_s.dtype).view_as(log_s)
        ((log_s.clamp_min(-50) * weights).sum() + values["src_matchability"].square().sum()).backward()
        values = {k: v.detach() for k, v in values.items()}
        values.update({f"grad/{n}": t.grad for n, t in zip(("src", "tgt", "fs", "ft"), (src, tgt, fs, ft))})
        values.update({f"grad/{n}": p.grad for n, p in matcher.named_parameters()})
        values.update({f"buffer/{n}": b.clone() for n, b in matcher.named_buffers()})
        return values

    @pytest.mark.parametrize("implementation", ["fused", "reference"])
    @pytest.mark.parametrize("with_gt", [True, False], ids=["gt-warp", "procrustes"])
    def test_training_equals_one_forward_of_the_batch(self, implementation, with_gt):
        cfg = IMatcherConfig(feature_dim=16, k=4, num_groups=4, implementation=implementation)
        matcher = _randomised(cfg, torch.float64, seed=15)[implementation == "fused"]
        inputs, masks, gt = self._inputs()
        gt = gt if with_gt else None
        want = self._train(matcher, inputs, masks, gt, None)
        assert int(want["buffer/compat.norms.0.num_batches_tracked"]) == 1
        for chunk in (1, 2, 3):
            _assert_same(self._train(matcher, inputs, masks, gt, chunk), want, 1e-10)

    def test_one_slice_is_bit_identical_to_forward(self):
        matcher = _randomised(IMatcherConfig(feature_dim=16, k=4, num_groups=4), torch.float64, seed=16)[1]
        inputs, masks, gt = self._inputs()
        want = self._train(matcher, inputs, masks, gt, None)
        got = self._train(matcher, inputs, masks, gt, 5)
        assert got.keys() == want.keys()
        assert all(torch.equal(got[k], want[k]) for k in want if want[k] is not None)

    def test_eval_slices_are_independent_forwards(self):
        matcher = _randomised(IMatcherConfig(feature_dim=16, k=4, num_groups=4), torch.float64, seed=17)[1].eval()
        inputs, masks, gt = self._inputs()
        with torch.no_grad():
            got = matcher.forward_chunked(*inputs, src_mask=masks[0], tgt_mask=masks[1], chunk_size=2,
                                          reduce=lambda result, sl: (result.scores, sl))
            assert [sl for _, sl in got] == [slice(0, 2), slice(2, 4), slice(4, 6)]
            for scores, sl in got:
                want = matcher(*(t[sl] for t in inputs), src_mask=masks[0][sl], tgt_mask=masks[1][sl]).scores
                assert torch.equal(scores, want)

    def test_without_global_consistency_and_bad_chunk_size(self):
        matcher = IMatcher(IMatcherConfig.ablation("c", feature_dim=16, k=4, num_groups=4)).double().train()
        assert not matcher.batch_statistics
        inputs, masks, _ = self._inputs()
        outs = matcher.forward_chunked(*inputs, src_mask=masks[0], tgt_mask=masks[1], chunk_size=2)
        assert [o.scores.shape[0] for o in outs] == [2, 2, 1]
        assert IMatcher(IMatcherConfig(feature_dim=16, k=4, num_groups=4)).train().batch_statistics
        for bad in (0, -1, 1.5, True, None):
            with pytest.raises(ValueError, match="chunk_size"):
                matcher.forward_chunked(*inputs, chunk_size=bad)


class TestStepsInterface:
    """The fused and the reference path: one set of steps under one set of names, chosen at construction."""

    def test_both_paths_implement_every_step_with_one_signature(self):
        import inspect

        from imatcher_core.matcher.steps import FusedSteps, MatcherSteps, ReferenceSteps

        steps = [name for name, _ in inspect.getmembers(MatcherSteps, inspect.isfunction) if not name.startswith("_")]
        assert len(steps) == 10
        for name in steps:
            want = inspect.signature(getattr(MatcherSteps, name))
            assert inspect.signature(getattr(FusedSteps, name)) == want, name
            assert inspect.signature(getattr(ReferenceSteps, name)) == want, name

    def test_the_kernels_share_the_step_names(self):
        from imatcher_core.matcher import fused, reference

        for name in ("local_consistency", "initial_scores", "guided_procrustes", "bilateral_nearest", "top1_pairs",
                     "gather_rows", "spatial_compatibility", "encode_compatibility", "matchability_logits",
                     "final_log_scores"):  # fmt: skip
            assert callable(getattr(fused, name)) and callable(getattr(reference, name)), name
        # the names from before, kept
        assert fused.mutual_nearest is fused.bilateral_nearest and fused.h2_encode is fused.encode_compatibility
        assert spatial_consistency is fused.spatial_compatibility
        assert reference.fosc_alpha is reference.spatial_compatibility
        assert reference.h2 is reference.encode_compatibility
        assert reference.batch_gather is reference.gather_rows

    @pytest.mark.parametrize("implementation", ["fused", "reference"])
    def test_the_path_is_chosen_at_construction(self, implementation):
        matcher = IMatcher(IMatcherConfig(feature_dim=16, k=4, num_groups=4, implementation=implementation))
        assert matcher.steps.name == implementation and matcher.is_fused == (implementation == "fused")
        assert copy.deepcopy(matcher).steps.name == implementation

    def test_moved_edgeconv_names_keep_their_import_path(self):
        from imatcher_core.matcher import edgeconv, fused, streaming

        assert edgeconv.forward_streaming is streaming.forward_streaming
        assert edgeconv.STREAM_COLUMNS == streaming.STREAM_COLUMNS
        assert edgeconv.local_consistency is fused.local_consistency
        with pytest.raises(AttributeError, match="no_such_name"):
            edgeconv.no_such_name  # noqa: B018
