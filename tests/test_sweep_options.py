"""The sweep options of ours: the training dustbin, the evaluation selection and budget ranking.

Each changes what it should and nothing else: ``dustbin="learned"`` adds one trained parameter,
``"none"`` drops the dustbin from the gap loss, ``selection="dual_softmax"`` selects on the tau-free
dual softmax of S_hat; the defaults stay the paper's (``tests/golden`` checks their bits).
"""

from __future__ import annotations

import json
import math

import pytest
import torch

from imatcher_core.assignment import learned_bin_log_scores, unassigned_log_scores
from imatcher_core.correspondences import ground_truth_matches, topk_correspondences
from imatcher_core.experiments.cli import build_parser
from imatcher_core.experiments.testing import tiny_train_config, toy_pairs
from imatcher_core.experiments.train.command import config_from_args
from imatcher_core.experiments.train.config import TrainConfig, matcher_options
from imatcher_core.geometry import apply_transform, random_transform
from imatcher_core.losses import gap_loss
from imatcher_core.matcher import IMatcherConfig
from imatcher_core.metrics import correspondence_inlier_ratio
from imatcher_core.plugin.layer import (
    BIN_SCORE_INIT,
    MatchingLayer,
    evaluation_selection,
    record_gap_loss,
    record_inlier_ratio,
)
from imatcher_core.pose import mutual_top1_mask, mutual_top1_procrustes

CFG = IMatcherConfig(feature_dim=16, k=4)


def _hand_gap_loss(s: torch.Tensor, g0: torch.Tensor, g1: torch.Tensor, margin: float, sm, tm) -> torch.Tensor:
    """The dustbin-less gap loss by loops: matched anchors, real valid negatives, per-item mean, batch mean."""
    b, m, n = s.shape
    items = []
    for k in range(b):
        rows = [i for i in range(m) if sm[k, i] and g0[k, i] >= 0]
        cols = [j for j in range(n) if tm[k, j] and g1[k, j] >= 0]

        def term(anchor_scores, pos, valid):
            hinge = sum(torch.relu(margin + anchor_scores[c] - anchor_scores[pos])
                        for c in range(len(anchor_scores)) if valid[c] and c != pos)  # fmt: skip
            return 2.0 * torch.log1p(torch.as_tensor(hinge, dtype=s.dtype))

        row = sum(term(s[k, i], int(g0[k, i]), tm[k]) for i in rows) / max(len(rows), 1)
        col = sum(term(s[k, :, j], int(g1[k, j]), sm[k]) for j in cols) / max(len(cols), 1)
        items.append(0.5 * (torch.as_tensor(row, dtype=s.dtype) + torch.as_tensor(col, dtype=s.dtype)))
    return torch.stack(items).mean()


def _problem(gen: torch.Generator, dtype: torch.dtype = torch.float64):
    b, m, n = 2, 5, 6
    s = torch.randn(b, m, n, generator=gen, dtype=dtype)
    sm = torch.ones(b, m, dtype=torch.bool)
    tm = torch.ones(b, n, dtype=torch.bool)
    sm[1, 4] = False
    tm[1, 5] = False
    g0 = torch.tensor([[0, 2, -1, 4, 5], [1, -1, 3, 0, -1]])
    g1 = torch.tensor([[0, -1, 1, -1, 3, 4], [3, 0, -1, 2, -1, -1]])
    return s, g0, g1, sm, tm


# ---------------------------------------------------------------------------------------------- the losses


def test_gap_loss_without_dustbin_is_the_formula(gen, dtype, tol):
    s, g0, g1, sm, tm = _problem(gen, dtype)
    got = gap_loss(s, g0, g1, 0.5, sm, tm, dustbin=False)
    assert torch.allclose(got, _hand_gap_loss(s, g0, g1, 0.5, sm, tm), atol=tol)
    # an unmatched row is no anchor: raising its scores changes the loss only through the column terms
    bumped = s.clone()
    bumped[0, 2] += 10.0  # row 2 of item 0 is unmatched; it is a negative of every matched column
    assert not torch.allclose(gap_loss(bumped, g0, g1, 0.5, sm, tm, dustbin=False), got)
    with pytest.raises(ValueError, match="src_mask must have shape"):  # (B, M, N) read as (B, M+1, N+1): refused
        gap_loss(s, g0, g1, 0.5, sm, tm)


