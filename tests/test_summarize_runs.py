"""The cpu-preset summary script (``benchmarks/cpu_preset/summarize_runs.py``): contrasts pair only like with like."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

_KEYS = ("ir", "ir@250", "ir@500", "ir@1000", "num_mutual", "rre", "tudl_trans_cm")


@pytest.fixture(scope="module")
def summarize(load_benchmark):
    return load_benchmark("cpu_preset/summarize_runs.py")


def _arm(name: str, per_pair: dict[str, list[float]]) -> dict:
    summary = {"IR": float(np.mean(per_pair["ir"])), "num_mutual": float(np.mean(per_pair["num_mutual"])),
               "RRE_median": float(np.median(per_pair["rre"]))}  # fmt: skip
    return {"name": name, "per_pair": per_pair, "summary": summary, "settings": {"estimator": "mutual_top1"}}


def _folder(root: Path, name: str, test_root: str, shift: dict[str, float], seeds=("0", "1")) -> Path:
    """A multi-seed compare folder's results.json: per seed, two arms on 20 pairs (iMatcher shifted by ``shift``)."""
    rng = np.random.default_rng(0)  # the same base values in every folder: differences are exactly the shifts
    per_seed = {}
    for s in seeds:
        base = {k: rng.uniform(0.1, 0.5, 20).tolist() for k in _KEYS}
        shifted = {k: (np.array(v) + shift.get(k, 0.0)).tolist() for k, v in base.items()}
        per_seed[s] = {"data": {"roots": {"test": test_root}},
                       "results": [_arm("Sinkhorn", base), _arm("iMatcher", shifted)]}  # fmt: skip
    folder = root / name
    folder.mkdir()
    (folder / "results.json").write_text(json.dumps({"seeds": list(seeds), "per_seed": per_seed}))
    return folder


def test_contrast_rows_give_each_arms_difference(summarize, tmp_path):
    a = _folder(tmp_path, "a", "/cache/test-1", {"ir@250": 0.05, "rre": -2.0})
    b = _folder(tmp_path, "b", "/cache/test-1", {})
    sink_row, imat_row = summarize.contrast_rows("real", a, b)
    assert sink_row.startswith("| real, Sinkhorn | 2 | +0.000 [+0.000, +0.000] n.s.")
    cells = [c.strip() for c in imat_row.strip("|").split("|")]
    assert cells[0] == "real, iMatcher"
    assert cells[2] == "+0.050 [+0.050, +0.050]"  # IR@250: shifted by exactly +0.05 on every pair
    assert cells[7] == "-2.00 [-2.00, -2.00]"  # RRE
    assert cells[3].endswith("n.s.")  # IR@500 unchanged


def test_cross_row_pairs_imatcher_of_one_folder_with_sinkhorn_of_another(summarize, tmp_path):
    a = _folder(tmp_path, "a", "/cache/test-1", {"ir@1000": 0.1})
    row = summarize.cross_row("x", a, a)
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[5] == "+0.100 [+0.100, +0.100]"
    assert cells[-1] == "RRE CI < 0: **not met**"


@pytest.mark.parametrize("other_root, other_seeds, message", [
    ("/cache/test-2", ("0", "1"), "different test sets"),
    ("/cache/test-1", ("0", "2"), "different seeds"),
])  # fmt: skip
def test_contrasts_refuse_folders_with_other_test_pairs(summarize, tmp_path, other_root, other_seeds, message):
    a = _folder(tmp_path, "a", "/cache/test-1", {})
    b = _folder(tmp_path, "b", other_root, {}, seeds=other_seeds)
    with pytest.raises(SystemExit, match=message):
        summarize.contrast_rows("x", a, b)
    with pytest.raises(SystemExit, match=message):
        summarize.cross_row("x", a, b)


def test_per_object_rows_read_the_compare_breakdown(summarize, tmp_path):
    folder = _folder(tmp_path, "p", "/cache/test-1", {})
    stat = {"mean_diff": -0.04, "ci_low": -0.06, "ci_high": -0.02, "pairs": 75}
    wide = {"mean_diff": 0.01, "ci_low": -0.02, "ci_high": 0.04, "pairs": 75}
    arm = {k: {"1": stat, "10": wide, "2": wide} for k, _ in summarize.PER_OBJECT_METRICS}
    rec = json.loads((folder / "results.json").read_text())
    rec["pooled"] = {"breakdown": {"label": "obj_id", "arms": {"iMatcher": arm}}}
    (folder / "results.json").write_text(json.dumps(rec))
    rows = summarize.per_object_rows("DCP", folder)
    assert [r.split(" | ")[0] for r in rows] == ["| DCP, obj_id 1", "| DCP, obj_id 2", "| DCP, obj_id 10"]
    assert rows[0].startswith("| DCP, obj_id 1 | default | 75 | -0.040 [-0.060, -0.020] |")
    assert rows[0].count("n.s.") == 0
    assert rows[1].count("n.s.") == len(summarize.PER_OBJECT_METRICS)
    rec["estimator_option"] = "native"
    (folder / "results.json").write_text(json.dumps(rec))
    assert summarize.per_object_rows("DCP", folder)[0].startswith("| DCP, obj_id 1 | native | 75 |")
    bare = _folder(tmp_path, "bare", "/cache/test-1", {})
    with pytest.raises(SystemExit, match="no per-object breakdown"):
        summarize.per_object_rows("DCP", bare)
