"""The trainer protocol of the GeoTransformer adapter: the mini model patched unchanged, its losses, the scene data,
the scene-level evaluation and a tiny end-to-end ``compare``."""

from __future__ import annotations

import json
import math
import pickle
from dataclasses import replace
from pathlib import Path

import imatcher_geotransformer as geotr
import numpy as np
import pytest
import torch
from imatcher_geotransformer.mini import MiniConfig, MiniGeoTransformer, build_data_dict, grid_subsample

from imatcher_core.experiments import registry
from imatcher_core.experiments.datasets.options import DataOptions, parse_data_spec
from imatcher_core.experiments.datasets.resolve import resolve_data
from imatcher_core.experiments.evaluate.scenes import information_rmse
from imatcher_core.experiments.train.config import TrainConfig, data_spec_for

TINY = {"voxel_size": 0.05, "hidden_dim": 16, "output_dim": 16, "num_neighbors": 8, "num_points_in_patch": 12,
        "num_correspondences": 16, "num_targets": 16, "ground_truth_matching_radius": 0.1}  # fmt: skip
TINY_MATCHER = {"feature_dim": 16, "k": 4}
TINY_DATA = {"scene_point_limit": 800, "synth_scene_rooms": (1, 1, 1), "synth_scene_fragments": 6}


