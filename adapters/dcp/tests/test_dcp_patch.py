"""imatcher_dcp on the real learning3d DCP (tiny sizes), and on the original repositories when checked out."""

from __future__ import annotations

import argparse
import contextlib
import copy
import dataclasses
import importlib
import sys

import imatcher_dcp
import pytest
import torch
from imatcher_dcp.upstream import DIFFUSIONREG_CHECKOUT, WANGYUEFT_CHECKOUT
from learning3d.models import DCP, DGCNN
from torch import nn

from imatcher_core.geometry import apply_transform, random_transform
from imatcher_core.plugin import MatcherWeightsNotLoadedError, allow_untrained
from imatcher_core.plugin.patching import adapter_state_dict
from imatcher_core.plugin.testing import checkout_or_skip

TOL = 1e-6
M = 64


def _model(seed: int = 0, **kwargs) -> DCP:
    torch.manual_seed(seed)
    return DCP(feature_model=DGCNN(emb_dims=32), **kwargs)


def _pair(batch: int = 2, seed: int = 1, max_angle: float = 0.5):
    gen = torch.Generator().manual_seed(seed)
    src = torch.rand(batch, M, 3, generator=gen) - 0.5
    gt = random_transform(batch, max_angle=max_angle, max_translation=0.2, generator=gen)
    perm = torch.randperm(M, generator=gen)
    tgt = apply_transform(gt, src)[:, perm]
    return src, tgt, gt


def _outputs(net: nn.Module, src: torch.Tensor, tgt: torch.Tensor) -> dict[str, torch.Tensor]:
    with torch.no_grad():
        return net(tgt, src)  # learning3d: forward(template, source)


def _max_err(a: dict, b: dict) -> float:
    return max(float((a[k] - b[k]).abs().max()) for k in a)


# ----------------------------------------------------------------------------------------------
# Parity and reversibility


@pytest.mark.parametrize("mode", ["eval", "train"])
def test_softmax_matches_unpatched(mode):
    net = _model()
    getattr(net, mode)()
    src, tgt, _ = _pair()
    patched = copy.deepcopy(net)  # train mode updates BatchNorm statistics: compare from one state
    ref = _outputs(net, src, tgt)
    imatcher_dcp.patch(patched, matcher="softmax")
    out = _outputs(patched, src, tgt)
    assert set(out) == set(ref)
    assert _max_err(out, ref) < TOL


def test_unpatch_is_bitwise_identity():
    net = _model().eval()
    src, tgt, _ = _pair()
    head_class, net_class = type(net.head), type(net)
    before = _outputs(net, src, tgt)
    keys = list(net.state_dict())
    for matcher in ("imatcher", "sinkhorn", "softmax"):
        imatcher_dcp.patch(net, matcher=matcher, k=4, feature_dim=32)
        assert imatcher_dcp.is_patched(net)
        _outputs(net, src, tgt)
        imatcher_dcp.unpatch(net)
        assert not imatcher_dcp.is_patched(net)
        assert type(net.head) is head_class and type(net) is net_class
        assert not hasattr(net.head, "imatcher")
        assert list(net.state_dict()) == keys
        after = _outputs(net, src, tgt)
        assert all(torch.equal(after[k], before[k]) for k in before)


def test_patched_context_manager():
    net = _model().eval()
    src, tgt, _ = _pair()
    before = _outputs(net, src, tgt)
    with imatcher_dcp.patched(net, matcher="sinkhorn") as same:
        assert same is net and imatcher_dcp.is_patched(net)
        assert imatcher_dcp.last_match is not None
        _outputs(net, src, tgt)
        assert imatcher_dcp.last_match(net).matcher == "sinkhorn"
    assert not imatcher_dcp.is_patched(net)
    assert all(torch.equal(_outputs(net, src, tgt)[k], before[k]) for k in before)


def test_patch_is_per_instance_and_idempotent():
    a, b = _model(), _model()
    imatcher_dcp.patch(a, matcher="imatcher", k=4, feature_dim=32)
    assert type(b.head).__name__ == "SVDHead" and not imatcher_dcp.is_patched(b)
    assert type(a.head) is not type(b.head)
    layer = a.head.imatcher
    imatcher_dcp.patch(a, matcher="imatcher", k=4, feature_dim=32)  # same options: nothing changes
    assert a.head.imatcher is layer
    imatcher_dcp.patch(a, matcher="sinkhorn")  # other options: replaced
    assert a.head.imatcher.matcher == "sinkhorn" and a.head.imatcher.imatcher is None


