"""LoGDesc adapter against the stand-in (CPU, float64, tiny sizes)."""

from __future__ import annotations

import copy

import pytest
import torch
from imatcher_logdesc import estimate_transform, evaluate_mvp, extract_matches, is_patched, patch, patched, unpatch
from imatcher_logdesc.adapter import extract_mutual_matches

from imatcher_core.losses import gap_loss
from imatcher_core.plugin import MatcherWeightsNotLoadedError


def _model(standin, seed=0):
    torch.manual_seed(seed)
    return standin.LoGDesc_reg({"descriptor_dim": 12}).double().eval()


def test_extract_matches_equals_upstream_rule(logdesc_standin):
    model = _model(logdesc_standin)
    with torch.no_grad():
        out = model(logdesc_standin.make_batch())
    mine = extract_matches(out["scores"])
    for key, value in mine.items():
        torch.testing.assert_close(value, out[key])


def test_sinkhorn_parity(logdesc_standin):
    model = _model(logdesc_standin)
    batch = logdesc_standin.make_batch(1)
    with torch.no_grad():
        ref = model(batch)
        with patched(model, "sinkhorn"):
            out = model(batch)
    torch.testing.assert_close(out["scores"], ref["scores"], rtol=1e-10, atol=1e-10)
    assert torch.equal(out["matches0"], ref["matches0"]) and torch.equal(out["matches1"], ref["matches1"])


def test_imatcher_float64_layout(logdesc_standin):
    model = _model(logdesc_standin)
    patch(model, k=4)
    assert next(model.imatcher.parameters()).dtype == torch.float64
    assert model.imatcher.config.input_dim == 12 and not model.imatcher.training
    batch = logdesc_standin.make_batch(2)
    with torch.no_grad():
        out = model(batch)
    b, n, m = 2, 24, 20
    assert out["scores"].shape == (b, n + 1, m + 1) and out["scores"].dtype == torch.float64
    assert out["matches0"].shape == (b, n) and out["matching_scores0"].dtype == torch.float64
    assert model.config["sinkhorn_iterations"] == 50  # restored after the call
    rows = out["scores"].exp().sum(2)[:, :-1]
    torch.testing.assert_close(rows, torch.ones_like(rows), rtol=1e-6, atol=1e-6)  # mass + dustbin = 1
    # evaluation with the iMatcher: the paper's mutual top-1 pairs (the default estimator)
    assert out["estimator"] == "mutual_top1"
    for key, value in extract_mutual_matches(out["scores"]).items():
        torch.testing.assert_close(value, out[key])


def test_mutual_matches_are_mutual_top1():
    log_s = torch.log(torch.tensor([[[0.7, 0.1, 0.2], [0.6, 0.3, 0.1], [0.01, 0.02, 0.97]]], dtype=torch.float64))
    out = extract_mutual_matches(log_s)  # 2x2 real block, last row/column the dustbin
    assert out["matches0"].tolist() == [[0, -1]] and out["matches1"].tolist() == [[0, -1]]
    torch.testing.assert_close(out["matching_scores0"], torch.tensor([[0.7, 0.0]], dtype=torch.float64))


@pytest.mark.parametrize(("matcher", "estimator", "rule"), [
    ("imatcher", "default", "mutual_top1"), ("sinkhorn", "default", "native"),
    ("imatcher", "native", "native"), ("sinkhorn", "mutual_top1", "mutual_top1"),
])
def test_eval_estimator_defaults_and_switch(logdesc_standin, matcher, estimator, rule):
    model = _model(logdesc_standin)
    patch(model, matcher, k=4, estimator=estimator)
    batch = logdesc_standin.make_batch(2)
    with torch.no_grad():
        out = model(batch)
        train_out = model.train()(batch)
    extract = extract_mutual_matches if rule == "mutual_top1" else extract_matches
    assert out["estimator"] == rule and train_out["estimator"] == "native"  # training: LoGDesc's rule
    for key, value in extract(out["scores"]).items():
        torch.testing.assert_close(value, out[key])
    model.eval()
    assert evaluate_mvp(model, [batch])["estimator"] == rule
    other = "native" if rule == "mutual_top1" else "mutual_top1"
    assert evaluate_mvp(model, [batch], estimator=other)["estimator"] == other


def test_unknown_estimator(logdesc_standin):
    with pytest.raises(ValueError, match="estimator"):
        patch(_model(logdesc_standin), k=4, estimator="argmax")


def test_identical_clouds_untrained_imatcher_gets_mutual_matches(logdesc_standin):
    # An untrained iMatcher on identical clouds: LoGDesc's rule may find (almost) nothing against
    # the dustbin (here none); the mutual top-1 default keeps pairs.
    model = _model(logdesc_standin)
    patch(model, k=4)
    batch = logdesc_standin.make_batch(3, n=20, m=20)
    batch["pc1"] = batch["pc0"].clone()
    batch["T_gt"] = torch.eye(4).repeat(2, 1, 1)
    with torch.no_grad():
        out = model(batch)
    native = int((extract_matches(out["scores"])["matches0"] >= 0).sum())
    assert int((out["matches0"] >= 0).sum()) > native == 0


def test_training_gap_loss_backward(logdesc_standin):
    model = _model(logdesc_standin).train()
    patch(model, k=4)
    batch = logdesc_standin.make_batch(3)
    out = model(batch)
    b, n = batch["pc0"].shape[:2]
    m = batch["pc1"].shape[1]
    gt0 = torch.arange(n).expand(b, n).masked_fill(torch.arange(n) >= m, -1)
    gt1 = torch.arange(m).expand(b, m)
    loss = gap_loss(out["scores"], gt0, gt1)
    loss.backward()
    assert torch.isfinite(loss)
    assert model.final_proj.weight.grad is not None and model.final_proj.weight.grad.abs().sum() > 0
    assert any(p.grad is not None for p in model.imatcher.parameters())


