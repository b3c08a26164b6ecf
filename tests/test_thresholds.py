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
