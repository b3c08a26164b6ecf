"""No evaluation of a matcher whose weights were neither trained nor loaded, unless the user says so."""

from __future__ import annotations

import copy
import warnings

import pytest
import torch

from imatcher_core.plugin import (
    ALLOW_UNTRAINED_ENV,
    AdapterWeightsNotLoadedWarning,
    MatcherWeightsNotLoadedError,
    allow_untrained,
    get_patch,
    weights_provenance,
)

pytest.importorskip("learning3d")

import imatcher_dcp


def _upstream(seed=0):
    torch.manual_seed(seed)
    return imatcher_dcp.build_model(emb_dims=16).eval()


def _pair():
    g = torch.Generator().manual_seed(0)
    return torch.rand(2, 24, 3, generator=g), torch.rand(2, 24, 3, generator=g)


def _eval(net):
    with torch.no_grad():
        return imatcher_dcp.estimate(net, *_pair())


def _load_quietly(net, state):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", AdapterWeightsNotLoadedWarning)
        net.load_state_dict(state)


@pytest.fixture(autouse=True)
def _strict(monkeypatch):
    monkeypatch.delenv(ALLOW_UNTRAINED_ENV, raising=False)


def test_a_fresh_patched_model_evaluates():
    net = imatcher_dcp.patch(_upstream(), "imatcher", k=4, feature_dim=16)
    assert weights_provenance(get_patch(net)) == "initial"
    assert _eval(net).shape == (2, 4, 4)  # nothing loaded anywhere: the whole model is at its initialisation


def test_an_upstream_checkpoint_then_evaluation_raises_naming_adapter_and_place():
    upstream = _upstream(seed=1).state_dict()
    net = imatcher_dcp.patch(_upstream(), "imatcher", k=4, feature_dim=16)
    with pytest.warns(AdapterWeightsNotLoadedWarning, match="an evaluation forward raises"):
        net.load_state_dict(upstream)
    assert weights_provenance(get_patch(net)) == "not loaded"
    with pytest.raises(MatcherWeightsNotLoadedError) as err:
        _eval(net)
    text = str(err.value)
    assert text.startswith("imatcher_dcp: the matcher's weights were neither trained nor loaded")
    assert "test_provenance.py:" in text and "had none of its" in text and "allow_untrained=True" in text


@pytest.mark.parametrize("how", ["patch", "function", "environment"])
def test_the_user_can_say_so(how, monkeypatch):
    net = imatcher_dcp.patch(_upstream(), "imatcher", k=4, feature_dim=16, allow_untrained=how == "patch")
    _load_quietly(net, _upstream(seed=1).state_dict())
    if how == "function":
        allow_untrained(net)
    elif how == "environment":
        monkeypatch.setenv(ALLOW_UNTRAINED_ENV, "1")
    assert torch.isfinite(_eval(net)).all()


def test_training_or_a_complete_checkpoint_clears_it():
    net = imatcher_dcp.patch(_upstream(), "imatcher", k=4, feature_dim=16)
    _load_quietly(net, _upstream(seed=1).state_dict())
    trained = copy.deepcopy(net)
    trained.train()
    imatcher_dcp.estimate(trained, *_pair())  # a training-mode forward with gradients: the user trains it
    assert weights_provenance(get_patch(trained)) == "trained"
    _eval(trained.eval())
    donor = imatcher_dcp.patch(_upstream(), "imatcher", k=4, feature_dim=16)
    net.load_state_dict(donor.state_dict())  # a checkpoint of a model patched the same way
    assert weights_provenance(get_patch(net)) == "loaded"
    _eval(net)
    with torch.no_grad():  # a forward in training mode without gradients trains nothing
        fresh = imatcher_dcp.patch(_upstream(), "imatcher", k=4, feature_dim=16)
        _load_quietly(fresh, _upstream(seed=1).state_dict())
        imatcher_dcp.estimate(fresh.train(), *_pair())
    assert weights_provenance(get_patch(fresh)) == "not loaded"


def test_an_upstream_checkpoint_into_trained_weights_keeps_them_trained():
    net = imatcher_dcp.patch(_upstream(), "imatcher", k=4, feature_dim=16).train()
    imatcher_dcp.estimate(net, *_pair())
    _load_quietly(net, _upstream(seed=1).state_dict())
    assert weights_provenance(get_patch(net)) == "trained"
    _eval(net.eval())


def test_a_given_matcher_counts_as_loaded_and_the_sinkhorn_arm_has_no_guard():
    donor = imatcher_dcp.patch(_upstream(), "imatcher", k=4, feature_dim=16)
    net = imatcher_dcp.patch(_upstream(), "imatcher", imatcher=donor.head.imatcher.imatcher)
    _load_quietly(net, _upstream(seed=1).state_dict())
    assert weights_provenance(get_patch(net)) == "given"
    _eval(net)
    sink = imatcher_dcp.patch(_upstream(), "sinkhorn")
    sink.load_state_dict(_upstream(seed=1).state_dict())
    _eval(sink)


def test_a_checkpoint_of_other_matcher_options_says_how_to_load_it():
    donor = imatcher_dcp.patch(_upstream(1), "imatcher", feature_dim=32, k=4)  # both project the 16-d features
    net = imatcher_dcp.patch(_upstream(1), "imatcher", feature_dim=48, k=4)
    with pytest.raises(ValueError, match=r"other matcher options\. .*patched with the options it was trained with "
                                         r"\(this model: patch\(\.\.\., .*feature_dim=48"):
        net.load_state_dict(donor.state_dict())
    partial = {k: v for k, v in donor.state_dict().items() if "input_proj" not in k}
    same = imatcher_dcp.patch(_upstream(1), "imatcher", feature_dim=32, k=4)
    with pytest.raises(ValueError, match=r"neither a checkpoint of the unpatched model.*under imatcher run"):
        same.load_state_dict(partial)