def test_sinkhorn_and_imatcher_outputs_keep_the_contract():
    net = _model().eval()
    src, tgt, _ = _pair()
    for matcher in ("sinkhorn", "imatcher"):
        imatcher_dcp.patch(net, matcher=matcher, k=4, feature_dim=32)
        out = _outputs(net, src, tgt)
        assert out["est_R"].shape == (2, 3, 3) and out["est_t"].shape == (2, 3) and out["est_T"].shape == (2, 4, 4)
        det = torch.linalg.det(out["est_R"])
        assert torch.allclose(det, torch.ones_like(det), atol=1e-5)
        rec = imatcher_dcp.last_match(net)
        assert rec.log_scores_with_dustbin.shape == (2, M + 1, M + 1)
        assert torch.equal(rec.src_xyz, src) and torch.equal(rec.tgt_xyz, tgt)
        assert torch.equal(rec.src_to_input, torch.eye(4).expand(2, 4, 4))
        assert rec.src_mask.all() and rec.tgt_mask.all()
        est = imatcher_dcp.estimate(net, src, tgt)
        assert torch.equal(est, out["est_T"])


def test_cycle_records_both_directions():
    net = _model(cycle=True).eval()
    src, tgt, gt = _pair()
    imatcher_dcp.patch(net, matcher="sinkhorn")
    _outputs(net, src, tgt)
    ab, ba = imatcher_dcp.last_matches(net)
    assert not ab.reversed and ba.reversed and torch.equal(ba.src_xyz, tgt)
    assert torch.isfinite(imatcher_dcp.gap_loss(net, gt, threshold=0.05))


# ----------------------------------------------------------------------------------------------
# Modules, devices, checkpoints


def test_registered_submodule_state_dict_and_modes():
    net = _model()
    imatcher_dcp.patch(net, matcher="imatcher", k=4, feature_dim=32)
    names = [n for n, _ in net.named_parameters()]
    assert any(n.startswith("head.imatcher.imatcher.") for n in names)
    assert set(adapter_state_dict(net)) == {k for k in net.state_dict() if k.startswith("head.imatcher.")}
    net.eval()
    assert not net.head.imatcher.training and not net.head.imatcher.imatcher.training
    net.double()
    assert next(net.head.imatcher.parameters()).dtype == torch.float64
    optim = torch.optim.Adam(net.parameters())
    ids = {id(p) for g in optim.param_groups for p in g["params"]}
    assert all(id(p) in ids for p in net.head.imatcher.parameters())


def test_checkpoints_round_trip():
    src, tgt, _ = _pair()
    original = _model(seed=3).eval()
    upstream_ckpt = copy.deepcopy(original.state_dict())
    assert "head.reflect" in upstream_ckpt

    a = copy.deepcopy(original)
    imatcher_dcp.patch(a, matcher="imatcher", k=4, feature_dim=32)
    adapter_before = copy.deepcopy(adapter_state_dict(a))
    a.load_state_dict(upstream_ckpt)  # an original checkpoint into a patched model, strict
    assert all(torch.equal(adapter_state_dict(a)[k], v) for k, v in adapter_before.items())

    b = _model(seed=5).eval()
    imatcher_dcp.patch(b, matcher="imatcher", k=4, feature_dim=32)
    b.load_state_dict(a.state_dict())  # a patched checkpoint into a freshly patched model
    with pytest.raises(MatcherWeightsNotLoadedError, match=r"imatcher_dcp: .*test_dcp_patch.py:\d+ had none of its"):
        _outputs(a, src, tgt)  # a's iMatcher is still at its initialisation: no silent evaluation
    allow_untrained(a)
    assert torch.equal(_outputs(a, src, tgt)["est_T"], _outputs(b, src, tgt)["est_T"])  # b: loaded