def test_gap_loss_without_dustbin_equals_the_dustbin_form_when_everything_is_matched(gen, dtype, tol):
    b, m, n = 2, 4, 4
    s = torch.randn(b, m, n, generator=gen, dtype=dtype)
    g0 = torch.stack([torch.randperm(n, generator=gen) for _ in range(b)])
    g1 = torch.argsort(g0, dim=1)
    with_bins = torch.full((b, m + 1, n + 1), -1e12, dtype=dtype)
    with_bins[:, :m, :n] = s  # dustbins that never beat a real entry
    assert torch.allclose(gap_loss(s, g0, g1, dustbin=False), gap_loss(with_bins, g0, g1), atol=tol)


def test_gap_loss_without_dustbin_of_an_item_without_matches_is_zero(gen):
    s = torch.randn(1, 3, 4, generator=gen, dtype=torch.float64, requires_grad=True)
    loss = gap_loss(s, torch.full((1, 3), -1), torch.full((1, 4), -1), dustbin=False)
    loss.backward()
    assert float(loss.detach()) == 0.0 and torch.isfinite(s.grad).all()


def test_learned_bin_layout_and_gradient(gen, dtype):
    b, m, n = 2, 3, 4
    log_s = torch.randn(b, m, n, generator=gen, dtype=dtype).clamp_max(-0.1)
    sm = torch.tensor([[True, True, True], [True, True, False]])
    tm = torch.ones(b, n, dtype=torch.bool)
    alpha = torch.tensor(-0.7, requires_grad=True)  # float32 parameter, any score dtype
    out = learned_bin_log_scores(log_s, alpha, sm, tm)
    assert out.shape == (b, m + 1, n + 1) and out.dtype == dtype
    ref = unassigned_log_scores(log_s, sm, tm)  # the same layout and padding, other dustbin values
    real = ref > -1e11
    assert torch.equal(out[:, :m, :n][real[:, :m, :n]], log_s[real[:, :m, :n]])
    assert torch.equal(out <= -1e11, ref <= -1e11)
    bins = real.clone()
    bins[:, :m, :n] = False
    assert torch.all(out[bins] == alpha.detach().to(dtype))
    w = torch.randn(out.shape, generator=gen, dtype=dtype)
    (out * w).sum().backward()
    assert torch.allclose(alpha.grad.double(), w[bins].sum().double(), atol=1e-5)
    with pytest.raises(ValueError, match="bin_score"):
        learned_bin_log_scores(log_s, torch.zeros(2), sm, tm)


# ---------------------------------------------------------------------------------------------- the layer


def _match(layer: MatchingLayer, seed: int = 3, m: int = 20, gt: bool = True):
    gen = torch.Generator().manual_seed(seed)
    src = torch.rand(2, m, 3, generator=gen)
    T = random_transform(2, max_angle=0.4, max_translation=0.1, generator=gen)
    tgt = apply_transform(T, src)[:, torch.randperm(m, generator=gen)]
    fs, ft = torch.randn(2, m, 16, generator=gen), torch.randn(2, m, 16, generator=gen)
    layer.begin()
    layer.gt_transform = T if gt else None
    scores, record = layer.match(src, tgt, fs, ft)
    return scores, record, T, src, tgt


def _layer(seed: int = 0, **kw) -> MatchingLayer:
    torch.manual_seed(seed)
    return MatchingLayer("imatcher", CFG, **kw)


def test_learned_dustbin_adds_one_trained_parameter_and_changes_nothing_else():
    base, learned = _layer(), _layer(dustbin="learned")
    names = dict(learned.named_parameters())
    assert set(names) - set(dict(base.named_parameters())) == {"bin_score"}
    assert "bin_score" in learned.state_dict() and float(learned.bin_score) == pytest.approx(BIN_SCORE_INIT)
    for key, value in base.state_dict().items():  # the iMatcher starts from the same weights
        assert torch.equal(value, learned.state_dict()[key])
    s0, r0, T, *_ = _match(base)
    s1, r1, *_ = _match(learned)
    assert torch.equal(s0, s1)  # S does not depend on the bin
    loss = record_gap_loss(r1, T, 0.05)
    loss.backward()
    assert learned.bin_score.grad is not None and float(learned.bin_score.grad.abs()) > 0
    expected = gap_loss(learned_bin_log_scores(r1.log_scores, learned.bin_score), *_gt(r1, T), 0.5)
    assert torch.equal(loss, expected)
    assert not torch.equal(loss, record_gap_loss(r0, T, 0.05))


