"""imatcher_rpmnet on the real learning3d RPMNet (tiny sizes), and on yewzijian/RPMNet when checked out."""

from __future__ import annotations

import argparse
import copy
import importlib
import sys

import imatcher_rpmnet
import learning3d.models.rpmnet as l3d_rpmnet
import pytest
import torch
from learning3d.models import PPFNet, RPMNet
from torch import nn

from imatcher_core.geometry import apply_transform, random_transform
from imatcher_core.plugin.patching import adapter_state_dict, allow_untrained
from imatcher_core.plugin.testing import checkout_or_skip

TOL = 1e-6
M = 48


def _model(seed: int = 0) -> RPMNet:
    torch.manual_seed(seed)
    return RPMNet(feature_model=PPFNet(emb_dims=32, radius=0.5, num_neighbors=8))


def _ellipsoid(batch: int, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    axes = torch.tensor([0.5, 0.3, 0.15])
    d = torch.randn(batch, M, 3, generator=gen)
    d = d / d.norm(dim=-1, keepdim=True)
    pts = d * axes
    normals = pts / axes**2
    return pts, normals / normals.norm(dim=-1, keepdim=True)


def _pair(batch: int = 2, seed: int = 1, max_angle: float = 0.5):
    """Source (B, M, 6) with normals, template = GT-moved source, permuted; GT source -> template."""
    gen = torch.Generator().manual_seed(seed)
    pts, normals = _ellipsoid(batch, gen)
    gt = random_transform(batch, max_angle=max_angle, max_translation=0.2, generator=gen)
    perm = torch.randperm(M, generator=gen)
    tgt = apply_transform(gt, pts)[:, perm]
    tgt_n = (normals @ gt[:, :3, :3].transpose(1, 2))[:, perm]
    return torch.cat([pts, normals], -1), torch.cat([tgt, tgt_n], -1), gt


def _run(net, src, tgt, iters):
    with torch.no_grad():
        return net(tgt, src, max_iterations=iters)  # learning3d: forward(template, source, max_iterations)


def _err(out: dict, ref: dict) -> float:
    errs = []
    for k, v in ref.items():
        a, b = (out[k], v) if isinstance(v, list) else ([out[k]], [v])
        errs += [float((torch.as_tensor(x) - torch.as_tensor(y)).abs().max()) for x, y in zip(a, b)]
    return max(errs)


# ----------------------------------------------------------------------------------------------
# Parity and reversibility


def test_native_sinkhorn_matches_unpatched():
    net = _model().eval()
    src, tgt, _ = _pair()
    ref1, ref3 = _run(net, src, tgt, 1), _run(net, src, tgt, 3)
    imatcher_rpmnet.patch(net, matcher="sinkhorn")  # default solver: weighted_procrustes
    out1 = _run(net, src, tgt, 1)
    assert set(out1) == set(ref1) and _err(out1, ref1) < TOL
    # Later iterations see the source moved by a transform that differs by float round-off, which an
    # untrained network amplifies: still equal to float precision, not to 1e-6.
    assert _err(_run(net, src, tgt, 3), ref3) < 1e-4
    imatcher_rpmnet.patch(net, matcher="sinkhorn", solver="native")  # RPMNet's own compute_rigid_transform
    assert _err(_run(net, src, tgt, 3), ref3) < TOL


def test_unpatch_is_bitwise_identity_and_nothing_global():
    net, other = _model(), _model()
    net.eval(), other.eval()
    src, tgt, _ = _pair()
    global_sinkhorn, global_solve = l3d_rpmnet.sinkhorn, l3d_rpmnet.compute_rigid_transform
    before = _run(net, src, tgt, 2)
    keys, cls = list(net.state_dict()), type(net)
    for kw in ({"matcher": "imatcher", "k": 4, "feature_dim": 32}, {"matcher": "sinkhorn"}):
        imatcher_rpmnet.patch(net, **kw)
        assert type(other) is cls and not imatcher_rpmnet.is_patched(other)
        assert l3d_rpmnet.sinkhorn is global_sinkhorn and l3d_rpmnet.compute_rigid_transform is global_solve
        _run(net, src, tgt, 2)
        imatcher_rpmnet.unpatch(net)
        assert type(net) is cls and not hasattr(net, "imatcher") and list(net.state_dict()) == keys
        assert _err(_run(net, src, tgt, 2), before) == 0.0
    with imatcher_rpmnet.patched(net, matcher="sinkhorn"):
        assert imatcher_rpmnet.is_patched(net)
    assert not imatcher_rpmnet.is_patched(net)


def test_outputs_keep_rpmnet_contract_and_losses_work():
    for matcher in ("sinkhorn", "imatcher"):
        net = _model().train()
        imatcher_rpmnet.patch(net, matcher=matcher, k=4, feature_dim=32)
        src, tgt, gt = _pair()
        imatcher_rpmnet.set_ground_truth(net, gt)
        out = net(tgt, src, max_iterations=2)
        assert len(out["transforms"]) == 2 and out["transforms"][0].shape == (2, 3, 4)
        for perm in out["perm_matrices"]:
            assert perm.shape == (2, M, M)
            assert (perm.sum(1) <= 1 + 1e-5).all() and (perm.sum(2) <= 1 + 1e-5).all()
        # RPMNet's own loss: L1 on the moved source + 0.01 x inlier loss, iterations weighted 0.5^(n-i-1).
        moved_gt = apply_transform(gt, src[..., :3])
        loss = sum(
            0.5 ** (1 - i) * ((apply_transform(t, src[..., :3]) - moved_gt).abs().mean()
                              + 0.01 * ((1 - p.sum(1)).mean() + (1 - p.sum(2)).mean()))
            for i, (t, p) in enumerate(zip(out["transforms"], out["perm_matrices"]))
        )
        loss.backward()
        grads = [p.grad for p in net.parameters() if p.grad is not None]
        assert grads and all(torch.isfinite(g).all() for g in grads)


def test_records_follow_the_transformed_source():
    net = _model().eval()
    imatcher_rpmnet.patch(net, matcher="imatcher", k=4, feature_dim=32)
    src, tgt, gt = _pair()
    out = _run(net, src, tgt, 3)
    records = imatcher_rpmnet.last_matches(net)
    assert len(records) == 3 and imatcher_rpmnet.last_match(net) is records[-1]
    assert torch.equal(records[0].src_xyz, src[..., :3])
    for i in (1, 2):
        prev = out["transforms"][i - 1]
        assert torch.allclose(records[i].src_xyz, apply_transform(prev, src[..., :3]), atol=1e-6)
        assert torch.allclose(apply_transform(records[i].src_to_input, records[i].src_xyz), src[..., :3], atol=1e-5)
        # the step's GT maps what it saw onto the template
        assert torch.allclose(apply_transform(records[i].ground_truth(gt), records[i].src_xyz),
                              apply_transform(gt, src[..., :3]), atol=1e-5)
    assert records[-1].log_scores_with_dustbin.shape == (2, M + 1, M + 1)
    for mode in ("all", "last"):
        assert torch.isfinite(imatcher_rpmnet.gap_loss(net, gt, threshold=0.05, iterations=mode))
    assert imatcher_rpmnet.estimate(net, src[..., :3], tgt[..., :3], src_normals=src[..., 3:],
                                    tgt_normals=tgt[..., 3:]).shape == (2, 4, 4)
    assert len(imatcher_rpmnet.last_matches(net)) == imatcher_rpmnet.PRESETS["tudl"].eval_iterations


def test_binarized_evaluation_runs():
    net = _model().eval()
    imatcher_rpmnet.patch(net, matcher="sinkhorn", binarize=True)
    src, tgt, _ = _pair()
    out = _run(net, src, tgt, 2)
    assert torch.isfinite(out["est_T"]).all()


def _solve_from_last_perm(net, src, tgt, estimator):
    """The pose the last iteration's assignment gives under ``estimator`` (recomputed here)."""
    from imatcher_core.geometry import weighted_procrustes
    from imatcher_core.pose import mutual_top1_procrustes

    out = _run(net, src, tgt, 1)
    perm = out["perm_matrices"][-1]
    if estimator == "mutual_top1":
        return mutual_top1_procrustes(perm, src[..., :3], tgt[..., :3])[0], out["est_T"]
    weighted = perm @ tgt[..., :3] / (perm.sum(2, keepdim=True) + 1e-5)
    return weighted_procrustes(src[..., :3], weighted, perm.sum(2)), out["est_T"]


@pytest.mark.parametrize(("matcher", "estimator", "expected"), [
    ("imatcher", "default", "mutual_top1"), ("sinkhorn", "default", "native"),
    ("imatcher", "native", "native"), ("sinkhorn", "mutual_top1", "mutual_top1"),
])
def test_eval_estimator_defaults_per_matcher_and_switch(matcher, estimator, expected):
    net = _model().eval()
    kwargs = {"k": 4, "feature_dim": 16} if matcher == "imatcher" else {}
    imatcher_rpmnet.patch(net, matcher=matcher, estimator=estimator, **kwargs)
    assert net.imatcher.estimator == expected
    src, tgt, _ = _pair()
    want, got = _solve_from_last_perm(net, src, tgt, expected)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    other = "native" if expected == "mutual_top1" else "mutual_top1"
    want_other, _ = _solve_from_last_perm(net, src, tgt, other)
    assert (want_other - want).abs().max() > 1e-4  # the two estimators differ here: the test can fail


def test_estimator_options_validated_and_legacy_binarize():
    net = _model()
    with pytest.raises(ValueError, match="estimator"):
        imatcher_rpmnet.patch(net, matcher="sinkhorn", estimator="soft")
    with pytest.raises(ValueError, match="contradicts"):
        imatcher_rpmnet.patch(net, matcher="sinkhorn", estimator="native", binarize=True)
    imatcher_rpmnet.patch(net, matcher="sinkhorn", binarize=True)
    assert net.imatcher.estimator == "mutual_top1"
    layer = net.imatcher
    imatcher_rpmnet.patch(net, matcher="sinkhorn", estimator="mutual_top1")  # same options: no-op
    assert net.imatcher is layer


# ----------------------------------------------------------------------------------------------
# Modules and checkpoints


def test_state_dict_modes_and_checkpoints():
    src, tgt, _ = _pair()
    original = _model(seed=3).eval()
    upstream_ckpt = copy.deepcopy(original.state_dict())
    a = copy.deepcopy(original)
    imatcher_rpmnet.patch(a, matcher="imatcher", k=4, feature_dim=32)
    assert any(k.startswith("imatcher.imatcher.") for k in a.state_dict())
    adapter = copy.deepcopy(adapter_state_dict(a))
    a.load_state_dict(upstream_ckpt)
    assert all(torch.equal(adapter_state_dict(a)[k], v) for k, v in adapter.items())
    b = _model(seed=4).eval()
    imatcher_rpmnet.patch(b, matcher="imatcher", k=4, feature_dim=32)
    b.load_state_dict(a.state_dict())
    allow_untrained(a)  # a's iMatcher is at its initialisation (upstream weights only): evaluated on purpose
    assert torch.equal(_run(a, src, tgt, 2)["est_T"], _run(b, src, tgt, 2)["est_T"])
    b.train()
    assert b.imatcher.training and b.imatcher.imatcher.training
    assert b.imatcher.imatcher.config.input_dim == 32 and b.imatcher.imatcher.config.feature_dim == 32


def test_shared_backbone_same_inputs_only_matcher_differs():
    base = _model().eval()
    src, tgt, _ = _pair()
    variants = {m: copy.deepcopy(base) for m in ("sinkhorn", "imatcher")}
    seen = {}
    for matcher, net in variants.items():
        imatcher_rpmnet.patch(net, matcher=matcher, k=4, feature_dim=32)
        def hook(mod, args, out, m=matcher):
            seen.setdefault(m, (args, out))  # the first call: the source features

        net.feat_extractor.register_forward_hook(hook)
        _run(net, src, tgt, 1)
        sd = net.state_dict()
        assert all(torch.equal(sd[k], v) for k, v in base.state_dict().items())
        assert all(k.startswith("imatcher.") for k in set(sd) - set(base.state_dict()))
    (args_s, out_s), (args_i, out_i) = seen["sinkhorn"], seen["imatcher"]
    assert all(torch.equal(x, y) for x, y in zip(args_s, args_i)) and torch.equal(out_s, out_i)


def test_unsupported_and_presets():
    with pytest.raises(TypeError, match="Supported"):
        imatcher_rpmnet.patch(nn.Linear(3, 3))
    with pytest.raises(ValueError, match="valid matchers"):
        imatcher_rpmnet.patch(_model(), matcher="softmax")
    with pytest.raises(ValueError, match="valid solvers"):
        imatcher_rpmnet.patch(_model(), matcher="sinkhorn", solver="svd")
    p = imatcher_rpmnet.PRESETS["tudl"]
    assert (p.matcher.feature_dim, p.matcher.k, p.batch_size, p.epochs, p.lr) == (96, 12, 16, 30, 1e-4)
    assert (p.train_iterations, p.eval_iterations) == (2, 5)
    a, b = imatcher_rpmnet.build_model(emb_dims=32), imatcher_rpmnet.build_model(emb_dims=32)
    assert a.feat_extractor is not b.feat_extractor and imatcher_rpmnet.detect(a) == "learning3d"


# ----------------------------------------------------------------------------------------------
# Training with the gap loss


@pytest.mark.parametrize("matcher", ["sinkhorn", "imatcher"])
def test_gap_loss_training_lowers_loss_and_raises_inlier_ratio(matcher):
    net = _model(seed=0).train()
    imatcher_rpmnet.patch(net, matcher=matcher, k=8, feature_dim=32)
    src, tgt, gt = _pair(batch=2, seed=7, max_angle=1.0)
    threshold = 0.03
    optim = torch.optim.Adam(net.parameters(), lr=3e-3)
    losses, ratios = [], []
    for _ in range(15):
        imatcher_rpmnet.set_ground_truth(net, gt)
        net(tgt, src, max_iterations=1)
        loss = imatcher_rpmnet.gap_loss(net, gt, threshold=threshold)
        losses.append(float(loss.detach()))
        optim.zero_grad()
        loss.backward()
        optim.step()
        ratios.append(float(imatcher_rpmnet.inlier_ratio(net, gt, threshold).mean()))  # of the pass before the step
    assert sum(losses[-3:]) / 3 < 0.8 * sum(losses[:3]) / 3
    assert sum(ratios[-3:]) / 3 > sum(ratios[:3]) / 3 + 0.1


# ----------------------------------------------------------------------------------------------
# yewzijian/RPMNet (runs when IMATCHER_RPMNET_SRC names a checkout)


@pytest.mark.upstream
def test_original_rpmnet():
    path = str(checkout_or_skip(imatcher_rpmnet.upstream.CHECKOUT) / "src")
    if path not in sys.path:
        sys.path.insert(0, path)
    rpmnet = importlib.import_module("models.rpmnet")
    args = argparse.Namespace(no_slack=False, num_sk_iter=5, features=["ppf", "dxyz", "xyz"], feat_dim=32,
                              radius=0.5, num_neighbors=8)
    torch.manual_seed(0)
    net = rpmnet.get_model(args).eval()
    assert imatcher_rpmnet.detect(net) == "yewzijian"
    src, tgt, gt = _pair()
    data = {"points_src": src, "points_ref": tgt}
    with torch.no_grad():
        ref_t, ref_e = net(data, 3)
        imatcher_rpmnet.patch(net, matcher="sinkhorn", solver="native")
        out_t, out_e = net(data, 3)
        assert max(float((a - b).abs().max()) for a, b in zip(out_t, ref_t)) < TOL
        assert set(out_e) == set(ref_e)
        imatcher_rpmnet.patch(net, matcher="sinkhorn")
        out_t, _ = net(data, 1)
        assert float((out_t[0] - ref_t[0]).abs().max()) < TOL
        imatcher_rpmnet.patch(net, matcher="imatcher", k=4)
        assert imatcher_rpmnet.estimate(net, src[..., :3], tgt[..., :3], src_normals=src[..., 3:],
                                        tgt_normals=tgt[..., 3:], max_iterations=2).shape == (2, 4, 4)
        assert torch.isfinite(imatcher_rpmnet.gap_loss(net, gt, threshold=0.05))
        imatcher_rpmnet.unpatch(net)
        after_t, _ = net(data, 3)
    assert all(torch.equal(a, b) for a, b in zip(after_t, ref_t))


def test_estimate_explains_the_neighbourhood_size_limit():
    net = imatcher_rpmnet.build_model(num_neighbors=16)
    with pytest.raises(ValueError, match="at least 16 points"):
        imatcher_rpmnet.estimate(net, torch.randn(1, 10, 3), torch.randn(1, 40, 3))


@pytest.mark.cuda
@pytest.mark.parametrize("matcher", ["sinkhorn", "imatcher"])
def test_patched_on_device_equals_cpu(device, matcher):
    """A patched RPMNet moved to the device: two iterations, gap-loss backward, the CPU's values and gradients."""
    from imatcher_core.plugin.testing import assert_grads_close, cpu_grads, to_device

    cpu_net = _model(seed=0).train()
    imatcher_rpmnet.patch(cpu_net, matcher=matcher, k=4, feature_dim=32)
    dev_net = copy.deepcopy(cpu_net).to(device)
    src, tgt, gt = _pair(batch=2, seed=5)
    results = []
    for net, where in ((cpu_net, "cpu"), (dev_net, device)):
        s, t, g = to_device((src, tgt, gt), where)
        imatcher_rpmnet.set_ground_truth(net, g)
        out = net(t, s, max_iterations=2)
        loss = imatcher_rpmnet.gap_loss(net, g, threshold=0.05)
        loss.backward()
        results.append((to_device([out["est_T"], *out["perm_matrices"]], "cpu"), loss.cpu(), cpu_grads(net)))
    (want, want_loss, want_grads), (got, got_loss, got_grads) = results
    assert got_loss.isfinite()
    torch.testing.assert_close(got_loss, want_loss, rtol=1e-4, atol=1e-5)
    for a, b in zip(got, want):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)
    assert_grads_close(got_grads, want_grads, 1e-3)
