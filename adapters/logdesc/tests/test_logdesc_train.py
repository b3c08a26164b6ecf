"""``imatcher train/compare --adapter logdesc`` against the stand-in checkout (CPU, float64, tiny sizes)."""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest
import torch
from imatcher_logdesc import build_model, estimate, gap_loss, input_settings, set_ground_truth

from imatcher_core.experiments.compare.command import compare
from imatcher_core.experiments.datasets.options import DataOptions
from imatcher_core.experiments.datasets.resolve import resolve_data
from imatcher_core.experiments.train.build import build_patched_model
from imatcher_core.experiments.train.config import TrainConfig, data_options_for
from imatcher_core.experiments.train.loop import train
from imatcher_core.plugin.testing import isolated_import_path

STANDIN = Path(__file__).parent / "standin"
SIZES = {"model_overrides": {"num_keypoints": 24, "patch_points": 12, "descriptor_dim": 12},
         "matcher_config": {"feature_dim": 16, "k": 4}}


@pytest.fixture
def standin_checkout(monkeypatch):
    """The stand-in as the user's LoGDesc checkout (IMATCHER_LOGDESC_SRC), imported in isolation."""
    monkeypatch.setenv("IMATCHER_LOGDESC_SRC", str(STANDIN))
    with isolated_import_path(STANDIN, ("models",)):
        yield STANDIN


def _cfg(tmp_path, name, **kw) -> TrainConfig:
    opts = DataOptions(synth_mvp_train=6, synth_mvp_test=3, synth_mvp_points=48)
    base = {"adapter": "logdesc", "preset": "mvp", "data": "synthetic-mvp", "data_options": opts, "epochs": 2,
            "batch_size": 2, "lr": 3e-3, "out_dir": str(tmp_path / name), "cache_dir": str(tmp_path / "cache"),
            "progress": False, "threads": 1, **SIZES}
    base.update(kw)
    return TrainConfig(**base)


def _fixed_loss(cfg: TrainConfig, net: torch.nn.Module) -> float:
    """Gap loss of the first training pairs (epoch-0 poses), the model in training mode."""
    bundle = resolve_data(cfg.data, data_options_for(cfg), seed=cfg.seed, cache_dir=cfg.cache_dir)
    items = [bundle.train[i] for i in range(4)]
    src, tgt = torch.stack([it["src"] for it in items]), torch.stack([it["tgt"] for it in items])
    gt = torch.stack([it["transform"] for it in items]).double()
    net.train()
    set_ground_truth(net, gt)
    with torch.no_grad():
        estimate(net, src, tgt)
        return float(gap_loss(net, gt, 0.05))


def test_data_options_and_presets(standin_checkout, tmp_path):
    cfg = _cfg(tmp_path, "opts")
    assert data_options_for(cfg).mvp_points is None  # full clouds: LoGDesc samples its keypoints
    net = build_model("mvp", num_keypoints=24, descriptor_dim=12)
    assert next(net.parameters()).dtype == torch.float64 and net.training
    assert input_settings(net).num_keypoints == 24
    with pytest.raises(TypeError, match="unknown build_model option"):
        build_model("mvp", emb_dims=3)


def test_train_lowers_the_gap_loss(standin_checkout, tmp_path):
    # the stand-in's descriptor is not rotation invariant: pairs with the GT rotation set to identity
    opts = DataOptions(synth_mvp_train=6, synth_mvp_test=3, synth_mvp_points=48, max_rotation_deg=0.0)
    cfg = _cfg(tmp_path, "run", epochs=4, data_options=opts)
    net0, _ = build_patched_model(cfg)
    before = _fixed_loss(cfg, net0)
    res = train(cfg)
    assert res.finished and len(res.history) == 4
    assert all(torch.isfinite(torch.tensor(r["gap_loss"])) for r in res.history)
    after = _fixed_loss(cfg, res.model)
    assert after < 0.9 * before, (before, after)


@pytest.mark.parametrize("matcher", ["imatcher", "sinkhorn"])
def test_resume_is_exact(standin_checkout, tmp_path, matcher):
    full = train(_cfg(tmp_path, f"full-{matcher}", matcher=matcher))
    part = train(_cfg(tmp_path, f"part-{matcher}", matcher=matcher, stop_after_steps=4))  # mid epoch 2 (3 steps/epoch)
    assert not part.finished
    rest = train(_cfg(tmp_path, f"part-{matcher}", matcher=matcher, resume=True))
    assert rest.finished
    a, b = full.model.state_dict(), rest.model.state_dict()
    assert set(a) == set(b) and all(torch.equal(a[k], b[k]) for k in a)
    assert [r["loss"] for r in full.history] == [r["loss"] for r in rest.history]


def test_compare_writes_a_table(standin_checkout, tmp_path):
    res = compare(_cfg(tmp_path, "unused", epochs=1), out_dir=tmp_path / "cmp")
    table = (tmp_path / "cmp" / "table.md").read_text()
    assert "| Sinkhorn |" in table and "| iMatcher |" in table and "L_RMSE" in table
    assert "mvp_test rule" in table and "mutual top-1" in table  # each arm's pose rule is named
    for r in res.results:
        assert r.kind == "mvp" and r.summary["num_pairs"] == 3
        assert 0.0 <= r.summary["RR"] <= 1.0


def test_init_checkpoint_loads_backbone_and_reports_once(standin_checkout, tmp_path):
    torch.manual_seed(5)
    published = build_model("mvp", descriptor_dim=12)
    ckpt = tmp_path / "best_model.pth"
    torch.save({f"module.{k}": v for k, v in published.state_dict().items()}, ckpt)  # DataParallel, as LoGDesc's
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = train(_cfg(tmp_path, "init", init_checkpoint=str(ckpt), epochs=1, lr=1e-12))
    reports = [str(w.message) for w in caught if "--init" in str(w.message) or "adapter's" in str(w.message)]
    assert len(reports) == 1, reports
    assert "iMatcher weight(s) missing" in reports[0] and "unexpected" not in reports[0]
    got = res.model.state_dict()
    for k, v in published.state_dict().items():  # lr 1e-12: still the published weights
        torch.testing.assert_close(got[k], v, rtol=1e-6, atol=1e-9)
    torch.save({"model": {"final_proj.weight": torch.zeros(3, 3, 1)}}, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="another shape"):
        train(_cfg(tmp_path, "bad", init_checkpoint=str(tmp_path / "bad.pt"), epochs=1))
