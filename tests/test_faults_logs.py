"""``metrics.jsonl`` on resume: every valid line kept, damaged and superseded lines set aside, nothing deleted."""

from __future__ import annotations

import json
import warnings
from collections import Counter

import pytest

from imatcher_core.experiments.io.rundir import reconcile_log
from imatcher_core.experiments.testing import tiny_train_config as tiny


def _rec(epoch: int, loss: float = 1.0) -> str:
    return json.dumps({"epoch": epoch, "loss": loss, "global_step": 2 * epoch})


def _all_lines(folder) -> Counter:
    """Every non-empty line of the log and of the files set aside next to it."""
    out: Counter = Counter()
    for f in folder.glob("metrics.jsonl*"):
        out.update(line.strip() for line in f.read_text().splitlines() if line.strip())
    return out


def _reconcile(path, epochs_done):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        records = reconcile_log(path, epochs_done)
    return records, [str(w.message) for w in caught]


@pytest.mark.parametrize("damaged", [1, 2, 3])
def test_one_damaged_line_keeps_every_other_record(tmp_path, damaged):
    lines = [_rec(1), _rec(2), _rec(3)]
    lines[damaged - 1] = lines[damaged - 1][:17]  # cut, as by a kill or a bad edit
    log = tmp_path / "metrics.jsonl"
    log.write_text("\n".join(lines) + "\n")
    before = _all_lines(tmp_path)
    records, messages = _reconcile(log, 3)
    assert [r["epoch"] for r in records] == [e for e in (1, 2, 3) if e != damaged]
    assert [json.loads(x)["epoch"] for x in log.read_text().splitlines()] == [r["epoch"] for r in records]
    aside = list(tmp_path.glob("metrics.jsonl.damaged-*"))
    assert len(aside) == 1 and aside[0].read_text().strip() == lines[damaged - 1]
    assert len(messages) == 1 and f"line(s) {damaged}" in messages[0] and str(aside[0]) in messages[0]
    assert f"epoch(s) {damaged}" in messages[0]
    assert _all_lines(tmp_path) == before  # nothing deleted


def test_lines_after_the_checkpoint_are_superseded_not_deleted(tmp_path):
    log = tmp_path / "metrics.jsonl"
    log.write_text("".join(_rec(e) + "\n" for e in (1, 2, 3, 4)))
    before = _all_lines(tmp_path)
    records, messages = _reconcile(log, 2)
    assert [r["epoch"] for r in records] == [1, 2]
    aside = list(tmp_path.glob("metrics.jsonl.superseded-*"))
    assert len(aside) == 1 and [json.loads(x)["epoch"] for x in aside[0].read_text().splitlines()] == [3, 4]
    assert "line(s) 3, 4" in messages[0]
    assert _all_lines(tmp_path) == before


def test_neighbours_duplicates_non_records_blank_lines_and_a_missing_newline(tmp_path):
    log = tmp_path / "metrics.jsonl"
    log.write_text("\n".join([_rec(1, 5.0), "", "[1, 2]", '{"epoch": "2"}', '{"epoch": true}', _rec(1, 4.0),
                              _rec(2)]))  # fmt: skip  (no final newline)
    before = _all_lines(tmp_path)
    records, messages = _reconcile(log, 2)
    assert [(r["epoch"], r["loss"]) for r in records] == [(1, 4.0), (2, 1.0)]  # the later line of epoch 1 wins
    assert log.read_text().endswith("\n")
    damaged = next(tmp_path.glob("metrics.jsonl.damaged-*")).read_text().splitlines()
    assert damaged == ["[1, 2]", '{"epoch": "2"}', '{"epoch": true}']
    assert json.loads(next(tmp_path.glob("metrics.jsonl.superseded-*")).read_text())["loss"] == 5.0
    assert len(messages) == 1
    assert _all_lines(tmp_path) == before


def test_a_clean_log_is_left_untouched(tmp_path):
    log = tmp_path / "metrics.jsonl"
    text = "".join(_rec(e) + "\n" for e in (1, 2))
    log.write_text(text)
    records, messages = _reconcile(log, 2)
    assert [r["epoch"] for r in records] == [1, 2] and not messages
    assert log.read_text() == text and sorted(p.name for p in tmp_path.iterdir()) == ["metrics.jsonl"]
    assert _reconcile(tmp_path / "absent.jsonl", 3) == ([], [])


def test_resume_of_a_finished_run_with_a_damaged_log(tmp_path):
    pytest.importorskip("learning3d")
    from imatcher_core.experiments.train.loop import train

    out = tmp_path / "run"
    cache = tmp_path / "cache"
    first = train(tiny(cache, out, epochs=3))
    assert [r["epoch"] for r in first.history] == [1, 2, 3]
    log = out / "metrics.jsonl"
    lines = log.read_text().splitlines()
    log.write_text("\n".join([lines[0], lines[1][:10], lines[2]]) + "\n")
    with pytest.warns(UserWarning, match=r"damaged line\(s\) 2 set aside in .*metrics\.jsonl\.damaged-"):
        again = train(tiny(cache, out, epochs=3, resume=True))
    assert [r["epoch"] for r in again.history] == [1, 3]  # epoch 3 is not lost
    assert log.read_text().splitlines() == [lines[0], lines[2]]
    # a fresh run in the same folder refuses to replace the finished one; with overwrite it moves the run's files
    # (the log included) aside instead of deleting them
    from imatcher_core.experiments.io.folders import OutputExistsError

    with pytest.raises(OutputExistsError, match="--resume to continue it, --overwrite"):
        train(tiny(cache, out, epochs=1))
    assert log.read_text().splitlines() == [lines[0], lines[2]]
    with pytest.warns(UserWarning, match="moved to"):
        train(tiny(cache, out, epochs=1), overwrite=True)
    previous = list(out.glob("previous-*/metrics.jsonl"))
    assert len(previous) == 1 and previous[0].read_text().splitlines() == [lines[0], lines[2]]
    assert {p.name for p in previous[0].parent.iterdir()} == {"model.pt", "checkpoints", "config.json",
                                                               "metrics.jsonl"}  # fmt: skip
