"""The gap loss's GT-match rule (ours, ``--gt-matches``): "nearest" is MDGAT's, "mutual" keeps mutual pairs only."""

from __future__ import annotations

import pytest
import torch

from imatcher_core.correspondences import ground_truth_matches
from imatcher_core.experiments.cli import build_parser
from imatcher_core.experiments.train.command import config_from_args
from imatcher_core.experiments.train.config import TrainConfig
from imatcher_core.experiments.train.config import check_ranges as _check_ranges
from imatcher_core.experiments.train.config import comparable as _comparable
from imatcher_core.geometry import apply_transform, random_transform
from imatcher_core.losses import gap_loss
from imatcher_core.matcher import IMatcherConfig
from imatcher_core.plugin.layer import GT_MATCHES, MatchingLayer, record_gap_loss, set_gt_matches

CFG = IMatcherConfig(feature_dim=16, k=4)


def _record(layer: MatchingLayer, m: int = 24):
    """A matching step whose target is a jittered half of the source: several sources share a nearest target."""
    gen = torch.Generator().manual_seed(5)
    src = torch.rand(2, m, 3, generator=gen, dtype=torch.float64)
    T = random_transform(2, max_angle=0.3, max_translation=0.1, generator=gen, dtype=torch.float64)
    tgt = apply_transform(T, src[:, : m // 2]) + 0.01 * torch.randn(2, m // 2, 3, generator=gen, dtype=torch.float64)
    layer.double().begin()
    layer.gt_transform = T
    fs = torch.randn(2, m, 16, generator=gen, dtype=torch.float64)
    ft = torch.randn(2, m // 2, 16, generator=gen, dtype=torch.float64)
    _, record = layer.match(src, tgt, fs, ft)
    return record, T


@pytest.mark.parametrize("matcher", ["imatcher", "sinkhorn"])
def test_mutual_rule_trains_on_the_mutual_gt_matches_only(matcher):
    torch.manual_seed(0)
    layer = MatchingLayer(matcher, CFG if matcher == "imatcher" else None)
    assert layer.gt_matches == GT_MATCHES[0] == "nearest"
    logits = torch.randn(2, 24, 12, dtype=torch.float64) if matcher == "sinkhorn" else None
    if logits is not None:  # the Sinkhorn layer needs the host's logits
        gen = torch.Generator().manual_seed(5)
        src = torch.rand(2, 24, 3, generator=gen, dtype=torch.float64)
        T = random_transform(2, max_angle=0.3, max_translation=0.1, generator=gen, dtype=torch.float64)
        tgt = apply_transform(T, src[:, :12])
        layer.begin()
        _, nearest = layer.match(src, tgt, logits=logits)
    else:
        nearest, T = _record(layer)
    radius = 0.3
    g0, g1 = ground_truth_matches(nearest.src_xyz, nearest.tgt_xyz, nearest.ground_truth(T), radius)
    m0, m1 = ground_truth_matches(nearest.src_xyz, nearest.tgt_xyz, nearest.ground_truth(T), radius, mutual=True)
    assert int((g0 >= 0).sum()) > int((m0 >= 0).sum()) > 0  # shared nearest targets: fewer mutual positives
    assert torch.equal(record_gap_loss(nearest, T, radius), gap_loss(nearest.log_scores_with_dustbin, g0, g1, 0.5))
    set_gt_matches(layer, "mutual")
    if logits is not None:
        layer.begin()
        _, mutual = layer.match(src, tgt, logits=logits)
    else:
        mutual, _ = _record(layer)
    assert mutual.gt_matches == "mutual" and torch.equal(mutual.log_scores, nearest.log_scores)
    loss = record_gap_loss(mutual, T, radius)
    assert torch.equal(loss, gap_loss(mutual.log_scores_with_dustbin, m0, m1, 0.5))
    assert not torch.equal(loss, record_gap_loss(nearest, T, radius))


def test_set_gt_matches_is_checked():
    layer = MatchingLayer("imatcher", CFG)
    with pytest.raises(ValueError, match="unknown gt_matches 'one_to_one'"):
        set_gt_matches(layer, "one_to_one")
    with pytest.raises(ValueError, match="needs a model patched by an adapter with a MatchingLayer"):
        set_gt_matches(torch.nn.Linear(2, 2), "mutual")
    assert set_gt_matches(torch.nn.Linear(2, 2), "nearest") is not None  # the default needs nothing
    assert "gt_matches" not in str(layer.state_dict().keys())  # a training setting, not a weight


def test_train_config_and_cli_reach_the_rule():
    parser = build_parser()
    assert config_from_args(parser.parse_args(["train"])).gt_matches == "nearest"
    cfg = config_from_args(parser.parse_args(["compare", "--gt-matches", "mutual"]), matcher="imatcher")
    assert cfg.gt_matches == "mutual" and TrainConfig.from_dict(cfg.to_dict()).gt_matches == "mutual"
    with pytest.raises(SystemExit):
        parser.parse_args(["train", "--gt-matches", "all"])
    bad = TrainConfig(gt_matches="all")
    with pytest.raises(ValueError, match="gt_matches must be one of"):
        _check_ranges(bad, {"epochs": 1, "batch_size": 1, "lr_decay_every": 1, "lr": 1e-4, "gap_margin": 0.5,
                            "weight_decay": 0.0, "gap_threshold": None, "lr_decay": 0.95})  # fmt: skip
    old = TrainConfig().to_dict()
    del old["gt_matches"]  # a checkpoint from before the option resumes as the default
    assert _comparable(old) == _comparable(TrainConfig().to_dict())
    assert _comparable(old) != _comparable(TrainConfig(gt_matches="mutual").to_dict())


@pytest.mark.parametrize("name", ["dcp", "rpmnet"])
def test_build_patched_model_sets_the_rule_on_every_layer_of_both_arms(name):
    pytest.importorskip("learning3d")
    from imatcher_core.experiments.train.build import build_patched_model
    from imatcher_core.plugin.layer import matching_layers

    overrides = {"emb_dims": 16} if name == "dcp" else {"num_neighbors": 8}
    for matcher in ("imatcher", "sinkhorn"):
        cfg = TrainConfig(adapter=name, matcher=matcher, model_overrides=overrides, gt_matches="mutual",
                          matcher_config={"feature_dim": 16, "k": 4} if matcher == "imatcher" else {})  # fmt: skip
        net, _ = build_patched_model(cfg)
        layers = matching_layers(net)
        assert layers and all(layer.gt_matches == "mutual" for layer in layers)
        default, _ = build_patched_model(TrainConfig(adapter=name, matcher=matcher, model_overrides=overrides))
        assert all(layer.gt_matches == "nearest" for layer in matching_layers(default))
