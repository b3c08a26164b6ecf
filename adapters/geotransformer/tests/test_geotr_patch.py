"""GeoTransformer adapter against the stand-in (CPU, tiny sizes)."""

from __future__ import annotations

import copy

import pytest
import torch
from imatcher_geotransformer import (
    fine_gap_loss,
    imatcher_dense_matching,
    is_patched,
    lookup_rows,
    patch,
    patch_chunk_size,
    patched,
    sinkhorn_dense_matching,
    unpatch,
)

from imatcher_core.assignment import unassigned_log_scores
from imatcher_core.geometry import random_transform
from imatcher_core.matcher import IMatcher
from imatcher_core.plugin.patching import adapter_state_dict
from imatcher_core.plugin.testing import assert_close_at_scale, assert_grads_close, cpu_grads


def _model(standin, seed=0, **cfg):
    torch.manual_seed(seed)
    return standin.create_model(standin.make_cfg(**cfg)).eval()


def _k_opts():
    return {"k": 3}


def test_unpatched_standin_runs(geotr_standin):
    model = _model(geotr_standin)
    out = model(geotr_standin.make_batch())
    p = out["ref_node_corr_knn_points"].shape[0]
    assert out["matching_scores"].shape == (p, 9, 9)


def test_sinkhorn_mode_parity(geotr_standin):
    model = _model(geotr_standin)
    batch = geotr_standin.make_batch(1)
    with torch.no_grad():
        ref = model(batch)
        with patched(model, "sinkhorn", chunk_size=2):
            out = model(batch)
    torch.testing.assert_close(out["matching_scores"], ref["matching_scores"], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(out["estimated_transform"], ref["estimated_transform"])


def test_imatcher_mode_scores_and_handoff(geotr_standin, monkeypatch):
    model = _model(geotr_standin)
    batch = geotr_standin.make_batch(2)
    seen = {}
    lgr = type(model.fine_matching)
    original = lgr.forward

    def recording(self, *args):  # what the original LocalGlobalRegistration code receives
        seen["score_mat"] = args[4]
        return original(self, *args)

    monkeypatch.setattr(lgr, "forward", recording)
    patch(model, "imatcher", **_k_opts())
    with torch.no_grad():
        out = model(batch)
    scores = out["matching_scores"]
    p = out["ref_node_corr_knn_points"].shape[0]
    assert scores.shape == (p, 9, 9)
    expected = imatcher_dense_matching(
        model.imatcher, out["ref_node_corr_knn_points"], out["src_node_corr_knn_points"],
        out["standin_ref_knn_feats"], out["standin_src_knn_feats"],
        out["ref_node_corr_knn_masks"], out["src_node_corr_knn_masks"],
    )
    assert_close_at_scale(scores, expected)  # another chunking: the same values up to rounding
    # LocalGlobalRegistration got iMatcher's log S (it exponentiates it)
    torch.testing.assert_close(seen["score_mat"], scores[:, :-1, :-1])
    mass = scores[:, :-1, :-1].exp().sum(-1)
    assert bool((mass <= 1 + 1e-5).all())
    assert out["estimated_transform"].shape == (4, 4)


def test_chunking_agrees_to_rounding_in_eval(geotr_standin):
    model = _model(geotr_standin)
    batch = geotr_standin.make_batch(3)
    with torch.no_grad():
        patch(model, **_k_opts())
        a = model(batch)["matching_scores"]
        module = model.imatcher
        patch(model, chunk_size=1, imatcher=module, **_k_opts())
        b = model(batch)["matching_scores"]
    assert_close_at_scale(b, a)


def test_training_end_to_end_both_losses(geotr_standin):
    model = _model(geotr_standin).train()
    patch(model, **_k_opts())
    batch = geotr_standin.make_batch(4)
    out = model(batch)
    loss_fn = geotr_standin.loss.FineMatchingLoss(geotr_standin.make_cfg())
    loss = loss_fn(out, batch) + fine_gap_loss(out, batch, positive_radius=0.1)
    assert torch.isfinite(loss)
    loss.backward()
    grads = [p.grad for p in model.imatcher.parameters() if p.requires_grad]
    assert any(g is not None and g.abs().sum() > 0 for g in grads)
    backbone = [p.grad for p in model.backbone.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in backbone)
    assert any(g.abs().sum() > 0 for g in backbone)


def test_patch_is_reversible_and_per_instance(geotr_standin):
    model = _model(geotr_standin)
    other = _model(geotr_standin)
    cls, keys = type(model), set(model.state_dict())
    batch = geotr_standin.make_batch(5)
    with torch.no_grad():
        before = model(batch)["matching_scores"]
        patch(model, **_k_opts())
        assert is_patched(model) and not is_patched(other)
        assert type(other) is cls and type(other.optimal_transport).__name__ == "LearnableLogOptimalTransport"
        assert any(k.startswith("imatcher.") for k in model.state_dict())
        assert set(adapter_state_dict(model)) == {k for k in model.state_dict() if k.startswith("imatcher.")}
        torch.testing.assert_close(other(batch)["matching_scores"], before)
        unpatch(model)
        unpatch(model)  # no-op
    assert type(model) is cls and set(model.state_dict()) == keys and not hasattr(model, "imatcher")
    with torch.no_grad():
        torch.testing.assert_close(model(batch)["matching_scores"], before, rtol=0, atol=0)


def test_idempotent_and_context_manager_restores(geotr_standin):
    model = _model(geotr_standin)
    patch(model, **_k_opts())
    first = model.imatcher
    patch(model, **_k_opts())
    assert model.imatcher is first
    with patched(model, "sinkhorn"):
        assert not hasattr(model, "imatcher")
    assert model.imatcher is first and is_patched(model)
    patch(model, k=2)
    assert model.imatcher is not first and model.imatcher.config.k == 2
    unpatch(model)
    with patched(model, **_k_opts()):
        assert is_patched(model)
    assert not is_patched(model)


def test_checkpoints_and_deepcopy(geotr_standin):
    model = _model(geotr_standin)
    plain = model.state_dict()
    patch(model, **_k_opts(), allow_untrained=True)  # evaluated below with the iMatcher as initialised
    model.load_state_dict(plain)  # an unpatched checkpoint loads strictly into the patched model
    full = copy.deepcopy(model.state_dict())
    twin = copy.deepcopy(model)
    assert twin.imatcher is not model.imatcher
    batch = geotr_standin.make_batch(6)
    with torch.no_grad():
        ref = model(batch)["matching_scores"]
        torch.testing.assert_close(twin(batch)["matching_scores"], ref)
        for p in twin.imatcher.parameters():
            p.add_(0.5)
        assert not torch.allclose(twin(batch)["matching_scores"], ref)
        torch.testing.assert_close(model(batch)["matching_scores"], ref)
    fresh = patch(_model(geotr_standin, seed=1), **_k_opts())
    fresh.load_state_dict(full)
    with torch.no_grad():
        torch.testing.assert_close(fresh(batch)["matching_scores"], ref)


def test_modelnet_layout_fine_level_zero(geotr_standin):
    model = _model(geotr_standin, fine_level=0)
    patch(model, **_k_opts())
    with torch.no_grad():
        out = model(geotr_standin.make_batch(7, fine_level=0))
    assert torch.isfinite(out["matching_scores"]).all()


def test_the_removed_harness_names_its_replacement():
    import imatcher_geotransformer

    with pytest.raises(AttributeError, match="ab_evaluate was removed: compare the arms with the runner"):
        imatcher_geotransformer.ab_evaluate  # noqa: B018


def test_dataparallel_wrapper(geotr_standin):
    model = _model(geotr_standin)
    wrapped = torch.nn.DataParallel(model)
    patch(wrapped, **_k_opts())
    assert is_patched(wrapped) and is_patched(model)
    with torch.no_grad():
        out = wrapped(geotr_standin.make_batch(10))
    assert out["matching_scores"].dim() == 3
    unpatch(wrapped)
    assert not is_patched(model)


def test_broken_data_flow_raises(geotr_standin):
    model = _model(geotr_standin)
    patch(model, **_k_opts())
    batch = geotr_standin.make_batch(11)
    # patch points that are not points of the fine cloud
    hook = model.fine_matching.register_forward_pre_hook(lambda m, args: (args[0] + 0.5, *args[1:]))
    with torch.no_grad(), pytest.raises(RuntimeError, match="not points of the fine cloud"):
        model(batch)
    hook.remove()
    # a user hook altering the backbone output after the adapter recorded it: caught by verify
    hook = model.backbone.register_forward_hook(lambda m, args, out: [out[0] * 1.5 + 0.01, out[1]])
    with torch.no_grad(), pytest.raises(RuntimeError, match="do not reproduce"):
        model(batch)
    hook.remove()


def test_lookup_rows_and_chunk_size():
    table = torch.tensor([[0.0, 1.0, 2.0], [3.0, 4.0, 5.0], [6.0, 7.0, 8.0]])
    idx, found = lookup_rows(table, torch.tensor([[6.0, 7.0, 8.0], [0.0, 1.0, 2.0], [9.0, 9.0, 9.0]]))
    assert idx.tolist() == [2, 0, -1] and found.tolist() == [True, True, False]
    assert patch_chunk_size(256, 64, 64, 256) == 128
    assert patch_chunk_size(256, 128, 128, 256) == 32
    assert patch_chunk_size(3, 128, 128, 256, max_elements=1) == 1


def test_dense_functions_standalone():
    torch.manual_seed(0)
    p, k, c = 5, 10, 16
    ref, src = torch.randn(p, k, 3), torch.randn(p, k, 3)
    fr, fs = torch.randn(p, k, c), torch.randn(p, k, c)
    mr = torch.rand(p, k) > 0.2
    ms = torch.rand(p, k) > 0.2
    mr[:, 0] = ms[:, 0] = True
    matcher = IMatcher(feature_dim=c, k=3).eval()
    with torch.no_grad():
        full = imatcher_dense_matching(matcher, ref, src, fr, fs, mr, ms, chunk_size=2)
        direct = matcher(ref, src, fr, fs, src_mask=mr, tgt_mask=ms)
    torch.testing.assert_close(full, unassigned_log_scores(direct.log_scores, mr, ms))
    from imatcher_core.sinkhorn import LearnableLogOptimalTransport

    ot = LearnableLogOptimalTransport(20)
    scores = torch.randn(p, k, k)
    torch.testing.assert_close(sinkhorn_dense_matching(ot, scores, mr, ms, chunk_size=2), ot(scores, mr, ms))


@pytest.mark.cuda
@pytest.mark.parametrize("training", [False, True], ids=["eval", "train"])
def test_patched_on_device_equals_cpu(geotr_standin, device, training):
    """The patched model on the device: fine matching scores (and in training both losses' gradients) as on the CPU."""
    cpu_model = _model(geotr_standin).train(training)
    patch(cpu_model, **_k_opts())
    dev_model = copy.deepcopy(cpu_model).to(device)
    loss_fn = geotr_standin.loss.FineMatchingLoss(geotr_standin.make_cfg())
    results = []
    for model, where in ((cpu_model, "cpu"), (dev_model, device)):
        batch = geotr_standin.make_batch(12, device=where)
        with torch.set_grad_enabled(training):
            out = model(batch)
            if training:
                (loss_fn(out, batch) + fine_gap_loss(out, batch, positive_radius=0.1)).backward()
        assert out["matching_scores"].device.type == torch.device(where).type
        results.append((out["matching_scores"].detach().cpu(), out["estimated_transform"].detach().cpu(),
                        cpu_grads(model)))  # fmt: skip
    (want, want_t, want_grads), (got, got_t, got_grads) = results
    assert next(dev_model.imatcher.parameters()).device.type == device.type
    torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(got_t, want_t, rtol=1e-4, atol=1e-4)
    if training:
        assert any(n.startswith("imatcher.") for n in got_grads)
        assert_grads_close(got_grads, want_grads, 1e-3)


@pytest.mark.cuda
@pytest.mark.parametrize("training", [False, True], ids=["eval", "train"])
def test_dense_stage_on_device_equals_cpu(device, training):
    """:func:`imatcher_dense_matching` (chunked, padded patches, GT pre-alignment in training) and the
    100-iteration :func:`sinkhorn_dense_matching` on the device: the CPU's log-scores and gradients."""
    from imatcher_core.sinkhorn import LearnableLogOptimalTransport

    gen = torch.Generator().manual_seed(3)
    p, k, c = 9, 16, 32
    inputs = [torch.randn(p, k, 3, generator=gen), torch.randn(p, k, 3, generator=gen),
              torch.randn(p, k, c, generator=gen), torch.randn(p, k, c, generator=gen)]  # fmt: skip
    masks = [torch.rand(p, k, generator=gen) > 0.2, torch.rand(p, k, generator=gen) > 0.2]
    masks[0][:, 0] = masks[1][:, 0] = True
    gt = random_transform(1, generator=gen)[0]
    torch.manual_seed(0)
    cpu_matcher = IMatcher(feature_dim=c, k=4).train(training)
    dev_matcher = copy.deepcopy(cpu_matcher).to(device)
    ot = LearnableLogOptimalTransport(100)
    results = []
    for matcher, sinkhorn, where in ((cpu_matcher, ot, "cpu"), (dev_matcher, copy.deepcopy(ot).to(device), device)):
        xs = [t.to(where).requires_grad_(t.is_floating_point() and training) for t in inputs]
        ms = [m.to(where) for m in masks]
        with torch.set_grad_enabled(training):
            dense = imatcher_dense_matching(matcher, *xs, *ms, gt_transform=gt.to(where) if training else None,
                                            chunk_size=4)  # fmt: skip
            scores = torch.einsum("bnd,bmd->bnm", xs[2], xs[3]) / c**0.5
            sink = sinkhorn_dense_matching(sinkhorn, scores, *ms, chunk_size=4)
            if training:
                (dense.clamp_min(-50).sum() + sink.clamp_min(-50).sum()).backward()
        grads = {"ref_feats": xs[2].grad.cpu(), "src_feats": xs[3].grad.cpu(), **cpu_grads(matcher)} if training else {}
        results.append((dense.detach().cpu(), sink.detach().cpu(), grads))
    (want, want_sink, want_grads), (got, got_sink, got_grads) = results
    assert got.shape == (p, k + 1, k + 1) and torch.isfinite(got).all()
    torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(got_sink, want_sink, rtol=1e-4, atol=1e-4)
    if training:
        assert_grads_close(got_grads, want_grads, 1e-3)


def test_dense_matching_half_precision_and_shifted_patches():
    """bfloat16 matcher: one clear error; patches far from the origin: the scores of the unshifted patches."""
    from imatcher_geotransformer.dense import imatcher_dense_matching
    from imatcher_geotransformer.loss import nearest_gt_matches

    from imatcher_core import IMatcher, IMatcherConfig

    g = torch.Generator().manual_seed(0)
    p, k, c = 3, 40, 16
    base = torch.rand(p, k, 3, generator=g) * 2.4  # metre-scale patches
    ref = torch.round(base / 2**-8) * 2**-8
    src = torch.round((ref + 0.01 * torch.randn(p, k, 3, generator=g)) / 2**-8) * 2**-8
    fr, fs = torch.randn(p, k, c, generator=g), torch.randn(p, k, c, generator=g)
    masks = torch.ones(p, k, dtype=torch.bool)
    torch.manual_seed(0)
    matcher = IMatcher(IMatcherConfig(feature_dim=c, k=4, num_groups=4)).eval()
    with torch.no_grad():
        want = imatcher_dense_matching(matcher, ref, src, fr, fs, masks, masks)
        want_gt = nearest_gt_matches(ref, src, masks, masks, torch.eye(4), 0.05)
        for offset in (80.0, 1e3, 1e4):
            shift = torch.tensor([1.0, -0.5, 0.7]) * offset
            got = imatcher_dense_matching(matcher, ref + shift, src + shift, fr, fs, masks, masks)
            torch.testing.assert_close(got, want, atol=1e-5, rtol=0)
            got_gt = nearest_gt_matches(ref + shift, src + shift, masks, masks, torch.eye(4), 0.05)
            assert all(torch.equal(a, b) for a, b in zip(got_gt, want_gt)), offset
        with pytest.raises(ValueError, match=r"parameters are torch.bfloat16"):
            imatcher_dense_matching(matcher.bfloat16(), ref.bfloat16(), src.bfloat16(), fr.bfloat16(),
                                    fs.bfloat16(), masks, masks)  # fmt: skip


def test_an_upstream_snapshot_then_evaluation_raises(geotr_standin, monkeypatch):
    """A released (Sinkhorn) snapshot loads the backbone and leaves the iMatcher random: no silent evaluation."""
    from imatcher_core.plugin import ALLOW_UNTRAINED_ENV, MatcherWeightsNotLoadedError, allow_untrained

    monkeypatch.delenv(ALLOW_UNTRAINED_ENV, raising=False)
    model = _model(geotr_standin)
    snapshot = copy.deepcopy(model.state_dict())
    patch(model, **_k_opts())
    with pytest.warns(UserWarning, match="none of the geotransformer adapter's"):
        model.load_state_dict(snapshot)
    batch = geotr_standin.make_batch(3)
    with torch.no_grad(), pytest.raises(MatcherWeightsNotLoadedError, match=r"imatcher_geotransformer: .*test_geotr"):
        model(batch)
    allow_untrained(model)
    with torch.no_grad():
        assert torch.isfinite(model(batch)["estimated_transform"]).all()


def test_confidence_threshold_is_the_imatchers_for_one_call(geotr_standin):
    from imatcher_geotransformer import patch, unpatch

    torch.manual_seed(0)
    model = geotr_standin.create_model(geotr_standin.make_cfg()).eval()
    batch = geotr_standin.make_batch(1)
    counts = {}
    for threshold in (None, 0.0, 0.9):
        patch(model, "imatcher", k=3, confidence_threshold=threshold)
        with torch.no_grad():
            counts[threshold] = model(batch)["ref_corr_points"].shape[0]
        assert model.fine_matching.confidence_threshold == 0.05  # the module keeps the model's own value
        unpatch(model)
    assert counts[0.0] >= counts[None] >= counts[0.9]
    assert counts[0.0] > counts[0.9]
    with pytest.raises(ValueError, match="matcher='imatcher' only"):
        patch(model, "sinkhorn", confidence_threshold=0.01)
    with pytest.raises(ValueError, match=r"in \[0, 1\)"):
        patch(model, "imatcher", k=3, confidence_threshold=1.5)