def _pair(seed: int = 0, n: int = 900) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A box-room corner scanned twice: ``(ref, src, transform src -> ref)``."""
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(n, 2, generator=g) * 1.5
    planes = [torch.stack([u[:, 0], u[:, 1], torch.zeros(n)], 1), torch.stack([u[:, 0], torch.zeros(n), u[:, 1]], 1),
              torch.stack([torch.zeros(n), u[:, 0], u[:, 1]], 1)]  # fmt: skip
    ref = torch.cat([p[: n // 3] for p in planes])
    angle = 0.4
    rot = torch.tensor([[math.cos(angle), -math.sin(angle), 0.0], [math.sin(angle), math.cos(angle), 0.0],
                        [0.0, 0.0, 1.0]])  # fmt: skip
    t = torch.tensor([0.1, -0.2, 0.05])
    src = (ref - t) @ rot  # ref = R src + t
    transform = torch.eye(4)
    transform[:3, :3], transform[:3, 3] = rot, t
    return ref, src + 0.002 * torch.randn(src.shape, generator=g), transform


def _model(matcher: str | None, seed: int = 0) -> MiniGeoTransformer:
    torch.manual_seed(seed)
    net = geotr.build_model("3dmatch", **TINY)
    if matcher is not None:
        torch.manual_seed(seed + 1)
        geotr.patch(net, matcher, preset="3dmatch", **TINY_MATCHER)
    return net


def test_trainer_protocol_and_default_data():
    assert registry.is_trainable(geotr)
    assert "geotransformer" in registry.trainable_adapters()
    assert data_spec_for(TrainConfig(adapter="geotransformer")) == "synthetic-3dmatch"
    assert data_spec_for(TrainConfig(adapter="geotransformer", preset="kitti")) == "synthetic-kitti"
    assert data_spec_for(TrainConfig(adapter="dcp")) == "synthetic-tudl"
    assert parse_data_spec("synthetic-3dmatch") == ("synthetic-3dmatch", None)
    assert parse_data_spec("synthetic-kitti") == ("synthetic-kitti", None)
    assert parse_data_spec("3dmatch:/x") == ("3dmatch", "/x")
    assert parse_data_spec("kitti:/y") == ("kitti", "/y")


def test_grid_levels_and_contract():
    ref, src, transform = _pair()
    cfg = MiniConfig(**TINY)
    dd = build_data_dict(ref, src, transform, cfg)
    sizes = [int(p.shape[0]) for p in dd["points"]]
    assert sizes == sorted(sizes, reverse=True) and len(sizes) == cfg.num_stages
    assert all(int(lv.sum()) == s for lv, s in zip(dd["lengths"], sizes))
    sub = grid_subsample(ref, 0.2)
    assert torch.unique(torch.floor(sub / 0.2), dim=0).shape[0] == sub.shape[0]


@pytest.mark.parametrize("matcher", ["sinkhorn", "imatcher"])
def test_mini_model_patched_both_arms(matcher):
    ref, src, transform = _pair()
    net = _model(matcher)
    assert geotr.is_patched(net)
    dd = build_data_dict(ref, src, transform, net.config)
    for training in (True, False):
        net.train(training)
        out = net(dd)
        p, k = out["ref_node_corr_knn_masks"].shape
        assert out["matching_scores"].shape == (p, k + 1, k + 1) and p > 0
        assert out["estimated_transform"].shape == (4, 4)
        assert out["ref_corr_points"].shape == out["src_corr_points"].shape
        assert ("gt_node_corr_indices" in out) == training


def test_sinkhorn_arm_equals_unpatched():
    ref, src, transform = _pair()
    plain = _model(None).eval()
    patched = _model(None).eval()
    geotr.patch(patched, "sinkhorn")
    dd = build_data_dict(ref, src, transform, plain.config)
    a, b = plain(dd), patched(dd)
    torch.testing.assert_close(a["matching_scores"], b["matching_scores"])
    torch.testing.assert_close(a["estimated_transform"], b["estimated_transform"])


@pytest.mark.parametrize("matcher", ["sinkhorn", "imatcher"])
def test_one_training_step_reaches_the_matcher(matcher):
    ref, src, transform = _pair()
    net = _model(matcher).train()
    geotr.set_ground_truth(net, transform[None])
    geotr.estimate(net, src[None], ref[None])
    loss = geotr.gap_loss(net, transform[None], 0.1)
    assert torch.isfinite(loss) and loss.item() > 0
    loss.backward()
    names = [n for n, p in net.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0]
    assert any(n.startswith("backbone.") for n in names)
    assert any(n.startswith("transformer.") for n in names)  # L_oc reaches the superpoint features
    if matcher == "imatcher":
        assert any(n.startswith("imatcher.") for n in names)
    else:
        assert "optimal_transport.alpha" in names


def test_the_protocol_records_through_the_kit_with_the_gt_as_given():
    from imatcher_core.plugin import CorrespondenceRecord

    ref, src, transform = _pair()
    near = transform.clone()
    near[0, 1] += 3e-4  # rounded as published poses are: the kit would otherwise make it an exact rotation
    net = _model("sinkhorn").train()
    geotr.set_ground_truth(net, near[None])
    assert geotr.ADAPTER.record(net).state["gt"].equal(near[None])  # kept as given, in the patch record
    geotr.estimate(net, src[None], ref[None])
    assert geotr.last_outputs(net)[0][0]["transform"].equal(near)  # what the model's GT pairs come from
    record = geotr.last_match(net)
    assert isinstance(record, CorrespondenceRecord) and record.matcher == "sinkhorn" and record.own_gt is None
    (r, s, c), = geotr.last_correspondences(net)
    (r2, s2, c2), = record.pairs()
    assert r2 is r and s2 is s and c2 is c and len(r) > 0
    ir = geotr.inlier_ratio(net, near[None], 0.1)
    by_hand = ((r - (s @ near[:3, :3].T + near[:3, 3])).norm(dim=-1) < 0.1).double().mean()
    assert ir.dtype == torch.float64 and ir.tolist() == [by_hand.item()] and 0 < by_hand < 1
    with pytest.raises(TypeError, match="no gap loss"):
        geotr.ADAPTER.training_loss(net, transform[None], 0.1)
    with pytest.raises(ValueError, match="not patched"):  # the GT lives in the patch record
        geotr.set_ground_truth(_model(None), near[None])


def test_losses_behave():
    ref, src, transform = _pair()
    net = _model("sinkhorn").train()
    out = net(build_data_dict(ref, src, transform, net.config))
    l_m = geotr.point_matching_loss(out, transform, 0.1)
    l_oc = geotr.overlap_circle_loss(out)
    assert torch.isfinite(l_m) and torch.isfinite(l_oc) and l_m > 0 and l_oc >= 0
    # the circle loss is lower when every positive pair shares its feature
    good = dict(out)
    idx = out["gt_node_corr_indices"]
    src_feats = torch.nn.functional.normalize(torch.randn_like(out["src_feats_c"]), dim=1)
    ref_feats = torch.nn.functional.normalize(torch.randn_like(out["ref_feats_c"]), dim=1)
    ref_feats[idx[:, 0]] = src_feats[idx[:, 1]]
    good.update(ref_feats_c=ref_feats, src_feats_c=src_feats)
    assert geotr.overlap_circle_loss(good) < geotr.overlap_circle_loss({**good, "ref_feats_c": ref_feats.flip(0)})


def test_information_rmse():
    info = np.zeros((6, 6))
    info[:3, :3] = np.eye(3) * 10
    info[0, 0] = 10
    gt = np.eye(4)
    assert information_rmse(gt, gt, info) == 0.0
    est = gt.copy()
    est[:3, 3] = [0.3, 0.0, 0.0]
    assert information_rmse(est, gt, info) == pytest.approx(0.3)
    assert information_rmse(np.full((4, 4), np.nan), gt, info) == math.inf


@pytest.fixture(scope="module")
def scene_cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("scene-cache")


def test_resolve_synthetic_3dmatch(scene_cache):
    opts = DataOptions(**TINY_DATA)
    bundle = resolve_data("synthetic-3dmatch", opts, cache_dir=scene_cache)
    assert bundle.kind == "3dmatch" and len(bundle.train) > 0 and len(bundle.test) > 0
    item = bundle.test[0]
    assert item["src"].shape[1] == 3 and item["src"].shape[0] <= 800
    assert item["info"].shape == (6, 6)  # the benchmark's gt.info rides along for the RR
    val = resolve_data("synthetic-3dmatch", replace(opts, eval_split="val"), cache_dir=scene_cache)
    assert "val.pkl" in val.roots["test"]


def test_resolve_kitti(tmp_path):
    rng = np.random.default_rng(0)
    (tmp_path / "downsampled" / "08").mkdir(parents=True)
    (tmp_path / "metadata").mkdir()
    scan = rng.uniform(-20, 20, size=(300, 3)).astype(np.float32)
    for f in (0, 1):
        np.save(tmp_path / "downsampled" / "08" / f"{f:06d}.npy", scan)
    items = [{"seq_id": 8, "frame0": 0, "frame1": 1, "transform": np.eye(4), "pcd0": "downsampled/08/000000.npy",
              "pcd1": "downsampled/08/000001.npy"}]  # fmt: skip
    for subset in ("train", "test"):
        with open(tmp_path / "metadata" / f"{subset}.pkl", "wb") as fh:
            pickle.dump(items, fh)
    bundle = resolve_data(f"kitti:{tmp_path}", DataOptions(scene_point_limit=100))
    assert bundle.kind == "kitti" and bundle.test[0]["src"].shape == (100, 3)


@pytest.mark.slow
def test_tiny_compare_end_to_end(scene_cache, tmp_path, monkeypatch):
    from imatcher_core.experiments.compare.command import compare
    from imatcher_core.plugin import get_patch

    seen: list[tuple[bool, bool, str | None]] = []  # (gradients on, training mode, matcher) of every forward
    forward = MiniGeoTransformer.forward

    def recording(self, data_dict):
        record = get_patch(self)
        seen.append((torch.is_grad_enabled(), self.training, record.options["matcher"] if record else None))
        return forward(self, data_dict)

    monkeypatch.setattr(MiniGeoTransformer, "forward", recording)
    base = TrainConfig(adapter="geotransformer", preset="3dmatch", epochs=1, lr=1e-3, gap_threshold=0.1,
                       data_options=DataOptions(**TINY_DATA, max_train_pairs=3, max_test_pairs=3),
                       model_overrides=TINY, matcher_config=TINY_MATCHER, cache_dir=str(scene_cache),
                       progress=False, threads=1)  # fmt: skip
    result = compare(base, out_dir=tmp_path / "cmp")
    table = (tmp_path / "cmp" / "table.md").read_text()
    assert "FMR" in table and "IR@250" in table and "RR" in table and "iMatcher" in table
    record = json.loads((tmp_path / "cmp" / "results.json").read_text())
    assert record["data"]["kind"] == "3dmatch" and record["identical_initial_backbone"]
    for run in record["runs"]:  # each arm's threshold, chosen on the validation split by one rule
        assert run["threshold"]["rule"] == "validation" and run["threshold"]["value"] is not None
        assert f"{run['label']} {run['threshold']['value']:g} (validation)" in table
    assert "RRE all pairs" in table and "RR@250" in table
    assert set(record["paired"]["iMatcher"]) >= {"pir", "fmr", "ir", "ir@250", "rr", "rre", "rte", "ir_gtc"}
    assert "PIR" in table and all(0.0 <= r.summary["PIR"] <= 1.0 for r in result.results)
    assert (tmp_path / "cmp" / "plots" / "ir_vs_correspondences.png").exists()
    sample = result.results[0].samples[0]  # the picture pairs keep the dense correspondences of their own forward
    assert sample["match_src"].shape == sample["match_tgt"].shape and sample["match_src"].shape[1] == 3
    assert sample["match_src"].shape[0] == len(sample["match_scores"]) > 0
    assert (tmp_path / "cmp" / "plots" / "matches_sinkhorn.png").exists()
    assert len(result.results) == 2 and result.results[0].summary["num_pairs"] == 3
    # both arms trained in training mode and evaluated in eval mode, without gradients (GeoTransformer's training
    # mode uses the GT superpoint pairs)
    evaluated = [(training, matcher) for grad, training, matcher in seen if not grad]
    assert {m for _, m in evaluated} == {"sinkhorn", "imatcher"} and not any(t for t, _ in evaluated)
    assert {m for grad, t, m in seen if grad and t} == {"sinkhorn", "imatcher"}
    again = compare(base, out_dir=tmp_path / "again", load_dir=tmp_path / "cmp", plots=False)  # --load-dir
    assert all(r["source"].endswith("model.pt") for r in again.record["runs"])
    assert again.results[1].per_pair["ir"] == result.results[1].per_pair["ir"]
    for before, now in zip(record["runs"], again.record["runs"]):  # the validation choice is not made again
        assert now["threshold"]["value"] == before["threshold"]["value"]
        assert now["threshold"]["reused_from"] == str(tmp_path / "cmp" / "results.json")
    assert "(validation, chosen before)" in (tmp_path / "again" / "table.md").read_text()


def test_upstream_compat_and_run_shim(tmp_path, monkeypatch, capsys):
    import os
    import textwrap

    import scipy.spatial

    from imatcher_core.experiments import cli

    monkeypatch.delenv("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", raising=False)
    original = scipy.spatial.cKDTree
    cuda = torch.Tensor.cuda
    with geotr.upstream_compat(cuda_on_cpu=True) as changed:
        assert os.environ["TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD"] == "1" and len(changed) == 3
        x = torch.ones(2)
        assert x.cuda() is x and torch.nn.Linear(2, 2).cuda().weight.device.type == "cpu"
        tree = scipy.spatial.cKDTree(np.random.default_rng(0).random((20, 3)))
        dist, _ = tree.query(np.zeros((2, 3)), k=1, n_jobs=-1)  # upstream's call, removed from scipy 1.9
        assert dist.shape == (2,)
    assert "TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD" not in os.environ and scipy.spatial.cKDTree is original
    assert torch.Tensor.cuda is cuda
    script = tmp_path / "probe.py"
    script.write_text(textwrap.dedent("""
        import os, sys
        from scipy.spatial import cKDTree
        cKDTree([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]]).query([[0.0, 0.0, 0.1]], k=1, n_jobs=-1)
        sys.exit(0 if os.environ.get("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD") == "1" else 3)
    """))  # builds no model: --allow-unpatched keeps the script's own status
    run = ["run", "--adapter", "geotransformer", "--allow-unpatched"]
    assert cli.main([*run, "--", str(script)]) == 0
    assert "compatibility shim" in capsys.readouterr().err
    assert cli.main([*run, "--no-compat", "--quiet", "--", str(script)]) == 1  # n_jobs fails without the shim


def test_export_upstream_state_dict():
    net = _model("imatcher")
    state = net.state_dict()
    assert any(k.startswith("imatcher.") for k in state)
    plain = geotr.export_upstream_state_dict(net)
    assert not any(k.startswith("imatcher.") for k in plain)
    fresh = geotr.build_model("3dmatch", **TINY)
    fresh.load_state_dict(plain, strict=True)  # what upstream's test.py does
    assert geotr.export_upstream_state_dict(state).keys() == plain.keys()
    with pytest.raises(RuntimeError, match="imatcher"):
        geotr.build_model("3dmatch", **TINY).load_state_dict(state, strict=True)


def test_coarse_oracle_uses_gt_superpoints_in_evaluation():
    ref, src, transform = _pair()
    net = _model("imatcher").eval()
    with pytest.raises(ValueError, match="needs the GT"):
        geotr.estimate(net, src[None], ref[None], coarse_oracle=True)
    geotr.set_ground_truth(net, transform[None])
    with torch.no_grad():
        geotr.estimate(net, src[None], ref[None], coarse_oracle=True)
    _, out = geotr.last_outputs(net)[0]
    assert "gt_node_corr_indices" in out
    gt = set(map(tuple, out["gt_node_corr_indices"].tolist()))
    pred = list(zip(out["ref_node_corr_indices"].tolist(), out["src_node_corr_indices"].tolist()))
    assert pred and all(p in gt for p in pred)


def test_coarse_precision_is_upstreams_pir():
    """PIR: 1 on the GT superpoint pairs, 0 under a GT that moves the source away; one value per pair."""
    ref, src, transform = _pair()
    net = _model(None).eval()
    geotr.patch(net, matcher="sinkhorn")
    geotr.set_ground_truth(net, transform[None])
    with torch.no_grad():
        geotr.estimate(net, src[None], ref[None], coarse_oracle=True)  # the GT superpoint pairs
    assert geotr.coarse_precision(net, transform[None]).tolist() == [1.0]
    away = transform.clone()
    away[:3, 3] += 100.0
    assert geotr.coarse_precision(net, away[None]).tolist() == [0.0]
    geotr.set_ground_truth(net, None)
    with torch.no_grad():
        geotr.estimate(net, src[None], ref[None])  # predicted pairs: the share of them that overlap
    _, out = geotr.last_outputs(net)[0]
    pir = float(geotr.coarse_precision(net, transform[None])[0])
    ref_owner = torch.cdist(out["ref_points_f"], out["ref_points_c"]).argmin(1)
    src_owner = torch.cdist(out["src_points_f"], out["src_points_c"]).argmin(1)
    moved = src @ transform[:3, :3].T + transform[:3, 3]
    moved_f = out["src_points_f"] @ transform[:3, :3].T + transform[:3, 3]
    close = torch.cdist(out["ref_points_f"], moved_f) < net.matching_radius
    expected = [bool(close[ref_owner == i][:, src_owner == j].any())
                for i, j in zip(out["ref_node_corr_indices"].tolist(), out["src_node_corr_indices"].tolist())]
    assert moved.shape == src.shape and pir == pytest.approx(sum(expected) / len(expected))
    with pytest.raises(ValueError, match="T_gt"):
        geotr.coarse_precision(net, transform.expand(2, 4, 4))


def test_kitti_sizes_use_the_kitti_grid_and_street_scans():
    import argparse

    from imatcher_core.experiments.train.command import add_arguments, config_from_args
    from imatcher_core.experiments.train.config import data_spec_for

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    for size, patch in (("quick", 32), ("cpu", 64)):
        cfg = config_from_args(parser.parse_args(["--adapter", "geotransformer", "--preset", "kitti", "--size", size]))
        assert cfg.model_overrides["voxel_size"] == 0.3 and cfg.model_overrides["num_points_in_patch"] == patch
        assert cfg.gap_threshold == 0.6 and data_spec_for(cfg) == "synthetic-kitti"
        indoor = config_from_args(parser.parse_args(["--adapter", "geotransformer", "--size", size]))
        assert indoor.model_overrides["voxel_size"] == 0.05 and data_spec_for(indoor) == "synthetic-3dmatch"
    assert cfg.data_options.synth_scene_rooms == (4, 1, 2) and cfg.matcher_config["k"] == 16
