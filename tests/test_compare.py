"""A/B runner end to end on a tiny synthetic set; report helpers; data specs and the cache."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import pytest
import torch

from imatcher_core.experiments.datasets.options import DataOptions, parse_data_spec
from imatcher_core.experiments.datasets.resolve import resolve_data
from imatcher_core.experiments.evaluate.objects import EvalResult, summarize
from imatcher_core.experiments.results.tables import improvement, markdown_table
from imatcher_core.experiments.testing import tiny_train_config
from imatcher_core.experiments.train.config import TrainConfig


def test_improvement_follows_the_papers_rows():
    assert improvement(0.79, 0.91, higher_is_better=True) == pytest.approx(15.19, abs=0.01)  # DCP mAP 5 deg
    assert improvement(2.0, 1.5, higher_is_better=False) == pytest.approx(25.0)
    assert improvement(1.0, 2.0, higher_is_better=False) == pytest.approx(-100.0)
    assert improvement(0.0, 0.0, True) == 0.0 and math.isnan(improvement(0.0, 1.0, True))
    assert math.isnan(improvement(float("inf"), 1.0, False))


def _result(name, rre, trans_cm, ir):
    per = {"rre": rre, "rte": [t / 25.6 for t in trans_cm], "ir": ir, "num_mutual": [10.0] * len(rre),
           "time_ms": [5.0] * len(rre), "tudl_rot_deg": rre, "tudl_trans_cm": trans_cm,
           "tudl_trans_cm2": [t * t for t in trans_cm]}  # fmt: skip
    ir_k = {250: sum(ir) / len(ir)}
    return EvalResult(name, "tudl", per, summarize("tudl", per, ir_k), ir_k, settings={"ir_threshold": 0.1})


def test_markdown_table_has_both_methods_and_improvement_row():
    a = _result("Sinkhorn", [2.0, 30.0], [0.5, 3.0], [0.2, 0.4])
    b = _result("iMatcher", [1.0, 4.0], [0.5, 1.5], [0.6, 0.6])
    assert a.summary["DR/mAP_R@5"] == 0.5 and b.summary["DR/mAP_R@5"] == 1.0
    assert b.summary["RR"] == 1.0 and a.summary["RR"] == 0.5
    table = markdown_table([a, b], baseline="Sinkhorn")
    lines = table.strip().splitlines()
    assert lines[2].startswith("| Sinkhorn |") and lines[3].startswith("| iMatcher |")
    assert lines[4].startswith("| *Improvement (%)* |")
    assert "+100.0" in lines[4]  # IR 0.3 -> 0.6, mAP 0.5 -> 1.0
    assert "mAP 1cm (DR)" in lines[0] and "mAP 1cm (Eucl.)" in lines[0] and "Time/pair" in lines[0]


def test_data_specs():
    assert parse_data_spec(None) == ("synthetic-tudl", None)
    assert parse_data_spec("tudl:/data/tudl") == ("tudl", "/data/tudl")
    assert parse_data_spec("mvp:/x/MVP_Test_RG.h5") == ("mvp", "/x/MVP_Test_RG.h5")
    for bad in ("scannet:/x", "tudl", "tudl:", "kitti:", "synthetic-tudl:/x", "synthetic-3dmatch:/x",
                "synthetic-kitti:/x"):
        with pytest.raises(ValueError):
            parse_data_spec(bad)


def test_synthetic_cache_is_reused_and_user_folders_stay_untouched(tmp_path):
    opts = DataOptions(num_src=16, num_tgt=16, synth_train_frames=1, synth_test_frames=1,
                       synth_image_size=(160, 120))  # fmt: skip
    first = resolve_data(None, opts, cache_dir=tmp_path / "cache")
    listing = sorted(p.name for p in (tmp_path / "cache").iterdir())
    assert len(listing) == 2  # train and test sets, keyed by their parameters
    again = resolve_data(None, opts, cache_dir=tmp_path / "cache")
    assert first.roots == again.roots and sorted(p.name for p in (tmp_path / "cache").iterdir()) == listing
    # a tudl:PATH folder is only read
    root = first.roots["test"].rsplit("/", 1)[0]
    before = sorted(str(p) for p in __import__("pathlib").Path(root).rglob("*"))
    bundle = resolve_data(f"tudl:{root}", DataOptions(num_src=16, num_tgt=16, train_split="test"))
    assert len(bundle.train) == len(bundle.test) == 4 and bundle.kind == "tudl"
    assert sorted(str(p) for p in __import__("pathlib").Path(root).rglob("*")) == before
    item = bundle.test[0]
    assert item["src"].shape == (16, 3) and item["transform"].shape == (4, 4)


def test_limited_rotation_keeps_pairs_consistent(tmp_path):
    from imatcher_core.correspondences import ground_truth_matches
    from imatcher_core.metrics import relative_rotation_error

    opts = DataOptions(num_src=64, num_tgt=64, synth_train_frames=1, synth_test_frames=2,
                       synth_image_size=(160, 120), normals=True)  # fmt: skip
    plain = resolve_data(None, opts, cache_dir=tmp_path)
    limited = resolve_data(None, DataOptions(**{**opts.__dict__, "max_rotation_deg": 20.0}), cache_dir=tmp_path)
    for i in range(len(plain.test)):
        a, b = plain.test[i], limited.test[i]
        angle = relative_rotation_error(b["transform"][None, :3, :3], torch.eye(3)[None])
        assert float(angle) <= 20.0 + 1e-4
        assert torch.equal(a["src"], b["src"])
        ga, _ = ground_truth_matches(a["src"][None], a["tgt"][None], a["transform"][None], 0.1)
        gb, _ = ground_truth_matches(b["src"][None], b["tgt"][None], b["transform"][None], 0.1)
        assert torch.equal(ga, gb)  # the same pair, only re-posed
        n = b["tgt_normals"].norm(dim=1)
        assert torch.allclose(n, torch.ones_like(n), atol=1e-4)


@pytest.mark.slow
def test_compare_end_to_end(tmp_path):
    pytest.importorskip("learning3d")
    from imatcher_core.experiments.compare.command import compare

    torch.set_num_threads(1)
    base = tiny_train_config(tmp_path / "cache", tmp_path / "unused", epochs=1)  # compare sets each arm's out_dir
    out = tmp_path / "cmp"
    res = compare(base, out_dir=out, eval_batch_size=2)
    table = (out / "table.md").read_text()
    assert "| Sinkhorn |" in table and "| iMatcher |" in table and "Improvement (%)" in table
    record = json.loads((out / "results.json").read_text())
    assert [r["name"] for r in record["results"]] == ["Sinkhorn", "iMatcher"]
    fps = record["backbone_fingerprints"]
    assert fps["Sinkhorn"] == fps["iMatcher"] and record["identical_initial_backbone"]
    assert [r["config"]["matcher"] for r in record["runs"]] == ["sinkhorn", "imatcher"]
    assert record["runs"][0]["config"]["seed"] == record["runs"][1]["config"]["seed"]
    for r in record["results"]:
        assert len(r["per_pair"]["rre"]) == 4 and 0 <= r["summary"]["IR"] <= 1
        assert set(r["per_pair"]["fallback_pose"]) <= {0.0, 1.0}
        assert r["summary"]["fallback_poses"] == sum(r["per_pair"]["fallback_pose"])
        assert set(r["ir_vs_num_correspondences"]) == {"250", "500", "1000"}  # 32 x 32 = 1024 entries
    for name in ("ir_vs_correspondences", "cumulative_errors", "registration_sinkhorn", "registration_imatcher",
                 "matches_sinkhorn", "matches_imatcher"):
        png = out / "plots" / f"{name}.png"
        assert png.exists() and png.read_bytes()[:4] == b"\x89PNG"
    assert len(res.results) == 2 and res.table in table

    # each pair's object id is kept, and the table splits the A/B by object (4 procedural objects)
    objects = record["results"][0]["labels"]["obj_id"]
    assert sorted(objects) == [1, 2, 3, 4] and record["results"][1]["labels"]["obj_id"] == objects
    assert "Per obj_id (Sinkhorn → arm" in table and table.count("| Sinkhorn → iMatcher | ") == 4
    per_object = record["breakdown"]["arms"]["iMatcher"]["rre"]
    rre = {o: (s, i) for o, s, i in zip(objects, *(r["per_pair"]["rre"] for r in record["results"]))}
    for o, (s, i) in rre.items():
        assert per_object[str(o)]["mean_diff"] == pytest.approx(i - s) and per_object[str(o)]["pairs"] == 1

    # which estimator each arm used: DCP's defaults are mutual top-1 for both arms
    assert record["estimator_option"] == "default"
    assert [r["estimator"] for r in record["runs"]] == ["mutual_top1", "mutual_top1"]
    assert record["estimators"]["iMatcher"]["estimator"] == "mutual_top1"
    assert all(r["settings"]["estimator"] == "mutual_top1" for r in record["results"])
    assert "| Pose from |" in table and "pose estimators (--estimator default)" in table

    # re-running in the same folder refuses to replace its tables; with overwrite it reuses the finished trainings
    # and moves the old tables aside; --load-dir of the folder itself re-tabulates it without overwrite
    from imatcher_core.experiments.io.folders import OutputExistsError

    with pytest.raises(OutputExistsError, match="--overwrite"):
        compare(base, out_dir=out, eval_batch_size=2)
    assert json.loads((out / "results.json").read_text())["results"] == record["results"]
    again = compare(base, out_dir=out, eval_batch_size=2, overwrite=True)
    assert [r.summary["RRE"] for r in again.results] == [r.summary["RRE"] for r in res.results]
    assert [p.name for p in out.glob("previous-*/*")] and all((p / "results.json").exists()
                                                              for p in out.glob("previous-*"))  # fmt: skip
    retab = compare(base, out_dir=out, load_dir=out, eval_batch_size=2)
    assert [r.summary["RRE"] for r in retab.results] == [r.summary["RRE"] for r in res.results]
    assert [r["source"] for r in retab.record["runs"]] == [str(out / "train" / v / "model.pt")
                                                           for v in ("sinkhorn", "imatcher")]  # fmt: skip

    # --estimator native: both arms under DCP's soft solve, trainings reused
    native = compare(replace(base, estimator="native"), out_dir=out, eval_batch_size=2, overwrite=True)
    record = json.loads((out / "results.json").read_text())
    assert [r["estimator"] for r in record["runs"]] == ["native", "native"]
    assert all(r["source"] != "trained" for r in record["runs"])
    assert "| Sinkhorn | DCP soft solve |" in (out / "table.md").read_text()
    assert [r.summary["RRE"] for r in native.results] != [r.summary["RRE"] for r in res.results]


def test_markdown_table_names_each_arms_estimator():
    a = _result("Sinkhorn", [2.0, 30.0], [0.5, 3.0], [0.2, 0.4])
    b = _result("iMatcher", [1.0, 4.0], [0.5, 1.5], [0.6, 0.6])
    a.settings["estimator_label"], b.settings["estimator_label"] = "RPMNet soft solve", "mutual top-1"
    lines = markdown_table([a, b], baseline="Sinkhorn").strip().splitlines()
    assert lines[0].startswith("| Method | Pose from | IR")
    assert lines[2].startswith("| Sinkhorn | RPMNet soft solve | ")
    assert lines[3].startswith("| iMatcher | mutual top-1 | ")
    assert lines[4].startswith("| *Improvement (%)* | | ")
    assert len({line.count("|") for line in lines}) == 1  # every row has the same columns


def test_variants_share_everything_but_the_matcher():
    from imatcher_core.experiments.compare.arms import variants

    base = TrainConfig(adapter="rpmnet", seed=3, epochs=2, matcher_config={"k": 8})
    two = variants(base)
    assert [(label, c.matcher, c.ablation) for label, _, c in two] == [("Sinkhorn", "sinkhorn", None),
                                                                       ("iMatcher", "imatcher", None)]  # fmt: skip
    rows = variants(base, ablation=True)
    assert [c.ablation for _, _, c in rows] == [None, "a", "b", "c", "d", "e"]
    for _, _, c in rows:
        assert (c.seed, c.epochs, c.matcher_config, c.data_options) == (3, 2, {"k": 8}, base.data_options)


def test_results_record_has_the_same_fields_for_one_seed_and_several():
    from imatcher_core.experiments.compare.record import results_record

    base = TrainConfig()
    common = dict(model=None, data={"spec": "synthetic-tudl"}, size="quick", ablation=False, selection={},
                  estimators={}, identical_backbone=True, fingerprints={}, table="t", paired_markdown="p",
                  wall=1.234)  # fmt: skip
    one = results_record(base, None, seeds=[3], layout={"runs": []}, **common)
    two = results_record(base, None, seeds=[3, 4], layout={"per_seed": {}}, **common)
    assert one["seed"] == 3 and "seeds" not in one and "seed_dirs" not in one
    assert two["seeds"] == [3, 4] and two["seed_dirs"] == {"3": "seed-3", "4": "seed-4"} and "seed" not in two
    assert set(one) - {"seed", "runs"} == set(two) - {"seeds", "seed_dirs", "per_seed"}
    assert one["quick"] and one["wall_time_s"] == 1.23 and one["adapter"] == base.adapter
    assert list(one)[-2:] == ["wall_time_s", "environment"]