def test_shared_backbone_same_inputs_only_matcher_differs():
    base = _model().eval()
    src, tgt, _ = _pair()
    seen = {}
    variants = {m: copy.deepcopy(base) for m in ("sinkhorn", "imatcher")}
    for matcher, net in variants.items():
        imatcher_dcp.patch(net, matcher=matcher, k=4, feature_dim=32)
        net.head.register_forward_pre_hook(lambda mod, args, m=matcher: seen.__setitem__(m, args))
        _outputs(net, src, tgt)
    backbone = {k: v for k, v in base.state_dict().items()}
    for net in variants.values():
        sd = net.state_dict()
        assert all(torch.equal(sd[k], v) for k, v in backbone.items())
        extra = set(sd) - set(backbone)
        assert all(k.startswith("head.imatcher.") for k in extra)
    for x, y in zip(seen["sinkhorn"], seen["imatcher"]):
        assert torch.equal(x, y)


def test_unsupported_models_raise_type_error():
    with pytest.raises(TypeError, match="Supported"):
        imatcher_dcp.patch(nn.Linear(3, 3))

    class NotDCP(nn.Module):
        def __init__(self):
            super().__init__()
            self.emb_nn, self.pointer, self.head = nn.Identity(), nn.Identity(), nn.Linear(2, 2)

    with pytest.raises(TypeError, match="SVDHead"):
        imatcher_dcp.patch(NotDCP())
    with pytest.raises(ValueError, match="valid matchers"):
        imatcher_dcp.patch(_model(), matcher="bogus")
    with pytest.raises(TypeError, match="unknown iMatcher option"):
        imatcher_dcp.patch(_model(), matcher="imatcher", kk=3)
    with pytest.raises(ValueError, match="not patched"):
        imatcher_dcp.last_match(_model())


def test_build_model_and_presets():
    preset = imatcher_dcp.PRESETS["tudl"]
    assert (preset.matcher.feature_dim, preset.matcher.k, preset.batch_size, preset.epochs, preset.lr) == (
        256, 12, 16, 20, 1e-4)
    with pytest.raises(dataclasses.FrozenInstanceError):
        preset.epochs = 3  # type: ignore[misc]
    a, b = imatcher_dcp.build_model(emb_dims=32), imatcher_dcp.build_model(emb_dims=32)
    assert a.emb_nn is not b.emb_nn and a.emb_nn.emb_dims == 32
    assert imatcher_dcp.detect(a) == "learning3d"
    with pytest.raises(TypeError):
        imatcher_dcp.build_model(nope=1)


# ----------------------------------------------------------------------------------------------
# Training with the gap loss


@pytest.mark.parametrize("matcher", ["sinkhorn", "imatcher"])
def test_gap_loss_training_lowers_loss_and_raises_inlier_ratio(matcher):
    net = _model(seed=0).train()
    imatcher_dcp.patch(net, matcher=matcher, k=8, feature_dim=32)
    src, tgt, gt = _pair(batch=2, seed=7, max_angle=3.14)  # large rotations: poor matches at first
    threshold = 0.02
    optim = torch.optim.Adam(net.parameters(), lr=3e-3)
    losses, ratios = [], []
    for _ in range(15):
        imatcher_dcp.set_ground_truth(net, gt)
        net(tgt, src)
        loss = imatcher_dcp.gap_loss(net, gt, threshold=threshold)
        ratios.append(float(imatcher_dcp.inlier_ratio(net, gt, threshold).mean()))
        optim.zero_grad()
        loss.backward()
        optim.step()
        losses.append(float(loss.detach()))
    assert all(torch.isfinite(torch.tensor(losses)))
    assert sum(losses[-3:]) / 3 < 0.8 * sum(losses[:3]) / 3
    assert sum(ratios[-3:]) / 3 > sum(ratios[:3]) / 3 + 0.1


# ----------------------------------------------------------------------------------------------
# The original repositories (run when an environment variable names a checkout)


def _import_from(spec, module: str, subdir: str = ""):
    path = str(checkout_or_skip(spec) / subdir)
    if path not in sys.path:
        sys.path.insert(0, path)
    return importlib.import_module(module)


def _dcp_args(**kw) -> argparse.Namespace:
    base = dict(emb_dims=32, cycle=False, emb_nn="pointnet", pointer="transformer", head="svd", n_blocks=1,
                dropout=0.0, ff_dims=64, n_heads=4)
    return argparse.Namespace(**{**base, **kw})