def _gt(record, T, threshold=0.05):
    return ground_truth_matches(record.src_xyz, record.tgt_xyz, record.ground_truth(T), threshold)


def test_no_dustbin_loss_is_the_dustbin_free_gap_loss_of_log_s():
    layer = _layer(dustbin="none")
    assert sum(p.numel() for p in layer.parameters()) == sum(p.numel() for p in _layer().parameters())
    _, record, T, *_ = _match(layer)
    loss = record_gap_loss(record, T, 0.05)
    assert torch.equal(loss, gap_loss(record.log_scores, *_gt(record, T), 0.5, dustbin=False))
    with pytest.raises(ValueError, match="no dustbin layout"):
        _ = record.log_scores_with_dustbin
    record.dustbin = "unassigned"
    assert not torch.equal(loss, record_gap_loss(record, T, 0.05))


def test_dustbin_options_are_checked():
    with pytest.raises(ValueError, match="iMatcher only"):
        MatchingLayer("sinkhorn", dustbin="learned")
    with pytest.raises(ValueError, match="unknown dustbin"):
        MatchingLayer("imatcher", CFG, dustbin="bin")


def _hand_dual_softmax(record) -> torch.Tensor:
    s_hat = record.result.initial_scores
    return torch.softmax(s_hat, dim=2) * torch.softmax(s_hat, dim=1)


def test_dual_softmax_selection_is_mutual_top1_of_the_hand_dual_softmax():
    layer = _layer(binarize=True).eval()
    scores, record, T, src, tgt = _match(layer, gt=False)
    hand = _hand_dual_softmax(record)
    assert torch.allclose(record.ranking_log_scores("dual_softmax").exp(), hand, atol=1e-6)
    assert torch.equal(record.ranking_log_scores("S"), record.log_scores)
    # default: S
    assert torch.equal(layer.binarized_scores(scores), scores)
    base_keep = mutual_top1_mask(record.selection_scores)
    assert torch.equal(base_keep, mutual_top1_mask(scores))
    with evaluation_selection(layer, "dual_softmax"):
        scores, record, *_ = _match(layer, gt=False)
        assert record.selection == "dual_softmax"
        keep = mutual_top1_mask(record.selection_scores)
        assert torch.equal(keep, mutual_top1_mask(hand))
        transform, _ = layer.solve(scores, src, tgt)
        ref, _, _ = mutual_top1_procrustes(record.selection_scores, src, tgt)  # tau-free weights too
        assert torch.equal(transform, ref)
        ir = record_inlier_ratio(record, T, 0.05)
        moved = apply_transform(T, src)
        good = (keep & (torch.cdist(moved, tgt) < 0.05)).sum(dim=(1, 2)) / keep.sum(dim=(1, 2)).clamp_min(1)
        assert torch.allclose(ir, good.to(ir.dtype))
        layer.train()  # training ignores the selection
        assert torch.equal(layer.binarized_scores(scores), scores)
        layer.eval()
    assert layer.selection == "S"  # switched back


def test_dual_softmax_selection_drops_tau():
    """S = tau_i tau_j DS: a low tau_j moves row 0's top-1 under S, never under the dual softmax."""
    from types import SimpleNamespace

    from imatcher_core.plugin.layer import MatchRecord

    s_hat = torch.tensor([[[3.0, 2.9, 0.0], [0.0, 0.0, 3.0], [2.9, 3.0, 0.0]]])
    ds = torch.softmax(s_hat, 2) * torch.softmax(s_hat, 1)
    tau_tgt = torch.tensor([0.1, 1.0, 1.0])
    tau_src = torch.ones(3)
    log_s = (tau_src[:, None] * tau_tgt[None, :] * ds).log()
    ones = torch.ones(1, 3, dtype=torch.bool)
    eye = torch.eye(4).expand(1, 4, 4)
    record = MatchRecord("imatcher", log_s, torch.zeros(1, 3, 3), torch.zeros(1, 3, 3), ones, ones, eye,
                         result=SimpleNamespace(initial_scores=s_hat))  # fmt: skip
    assert mutual_top1_mask(record.selection_scores)[0].nonzero().tolist() == [[1, 2], [2, 1]]  # S: (0, 0) lost
    record.selection = "dual_softmax"
    assert mutual_top1_mask(record.selection_scores)[0].nonzero().tolist() == [[0, 0], [1, 2], [2, 1]]
    assert torch.allclose(record.selection_scores, ds)


