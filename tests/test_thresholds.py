"""The confidence-threshold rule of the scene-level A/B (thresholds.choose_threshold) and its options."""

from __future__ import annotations

import argparse

import pytest

from imatcher_core.experiments.compare.thresholds import (
    SceneRunOptions,
    add_scene_arguments,
    choose_threshold,
    scene_run_options,
)


def _pairs(ir, num, rr):
    return {"ir": list(ir), "num_corr": list(num), "rr": list(rr)}


def test_inlier_f1_balances_starving_and_flooding():
    # t=0: many correspondences, few inliers; t=0.05: starved (2 kept); t=0.01 keeps most inliers at a good IR
    per = {0.0: _pairs([0.1] * 10, [1000] * 10, [0] * 10),
           0.01: _pairs([0.6] * 10, [150] * 10, [0] * 10),
           0.05: _pairs([1.0] * 10, [2] * 10, [0] * 10)}  # fmt: skip
    chosen, rows = choose_threshold(per)
    assert chosen == 0.01
    f1 = {r["threshold"]: r["inlier_f1"] for r in rows}
    assert f1[0.01] > f1[0.0] and f1[0.01] > f1[0.05]
    # kept = 90 / 100 inliers at t=0.01: F1 = 2 * 0.6 * 0.9 / 1.5
    assert f1[0.01] == pytest.approx(2 * 0.6 * 0.9 / 1.5)


def test_one_or_two_registered_pairs_do_not_decide():
    base = _pairs([0.5] * 20, [100] * 20, [0] * 20)
    two_more = _pairs([0.2] * 20, [100] * 20, [1, 1] + [0] * 18)  # registers 2 more pairs, but a worse IR
    chosen, rows = choose_threshold({0.02: base, 0.005: two_more})
    assert chosen == 0.02 and all(r["candidate"] for r in rows)
    many_more = _pairs([0.2] * 20, [100] * 20, [1] * 8 + [0] * 12)  # 8 of 20: a clear margin
    assert choose_threshold({0.02: base, 0.005: many_more})[0] == 0.005


def test_ties_go_to_the_larger_threshold_and_bad_input_raises():
    same = _pairs([0.5, 0.4], [10, 10], [0, 0])
    assert choose_threshold({0.01: same, 0.02: same, 0.005: same})[0] == 0.02
    with pytest.raises(ValueError, match="different pairs"):
        choose_threshold({0.01: same, 0.02: _pairs([0.5], [10], [0])})
    with pytest.raises(ValueError, match="empty"):
        choose_threshold({})


def test_command_line_options():
    p = argparse.ArgumentParser()
    add_scene_arguments(p)
    assert scene_run_options(p.parse_args([])) == SceneRunOptions()
    opts = scene_run_options(p.parse_args(["--confidence-threshold", "0.02", "--scene-estimator", "ransac",
                                           "--ransac-iterations", "1000"]))  # fmt: skip
    assert opts.confidence_threshold == 0.02 and opts.eval_kwargs() == {"scene_estimator": "ransac",
                                                                         "ransac_iterations": 1000}  # fmt: skip
    assert scene_run_options(p.parse_args(["--confidence-threshold", "upstream"])).confidence_threshold == "upstream"
    for bad in (["--confidence-threshold", "1.5"], ["--confidence-threshold", "best"], ["--scene-estimator", "icp"],
                ["--ransac-iterations", "0"]):
        with pytest.raises(SystemExit):
            p.parse_args(bad)


def test_threshold_note_per_arm_and_seed():
    from imatcher_core.experiments.compare.thresholds import threshold_note

    runs = [{"label": "Sinkhorn", "threshold": {"rule": "validation", "value": 0.02}},
            {"label": "iMatcher", "threshold": {"rule": "validation", "value": 0.005}},
            {"label": "Sinkhorn", "threshold": {"rule": "validation", "value": 0.05}},
            {"label": "iMatcher", "threshold": {"rule": "validation", "value": 0.01}}]  # fmt: skip
    assert threshold_note(runs) == ("fine-matching confidence threshold: Sinkhorn 0.02/0.05 (validation), "
                                    "iMatcher 0.005/0.01 (validation), ")  # fmt: skip
    assert threshold_note([{"label": "x", "threshold": {"rule": None, "value": None}}]) == ""


def test_the_grid_reaches_past_upstream_and_a_top_choice_is_flagged():
    from imatcher_core.experiments.compare.thresholds import THRESHOLD_GRID, UPSTREAM_THRESHOLD, threshold_note

    assert list(THRESHOLD_GRID) == sorted(THRESHOLD_GRID) and THRESHOLD_GRID[0] == 0.0
    assert max(THRESHOLD_GRID) >= 4 * UPSTREAM_THRESHOLD  # a Sinkhorn arm preferring 0.1 is not cut by the grid
    runs = [{"label": "Sinkhorn", "threshold": {"rule": "validation", "value": 0.5, "at_grid_top": True}},
            {"label": "iMatcher", "threshold": {"rule": "validation", "value": 0.01, "at_grid_top": False}}]
    assert threshold_note(runs) == ("fine-matching confidence threshold: Sinkhorn 0.5 at the grid's top "
                                    "(validation), iMatcher 0.01 (validation), ")


