"""GeoTransformer's evaluator's conventions (scene_metrics, scene_estimators, scene_eval) on hand-made pairs."""

from __future__ import annotations

import math
import types

import numpy as np
import pytest
import torch
from torch import nn

from imatcher_core.experiments.evaluate.scene_estimators import ransac_pose, svd_pose
from imatcher_core.experiments.evaluate.scene_metrics import (
    correspondence_metrics,
    counted_pairs,
    registration_metrics,
    scene_summary,
)
from imatcher_core.experiments.evaluate.scenes import SceneEvalOptions, scene_evaluate
from imatcher_core.geometry import apply_transform


def _pose(angle_deg: float, t: tuple[float, float, float], axis: int = 2) -> torch.Tensor:
    a = math.radians(angle_deg)
    c, s = math.cos(a), math.sin(a)
    i, j = [k for k in range(3) if k != axis]
    T = torch.eye(4, dtype=torch.float64)
    T[i, i], T[i, j], T[j, i], T[j, j] = c, -s, s, c
    T[:3, 3] = torch.tensor(t, dtype=torch.float64)
    return T


def _per_pair(rows):
    keys = ("scene", "counted", "rr", "rre", "rte", "ir", "fmr")
    per = {k: [float(r[i]) for r in rows] for i, k in enumerate(keys)}
    n = len(rows)
    per.update(rmse=[0.1] * n, num_corr=[10.0] * n, time_ms=[1.0] * n, fallback_pose=[0.0] * n)
    return per


# scene, counted (non-consecutive), registered, RRE, RTE, IR, FMR
ROWS = [
    (0, 1, 1, 2.0, 0.10, 0.50, 1),
    (0, 1, 0, 90.0, 3.00, 0.01, 0),
    (0, 0, 1, 1.0, 0.05, 0.40, 1),  # consecutive: not in RR, nor in RRE / RTE
    (1, 1, 1, 4.0, 0.30, 0.20, 1),
]


def test_rr_per_scene_then_scenes_over_non_consecutive_pairs():
    s = scene_summary("3dmatch", _per_pair(ROWS), budgets=())
    assert s["RR"] == pytest.approx((0.5 + 1.0) / 2)  # scene 0: 1 of 2 counted; scene 1: 1 of 1
    assert s["RR_pairs"] == pytest.approx(2 / 3) and s["RR_all"] == pytest.approx(3 / 4)
    assert s["rr_pairs_counted"] == 3 and s["registered_pairs"] == 2


def test_rre_rte_over_registered_pairs_with_all_pairs_extra():
    s = scene_summary("3dmatch", _per_pair(ROWS), budgets=())
    assert s["RRE"] == pytest.approx((2.0 + 4.0) / 2)  # per scene over registered counted, then scenes
    assert s["RTE"] == pytest.approx((0.10 + 0.30) / 2)
    assert s["RRE_all"] == pytest.approx((2 + 90 + 1 + 4) / 4)
    assert s["FMR"] == pytest.approx((2 / 3 + 1) / 2)  # FMR / IR: every pair, per scene then scenes
    assert s["IR"] == pytest.approx(((0.5 + 0.01 + 0.4) / 3 + 0.2) / 2)
    assert s["IR_pairs"] == pytest.approx((0.5 + 0.01 + 0.4 + 0.2) / 4)


def test_pir_is_averaged_per_scene_as_ir():
    per = _per_pair(ROWS)
    per["pir"] = [0.8, 0.2, 0.6, 0.1]
    s = scene_summary("3dmatch", per, budgets=())
    assert s["PIR"] == pytest.approx(((0.8 + 0.2 + 0.6) / 3 + 0.1) / 2) and s["PIR_pairs"] == pytest.approx(0.425)
    assert "PIR" not in scene_summary("3dmatch", _per_pair(ROWS), budgets=())


def test_kitti_averages_over_pairs_not_scenes():
    s = scene_summary("kitti", _per_pair(ROWS), budgets=())
    assert s["RR"] == pytest.approx(2 / 3)  # the counted flag is the caller's; scenes are ignored
    assert s["RRE"] == pytest.approx((2.0 + 4.0) / 2)
    assert s["FMR"] == pytest.approx(3 / 4)


