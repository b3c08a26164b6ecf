"""The budget anatomy (``benchmarks/matching_budgets/budget_anatomy.py``): the statistics of the top-n entries of S."""

from __future__ import annotations

import math

import pytest
import torch


@pytest.fixture(scope="module")
def anatomy(load_benchmark):
    return load_benchmark("matching_budgets/budget_anatomy.py")


def test_crowded_threshold_is_three_times_the_mean_per_column(anatomy):
    assert anatomy.crowded_threshold(250, 192) == 4 and anatomy.crowded_threshold(1000, 192) == 16
    assert anatomy.crowded_threshold(10, 100) == 3  # never below 3


def test_a_hub_column_is_found_and_its_entries_scored_apart(anatomy):
    s = torch.full((6, 8), -10.0)
    s[:, 0] = torch.tensor([-0.1, -0.2, -0.3, -0.4, -9.0, -9.0])  # a hub: 4 sources point at column 0
    s[4, 1], s[5, 2] = -0.5, -0.6  # two one-to-one entries
    inlier = torch.zeros(6, 8, dtype=torch.bool)
    inlier[0, 0] = inlier[4, 1] = inlier[5, 2] = True
    st = anatomy.anatomy(s, inlier, 6)  # the 6 highest: the hub's 4 and the two others
    assert st["ir"] == pytest.approx(3 / 6) and st["rows"] == 6 and st["cols"] == 3 and st["max_per_col"] == 4
    assert st["crowded_share"] == pytest.approx(4 / 6)  # crowded: max(3, ceil(3 * 6 / 8)) = 3 entries or more
    assert st["ir_crowded"] == pytest.approx(1 / 4) and st["ir_other"] == pytest.approx(1.0)


def test_no_crowded_column_gives_nan_for_it(anatomy):
    s = -torch.arange(16.0).reshape(4, 4)
    st = anatomy.anatomy(s, torch.eye(4, dtype=torch.bool), 4)  # the top 4 lie in row 0, one per column
    assert st["rows"] == 1 and st["cols"] == 4 and st["crowded_share"] == 0.0
    assert math.isnan(st["ir_crowded"]) and st["ir_other"] == pytest.approx(0.25)


def test_misses_split_the_entries_into_inliers_unmatchable_rows_near_and_far(anatomy):
    # 4 sources, 3 targets; dist[i, j] in units of the radius r = 1
    dist = torch.tensor([
        [0.5, 1.5, 3.0],  # row 0: matchable (column 0)
        [2.0, 1.2, 5.0],  # row 1: unmatchable (nothing below 1)
        [0.2, 4.0, 1.8],  # row 2: matchable
        [9.0, 9.0, 0.9],  # row 3: matchable
    ])  # fmt: skip
    s = torch.full((4, 3), -10.0)
    s[0, 0], s[1, 1], s[2, 2], s[3, 0] = -0.1, -0.2, -0.3, -0.4  # inlier, unmatchable, near, far
    st = anatomy.misses(s, dist, 1.0, 4)
    assert st["ir"] == pytest.approx(0.25) and st["unmatchable"] == pytest.approx(0.25)
    assert st["near"] == pytest.approx(0.25) and st["far"] == pytest.approx(0.25)
    assert st["ir"] + st["unmatchable"] + st["near"] + st["far"] == pytest.approx(1.0)
    assert st["ir_2x"] == pytest.approx(0.75)  # 0.5, 1.2, 1.8 are within 2 r; 9.0 is not
    assert st["matchable_rows"] == pytest.approx(0.75)
    assert anatomy.misses(s, dist, 1.0, 1)["ir"] == 1.0  # the single highest entry is the inlier


def test_miss_differences_are_paired_per_object_and_budget(anatomy):
    def pair(ir, near):
        return {"ir": ir, "unmatchable": 0.0, "near": near, "far": 1.0 - ir - near, "ir_2x": ir + near,
                "matchable_rows": 1.0}  # fmt: skip

    def arm(ir, near):
        return {7: {n: [pair(ir, near), pair(ir + 0.1, near)] for n in anatomy.BUDGETS}}

    per_seed = [{"Sinkhorn": arm(0.5, 0.2), "iMatcher": arm(0.4, 0.35)} for _ in range(2)]
    rows = anatomy._miss_diff_rows("DCP", per_seed)
    assert len(rows) == len(anatomy.BUDGETS)
    cells = rows[0].strip("| ").split(" | ")
    assert cells[:4] == ["DCP, obj_id 7", "250", "iMatcher − Sinkhorn", "4"]
    assert cells[4] == "-0.100 [-0.100, -0.100]"  # every pair: 0.1 lower IR@n
    assert cells[6] == "+0.150 [+0.150, +0.150]"  # and 0.15 more near misses
    assert cells[8] == "+0.050 [+0.050, +0.050]"  # IR@n at 2 r: ahead by their difference
    assert cells[5] == "+0.000 [+0.000, +0.000] n.s."  # no difference in unmatchable rows
    mean_rows = anatomy._miss_rows("DCP", per_seed)
    assert mean_rows[1].startswith("| DCP | 7 | 250 | iMatcher | 2 | 0.450 | 0.000 | 0.350 | 0.200 | 0.800 |")
