"""Several seeds: the seeds x pairs bootstrap, the pooled tables, per-seed folders, resume and --load-dir per seed.

Also the size presets (``--size quick|cpu``) and the per-pair IR@n of the evaluation.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from imatcher_core.experiments.cli import build_parser
from imatcher_core.experiments.evaluate.objects import EvalResult, _entries, summarize
from imatcher_core.experiments.results.stats import paired_stats, seed_pair_bootstrap, seed_paired_stats, verdict
from imatcher_core.experiments.results.tables import markdown_table, paired_table, seed_paired_table, seed_table
from imatcher_core.experiments.testing import tiny_train_config
from imatcher_core.experiments.train.command import config_from_args
from imatcher_core.experiments.train.config import TrainConfig, size_presets

CPU = size_presets()["cpu"]
QUICK = size_presets()["quick"]
SIZES = size_presets()

# ------------------------------------------------------------------------------------- bootstrap


def test_bootstrap_interval_contains_the_mean_of_the_seed_means():
    rng = np.random.default_rng(1)
    diffs = [rng.normal(0.3, 1.0, size=n) for n in (40, 55, 60)]
    st = seed_pair_bootstrap(diffs, n_boot=1000, seed=3)
    assert st["mean"] == pytest.approx(np.mean([d.mean() for d in diffs]))
    assert st["lo"] < st["mean"] < st["hi"]
    assert (st["seeds"], st["pairs"]) == (3, 155)
    assert seed_pair_bootstrap(diffs, n_boot=1000, seed=3) == st  # seeded
    assert seed_pair_bootstrap(diffs, n_boot=1000, seed=4) != st


def test_bootstrap_zero_variance_collapses_to_the_value():
    st = seed_pair_bootstrap([np.full(10, 0.25), np.full(7, 0.25)], n_boot=200)
    assert st["mean"] == st["lo"] == st["hi"] == pytest.approx(0.25)
    assert verdict(st["lo"], st["hi"], True) == "significant: new better"
    zero = seed_pair_bootstrap([np.zeros(5), np.zeros(5)], n_boot=50)
    assert zero["lo"] == zero["hi"] == 0.0 and verdict(zero["lo"], zero["hi"], True) == "not significant"


def test_one_seed_is_the_pair_bootstrap():
    rng = np.random.default_rng(0)
    d = rng.normal(0.1, 1.0, size=30)
    st = seed_pair_bootstrap([d], n_boot=500, seed=7)
    means = d[np.random.default_rng(7).integers(0, 30, size=(500, 30))].mean(axis=1)  # the plain pair bootstrap
    assert (st["lo"], st["hi"]) == tuple(np.percentile(means, [2.5, 97.5]))
    assert st["mean"] == pytest.approx(d.mean())


def test_bootstrap_detects_a_shift_and_not_a_symmetric_zero_mean():
    rng = np.random.default_rng(2)
    shifted = [rng.normal(0.5, 1.0, size=80) for _ in range(4)]
    st = seed_pair_bootstrap(shifted)
    assert st["lo"] > 0 and verdict(st["lo"], st["hi"], True, "iMatcher", "Sinkhorn") == "significant: iMatcher better"
    assert verdict(st["lo"], st["hi"], False, "iMatcher", "Sinkhorn") == "significant: Sinkhorn better"
    symmetric = [np.concatenate([x, -x]) for x in (rng.normal(0, 1.0, size=40) for _ in range(4))]
    st = seed_pair_bootstrap(symmetric)
    assert st["mean"] == pytest.approx(0.0, abs=1e-12) and st["lo"] < 0 < st["hi"]
    assert verdict(st["lo"], st["hi"], True) == "not significant"


def test_seeds_add_their_spread_to_the_interval():
    # every seed is tight around its own mean, but the seed means disagree: the seeds level must widen the CI
    rng = np.random.default_rng(5)
    diffs = [m + rng.normal(0, 0.01, size=50) for m in (-1.0, 0.2, 1.5)]
    pooled = seed_pair_bootstrap([np.concatenate(diffs)])
    hier = seed_pair_bootstrap(diffs)
    assert hier["hi"] - hier["lo"] > 3 * (pooled["hi"] - pooled["lo"])
    assert hier["lo"] < 0 < hier["hi"]


def test_bootstrap_drops_non_finite_values_and_validates_inputs():
    st = seed_pair_bootstrap([np.array([1.0, np.nan, 1.0]), np.array([np.inf, np.nan])], n_boot=20)
    assert (st["seeds"], st["pairs"], st["mean"]) == (1, 2, 1.0)
    assert math.isnan(seed_pair_bootstrap([np.array([np.nan])])["mean"])
    with pytest.raises(ValueError, match="n_boot"):
        seed_pair_bootstrap([np.zeros(3)], n_boot=0)
    with pytest.raises(ValueError, match="list of per-seed"):
        seed_pair_bootstrap(np.zeros(3))
    with pytest.raises(ValueError, match=r"diffs\[0\]"):
        seed_pair_bootstrap([np.zeros((2, 2))])


# ----------------------------------------------------------------------------------------- tables


def _result(name, rre, ir, mutual, ir250):
    n = len(rre)
    per = {"rre": rre, "rte": [0.1] * n, "ir": ir, "num_mutual": mutual, "time_ms": [5.0] * n, "tudl_rot_deg": rre,
           "tudl_trans_cm": [1.0] * n, "tudl_trans_cm2": [1.0] * n, "ir@250": ir250, "ir@500": ir250,
           "ir@1000": [float("nan")] * n}  # fmt: skip
    ir_k = {250: float(np.nanmean(ir250)), 500: float(np.nanmean(ir250))}
    return EvalResult(name, "tudl", per, summarize("tudl", per, ir_k), ir_k, settings={"ir_threshold": 0.1})


def _seed(shift):
    a = _result("Sinkhorn", [10.0, 20.0, 30.0, 40.0], [0.2, 0.3, 0.4, 0.3], [10.0, 12.0, 8.0, 9.0],
                [0.1, 0.2, 0.3, 0.2])  # fmt: skip
    b = _result("iMatcher", [5.0 + shift, 15.0, 25.0, 30.0], [0.5, 0.4, 0.6, 0.5], [20.0, 22.0, 18.0, 19.0],
                [0.3, 0.4, 0.5, 0.3])  # fmt: skip
    return [a, b]


def test_tables_put_ir_at_n_and_mutual_pairs_next_to_the_ir():
    one = _seed(0.0)
    head = markdown_table(one).splitlines()[0]
    assert "| IR ↑ | IR@250 ↑ | IR@500 ↑ | IR@1000 ↑ | mutual pairs | RRE" in head
    improvement_row = markdown_table(one).splitlines()[-1].split("|")
    assert improvement_row[6].strip() == "–"  # mutual pairs: no better direction, no improvement
    paired = paired_table(one)
    for label in ("| IR ↑ |", "| IR@250 ↑ |", "| IR@500 ↑ |", "| mutual pairs |"):
        assert label in paired
    assert "| iMatcher − Sinkhorn | IR@1000 ↑ | – | – | no pairs | – | – |" in paired  # undefined on every pair
    st = paired_stats(one[0], one[1], "num_mutual", None)
    assert st["mean_diff"] == 10.0 and st["better"] == 1.0 and not st["significant"]  # 4 pairs: too few
    assert "| iMatcher − Sinkhorn | mutual pairs | +10.000 | [+10.000, +10.000] | too few pairs (4 < 10) |" in paired
    many = [_result(r.name, *(v * 3 for v in (r.per_pair["rre"], r.per_pair["ir"], r.per_pair["num_mutual"],
                                               r.per_pair["ir@250"]))) for r in one]  # fmt: skip
    assert paired_stats(many[0], many[1], "num_mutual", None)["significant"]  # 12 pairs, all +10
    assert paired_stats(one[0], one[1], "ir@1000", True)["pairs"] == 0


def test_seed_tables_give_mean_std_and_the_seeds_favouring_each_arm():
    seeds = [_seed(0.0), _seed(10.0), _seed(20.0)]  # iMatcher's first pair gets worse with the seed
    table = seed_table(seeds, baseline="Sinkhorn")
    lines = table.splitlines()
    assert "| IR ↑ | IR@250 ↑ | IR@500 ↑ | IR@1000 ↑ | mutual pairs |" in lines[0]
    assert lines[2].startswith("| Sinkhorn | 0.300 ± 0.000 | 0.200 ± 0.000 |")
    mean_rre = np.mean([np.mean(r[1].per_pair["rre"]) for r in seeds])
    std_rre = np.std([np.mean(r[1].per_pair["rre"]) for r in seeds], ddof=1)
    assert f"| {mean_rre:.2f} ± {std_rre:.2f} |" in lines[3]
    assert lines[4].startswith("| *Improvement (%) of the means* |")
    rre = seed_paired_stats([s[0] for s in seeds], [s[1] for s in seeds], "rre", False)
    # per-seed mean RRE differences: -6.25, -3.75, -1.25: every seed favours the iMatcher
    assert rre["seed_mean_diffs"] == pytest.approx([-6.25, -3.75, -1.25])
    assert (rre["seeds_new"], rre["seeds_base"], rre["seeds_tied"]) == (3, 0, 0)
    assert rre["mean_diff"] == pytest.approx(-3.75)
    paired = seed_paired_table(seeds, baseline="Sinkhorn")
    assert "seeds favouring the arm | seeds favouring Sinkhorn" in paired
    assert "| iMatcher − Sinkhorn | RRE (°) ↓ | -3.750 |" in paired and "| 3/3 | 0/3 |" in paired
    assert "| iMatcher − Sinkhorn | IR@500 ↑ |" in paired and "| iMatcher − Sinkhorn | mutual pairs |" in paired
    with pytest.raises(ValueError, match="methods"):
        seed_table([seeds[0], seeds[1][::-1]])


def test_entries_count_real_rows_times_real_columns():
    scores = torch.zeros(2, 4, 5)
    assert _entries(scores, None, None).tolist() == [20, 20]
    src = torch.tensor([[True] * 4, [True, True, False, False]])
    tgt = torch.tensor([[True] * 5, [True, True, True, False, False]])
    assert _entries(scores, src, tgt).tolist() == [20, 6]


# ------------------------------------------------------------------------------------ size presets


def test_size_presets_parse_and_apply():
    parse = build_parser().parse_args
    cpu = config_from_args(parse(["compare", "--adapter", "rpmnet", "--size", "cpu"]), matcher="imatcher")
    assert cpu.epochs == CPU["rpmnet"]["train"]["epochs"] and cpu.data_options.num_src == 128
    assert cpu.matcher_config["feature_dim"] == 96 and cpu.data_options.synth_test_frames == 25  # the paper's d
    assert cpu.data_options.normals  # RPMNet's
    quick = config_from_args(parse(["train", "--size", "quick"]))
    alias = config_from_args(parse(["train", "--quick"]))
    assert quick == alias and quick.epochs == QUICK["dcp"]["train"]["epochs"]
    assert config_from_args(parse(["train", "--size", "cpu", "--epochs", "3"])).epochs == 3  # options win
    assert set(SIZES) == {"quick", "cpu"} and SIZES["quick"] is QUICK
    for adapter in ("dcp", "rpmnet"):  # cpu sits between quick and the paper preset
        assert QUICK[adapter]["train"]["epochs"] < CPU[adapter]["train"]["epochs"] <= 30
        assert CPU[adapter]["data"]["synth_train_frames"] >= QUICK[adapter]["data"]["synth_train_frames"]
        assert CPU[adapter]["data"]["synth_test_frames"] > QUICK[adapter]["data"]["synth_test_frames"]
    with pytest.raises(ValueError, match="--quick is --size quick"):
        config_from_args(parse(["train", "--quick", "--size", "cpu"]))
    assert CPU["dcp"]["train"]["matcher_config"]["feature_dim"] == 256  # the paper's d per baseline
    with pytest.raises(SystemExit):
        parse(["train", "--size", "huge"])
    args = parse(["compare", "--seeds", "0", "1", "2"])
    assert args.seeds == [0, 1, 2] and parse(["compare"]).seeds is None
    with pytest.raises(SystemExit):
        parse(["compare", "--seeds"])


# ------------------------------------------------------------------------------------- end to end


@pytest.mark.slow
def test_two_seeds_end_to_end(tmp_path):
    pytest.importorskip("learning3d")
    from imatcher_core.experiments.compare.command import compare

    torch.set_num_threads(1)
    base = tiny_train_config(tmp_path / "cache", tmp_path / "unused", epochs=1, model_overrides={"emb_dims": 8},
                             matcher_config={"feature_dim": 8, "k": 4},
                             data_options={"num_src": 24, "synth_train_frames": 1})  # fmt: skip
    out = tmp_path / "cmp"
    res = compare(base, seeds=[0, 3], out_dir=out, size="quick", plots=False)
    for s in (0, 3):
        for slug in ("sinkhorn", "imatcher"):
            assert (out / f"seed-{s}" / "train" / slug / "model.pt").exists()
        assert json.loads((out / f"seed-{s}" / "results.json").read_text())["seed"] == s
    assert not (out / "train").exists()
    record = json.loads((out / "results.json").read_text())
    assert record["seeds"] == [0, 3] and record["size"] == "quick" and record["quick"] is True
    fps = record["backbone_fingerprints"]
    assert fps["0"]["Sinkhorn"] == fps["0"]["iMatcher"] and fps["3"]["Sinkhorn"] == fps["3"]["iMatcher"]
    assert fps["0"]["Sinkhorn"] != fps["3"]["Sinkhorn"]  # the seed reaches the backbone
    for s in ("0", "3"):
        seed_rec = record["per_seed"][s]
        assert [r["config"]["seed"] for r in seed_rec["runs"]] == [int(s)] * 2
        for r in seed_rec["results"]:
            pp = r["per_pair"]
            assert len(pp["ir@250"]) == len(pp["rre"]) == 4 and len(pp["num_mutual"]) == 4
            assert pp["ir@5000"] == [None] * 4  # 24 x 24 = 576 entries < 5000: undefined, the documented rule
            assert "5000" not in r["ir_vs_num_correspondences"] and r["settings"]["topk_pairs"]["5000"] == 0
            assert r["summary"]["IR@250"] == pytest.approx(float(np.mean(pp["ir@250"])))
    paired = record["pooled"]["paired"]["iMatcher"]
    assert {"ir", "ir@250", "ir@500", "num_mutual", "rre", "tudl_trans_cm"} <= set(paired)
    assert paired["rre"]["seeds"] == 2 and paired["rre"]["pairs"] == 8
    assert paired["rre"]["seeds_new"] + paired["rre"]["seeds_base"] + paired["rre"]["seeds_tied"] == 2
    summary = record["pooled"]["summary"]["iMatcher"]["RRE"]
    assert summary["mean"] == pytest.approx(np.mean(summary["values"]))
    table = (out / "table.md").read_text()
    assert "2 seeds (0, 3)" in table and "size preset `quick`" in table
    assert "| IR@250 ↑ | IR@500 ↑ | IR@1000 ↑ | mutual pairs |" in table and " ± " in table
    assert "seeds × pairs bootstrap" in table and "| iMatcher − Sinkhorn | mutual pairs |" in table
    assert not (out / "plots").exists()  # plots=False: no plots/ folder at all
    assert "Per obj_id (Sinkhorn → arm, paired difference [95 % CI], pooled over 2 seeds" in table
    per_object = record["pooled"]["breakdown"]["arms"]["iMatcher"]["ir@250"]
    assert sorted(per_object) == ["1", "2", "3", "4"] and all(v["seeds"] == 2 for v in per_object.values())
    assert len(res.results) == 4 and set(res.per_seed) == {0, 3}

    # a single-seed compare never writes into the multi-seed folder (its pooled tables stay); a re-run there needs
    # overwrite (the old tables are moved aside) and reuses every seed's trainings (resume per seed)
    from imatcher_core.experiments.io.folders import OutputExistsError

    pooled = (out / "results.json").read_text()
    for extra in ({}, {"overwrite": True}, {"load_dir": out}):
        with pytest.raises(OutputExistsError, match="several seeds"):
            compare(base, seeds=[0], out_dir=out, size="quick", plots=False, **extra)
    with pytest.raises(OutputExistsError, match="--overwrite"):
        compare(base, seeds=[0, 3], out_dir=out, size="quick", plots=False)
    assert (out / "results.json").read_text() == pooled
    again = compare(base, seeds=[0, 3], out_dir=out, size="quick", plots=False, overwrite=True)
    assert len(list(out.glob("previous-*/results.json"))) == 1
    sources = [run["source"] for s in ("0", "3") for run in again.record["per_seed"][s]["runs"]]
    assert all(src.startswith("reused") for src in sources)
    assert [r.summary["RRE"] for r in again.results] == [r.summary["RRE"] for r in res.results]

    # --load-dir per seed; a single-seed folder serves its own seed; a seed not there is trained.
    # The header gives the epochs the loaded models were trained with, not the command line's.
    loaded = compare(replace(base, epochs=7), seeds=[3, 0], out_dir=tmp_path / "loaded", load_dir=out, plots=False)
    assert "epochs 1," in (tmp_path / "loaded" / "table.md").read_text()
    for s in (3, 0):
        runs = loaded.record["per_seed"][str(s)]["runs"]
        assert all(r["trained_config"]["epochs"] == 1 and r["config"]["epochs"] == 7 for r in runs)
        assert [r["source"] for r in runs] == [str(out / f"seed-{s}" / "train" / v / "model.pt")
                                               for v in ("sinkhorn", "imatcher")]  # fmt: skip
        assert [r.summary["RRE"] for r in loaded.per_seed[s].results] == [r.summary["RRE"]
                                                                          for r in res.per_seed[s].results]
    one = compare(base, seeds=[3], out_dir=tmp_path / "one", load_dir=out, plots=False)  # one seed of a multi-seed
    assert [r["source"] for r in one.record["runs"]] == [str(out / "seed-3" / "train" / v / "model.pt")
                                                         for v in ("sinkhorn", "imatcher")]  # fmt: skip
    single = out / "seed-0"  # a complete single-seed folder, run with seed 0
    mixed = compare(base, seeds=[0, 5], out_dir=tmp_path / "mixed", load_dir=single, plots=False)
    assert all(r["source"].startswith(str(single / "train")) for r in mixed.record["per_seed"]["0"]["runs"])
    assert all(r["source"] == "trained" for r in mixed.record["per_seed"]["5"]["runs"])
    assert (tmp_path / "mixed" / "seed-5" / "train" / "imatcher" / "model.pt").exists()


def test_seed_plots_draw_the_spread(tmp_path):
    from imatcher_core.experiments.results.plots import plot_cumulative_errors, plot_ir_vs_correspondences

    seeds = [_seed(0.0), _seed(10.0)]
    for plot, name in ((plot_ir_vs_correspondences, "ir.png"), (plot_cumulative_errors, "cdf.png")):
        path = plot(seeds, tmp_path / name)
        assert path.read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(ValueError, match="no results"):
        plot_ir_vs_correspondences([], tmp_path / "x.png")


def test_seeds_are_validated():
    from imatcher_core.experiments.compare.command import compare

    for bad in ([], [0, 0], [-1], [1.5]):
        with pytest.raises(ValueError, match="seeds"):
            compare(TrainConfig(), seeds=bad)
    with pytest.raises(ValueError, match="size"):
        compare(TrainConfig(), size="huge")


def test_a_single_pair_is_never_significant_and_fallback_poses_are_counted():
    from imatcher_core.experiments.results.stats import MIN_PAIRS, verdict

    a = _result("Sinkhorn", [10.0], [0.2], [10.0], [0.1])
    b = _result("iMatcher", [5.0], [0.5], [20.0], [0.3])
    for key, higher in (("ir", True), ("rre", False)):
        st = paired_stats(a, b, key, higher)
        assert st["ci_low"] == st["ci_high"] and not st["significant"]
    assert "too few pairs (1 < 10)" in paired_table([a, b])
    assert "significant" not in paired_table([a, b]).replace("not significant", "")
    assert verdict(0.1, 0.2, True, pairs=MIN_PAIRS) == "significant: new better"
    seeds = seed_paired_stats([a, a], [b, b], "ir", True)
    assert seeds["pairs"] == 2 and not seeds["significant"]


def test_fallback_poses_have_a_column():
    from imatcher_core.experiments.evaluate.objects import summarize

    one = _seed(0.0)
    for r, flags in zip(one, ([0.0, 1.0, 1.0, 0.0], [0.0] * 4)):
        r.per_pair["fallback_pose"] = flags
        r.summary = summarize("tudl", r.per_pair, r.ir_vs_k)
    table = markdown_table(one).splitlines()
    col = table[0].split(" | ").index("fallback poses")
    assert [line.split(" | ")[col] for line in table[2:4]] == ["2", "0"]
    assert table[4].split(" | ")[col] == "–"  # no better direction: no improvement cell
