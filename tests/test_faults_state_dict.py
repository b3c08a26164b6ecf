"""state_dict loading into a patched model: upstream checkpoints load with one warning; partial adapter weights fail."""

from __future__ import annotations

import warnings

import pytest
import torch

from imatcher_core.plugin.patching import AdapterWeightsNotLoadedWarning

pytest.importorskip("learning3d")

from imatcher_core.experiments.train.build import build_patched_model
from imatcher_core.experiments.train.config import TrainConfig


def _net(matcher="imatcher", seed=0):
    return build_patched_model(TrainConfig(matcher=matcher, seed=seed, model_overrides={"emb_dims": 16},
                                           matcher_config={"feature_dim": 16, "k": 4}))[0]  # fmt: skip


def _adapter_keys(net):
    return [k for k in net.state_dict() if k.startswith("head.imatcher.")]


@pytest.mark.parametrize("source", ["sinkhorn", "upstream"])
def test_checkpoint_without_adapter_weights_loads_and_warns_once(source):
    import imatcher_dcp

    donor = _net("sinkhorn", seed=3)
    if source == "upstream":
        imatcher_dcp.unpatch(donor)
    target = _net("imatcher")
    before = {k: v.clone() for k, v in target.state_dict().items()}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        target.load_state_dict(donor.state_dict(), strict=True)
    ours = [w for w in caught if issubclass(w.category, AdapterWeightsNotLoadedWarning)]
    assert len(ours) == 1
    assert "head.imatcher." in str(ours[0].message) and f"{len(_adapter_keys(target))} weights" in str(ours[0].message)
    state = target.state_dict()
    for k, v in donor.state_dict().items():
        assert torch.equal(state[k], v)  # the backbone came from the checkpoint
    for k in _adapter_keys(target):
        assert torch.equal(state[k], before[k])  # the adapter kept its weights


def test_complete_checkpoint_loads_silently():
    source, target = _net(seed=1), _net(seed=2)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        target.load_state_dict(source.state_dict())
    assert all(torch.equal(a, b) for a, b in zip(source.state_dict().values(), target.state_dict().values()))


@pytest.mark.parametrize("strict", [True, False])
def test_partial_adapter_weights_are_an_error(strict):
    source, target = _net(seed=1), _net(seed=2)
    state = source.state_dict()
    dropped = _adapter_keys(target)[-1]
    del state[dropped]
    with pytest.raises(ValueError, match="adapter's") as err:
        target.load_state_dict(state, strict=strict)
    assert dropped in str(err.value)


def test_patch_under_inference_mode_then_train():
    """Patching inside torch.inference_mode() used to fail at backward ("Inference tensors cannot be saved")."""
    import imatcher_dcp

    torch.manual_seed(0)
    net = _net("sinkhorn")
    imatcher_dcp.unpatch(net)
    with torch.inference_mode():
        imatcher_dcp.patch(net, "imatcher", feature_dim=16, k=4)
    assert not any(p.is_inference() for p in net.parameters())
    net.train()
    src = torch.randn(2, 32, 3)
    gt = torch.eye(4).repeat(2, 1, 1)
    imatcher_dcp.set_ground_truth(net, gt)
    imatcher_dcp.estimate(net, src, src + 0.01)
    loss = imatcher_dcp.gap_loss(net, gt, 0.05)
    loss.backward()
    grads = [p.grad for n, p in net.named_parameters() if n.startswith("head.imatcher.")]
    assert grads and any(g is not None and bool(g.abs().sum() > 0) for g in grads)
