"""The balanced selection (ours): mutual top-1 on S after one row-then-column normalisation."""

from __future__ import annotations

import json

import pytest
import torch

from imatcher_core.assignment import MASKED_LOG_SCORE, log_balanced_assignment
from imatcher_core.experiments.testing import tiny_train_config, toy_pairs
from imatcher_core.experiments.train.config import TrainConfig
from imatcher_core.pose import mutual_top1_mask


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_every_valid_column_sums_to_one_and_padding_stays_masked(dtype):
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 5, 7, generator=g, dtype=dtype) * 4
    src_mask = torch.ones(2, 5, dtype=torch.bool)
    tgt_mask = torch.ones(2, 7, dtype=torch.bool)
    src_mask[1, 3:], tgt_mask[1, 5:] = False, False
    out = log_balanced_assignment(x, src_mask, tgt_mask)
    assert out.dtype == dtype and torch.isfinite(out).all()
    cols = out.exp().sum(dim=1)
    torch.testing.assert_close(cols[0], torch.ones(7, dtype=dtype))
    torch.testing.assert_close(cols[1, :5], torch.ones(5, dtype=dtype))  # padded rows gave no mass
    assert (out[1, 3:] == MASKED_LOG_SCORE).all() and (out[1, :, 5:] == MASKED_LOG_SCORE).all()
    # a shift of a whole row leaves it unchanged (the row step normalises it away)
    shifted = x + torch.arange(5, dtype=dtype)[None, :, None]
    torch.testing.assert_close(log_balanced_assignment(shifted, src_mask, tgt_mask), out)


def test_a_hub_column_gives_its_second_row_back():
    s = torch.tensor([[[0.9, 0.1], [0.8, 0.2]]], dtype=torch.float64)  # both rows peak on column 0
    assert int(mutual_top1_mask(s).sum()) == 1
    balanced = log_balanced_assignment(s.log()).exp()
    assert mutual_top1_mask(balanced)[0].tolist() == [[True, False], [False, True]]


def test_gradients_are_finite_even_for_equal_and_masked_entries():
    x = torch.zeros(1, 4, 3, dtype=torch.float64, requires_grad=True)  # all ties
    src_mask = torch.tensor([[True, True, False, False]])
    log_balanced_assignment(x, src_mask, None).exp().sum().backward()
    assert torch.isfinite(x.grad).all()


@pytest.mark.parametrize(
    ("bad", "match"),
    [(torch.full((1, 2, 2), float("nan")), "log_scores"), (torch.zeros(2, 2), "log_scores"),
     (torch.zeros(1, 0, 2), "non-empty")],
)  # fmt: skip
def test_bad_inputs_name_the_argument(bad, match):
    with pytest.raises(ValueError, match=match):
        log_balanced_assignment(bad)


def test_bad_mask_names_the_argument():
    with pytest.raises(ValueError, match="tgt_mask"):
        log_balanced_assignment(torch.zeros(1, 2, 3), None, torch.ones(1, 4, dtype=torch.bool))


@pytest.mark.parametrize("name", ["dcp", "rpmnet"])
@pytest.mark.parametrize("matcher", ["imatcher", "sinkhorn"])
def test_evaluate_balanced_selects_the_mutual_pairs_of_the_balanced_s(name, matcher):
    pytest.importorskip("learning3d")
    from imatcher_core.experiments.evaluate.objects import evaluate
    from imatcher_core.experiments.train.build import build_patched_model
    from imatcher_core.experiments.train.config import load_adapter

    torch.manual_seed(0)
    torch.set_num_threads(1)
    overrides = {"emb_dims": 16} if name == "dcp" else {"num_neighbors": 8}
    cfg = TrainConfig(adapter=name, matcher=matcher, model_overrides=overrides,
                      matcher_config={"feature_dim": 16, "k": 4})  # fmt: skip
    adapter, (net, _) = load_adapter(name), build_patched_model(cfg)
    data = toy_pairs(name)
    kw = dict(progress=False, batch_size=len(data), picture_indices=())
    plain = evaluate(net, adapter, data, **kw)
    record = adapter.last_match(net)
    assert plain.per_pair["num_mutual"] == mutual_top1_mask(record.scores).sum(dim=(1, 2)).tolist()
    balanced = evaluate(net, adapter, data, selection="balanced", **kw)
    assert (balanced.settings["selection"], balanced.settings["budget_ranking"]) == ("balanced", "balanced")
    record = adapter.last_match(net)
    hand = log_balanced_assignment(record.log_scores, record.src_mask, record.tgt_mask).exp()
    assert balanced.per_pair["num_mutual"] == mutual_top1_mask(hand).sum(dim=(1, 2)).tolist()
    # the model is left as it was: the next plain evaluation is the first one again
    again = evaluate(net, adapter, data, **kw)
    for key in ("rre", "ir", "num_mutual", "ir@250"):
        assert again.per_pair[key] == plain.per_pair[key]


def test_compare_applies_balanced_to_both_arms(tmp_path):
    pytest.importorskip("learning3d")
    from imatcher_core.experiments.compare.command import compare

    torch.set_num_threads(1)
    base = tiny_train_config(tmp_path / "cache", tmp_path / "train", epochs=1)
    compare(base, out_dir=tmp_path / "cmp", eval_batch_size=2, selection="balanced", plots=False)
    record = json.loads((tmp_path / "cmp" / "results.json").read_text())
    assert [(r["selection"], r["budget_ranking"]) for r in record["runs"]] == [("balanced", "balanced")] * 2
