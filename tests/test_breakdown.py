"""Per-object breakdown of an A/B: exact means and differences per label, and its refusals."""

from __future__ import annotations

import numpy as np
import pytest

from imatcher_core.experiments.evaluate.breakdown import breakdown_label, breakdown_stats, breakdown_table
from imatcher_core.experiments.evaluate.objects import EvalResult, summarize


def _result(name: str, ir250: list[float], rre: list[float], obj: list[int], kind: str = "tudl") -> EvalResult:
    n = len(rre)
    per = {"rre": rre, "rte": [0.1] * n, "ir": ir250, "num_mutual": [10.0] * n, "time_ms": [1.0] * n,
           "tudl_rot_deg": rre, "tudl_trans_cm": [1.0] * n, "tudl_trans_cm2": [1.0] * n, "ir@250": ir250}  # fmt: skip
    ir_k = {250: float(np.nanmean(ir250))}
    return EvalResult(name, kind, per, summarize("tudl", per, ir_k), ir_k, settings={"ir_threshold": 0.1},
                      labels={"obj_id": obj, "scene_id": obj})  # fmt: skip


def test_stats_split_by_object_with_exact_means():
    obj = [1, 1, 2, 2, 2]
    s = _result("Sinkhorn", [0.2, 0.4, 0.5, 0.5, 0.5], [10.0, 20.0, 5.0, 5.0, 5.0], obj)
    i = _result("iMatcher", [0.1, 0.3, 0.7, 0.7, 0.7], [12.0, 22.0, 1.0, 2.0, 3.0], obj)
    ir = breakdown_stats([s], [i], "ir@250", "obj_id")
    assert list(ir) == [1, 2]
    assert ir[1]["base"] == pytest.approx(0.3) and ir[1]["new"] == pytest.approx(0.2)
    assert ir[1]["mean_diff"] == pytest.approx(-0.1) and ir[1]["pairs"] == 2
    assert ir[1]["ci_low"] == pytest.approx(-0.1) and ir[1]["ci_high"] == pytest.approx(-0.1)  # constant difference
    assert ir[2]["mean_diff"] == pytest.approx(0.2) and ir[2]["pairs"] == 3
    rre = breakdown_stats([s], [i], "rre", "obj_id")
    assert rre[2]["mean_diff"] == pytest.approx(-3.0) and rre[2]["ci_low"] < -3.0 < rre[2]["ci_high"] < 0


def test_seeds_weigh_equally_and_non_finite_values_drop_out():
    s0 = _result("Sinkhorn", [0.2, 0.2], [1.0, 1.0], [1, 2])
    i0 = _result("iMatcher", [0.4, 0.2], [1.0, 1.0], [1, 2])
    s1 = _result("Sinkhorn", [0.2, 0.2, 0.2, float("nan")], [1.0] * 4, [1, 1, 1, 2])
    i1 = _result("iMatcher", [0.3, 0.3, 0.3, 0.9], [1.0] * 4, [1, 1, 1, 2])
    st = breakdown_stats([s0, s1], [i0, i1], "ir@250", "obj_id")
    assert st[1]["mean_diff"] == pytest.approx((0.2 + 0.1) / 2) and st[1]["seeds"] == 2 and st[1]["pairs"] == 4
    assert st[2]["mean_diff"] == pytest.approx(0.0) and st[2]["seeds"] == 1 and st[2]["pairs"] == 1
    assert st[2]["base"] == pytest.approx(0.2)


def test_table_gives_one_row_per_object_and_marks_spanning_intervals():
    obj = [1] * 12 + [2] * 12
    s = _result("Sinkhorn", [0.2] * 12 + [0.5, 0.4, 0.6] * 4, [10.0] * 24, obj)
    i = _result("iMatcher", [0.3] * 12 + [0.6, 0.3, 0.5] * 4, [10.0] * 24, obj)
    table = breakdown_table([[s, i]], baseline="Sinkhorn")
    rows = [line for line in table.splitlines() if line.startswith("| Sinkhorn → iMatcher |")]
    assert len(rows) == 2 and "| object | pairs | IR@250 |" in table
    assert "| 1 | 12 | 0.200 → 0.300, +0.100 [+0.100, +0.100] |" in rows[0]
    assert rows[1].split(" | ")[3].endswith("n.s.")  # IR@250 of object 2: +0.1, -0.1, -0.1
    assert "IR@500" not in table  # a metric the results lack is left out


def test_objects_with_few_pairs_get_no_verdict():
    obj = [1, 1, 1, 2, 2, 2]
    s = _result("Sinkhorn", [0.2, 0.2, 0.2, 0.5, 0.4, 0.6], [10.0] * 6, obj)
    i = _result("iMatcher", [0.3, 0.3, 0.3, 0.6, 0.3, 0.5], [10.0] * 6, obj)
    rows = [line for line in breakdown_table([[s, i]]).splitlines() if line.startswith("| Sinkhorn → iMatcher |")]
    # a zero-width interval over 3 pairs is no evidence
    assert "| 1 | 3 | 0.200 → 0.300, +0.100 [+0.100, +0.100] (too few pairs (3 < 10)) |" in rows[0]


def test_nothing_to_split_by_gives_no_table():
    s = _result("Sinkhorn", [0.2, 0.3], [1.0, 1.0], [1, 1])
    i = _result("iMatcher", [0.2, 0.3], [1.0, 1.0], [1, 1])
    assert breakdown_label([s, i]) is None and breakdown_table([[s, i]]) == ""
    i.labels = {}
    assert breakdown_label([s, i]) is None
    unlabeled = _result("Sinkhorn", [0.2, 0.3], [1.0, 1.0], [-1, -1], kind="mvp")
    assert breakdown_label([unlabeled]) is None  # MVP splits by cat_label, which it lacks


def test_refuses_unpaired_arms():
    s = _result("Sinkhorn", [0.2, 0.3], [1.0, 1.0], [1, 2])
    i = _result("iMatcher", [0.2, 0.3], [1.0, 1.0], [2, 1])
    with pytest.raises(ValueError, match="different 'obj_id' labels"):
        breakdown_stats([s], [i], "ir@250", "obj_id")
    with pytest.raises(ValueError, match="records no 'cat_label'"):
        breakdown_stats([s], [s], "ir@250", "cat_label")
    with pytest.raises(ValueError, match="seeds"):
        breakdown_stats([s, s], [s], "ir@250", "obj_id")
    short = _result("iMatcher", [0.2], [1.0], [1])
    short.labels = {"obj_id": [1, 2]}
    with pytest.raises(ValueError, match="1 values of 'rre' for 2 labelled pairs"):
        breakdown_stats([s], [short], "rre", "obj_id")
