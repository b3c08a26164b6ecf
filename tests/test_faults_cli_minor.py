"""Small honesty fixes: no empty plots/ folder, the data a default stood for recorded, no option ignored in silence."""

from __future__ import annotations

import json

import pytest

from imatcher_core.experiments.testing import tiny_train_config as tiny


def test_no_plots_makes_no_plots_folder(tmp_path):
    pytest.importorskip("learning3d")
    from imatcher_core.experiments.compare.command import compare

    for seeds in ([0], [0, 1]):
        out = tmp_path / f"cmp-{len(seeds)}"
        compare(tiny(tmp_path / "cache", tmp_path / "unused", epochs=1), seeds=seeds, out_dir=out, plots=False)
        assert (out / "table.md").exists() and not list(out.rglob("plots"))


def test_config_json_records_the_data_a_default_stood_for(tmp_path):
    pytest.importorskip("learning3d")
    from imatcher_core.experiments.train.config import TrainConfig, data_spec_for
    from imatcher_core.experiments.train.loop import train

    assert data_spec_for(TrainConfig(adapter="logdesc", preset="mvp")) == "synthetic-mvp"  # LoGDesc's default
    res = train(tiny(tmp_path / "cache", tmp_path / "run", epochs=1, data=None))
    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    assert saved["config"]["data"] is None  # what was asked: the preset's set
    assert saved["resolved"]["data"] == "synthetic-tudl" == res.resolved["data"]  # what it stood for


def test_val_fraction_without_the_val_split_is_an_error(capsys):
    from imatcher_core.experiments import cli

    assert cli.main(["train", "--val-fraction", "0.3", "--epochs", "1", "--out", "/nonexistent/never"]) == 1
    err = capsys.readouterr().err
    assert "--val-fraction 0.3 sizes the validation split of --eval-split val" in err and "add --eval-split val" in err
