"""The user's own GeoTransformer experiment in ``imatcher train/compare`` (``--upstream-src/-experiment``).

Run against the stand-in checkout under ``tests/standin`` (own code: upstream's experiment layout, ``make_cfg``,
``create_model``, ``OverallLoss``, and ``geotransformer.utils.data``'s stacked-mode collate and neighbour
calibration with upstream's signatures). ``test_geotr_upstream.py`` runs the same A/B on a real checkout.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import imatcher_geotransformer as geotr
import pytest
import torch
from imatcher_geotransformer import upstream as checkout

from imatcher_core.experiments.datasets.options import DataOptions
from imatcher_core.experiments.datasets.resolve import resolve_data
from imatcher_core.experiments.train.command import add_arguments, config_from_args, parse_upstream_cfg
from imatcher_core.experiments.train.config import TrainConfig
from imatcher_core.plugin.testing import isolated_import_path

STANDIN = Path(__file__).parent / "standin"
NAME = "geotransformer.standin"
TINY_DATA = {"scene_point_limit": 500, "synth_scene_rooms": (1, 1, 1), "synth_scene_fragments": 6}
TINY_MATCHER = {"feature_dim": 16, "k": 4}


@pytest.fixture
def standin_checkout():
    """The stand-in checkout importable (its ``geotransformer`` package), removed again afterwards."""
    with isolated_import_path(STANDIN, ("geotransformer",)):
        yield STANDIN


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    cache = tmp_path_factory.mktemp("scene-cache")
    opts = DataOptions(**TINY_DATA, max_train_pairs=3, max_test_pairs=2)
    return resolve_data("synthetic-3dmatch", opts, cache_dir=cache), cache


def _overrides(limits=None, **cfg):
    out = {"upstream_src": str(STANDIN), "upstream_experiment": NAME}
    if cfg:
        out["upstream_cfg"] = cfg
    if limits is not None:
        out["neighbor_limits"] = limits
    return out


def test_load_experiment_keeps_bare_module_names_free(standin_checkout):
    exp = checkout.load_experiment(STANDIN, NAME)
    assert exp.name == NAME and exp.root == STANDIN.resolve()
    assert not any(n in sys.modules for n in ("config", "model", "loss", "backbone"))
    assert f"imatcher_upstream.{NAME}.model" in sys.modules
    assert checkout.load_experiment(str(STANDIN), NAME) is exp  # cached
    cfg = checkout.experiment_config(exp, {"model.num_points_in_patch": 9})
    assert cfg.model.num_points_in_patch == 9 and exp.make_cfg().model.num_points_in_patch == 12  # a copy


def test_no_checkout_named_says_how_to_name_one(monkeypatch):
    monkeypatch.delenv(checkout.SOURCE_ENV, raising=False)
    with pytest.raises(ValueError, match="--upstream-src PATH or set IMATCHER_GEOTRANSFORMER_SRC"):
        checkout.resolve_source(None)


def test_checkout_errors_name_what_is_wrong(standin_checkout, tmp_path, monkeypatch):
    monkeypatch.delenv(checkout.SOURCE_ENV, raising=False)
    assert checkout.resolve_source(None) == STANDIN.resolve()  # nothing named: the importable package's checkout
    with pytest.raises(FileNotFoundError, match=r"is not a GeoTransformer checkout: no geotransformer/__init__\.py"):
        checkout.resolve_source(tmp_path)
    with pytest.raises(FileNotFoundError, match=r"its experiments: \['geotransformer.standin'\]"):
        checkout.load_experiment(STANDIN, "geotransformer.3dmatch.nope")
    with pytest.raises(KeyError, match=r"has no model\.no_such_field"):
        checkout.experiment_config(checkout.load_experiment(STANDIN, NAME), {"model.no_such_field": 1})
    other = tmp_path / "other"
    (other / "geotransformer").mkdir(parents=True)
    (other / "geotransformer" / "__init__.py").write_text("")
    (other / "experiments" / NAME).mkdir(parents=True)
    (other / "experiments" / NAME / "model.py").write_text("")
    with pytest.raises(ImportError, match="already imported from"):
        checkout.load_experiment(other, NAME)


def test_env_variable_names_the_checkout(standin_checkout, monkeypatch):
    monkeypatch.setenv(checkout.SOURCE_ENV, str(STANDIN))
    out = geotr.upstream_overrides("3dmatch", None, NAME, {"model.num_points_in_patch": 10})
    assert out == {"upstream_src": str(STANDIN.resolve()), "upstream_experiment": NAME,
                   "upstream_cfg": {"model.num_points_in_patch": 10}}  # fmt: skip
    with pytest.raises(FileNotFoundError, match=r"no experiments/geotransformer\.3dmatch"):
        geotr.upstream_overrides("3dmatch", None, None)  # the preset's default experiment is not in the stand-in


def test_build_model_options(standin_checkout):
    net = geotr.build_model("3dmatch", **_overrides())
    assert type(net).__name__ == "GeoTransformer" and net.training
    assert checkout.upstream_state(net).neighbor_limits is None
    assert not any(k.startswith("_imatcher") for k in net.state_dict())  # upstream's state dict, nothing added
    with pytest.raises(TypeError, match=r"mini-model option\(s\) \['hidden_dim'\]"):
        geotr.build_model("3dmatch", hidden_dim=8, **_overrides())
    with pytest.raises(ValueError, match="without upstream_experiment"):
        geotr.build_model("3dmatch", upstream_src=str(STANDIN))
    with pytest.raises(ValueError, match="3 backbone stages"):
        geotr.build_model("3dmatch", **_overrides(limits=[5, 5]))


def test_forward_needs_calibrated_limits_then_runs_both_arms(standin_checkout, scenes):
    bundle, _ = scenes
    limits = geotr.overrides_from_data("3dmatch", _overrides(), bundle.train)["neighbor_limits"]
    assert len(limits) == 3 and all(isinstance(n, int) and n > 0 for n in limits)
    assert geotr.overrides_from_data("3dmatch", _overrides(limits=limits), bundle.train) == {}
    assert geotr.overrides_from_data("3dmatch", {}, bundle.train) == {}  # the mini model needs nothing
    item = bundle.train[0]
    exp = checkout.load_experiment(STANDIN, NAME)
    raw = exp.collate([checkout.upstream_item(item["tgt"], item["src"], item["transform"])], 3, 0.05, 0.125, limits)
    assert not all(t.is_contiguous() for t in raw["neighbors"])  # upstream's column slices, which KPConv views
    uncalibrated = geotr.build_model("3dmatch", **_overrides())
    with pytest.raises(RuntimeError, match="neighbour limits are not calibrated"):
        geotr.estimate(uncalibrated, [item["src"]], [item["tgt"]])
    for matcher in ("sinkhorn", "imatcher"):
        torch.manual_seed(0)
        net = geotr.build_model("3dmatch", **_overrides(limits=limits))
        geotr.patch(net, matcher, preset="3dmatch", **(TINY_MATCHER if matcher == "imatcher" else {}))
        geotr.set_ground_truth(net, item["transform"][None])
        T = geotr.estimate(net, [item["src"]], [item["tgt"]])
        assert T.shape == (1, 4, 4) and torch.isfinite(T).all()
        data, out = geotr.last_outputs(net)[0]
        assert all(t.is_contiguous() for t in data["neighbors"])  # moved as upstream's .cuda() copy would
        loss = geotr.gap_loss(net, item["transform"][None], threshold=0.1)
        expected = checkout.upstream_state(net).loss(out, data)["loss"]
        assert torch.allclose(loss, expected)
        loss.backward()
        if matcher == "imatcher":
            grads = [p.grad for n, p in net.named_parameters() if n.startswith("imatcher.")]
            assert grads and all(g is not None and torch.isfinite(g).all() for g in grads)


def test_coarse_oracle_uses_gt_superpoints_with_every_module_in_eval(standin_checkout, scenes):
    bundle, _ = scenes
    limits = geotr.overrides_from_data("3dmatch", _overrides(), bundle.train)["neighbor_limits"]
    net = geotr.build_model("3dmatch", **_overrides(limits=limits))
    geotr.patch(net, "imatcher", preset="3dmatch", **TINY_MATCHER)
    net.eval()
    seen = []
    net.imatcher.register_forward_pre_hook(lambda m, args: seen.append(m.training))
    item = bundle.test[0]
    geotr.set_ground_truth(net, item["transform"][None])
    with torch.no_grad():
        geotr.estimate(net, [item["src"]], [item["tgt"]], coarse_oracle=True)
    _, out = geotr.last_outputs(net)[0]
    assert not any(m.training for m in net.modules())  # restored
    assert seen and not any(seen)  # the matcher ran in eval: no GT reached it
    gt = out["gt_node_corr_indices"]
    got = out["ref_node_corr_knn_points"].shape[0]
    assert got == min(gt.shape[0], 16)  # the fine stage got the GT superpoint pairs (num_targets = 16)


def _args(*extra: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return parser.parse_args(["--adapter", "geotransformer", *extra])


def test_command_line_options(standin_checkout):
    assert parse_upstream_cfg(["a.b=3", "c=x", "d=[1, 2]"]) == {"a.b": 3, "c": "x", "d": [1, 2]}
    with pytest.raises(ValueError, match="expected KEY=VALUE"):
        parse_upstream_cfg(["nonsense"])
    cfg = config_from_args(_args("--quick", "--upstream-src", str(STANDIN), "--upstream-experiment", NAME,
                                 "--upstream-cfg", "model.num_points_in_patch=10", "--matcher-k", "5"))
    assert cfg.model_overrides == {"upstream_src": str(STANDIN.resolve()), "upstream_experiment": NAME,
                                   "upstream_cfg": {"model.num_points_in_patch": 10}}  # fmt: skip
    assert cfg.matcher_config == {"k": 5}  # the quick size's mini-model widths do not apply; --matcher-k does
    assert cfg.epochs == geotr.SIZES["quick"]["train"]["epochs"]  # the quick size's schedule does
    with pytest.raises(ValueError, match="give --upstream-experiment or --upstream-src too"):
        config_from_args(_args("--upstream-cfg", "a=1"))
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    dcp = parser.parse_args(["--adapter", "dcp", "--upstream-experiment", NAME])
    with pytest.raises(ValueError, match="adapter 'dcp' has no upstream model"):
        config_from_args(dcp)


@pytest.mark.slow
def test_compare_on_the_checkout_with_init_and_load_dir(standin_checkout, scenes, tmp_path):
    from imatcher_core.experiments.compare.command import compare

    bundle, cache = scenes
    torch.manual_seed(5)
    donor = geotr.build_model("3dmatch", **_overrides())
    snapshot = tmp_path / "geotransformer-standin.pth.tar"  # upstream's snapshot layout
    torch.save({"epoch": 40, "iteration": 1000, "model": donor.state_dict()}, snapshot)
    base = TrainConfig(adapter="geotransformer", preset="3dmatch", epochs=1, lr=1e-3, gap_threshold=0.1,
                       data_options=DataOptions(**TINY_DATA, max_train_pairs=3, max_test_pairs=2),
                       model_overrides=_overrides(), matcher_config=TINY_MATCHER, cache_dir=str(cache),
                       init_checkpoint=str(snapshot), progress=False, threads=1)  # fmt: skip
    with pytest.warns(UserWarning, match=r"loaded \d+ tensor\(s\); \d+ iMatcher weight\(s\) missing"):
        result = compare(base, out_dir=tmp_path / "cmp", plots=False)
    table = (tmp_path / "cmp" / "table.md").read_text()
    assert f"GeoTransformer experiment `{NAME}`" in table and "initialised from" in table
    record = json.loads((tmp_path / "cmp" / "results.json").read_text())
    assert record["model"].startswith("GeoTransformer experiment") and record["identical_initial_backbone"]
    for run in record["runs"]:
        assert len(run["config"]["model_overrides"]["neighbor_limits"]) == 3
    saved = json.loads((tmp_path / "cmp" / "train" / "imatcher" / "config.json").read_text())
    assert saved["config"]["model_overrides"]["neighbor_limits"] == record["runs"][0]["config"]["model_overrides"][
        "neighbor_limits"]
    assert set(record["paired"]["iMatcher"]) >= {"pir", "fmr", "ir", "ir@250", "rr", "rre", "rte", "ir_gtc"}
    again = compare(base, out_dir=tmp_path / "again", load_dir=tmp_path / "cmp", plots=False)  # --load-dir
    assert all(r["source"].endswith("model.pt") for r in again.record["runs"])
    assert again.results[1].per_pair["ir"] == result.results[1].per_pair["ir"]


def test_cpu_cuda_shim_gives_contiguous_tensors_as_a_gpu_copy_would():
    table = torch.arange(12).reshape(3, 4)[:, :2]  # a column slice, as upstream's radius_search returns
    assert not table.is_contiguous()
    with geotr.upstream_compat(weights_only_env=False, kdtree_n_jobs=False, cuda_on_cpu=True):
        moved = table.cuda()
        assert moved.is_contiguous() and moved.view(-1).tolist() == [0, 1, 4, 5, 8, 9]
        whole = torch.ones(3)
        assert whole.cuda() is whole


@pytest.mark.parametrize("kind", ["3dmatch", "kitti"])
def test_augmentation_keeps_the_ground_truth(kind, standin_checkout):
    from types import SimpleNamespace as ns

    import numpy as np
    from geotransformer.utils.pointcloud import random_sample_rotation

    train = ns(use_augmentation=True, augmentation_noise=0.0, augmentation_rotation=1.0)
    if kind == "kitti":
        train.augmentation_min_scale, train.augmentation_max_scale, train.augmentation_shift = 0.8, 1.2, 2.0
    rng = np.random.default_rng(0)
    src = rng.normal(size=(50, 3)).astype(np.float32)
    T = np.eye(4, dtype=np.float32)
    T[:3, :3] = random_sample_rotation(1.0)
    T[:3, 3] = [0.3, -1.0, 2.0]
    ref = src @ T[:3, :3].T + T[:3, 3]
    for seed in range(4):
        np.random.seed(seed)  # noqa: NPY002
        r2, s2, T2 = checkout.augment_pair(ns(train=train), ref, src, T, random_sample_rotation)
        np.testing.assert_allclose(s2 @ T2[:3, :3].T + T2[:3, 3], r2, atol=1e-4 * (1 + np.abs(r2).max()))
        assert not np.allclose(r2, ref) or not np.allclose(s2, src)  # something moved
        np.testing.assert_allclose(T2[:3, :3] @ T2[:3, :3].T, np.eye(3), atol=1e-5)
    train.augmentation_noise = 0.01
    np.random.seed(0)  # noqa: NPY002
    r2, s2, T2 = checkout.augment_pair(ns(train=train), ref, src, T, random_sample_rotation)
    scale = 1.2 if kind == "kitti" else 1.0
    residual = np.linalg.norm(s2 @ T2[:3, :3].T + T2[:3, 3] - r2, axis=1)
    assert 0 < residual.max() <= np.sqrt(3) * 0.01 * scale + 1e-4  # two cubes of width 0.01 at most


def test_training_forward_augments_and_evaluation_does_not(standin_checkout, scenes):
    bundle, _ = scenes
    limits = geotr.overrides_from_data("3dmatch", _overrides(), bundle.train)["neighbor_limits"]
    item = bundle.train[0]
    net = geotr.build_model("3dmatch", **_overrides(limits=limits))
    geotr.patch(net, "sinkhorn", preset="3dmatch")
    geotr.set_ground_truth(net, item["transform"][None])
    geotr.estimate(net, [item["src"]], [item["tgt"]])
    data, _ = geotr.last_outputs(net)[0]
    assert not torch.allclose(data["transform"], item["transform"])  # augmented, GT following
    ir = geotr.inlier_ratio(net, item["transform"][None], 0.1)  # judged against the augmented GT
    assert ir.shape == (1,)
    net.eval()
    with torch.no_grad():
        geotr.estimate(net, [item["src"]], [item["tgt"]], coarse_oracle=True)
    data, _ = geotr.last_outputs(net)[0]
    torch.testing.assert_close(data["transform"], item["transform"])
    off = geotr.build_model("3dmatch", **_overrides(limits=limits, **{"train.use_augmentation": False}))
    geotr.patch(off, "sinkhorn", preset="3dmatch")
    geotr.set_ground_truth(off, item["transform"][None])
    geotr.estimate(off, [item["src"]], [item["tgt"]])
    torch.testing.assert_close(geotr.last_outputs(off)[0][0]["transform"], item["transform"])


@pytest.mark.slow
def test_train_calibrates_once_and_resumes(standin_checkout, scenes, tmp_path):
    from imatcher_core.experiments.train.loop import train

    _, cache = scenes
    cfg = TrainConfig(adapter="geotransformer", preset="3dmatch", epochs=2, lr=1e-3, gap_threshold=0.1,
                      data_options=DataOptions(**TINY_DATA, max_train_pairs=3, max_test_pairs=2),
                      model_overrides=_overrides(), matcher_config=TINY_MATCHER, cache_dir=str(cache),
                      progress=False, threads=1, out_dir=str(tmp_path / "run"), stop_after_epochs=1)  # fmt: skip
    first = train(cfg)
    assert first.epochs_run == 1
    saved = json.loads((tmp_path / "run" / "config.json").read_text())["config"]["model_overrides"]
    assert len(saved["neighbor_limits"]) == 3
    from dataclasses import replace

    second = train(replace(cfg, resume=True, stop_after_epochs=None))  # the same limits again: the resume is accepted
    assert second.epochs_run == 1 and second.history[-1]["epoch"] == 2


def test_imatcher_confidence_threshold_reaches_the_imatcher_arm_only(standin_checkout):
    from imatcher_core.experiments.compare.arms import variants
    from imatcher_core.experiments.train.config import comparable, matcher_options

    cfg = config_from_args(_args("--quick", "--imatcher-confidence-threshold", "0.01"))
    sinkhorn, imatcher = (c for _, _, c in variants(cfg))
    assert matcher_options(imatcher)["confidence_threshold"] == 0.01
    assert "confidence_threshold" not in matcher_options(sinkhorn)
    unset = TrainConfig.from_dict({**cfg.to_dict(), "imatcher_confidence_threshold": None})
    assert comparable(cfg.to_dict()) == comparable(unset.to_dict())  # an evaluation option: a resume may change it
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    with pytest.raises(ValueError, match="adapter 'dcp' has no fine matching threshold"):
        config_from_args(parser.parse_args(["--adapter", "dcp", "--imatcher-confidence-threshold", "0.01"]))
    with pytest.raises(SystemExit):
        parser.parse_args(["--adapter", "geotransformer", "--imatcher-confidence-threshold", "1.0"])