@pytest.mark.upstream
def test_wangyueft_dcp():
    model = _import_from(WANGYUEFT_CHECKOUT, "model")
    torch.manual_seed(0)
    net = model.DCP(_dcp_args()).eval()  # PointNet embedding: its DGCNN hard-codes cuda
    assert imatcher_dcp.detect(net) == "wangyueft"
    src, tgt, _ = _pair()
    with torch.no_grad():
        ref = net(src.transpose(1, 2), tgt.transpose(1, 2))
        imatcher_dcp.patch(net, matcher="softmax")
        out = net(src.transpose(1, 2), tgt.transpose(1, 2))
        assert max(float((a - b).abs().max()) for a, b in zip(out, ref)) < TOL
        imatcher_dcp.patch(net, matcher="imatcher", k=4, feature_dim=32)
        est = imatcher_dcp.estimate(net, src, tgt)
        assert est.shape == (2, 4, 4) and imatcher_dcp.last_match(net).src_xyz.shape == (2, M, 3)
        imatcher_dcp.unpatch(net)
        after = net(src.transpose(1, 2), tgt.transpose(1, 2))
    assert all(torch.equal(a, b) for a, b in zip(after, ref))
    net.load_state_dict(copy.deepcopy(net.state_dict()))


@pytest.mark.upstream
def test_diffusionreg_dcp():
    dcp = _import_from(DIFFUSIONREG_CHECKOUT, "modules.DCP.dcp")
    torch.manual_seed(0)
    net = dcp.DCP(_dcp_args()).eval()
    assert imatcher_dcp.detect(net) == "diffusionreg"
    src, tgt, _ = _pair()
    with torch.no_grad():
        ref = imatcher_dcp.estimate(net, src, tgt)
        imatcher_dcp.patch(net, matcher="softmax")
        assert float((imatcher_dcp.estimate(net, src, tgt) - ref).abs().max()) < TOL
        imatcher_dcp.patch(net, matcher="sinkhorn")
        assert imatcher_dcp.estimate(net, src, tgt).shape == (2, 4, 4)
        imatcher_dcp.unpatch(net)
        assert torch.equal(imatcher_dcp.estimate(net, src, tgt), ref)


def test_estimate_explains_learning3d_size_limit():
    net = imatcher_dcp.build_model(emb_dims=32)
    with pytest.raises(ValueError, match="equal size"):
        imatcher_dcp.estimate(net, torch.randn(1, 40, 3), torch.randn(1, 48, 3))


# ----------------------------------------------------------------------------------------------
# On the device (IMATCHER_TEST_DEVICE, default CUDA)


@pytest.mark.cuda
@pytest.mark.parametrize("matcher", ["sinkhorn", "imatcher"])
def test_patched_on_device_equals_cpu(device, matcher):
    """A patched DCP moved to the device: forward, gap-loss backward, the same values and gradients as on the CPU."""
    from imatcher_core.plugin.testing import assert_grads_close, cpu_grads, hide_cuda, to_device

    cpu_net = _model(seed=0).train()
    imatcher_dcp.patch(cpu_net, matcher=matcher, k=4, feature_dim=32)
    dev_net = copy.deepcopy(cpu_net).to(device)
    src, tgt, gt = _pair(batch=2, seed=5)
    results = []
    for net, where in ((cpu_net, "cpu"), (dev_net, device)):
        s, t, g = to_device((src, tgt, gt), where)
        with hide_cuda() if where == "cpu" else contextlib.nullcontext():  # learning3d's DGCNN picks cuda
            imatcher_dcp.set_ground_truth(net, g)
            out = net(t, s)
            loss = imatcher_dcp.gap_loss(net, g, threshold=0.05)
            loss.backward()
        results.append((to_device({k: v for k, v in out.items() if torch.is_tensor(v)}, "cpu"), loss.cpu(),
                        cpu_grads(net)))  # fmt: skip
    (want, want_loss, want_grads), (got, got_loss, got_grads) = results
    assert got_loss.isfinite()
    if matcher == "imatcher":
        assert any(n.startswith("head.imatcher.") for n in got_grads)
    torch.testing.assert_close(got_loss, want_loss, rtol=1e-4, atol=1e-5)
    for key in want:
        torch.testing.assert_close(got[key], want[key], rtol=1e-4, atol=1e-4, msg=key)
    assert_grads_close(got_grads, want_grads, 1e-3)