def test_selection_is_checked():
    sink = MatchingLayer("sinkhorn")
    with pytest.raises(ValueError, match="S_hat"), evaluation_selection(sink, "dual_softmax"):
        pass  # pragma: no cover
    with pytest.raises(ValueError, match="unknown selection"), evaluation_selection(sink, "tau"):
        pass  # pragma: no cover
    with evaluation_selection(sink, "S"):
        assert sink.selection == "S"


# ---------------------------------------------------------------------------------------------- config and CLI


def test_train_config_and_cli_reach_the_options():
    cfg = TrainConfig(imatcher_dustbin="learned", matcher_config={"k": 4})
    assert matcher_options(cfg) == {"k": 4, "dustbin": "learned"}
    assert matcher_options(TrainConfig(matcher_config={"k": 4})) == {"k": 4}  # the default adds nothing
    assert matcher_options(TrainConfig(matcher="sinkhorn", imatcher_dustbin="none")) == {}
    with pytest.raises(ValueError, match="imatcher_dustbin"):
        matcher_options(TrainConfig(imatcher_dustbin="bin"))
    assert TrainConfig.from_dict(cfg.to_dict()).imatcher_dustbin == "learned"

    parser = build_parser()
    args = parser.parse_args(["train", "--imatcher-dustbin", "none", "--train-warp", "predicted", "--score-scale",
                              "sqrt_d", "--gap-threshold", "0.07", "--matcher-d", "32", "--epochs", "3"])  # fmt: skip
    cfg = config_from_args(args)
    assert cfg.imatcher_dustbin == "none" and cfg.gap_threshold == 0.07 and cfg.epochs == 3
    assert cfg.matcher_config == {"feature_dim": 32, "score_scale": "sqrt_d", "use_gt_in_training": False}
    default = config_from_args(parser.parse_args(["train"]))
    assert default.imatcher_dustbin == "unassigned" and "use_gt_in_training" not in default.matcher_config
    args = parser.parse_args(["compare", "--selection", "dual_softmax", "--budget-ranking", "S", "--train-warp", "gt"])
    assert (args.selection, args.budget_ranking) == ("dual_softmax", "S")
    assert config_from_args(args, matcher="imatcher").matcher_config == {"use_gt_in_training": True}
    assert parser.parse_args(["compare"]).selection == "S" and parser.parse_args(["compare"]).budget_ranking is None
    with pytest.raises(SystemExit):
        parser.parse_args(["compare", "--selection", "tau"])


# ---------------------------------------------------------------------------------------------- adapters


def _adapter(name: str):
    pytest.importorskip("learning3d")
    from imatcher_core.experiments.train.build import build_patched_model
    from imatcher_core.experiments.train.config import load_adapter

    overrides = {"emb_dims": 16} if name == "dcp" else {"num_neighbors": 8}
    cfg = TrainConfig(adapter=name, model_overrides=overrides, matcher_config={"feature_dim": 16, "k": 4})
    return load_adapter(name), cfg, build_patched_model


@pytest.mark.parametrize("name", ["dcp", "rpmnet"])
def test_adapters_train_the_learned_bin_and_keep_it(name):
    adapter, cfg, build = _adapter(name)
    torch.set_num_threads(1)
    from imatcher_core.experiments.train.batches import collate_pairs
    from imatcher_core.experiments.train.loop import _TrainStep

    net, _ = build(TrainConfig(**{**cfg.__dict__, "imatcher_dustbin": "learned"}))
    keys = [k for k in net.state_dict() if k.endswith("bin_score")]
    assert len(keys) == 1
    default, _ = build(cfg)
    assert set(net.state_dict()) - set(default.state_dict()) == set(keys)
    loss, _, _ = _TrainStep(net, adapter, name, 0.1, 0.5, 0.0)(collate_pairs(toy_pairs(name)))
    loss.backward()
    bins = [p for k, p in net.named_parameters() if k.endswith("bin_score")]
    assert len(bins) == 1 and bins[0].grad is not None and float(bins[0].grad.abs()) > 0
    none, _ = build(TrainConfig(**{**cfg.__dict__, "imatcher_dustbin": "none"}))
    assert set(none.state_dict()) == set(default.state_dict())
    loss, _, _ = _TrainStep(none, adapter, name, 0.1, 0.5, 0.0)(collate_pairs(toy_pairs(name)))
    assert all(r.dustbin == "none" for r in adapter.last_matches(none)) and torch.isfinite(loss)


