"""Re-patching a model an optimizer may hold, and what a backbone-only load_state_dict reports as missing."""

from __future__ import annotations

import warnings

import pytest
import torch

from imatcher_core.plugin import ALLOW_UNTRAINED_ENV, AdapterWeightsNotLoadedWarning, MatcherWeightsNotLoadedError
from imatcher_core.plugin.patching import RepatchWarning, adapter_state_dict

pytest.importorskip("learning3d")

import imatcher_dcp


def _upstream(seed=0):
    torch.manual_seed(seed)
    return imatcher_dcp.build_model(emb_dims=16).eval()


@pytest.fixture(autouse=True)
def _strict(monkeypatch):
    monkeypatch.delenv(ALLOW_UNTRAINED_ENV, raising=False)


def test_repatching_after_an_optimizer_was_made_says_what_changed_and_how_to_rebuild_it():
    net = imatcher_dcp.patch(_upstream(), k=12, feature_dim=16)
    old = list(adapter_state_dict(net))
    opt = torch.optim.Adam(net.parameters())
    held = {id(p) for g in opt.param_groups for p in g["params"]}
    with pytest.warns(RepatchWarning) as caught:
        imatcher_dcp.patch(net, k=6, feature_dim=16)
    assert len(caught) == 1
    msg = str(caught[0].message)
    n_params = sum(1 for name, _ in net.named_parameters() if name.startswith("head.imatcher."))
    assert "'k': 12 -> 6" not in msg and "k: 12 -> 6" in msg
    assert f"its {n_params} matcher parameter(s) were replaced by {n_params} new one(s)" in msg
    assert "create it again from model.parameters()" in msg
    new = [p for name, p in net.named_parameters() if name.startswith("head.imatcher.")]
    assert new and not any(id(p) in held for p in new) and list(adapter_state_dict(net)) == old  # what it warns of


def test_patching_with_the_same_options_or_after_unpatch_stays_quiet():
    net = imatcher_dcp.patch(_upstream(), k=12, feature_dim=16)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RepatchWarning)
        imatcher_dcp.patch(net, k=12, feature_dim=16)  # a no-op
        imatcher_dcp.unpatch(net)
        imatcher_dcp.patch(net, k=6, feature_dim=16)  # on purpose: unpatched first
        with imatcher_dcp.patched(net, k=4, feature_dim=16):  # a temporary patch puts the old one back
            pass
    with pytest.warns(RepatchWarning, match=r"matcher: 'imatcher' -> 'sinkhorn'.*replaced by 0 new one"):
        imatcher_dcp.patch(net, "sinkhorn")


@pytest.mark.parametrize("strict", [False, True])
def test_a_backbone_only_state_dict_lists_the_matcher_weights_as_missing(strict):
    net = imatcher_dcp.patch(_upstream(1), k=4, feature_dim=16)
    matcher = list(adapter_state_dict(net))
    with pytest.warns(AdapterWeightsNotLoadedWarning):
        result = net.load_state_dict(_upstream(2).state_dict(), strict=strict)
    assert sorted(result.missing_keys) == sorted(matcher) and len(matcher) > 10
    assert result.unexpected_keys == []
    g = torch.Generator().manual_seed(0)
    with pytest.raises(MatcherWeightsNotLoadedError), torch.no_grad():  # the provenance rule stays
        imatcher_dcp.estimate(net, torch.rand(1, 24, 3, generator=g), torch.rand(1, 24, 3, generator=g))


def test_init_report_counts_the_matcher_weights_missing(tmp_path):
    from imatcher_core.experiments.train.build import load_init_checkpoint

    net = imatcher_dcp.patch(_upstream(1), k=4, feature_dim=16)
    path = tmp_path / "upstream.pt"
    torch.save(_upstream(2).state_dict(), path)
    with pytest.warns(UserWarning, match=r"--init") as caught:
        out = load_init_checkpoint(net, path)
    n = len(adapter_state_dict(net))
    assert len(out["missing_matcher"]) == n and out["missing"] == []
    assert any(f"{n} iMatcher weight(s) missing" in str(w.message) for w in caught)