def test_no_registered_pair_gives_nan_rre():
    rows = [(0, 1, 0, 50.0, 2.0, 0.0, 0), (1, 1, 0, 70.0, 1.0, 0.0, 0)]
    s = scene_summary("3dmatch", _per_pair(rows), budgets=())
    assert s["RR"] == 0.0 and math.isnan(s["RRE"]) and s["RRE_all"] == pytest.approx(60.0)


def test_counted_pairs():
    assert counted_pairs("3dmatch", 0, 2) and not counted_pairs("3dmatch", 3, 4) and not counted_pairs("3dmatch", 3, 3)
    assert counted_pairs("kitti", 0, 1) and counted_pairs("3dmatch", None, None)


def test_registration_metrics_thresholds():
    gt = _pose(10.0, (1.0, 0.0, 0.0))
    src = torch.rand(50, 3, dtype=torch.float64)
    ok = registration_metrics("kitti", _pose(14.0, (2.5, 0.0, 0.0)), gt, src)
    assert ok["rre"] == pytest.approx(4.0) and ok["rte"] == pytest.approx(1.5) and ok["rr"] == 1.0
    assert registration_metrics("kitti", _pose(16.0, (1.0, 0.0, 0.0)), gt, src)["rr"] == 0.0
    assert registration_metrics("kitti", _pose(10.0, (3.1, 0.0, 0.0)), gt, src)["rr"] == 0.0
    near = registration_metrics("3dmatch", _pose(10.0, (1.1, 0.0, 0.0)), gt, src)
    assert near["rmse"] == pytest.approx(0.1) and near["rr"] == 1.0


def test_correspondence_metrics_top_n():
    res = torch.tensor([0.01, 0.5, 0.02, 0.9, 0.03], dtype=torch.float64)
    scores = torch.tensor([0.9, 0.8, 0.1, 0.7, 0.05])
    m = correspondence_metrics(res, scores, 0.1, (2, 3, 10))
    assert m["ir"] == pytest.approx(3 / 5) and m["num_corr"] == 5 and m["fmr"] == 1.0
    assert m["ir@2"] == pytest.approx(1 / 2) and m["ir@3"] == pytest.approx(1 / 3) and m["ir@10"] == m["ir"]


def test_ransac_recovers_a_known_pose_with_outliers():
    g = torch.Generator().manual_seed(0)
    gt = _pose(35.0, (0.4, -1.2, 0.3), axis=1)
    src = torch.rand(400, 3, generator=g, dtype=torch.float64) * 3.0
    ref = apply_transform(gt, src) + 0.005 * torch.randn(400, 3, generator=g, dtype=torch.float64)
    outliers = torch.rand(400, generator=g) < 0.7
    ref[outliers] = torch.rand(int(outliers.sum()), 3, generator=g, dtype=torch.float64) * 3.0
    T = ransac_pose(src, ref, iterations=5000, seed=1)
    assert torch.allclose(T, gt, atol=0.02)
    # the weighted SVD of all correspondences is pulled away by the outliers
    assert not torch.allclose(svd_pose(src, ref, torch.ones(400, dtype=torch.float64)), gt, atol=0.02)
    assert torch.equal(ransac_pose(src[:2], ref[:2]), torch.eye(4, dtype=torch.float64))
    # float32 far from the origin (KITTI-like coordinates): the test runs on centred points
    far = torch.tensor([60.0, -40.0, 2.0], dtype=torch.float64)
    T32 = ransac_pose((src + far).float(), (ref + far).float(), iterations=5000, seed=1).double()
    shift = torch.eye(4, dtype=torch.float64)
    shift[:3, 3] = far
    torch.testing.assert_close(T32, shift @ gt @ torch.linalg.inv(shift), atol=0.05, rtol=0)


def test_svd_pose_exact_on_clean_correspondences():
    gt = _pose(-20.0, (0.1, 0.2, 0.3), axis=0)
    src = torch.rand(30, 3, dtype=torch.float64)
    torch.testing.assert_close(svd_pose(src, apply_transform(gt, src), torch.rand(30, dtype=torch.float64)), gt)


class _Adapter(types.SimpleNamespace):
    """A stand-in adapter: the pose and correspondences of each pair are scripted."""


def _fake(pairs):
    """Adapter whose ``estimate`` returns the scripted pose of the pair with that source cloud."""
    state = {}

    def estimate(net, src, tgt, **_):
        key = float(src[0, 0, 0])
        T, ref_c, src_c, scores = pairs[key]
        state["last"] = (ref_c, src_c, scores)
        return T[None].float()

    return _Adapter(estimate=estimate, set_ground_truth=lambda net, T: None,
                    last_correspondences=lambda net: [state["last"]])  # fmt: skip