@pytest.mark.parametrize("name", ["dcp", "rpmnet"])
def test_evaluate_dual_softmax_selection_and_budget_ranking(name):
    from imatcher_core.experiments.evaluate.objects import evaluate

    adapter, cfg, build = _adapter(name)
    torch.set_num_threads(1)
    net, _ = build(cfg)
    data = toy_pairs(name)
    kw = dict(progress=False, batch_size=2, picture_indices=())
    base = evaluate(net, adapter, data, **kw)
    assert (base.settings["selection"], base.settings["budget_ranking"]) == ("S", "S")
    dual = evaluate(net, adapter, data, selection="dual_softmax", **kw)
    assert (dual.settings["selection"], dual.settings["budget_ranking"]) == ("dual_softmax", "dual_softmax")
    only_budget = evaluate(net, adapter, data, budget_ranking="dual_softmax", **kw)
    assert only_budget.per_pair["rre"] == base.per_pair["rre"] and only_budget.per_pair["ir"] == base.per_pair["ir"]
    assert only_budget.ir_vs_k == dual.ir_vs_k
    # by hand, on the last forward (the whole data set in one batch): the tau-free dual softmax of S_hat
    record = adapter.last_match(net)
    hand = _hand_dual_softmax(record)
    keep = mutual_top1_mask(hand)
    assert dual.per_pair["num_mutual"] == keep.sum(dim=(1, 2)).tolist()
    gt = torch.stack([d["transform"] for d in data])
    step_gt = record.ground_truth(gt)
    for n, value in dual.ir_vs_k.items():
        corr = topk_correspondences(hand.log(), n)
        assert value == pytest.approx(float(correspondence_inlier_ratio(corr, record.src_xyz, record.tgt_xyz,
                                                                        step_gt, 0.1).double().mean()))  # fmt: skip
    if name == "dcp":  # one matching step: the pose is the mutual top-1 Procrustes of the dual softmax
        T, _, _ = mutual_top1_procrustes(hand, record.src_xyz, record.tgt_xyz)
        from imatcher_core.metrics import registration_errors

        rre = registration_errors(T.to(gt.dtype), gt)["rre"]
        assert torch.allclose(torch.tensor(dual.per_pair["rre"], dtype=torch.float64), rre.double(), atol=1e-3)
    assert dual.per_pair != base.per_pair
    # the Sinkhorn arm has no S_hat
    sink, _ = build(TrainConfig(**{**cfg.__dict__, "matcher": "sinkhorn"}))
    with pytest.raises(ValueError, match="S_hat"):
        evaluate(sink, adapter, data, selection="dual_softmax", **kw)
    with pytest.raises(ValueError, match="S_hat"):
        evaluate(sink, adapter, data, budget_ranking="dual_softmax", **kw)


def test_compare_records_the_selection_and_trains_the_bin(tmp_path):
    pytest.importorskip("learning3d")
    from imatcher_core.experiments.compare.command import compare

    torch.set_num_threads(1)
    base = tiny_train_config(tmp_path / "cache", tmp_path / "unused", epochs=1, imatcher_dustbin="learned")
    compare(base, out_dir=tmp_path / "cmp", eval_batch_size=2, selection="dual_softmax", budget_ranking="S")
    record = json.loads((tmp_path / "cmp" / "results.json").read_text())
    assert [(r["selection"], r["budget_ranking"]) for r in record["runs"]] == [("S", "S"), ("dual_softmax", "S")]
    assert record["selection"]["selection_option"] == "dual_softmax"
    assert record["results"][1]["settings"]["selection"] == "dual_softmax"
    assert [r["config"]["imatcher_dustbin"] for r in record["runs"]] == ["learned", "learned"]
    history = record["runs"][1]["train_history"]
    assert "bin_score" in history[-1] and math.isfinite(history[-1]["bin_score"])
    assert "bin_score" not in record["runs"][0]["train_history"][-1]  # the Sinkhorn arm has none
    assert "selection dual_softmax" in (tmp_path / "cmp" / "table.md").read_text()


def test_a_checkpoint_from_before_the_dustbin_option_resumes_as_the_default():
    from imatcher_core.experiments.train.config import comparable as _comparable

    old = TrainConfig().to_dict()
    del old["imatcher_dustbin"]
    assert _comparable(old) == _comparable(TrainConfig().to_dict())
    assert _comparable(old) != _comparable(TrainConfig(imatcher_dustbin="learned").to_dict())
