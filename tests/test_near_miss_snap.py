"""The near-miss re-picks (``benchmarks/matching_budgets/near_miss_snap.py``) on exact small cases."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(scope="module")
def snap(load_benchmark):
    return load_benchmark("matching_budgets/near_miss_snap.py")


# four targets on a line at x = 0, 1, 2.5, 10; two sources whose GT positions are x = 0.1 and x = 9.9
TGT = torch.tensor([[0.0, 0, 0], [1.0, 0, 0], [2.5, 0, 0], [10.0, 0, 0]])
GT_SRC = torch.tensor([[0.1, 0, 0], [9.9, 0, 0]])
DIST = torch.cdist(GT_SRC, TGT)  # (2, 4)


def test_neighbourhoods_start_with_the_point_itself_also_among_duplicates(snap):
    nb = snap.neighbourhoods(TGT, 2)
    assert nb.tolist() == [[0, 1], [1, 0], [2, 1], [3, 2]]
    dup = torch.tensor([[0.0, 0, 0], [0.0, 0, 0], [5.0, 0, 0]])
    assert snap.neighbourhoods(dup, 1)[:, 0].tolist() == [0, 1, 2]


def test_first_distinct_keeps_the_ranked_order(snap):
    rows, cols = torch.tensor([0, 1, 0, 0, 2]), torch.tensor([3, 3, 3, 1, 0])
    assert snap.first_distinct(rows, cols, 3).tolist() == [0, 1, 3]  # the third entry repeats the first


def test_a_near_miss_moves_onto_the_inlier_and_duplicates_are_refilled(snap):
    s = torch.full((2, 4), -10.0)
    s[0, 1] = -0.1  # row 0's best: a near miss (target 1 at 0.9 from x = 0.1); its inlier is target 0
    s[0, 2] = -0.2  # row 0 again, further off
    s[1, 3] = -0.3  # row 1: an inlier
    moved = {"gt": GT_SRC}  # a rule that moves the sources by the GT: the nearest candidate is the inlier
    scores = {"S": s}
    out = snap.repicks(s, DIST, 0.5, 2, TGT, snap.neighbourhoods(TGT, 2), moved, scores)
    assert out["as is"] == 0.0  # the top 2 are (0, 1) and (0, 2): both misses
    assert out["oracle"] == pytest.approx(0.5)  # (0, 1)'s neighbourhood {1, 0} holds the inlier; (0, 2)'s {2, 1} not
    # the GT rule sends (0, 1) -> (0, 0) and (0, 2) -> (0, 1); then (1, 3) stays: the first 2 distinct
    # entries are (0, 0) and (0, 1), IR 1/2
    assert out["gt"] == pytest.approx(0.5)
    # S re-picks (0, 2) -> (0, 1), a duplicate of the first entry, so the budget reads on to (1, 3)
    assert out["S"] == pytest.approx(0.5)
    assert out["row-best share"] == pytest.approx(0.5)
    assert out["row-first"] == pytest.approx(0.5)  # row 0's best (a miss), then row 1's best (an inlier)


def test_row_first_ranks_every_rows_best_before_any_second(snap):
    s = torch.tensor([[5.0, 4.0, 0.0], [3.0, 2.0, 1.0], [9.0, -1.0, -1e12]])
    rows, cols = snap.row_first_entries(s, 5)
    assert list(zip(rows.tolist(), cols.tolist(), strict=True)) == [(2, 0), (0, 0), (1, 0), (0, 1), (1, 1)]


def test_arm_differences_pair_the_same_rule_on_the_same_pairs(snap):
    def pair(as_is, row_first, s_hat=None):
        p = {"as is": as_is, "oracle": 1.0, "S": as_is, "soft pose": as_is, "row-first": row_first}
        return p if s_hat is None else {**p, "S_hat": s_hat, "pre-alignment": as_is}

    per_seed = [{"sinkhorn": {n: [pair(0.5, 0.4), pair(0.3, 0.2)] for n in snap.BUDGETS},
                 "default": {n: [pair(0.4, 0.5, 0.1), pair(0.2, 0.4, 0.1)] for n in snap.BUDGETS}}]  # fmt: skip
    rows = snap.arm_diff_rows("X", per_seed)
    assert len(rows) == len(snap.BUDGETS)
    cells = rows[0].strip("|").split("|")
    assert cells[1].strip() == "default − sinkhorn"
    assert cells[3].strip().startswith("-0.100")  # as is: 0.4 − 0.5 and 0.2 − 0.3
    assert cells[-1].strip().startswith("+0.150")  # row-first: 0.5 − 0.4 and 0.4 − 0.2
    assert cells[3 + snap.RULES.index("S_hat")].strip() == "–"  # Sinkhorn has no S_hat