def test_scene_evaluate_end_to_end_with_ransac_and_budgets():
    g = torch.Generator().manual_seed(3)
    items, scripted = [], {}
    # (scene, frag0, frag1, model pose correct?)
    spec = [("a", 0, 2, True), ("a", 0, 1, True), ("a", 1, 4, False), ("b", 0, 3, True)]
    for i, (scene, f0, f1, correct) in enumerate(spec):
        gt = _pose(15.0 * (i + 1), (0.2 * i, 0.1, 0.0))
        src = torch.rand(300, 3, generator=g, dtype=torch.float64) * 2.0
        src[0, 0] = 10.0 + i  # the key of the scripted pair
        ref = apply_transform(gt, src)
        bad = torch.arange(300) >= 200  # 1/3 outliers, all with the lowest scores
        ref_c = ref.clone()
        ref_c[bad] += 1.0
        scores = torch.linspace(1.0, 0.01, 300, dtype=torch.float64)
        T_model = gt if correct else torch.eye(4, dtype=torch.float64)
        scripted[float(src[0, 0])] = (T_model, ref_c, src, scores)
        items.append({"src": src.float(), "tgt": ref.float(), "transform": gt.float(), "scene_name": scene,
                      "frag_id0": f0, "frag_id1": f1})  # fmt: skip
    net = nn.Linear(1, 1)
    adapter = _fake(scripted)
    per, summ, _, _, settings = scene_evaluate(net, adapter, items, kind="3dmatch", progress=False,
                                               topk_counts=(100, 250))  # fmt: skip
    assert per["counted"] == [1.0, 0.0, 1.0, 1.0]
    assert summ["RR"] == pytest.approx((0.5 + 1.0) / 2) and summ["RR_pairs"] == pytest.approx(2 / 3)
    assert summ["IR"] == pytest.approx(200 / 300) and summ["IR@100"] == 1.0 and summ["FMR@250"] == 1.0
    assert summ["RR@100"] == summ["RR"]  # lgr: the model's pose whatever the budget
    assert np.isfinite(summ["RRE"]) and summ["RRE"] < 0.05 and summ["RRE_all"] > 10.0
    assert summ["fallback_poses"] == 1.0 and settings["scene_estimator"] == "lgr"
    opts = SceneEvalOptions(kind="3dmatch", progress=False, topk_counts=(100,), scene_estimator="ransac",
                            ransac_iterations=2000)  # fmt: skip
    _, ransac, _, _, settings = scene_evaluate(net, adapter, items, options=opts)
    assert ransac["RR"] == 1.0 and ransac["RR@100"] == 1.0 and "RANSAC" in settings["estimator_label"]
    _, svd, _, _, _ = scene_evaluate(net, adapter, items, kind="3dmatch", progress=False, topk_counts=(100,),
                                     scene_estimator="svd")  # fmt: skip
    assert svd["RR@100"] == 1.0 and svd["RR"] < 1.0  # the outliers spoil the SVD of all, not of the best 100
    with pytest.raises(ValueError, match="scene_estimator"):
        scene_evaluate(net, adapter, items, kind="3dmatch", scene_estimator="icp")


def test_scene_evaluate_reads_the_adapters_pir_with_the_gt():
    g = torch.Generator().manual_seed(4)
    gt = _pose(20.0, (0.3, 0.0, 0.1))
    src = torch.rand(200, 3, generator=g, dtype=torch.float64)
    src[0, 0] = 7.0
    ref = apply_transform(gt, src)
    adapter = _fake({7.0: (gt, ref, src, torch.ones(200, dtype=torch.float64))})
    seen = []

    def coarse_precision(net, T_gt):
        seen.append(T_gt)
        return torch.tensor([0.25])

    adapter.coarse_precision = coarse_precision
    item = {"src": src.float(), "tgt": ref.float(), "transform": gt.float(), "scene_name": "a", "frag_id0": 0,
            "frag_id1": 2}  # fmt: skip
    per, summ, _, _, settings = scene_evaluate(nn.Linear(1, 1), adapter, [item], kind="3dmatch", progress=False,
                                               topk_counts=())  # fmt: skip
    assert per["pir"] == [0.25] and summ["PIR"] == 0.25 and settings["pir"]
    assert len(seen) == 1 and torch.allclose(seen[0][0], gt.float().double(), atol=1e-6)