def _recorded(tmp_path, *, grid=None, rule="validation", seed=0, options=None, rule_name=None):
    import json

    from imatcher_core.experiments.compare.thresholds import RULE, THRESHOLD_GRID

    rows = [{"threshold": t, "registered": 1.0, "inlier_f1": 0.5, "num_corr": 9.0, "candidate": True}
            for t in (grid or THRESHOLD_GRID)]
    opts = {"scene_point_limit": 2000, "scene_test_subset": "3DMatch", "eval_split": "test", "rooms": [8, 1, 3]}
    record = {"seed": seed, "data": {"spec": "synthetic-3dmatch", "options": {**opts, **(options or {})}},
              "runs": [{"label": "Sinkhorn", "config": {"model_overrides": {}},
                        "threshold": {"rule": rule, "rule_name": rule_name or RULE, "value": 0.2,
                                      "validation": rows}}]}  # fmt: skip
    (tmp_path / "results.json").write_text(json.dumps(record))
    return tmp_path


class _Options:
    def __init__(self, **kw):
        self.kw = {"scene_point_limit": 2000, "scene_test_subset": "3DMatch", "eval_split": "test",
                   "rooms": (8, 1, 3), **kw}

    def to_dict(self):
        return dict(self.kw)


@pytest.fixture
def current_data(monkeypatch):
    """previous_choice's view of the current run's data: patched in, set by each test."""
    import imatcher_core.experiments.train.config as config

    state = {"options": _Options()}
    monkeypatch.setattr(config, "data_spec_for", lambda cfg: "synthetic-3dmatch")
    monkeypatch.setattr(config, "data_options_for", lambda cfg: state["options"])
    return state


def test_a_recorded_validation_choice_is_reused_on_another_test_subset(tmp_path, current_data, monkeypatch):
    from types import SimpleNamespace

    from imatcher_core.experiments.compare import thresholds

    folder = _recorded(tmp_path)
    current_data["options"] = _Options(scene_test_subset="3DLoMatch")  # another test split: the same validation
    cfg = SimpleNamespace(seed=0, matcher="sinkhorn", model_overrides={})
    prev = thresholds.previous_choice(folder, "Sinkhorn", cfg)
    assert prev["value"] == 0.2 and prev["reused_from"] == str(folder / "results.json")
    assert thresholds.previous_choice(folder, "iMatcher", cfg) is None  # no such arm recorded

    set_to = []
    adapter = SimpleNamespace(set_confidence_threshold=lambda net, v: set_to.append(v),
                              confidence_threshold_of=lambda net: set_to[-1])
    monkeypatch.setattr(thresholds, "_validation_set", lambda cfg: pytest.fail("the validation pass ran again"))
    got = thresholds.arm_threshold(None, adapter, cfg, "3dmatch", thresholds.SceneRunOptions(), previous=prev)
    assert got is prev and set_to == [0.2]
    note = thresholds.threshold_note([{"label": "Sinkhorn", "threshold": got}])
    assert note == "fine-matching confidence threshold: Sinkhorn 0.2 (validation, chosen before), "


@pytest.mark.parametrize("change", ["points", "seed", "model", "grid", "rule", "rule_name", "missing", "garbage"])
def test_a_recorded_choice_is_not_reused_when_anything_it_depends_on_differs(tmp_path, current_data, change):
    from types import SimpleNamespace

    from imatcher_core.experiments.compare.thresholds import previous_choice

    folder = _recorded(tmp_path, grid=(0.0, 0.05, 0.1) if change == "grid" else None,
                       rule="upstream" if change == "rule" else "validation",
                       rule_name="an earlier rule" if change == "rule_name" else None)  # fmt: skip
    if change == "points":
        current_data["options"] = _Options(scene_point_limit=4000)
    if change == "missing":
        (folder / "results.json").unlink()
    if change == "garbage":
        (folder / "results.json").write_text("{not json")
    cfg = SimpleNamespace(seed=1 if change == "seed" else 0, matcher="sinkhorn",
                          model_overrides={"acceptance_radius": 0.2} if change == "model" else {})  # fmt: skip
    assert previous_choice(folder, "Sinkhorn", cfg) is None
    assert previous_choice(None, "Sinkhorn", cfg) is None


def test_a_threshold_that_keeps_one_correspondence_does_not_win_on_precision():
    # a model with a low inlier ratio: t = 0 keeps 200 correspondences, 6 of them inliers; 0.3 keeps one, an
    # inlier. The inlier F1 alone prefers 0.3 (IR 1, a sixth of the inliers); the registration then starves.
    per = {0.0: _pairs([0.03] * 12, [200] * 12, [0] * 12),
           0.1: _pairs([0.05] * 12, [80] * 12, [0] * 12),  # 4 inliers: two thirds kept
           0.3: _pairs([1.0] * 12, [1] * 12, [0] * 12)}
    t, rows = choose_threshold(per)
    by_t = {r["threshold"]: r for r in rows}
    assert by_t[0.3]["inlier_f1"] > by_t[0.1]["inlier_f1"]  # what the floor is there for
    assert not by_t[0.3]["candidate"] and by_t[0.3]["inliers_kept"] == pytest.approx(1 / 6)
    assert t == 0.1 and by_t[0.1]["inliers_kept"] == pytest.approx(4 / 6)
    # no inlier anywhere: everything is kept
    none = {0.0: _pairs([0.0] * 3, [50] * 3, [0] * 3), 0.5: _pairs([0.0] * 3, [2] * 3, [0] * 3)}
    assert choose_threshold(none)[0] == 0.0