def test_reversible_per_instance_state_dict(logdesc_standin):
    model, other = _model(logdesc_standin), _model(logdesc_standin)
    cls, keys = type(model), set(model.state_dict())
    batch = logdesc_standin.make_batch(4)
    with torch.no_grad():
        before = model(batch)["scores"]
        patch(model, k=4)
        first = model.imatcher
        patch(model, k=4)
        assert model.imatcher is first  # idempotent
        assert is_patched(model) and not is_patched(other) and type(other) is cls
        assert any(k.startswith("imatcher.") for k in model.state_dict())
        model.load_state_dict({k: v for k, v in model.state_dict().items() if not k.startswith("imatcher.")})
        with pytest.raises(MatcherWeightsNotLoadedError, match="imatcher_logdesc: the matcher's weights"):
            model(batch)
        patch(model, k=4, allow_untrained=True)  # the same patch, evaluated as initialised on purpose
        twin = copy.deepcopy(model)
        torch.testing.assert_close(twin(batch)["scores"], model(batch)["scores"])
        with patched(model, "sinkhorn"):
            torch.testing.assert_close(model(batch)["scores"], before)
        assert model.imatcher is first
        unpatch(model)
    assert type(model) is cls and set(model.state_dict()) == keys
    with torch.no_grad():
        torch.testing.assert_close(model(batch)["scores"], before, rtol=0, atol=0)


def test_module_level_function_untouched(logdesc_standin):
    fn = logdesc_standin.log_optimal_transport
    model = _model(logdesc_standin)
    patch(model, k=4)
    assert logdesc_standin.log_optimal_transport is fn


def test_evaluate_mvp(logdesc_standin):
    model = _model(logdesc_standin).train()
    batches = [logdesc_standin.make_batch(5), logdesc_standin.make_batch(6)]
    base = evaluate_mvp(model, batches)
    assert model.training
    patch(model, k=4)
    res = evaluate_mvp(model, batches)
    for r in (base, res):
        assert set(r) >= {"RRE", "RTE", "L_RMSE", "recall"} and r["rre"].shape == (4,)
        assert 0.0 <= r["recall"] <= 1.0
    # perfect matches recover the GT pose exactly
    batch = logdesc_standin.make_batch(7, n=20, m=20)
    t = batch["T_gt"].double()
    fake = {"keypoints0": batch["pc0"].double(), "keypoints1": batch["pc0"].double() @ t[:, :3, :3].transpose(1, 2)
            + t[:, None, :3, 3], "matches0": torch.arange(20).expand(2, 20), "matching_scores0": torch.ones(2, 20)}
    est, ok = estimate_transform(fake)
    assert ok.all()
    torch.testing.assert_close(est, t, rtol=1e-6, atol=1e-6)


def test_half_precision_matcher_in_patched_model_names_the_dtype(logdesc_standin):
    """A patched model whose matcher was made bfloat16: one clear error naming the dtype, not an SVD failure."""
    model = _model(logdesc_standin)
    patch(model, k=4)
    model.imatcher.bfloat16()
    with pytest.raises(ValueError, match=r"parameters are torch.bfloat16.*float32 or float64"), torch.no_grad():
        model(logdesc_standin.make_batch(1))


def test_float32_matcher_on_shifted_keypoints(logdesc_standin):
    """LoGDesc keypoints far from the origin: the float32 iMatcher gives the scores of the unshifted clouds."""
    model = _model(logdesc_standin)
    patch(model, k=4, dtype=torch.float32)
    batch = logdesc_standin.make_batch(2)
    with torch.no_grad():
        want = model(batch)
        for offset in (40.0, 1e3, 1e4):
            shifted = {**batch}
            for key in ("pc0", "pc1"):  # shifted in float64 (LoGDesc's dtype): a float32 input at 1e4 is itself rounded
                shifted[key] = batch[key].double() + offset
            got = model(shifted)
            assert torch.equal(got["matches0"], want["matches0"]), offset
            torch.testing.assert_close(got["imatcher_scores"], want["imatcher_scores"], atol=1e-5, rtol=0)


@pytest.mark.cuda
def test_patched_on_device_equals_cpu(logdesc_standin, device):
    """The patched (float64) model on the device: scores, matches and gap-loss gradients as on the CPU."""
    from imatcher_core.plugin.testing import assert_grads_close, cpu_grads, to_device

    cpu_model = _model(logdesc_standin).train()
    patch(cpu_model, k=4)
    dev_model = copy.deepcopy(cpu_model).to(device)
    batch = logdesc_standin.make_batch(3)
    b, n = batch["pc0"].shape[:2]
    m = batch["pc1"].shape[1]
    gt0 = torch.arange(n).expand(b, n).masked_fill(torch.arange(n) >= m, -1)
    gt1 = torch.arange(m).expand(b, m)
    results = []
    for model, where in ((cpu_model, "cpu"), (dev_model, device)):
        out = model(to_device(batch, where))
        gap_loss(out["scores"], gt0.to(where), gt1.to(where)).backward()
        assert out["scores"].device.type == torch.device(where).type
        results.append((out["scores"].detach().cpu(), out["matches0"].cpu(), cpu_grads(model)))
    (want, want_matches, want_grads), (got, got_matches, got_grads) = results
    torch.testing.assert_close(got, want, rtol=1e-9, atol=1e-9)
    assert torch.equal(got_matches, want_matches)
    assert any(k.startswith("imatcher.") for k in got_grads)
    assert_grads_close(got_grads, want_grads, 1e-8)