def test_ransac_samples_are_distinct_and_uniform():
    from imatcher_core.experiments.evaluate.scene_estimators import _distinct_samples

    for n in (3, 4):
        idx = _distinct_samples(20000, 6, n, torch.Generator().manual_seed(3))
        assert idx.shape == (20000, n) and int(idx.min()) >= 0 and int(idx.max()) <= 5
        assert (idx.sort(1).values.diff(dim=1) > 0).all()  # n distinct indices per row
        # every index equally likely in every slot: 20000 / 6 per cell, binomial std ~ 53
        counts = torch.stack([torch.bincount(idx[:, j], minlength=6) for j in range(n)]).double()
        assert (counts - 20000 / 6).abs().max() < 6 * (20000 * (1 / 6) * (5 / 6)) ** 0.5


def test_ransac_uses_each_benchmarks_upstream_settings(monkeypatch):
    from imatcher_core.experiments.evaluate import scenes
    from imatcher_core.experiments.evaluate.scene_estimators import RANSAC_SETTINGS

    assert RANSAC_SETTINGS == {"3dmatch": (0.05, 3), "kitti": (0.3, 4)}  # upstream's experiment configs
    seen = []
    monkeypatch.setattr(scenes, "ransac_pose", lambda src, ref, **kw: seen.append(kw) or torch.eye(4))
    pts = torch.zeros(5, 3, dtype=torch.float64)
    for kind in ("3dmatch", "kitti"):
        opts = scenes.SceneEvalOptions(kind=kind, scene_estimator="ransac", ransac_iterations=7)
        scenes._pose(opts, torch.eye(4), pts, pts, torch.ones(5), seed=0)
    assert [(kw["distance"], kw["sample"], kw["iterations"]) for kw in seen] == [(0.05, 3, 7), (0.3, 4, 7)]


def test_ransac_with_four_point_hypotheses_on_street_scale_noise():
    g = torch.Generator().manual_seed(5)
    gt = _pose(10.0, (3.0, -1.0, 0.2), axis=2)
    src = (torch.rand(300, 3, generator=g, dtype=torch.float64) - 0.5) * 40.0
    ref = apply_transform(gt, src) + 0.05 * torch.randn(300, 3, generator=g, dtype=torch.float64)
    outliers = torch.rand(300, generator=g) < 0.6
    ref[outliers] = (torch.rand(int(outliers.sum()), 3, generator=g, dtype=torch.float64) - 0.5) * 40.0
    T = ransac_pose(src, ref, distance=0.3, sample=4, iterations=5000, seed=2)
    assert torch.allclose(T[:3, :3], gt[:3, :3], atol=0.01) and torch.allclose(T[:3, 3], gt[:3, 3], atol=0.1)
    assert torch.equal(ransac_pose(src[:3], ref[:3], sample=4), torch.eye(4, dtype=torch.float64))
    with pytest.raises(ValueError, match="sample"):
        ransac_pose(src, ref, sample=2)


def test_paired_rr_counts_the_pairs_upstream_counts():
    # 3DMatch's RR is upstream's on the non-consecutive fragment pairs: the paired difference leaves the consecutive
    # ones out (here the new arm registers only those), while IR is paired on every pair
    from imatcher_core.experiments.evaluate.objects import EvalResult
    from imatcher_core.experiments.results.stats import paired_stats, seed_paired_stats

    counted = [1.0] * 12 + [0.0] * 12
    base = EvalResult(name="Sinkhorn", kind="3dmatch", summary={}, ir_vs_k={}, settings={},
                      per_pair={"rr": [1.0] * 12 + [0.0] * 12, "ir": [0.1] * 24, "counted": counted})
    new = EvalResult(name="iMatcher", kind="3dmatch", summary={}, ir_vs_k={}, settings={},
                     per_pair={"rr": [1.0] * 24, "ir": [0.2] * 24, "counted": counted})  # fmt: skip
    rr = paired_stats(base, new, "rr", True)
    assert rr["pairs"] == 12 and rr["mean_diff"] == 0.0 and not rr["significant"]
    ir = paired_stats(base, new, "ir", True)
    assert ir["pairs"] == 24 and abs(ir["mean_diff"] - 0.1) < 1e-12
    assert seed_paired_stats([base, base], [new, new], "rr", True)["pairs"] == 24  # 12 per seed
