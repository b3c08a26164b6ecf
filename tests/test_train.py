"""Training runner: loss goes down, resume is bit-exact, logs/checkpoints/final model, CLI wiring."""

from __future__ import annotations

import contextlib
import json
import math

import pytest
import torch

from imatcher_core.experiments.cli import build_parser
from imatcher_core.experiments.datasets.options import DataOptions
from imatcher_core.experiments.datasets.resolve import resolve_data
from imatcher_core.experiments.testing import tiny_train_config as tiny
from imatcher_core.experiments.train.batches import collate_pairs
from imatcher_core.experiments.train.build import build_patched_model, load_trained_model
from imatcher_core.experiments.train.command import config_from_args
from imatcher_core.experiments.train.config import data_options_for, load_adapter
from imatcher_core.experiments.train.loop import _TrainStep, pose_loss, train
from imatcher_core.plugin.testing import hide_cuda

pytest.importorskip("learning3d")


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("imatcher-cache")




def _states_equal(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_loss_decreases_on_a_fixed_batch(cache, tmp_path):
    torch.set_num_threads(1)
    cfg = tiny(cache, tmp_path / "x")
    bundle = resolve_data(cfg.data, data_options_for(cfg), cache_dir=cfg.cache_dir)
    batch = collate_pairs([bundle.train[i] for i in range(4)])
    net, _ = build_patched_model(cfg)
    step = _TrainStep(net, load_adapter("dcp"), "dcp", 0.05, 0.5, 0.0)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    losses = []
    for _ in range(6):
        opt.zero_grad()
        loss, gap, _ = step(batch)
        loss.backward()
        opt.step()
        losses.append(float(gap))
    assert losses[-1] < losses[0], losses


def test_resume_is_bit_exact(cache, tmp_path):
    torch.set_num_threads(1)
    full = train(tiny(cache, tmp_path / "full"))
    assert full.finished and (tmp_path / "full" / "model.pt").exists()

    # killed after epoch 1, then resumed
    part = train(tiny(cache, tmp_path / "part", stop_after_epochs=1))
    assert not part.finished and not (tmp_path / "part" / "model.pt").exists()
    resumed = train(tiny(cache, tmp_path / "part", resume=True))
    assert resumed.finished
    assert _states_equal(full.model.state_dict(), resumed.model.state_dict())

    # killed in the middle of epoch 1 (2 steps per epoch; checkpoint every step)
    mid = train(tiny(cache, tmp_path / "mid", save_every_steps=1, stop_after_steps=1))
    assert not mid.finished
    ck = torch.load(tmp_path / "mid" / "checkpoints" / "last.pt", weights_only=True)
    assert (ck["epoch"], ck["step_in_epoch"], ck["global_step"]) == (0, 1, 1)
    resumed_mid = train(tiny(cache, tmp_path / "mid", save_every_steps=1, resume=True))
    assert _states_equal(full.model.state_dict(), resumed_mid.model.state_dict())

    logs = [json.loads(line) for line in (tmp_path / "mid" / "metrics.jsonl").read_text().splitlines()]
    ref = [json.loads(line) for line in (tmp_path / "full" / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in logs] == [1, 2]
    for a, b in zip(logs, ref):
        assert a["loss"] == pytest.approx(b["loss"], rel=1e-9) and a["global_step"] == b["global_step"]
        assert a["lr"] == b["lr"]
    assert ref[1]["lr"] == pytest.approx(ref[0]["lr"] * 0.95)

    # resuming a finished run trains nothing and returns the same weights
    again = train(tiny(cache, tmp_path / "full", resume=True))
    assert _states_equal(full.model.state_dict(), again.model.state_dict())

    # the final model loads with weights_only and rebuilds the same network
    net, cfg = load_trained_model(tmp_path / "full" / "model.pt")
    assert cfg.matcher == "imatcher" and not net.training
    assert _states_equal(full.model.state_dict(), net.state_dict())


def test_resume_refuses_another_configuration(cache, tmp_path):
    train(tiny(cache, tmp_path / "r", stop_after_epochs=1, epochs=2))
    with pytest.raises(ValueError, match=r"another configuration \(seed: 0 -> 5\); resume with the same options"):
        train(tiny(cache, tmp_path / "r", resume=True, epochs=2, seed=5))


def test_backbone_identical_across_matchers(cache, tmp_path):
    _, fp_a = build_patched_model(tiny(cache, tmp_path, matcher="sinkhorn"))
    _, fp_b = build_patched_model(tiny(cache, tmp_path, matcher="imatcher"))
    _, fp_c = build_patched_model(tiny(cache, tmp_path, matcher="imatcher", seed=1))
    assert fp_a == fp_b != fp_c


def test_pose_losses_vanish_at_the_ground_truth():
    T = torch.eye(4).repeat(2, 1, 1)
    T[:, :3, 3] = torch.tensor([0.1, -0.2, 0.3])
    src = torch.randn(2, 10, 3)
    for name in ("dcp", "rpmnet"):
        assert float(pose_loss(name, T, T, src)) == pytest.approx(0.0, abs=1e-7)
        assert float(pose_loss(name, torch.eye(4).repeat(2, 1, 1), T, src)) > 0


def test_cli_arguments_build_the_config():
    args = build_parser().parse_args(["train", "--adapter", "rpmnet", "--matcher", "sinkhorn", "--quick",
                                      "--epochs", "3", "--matcher-k", "8", "--data", "synthetic-tudl"])  # fmt: skip
    cfg = config_from_args(args)
    assert (cfg.adapter, cfg.matcher, cfg.epochs, cfg.matcher_config["k"]) == ("rpmnet", "sinkhorn", 3, 8)
    assert data_options_for(cfg).normals  # RPMNet's PPF features need normals
    dcp = config_from_args(build_parser().parse_args(["train", "--adapter", "dcp", "--num-src", "64"]))
    assert data_options_for(dcp).num_tgt == 64  # learning3d's DCP needs clouds of one size


def test_estimator_option_reaches_the_patch_and_defaults_per_matcher(cache, tmp_path):
    from imatcher_core.plugin.layer import estimator_of

    assert config_from_args(build_parser().parse_args(["train"])).estimator == "default"
    args = build_parser().parse_args(["compare", "--adapter", "rpmnet", "--estimator", "mutual_top1"])
    assert config_from_args(args, matcher="imatcher").estimator == "mutual_top1"
    with pytest.raises(SystemExit):
        build_parser().parse_args(["train", "--estimator", "soft"])
    rpm = dict(adapter="rpmnet", model_overrides={"num_neighbors": 8}, matcher_config={"feature_dim": 16, "k": 4})
    expected = {("sinkhorn", "default"): "native", ("imatcher", "default"): "mutual_top1",
                ("sinkhorn", "mutual_top1"): "mutual_top1", ("imatcher", "native"): "native"}
    for (matcher, estimator), want in expected.items():
        net, _ = build_patched_model(tiny(cache, tmp_path, matcher=matcher, estimator=estimator, **rpm))
        assert estimator_of(net) == want, (matcher, estimator)
    for matcher in ("sinkhorn", "imatcher"):  # DCP: mutual top-1 for both arms by default
        assert estimator_of(build_patched_model(tiny(cache, tmp_path, matcher=matcher))[0]) == "mutual_top1"


@pytest.mark.cuda
@pytest.mark.parametrize("adapter", ["dcp", "rpmnet"])
def test_training_steps_on_device(device, adapter, cache, tmp_path):
    """A few :func:`train` steps with ``device`` set: the model and its checkpoints live there, the
    losses are finite and the first epoch's loss is the CPU run's (same seed, data and order)."""
    torch.set_num_threads(1)
    extra = {"model_overrides": {"num_neighbors": 8, "emb_dims": 16}, "data_options": DataOptions(
        num_src=32, num_tgt=48, synth_train_frames=2, synth_test_frames=1, synth_image_size=(160, 120),
        max_rotation_deg=30.0)} if adapter == "rpmnet" else {}  # fmt: skip
    runs = {}
    for name, where in (("cpu", "cpu"), ("device", str(device))):
        cfg = tiny(cache, tmp_path / name, adapter=adapter, epochs=1, device=where, save_every_steps=1, **extra)
        with hide_cuda() if where == "cpu" else contextlib.nullcontext():  # learning3d's DGCNN picks cuda
            runs[name] = train(cfg)
    dev = runs["device"]
    assert dev.finished and len(dev.history) == 1
    assert all(p.device.type == device.type for p in dev.model.parameters())
    loss = dev.history[0]["loss"]
    assert math.isfinite(loss) and loss == pytest.approx(runs["cpu"].history[0]["loss"], rel=1e-3)
    initial, _ = build_patched_model(tiny(cache, tmp_path / "init", adapter=adapter, **extra))
    moved = [not torch.equal(a.detach().cpu(), b) for a, b in zip(dev.model.parameters(), initial.parameters())]
    assert any(moved)  # the optimiser stepped
    net, _ = load_trained_model(tmp_path / "device" / "model.pt", device=device)
    assert _states_equal({k: v.cpu() for k, v in net.state_dict().items()},
                         {k: v.cpu() for k, v in dev.model.state_dict().items()})
