"""CLI ranges: every numeric option is checked while parsing; run-time errors print as one line without a traceback."""

from __future__ import annotations

import pytest

from imatcher_core.experiments.cli import build_parser, main

TRAIN_BAD = [
    ("--epochs", "0"), ("--epochs", "-3"), ("--epochs", "2.5"), ("--batch-size", "0"), ("--batch-size", "abc"),
    ("--save-every", "-1"), ("--save-every", "0"), ("--stop-after-epochs", "0"), ("--lr-decay", "0"),
    ("--lr-decay", "1.5"), ("--lr-decay", "nan"), ("--lr-decay-every", "0"), ("--lr", "0"), ("--lr", "-1e-4"),
    ("--lr", "inf"), ("--grad-clip", "0"), ("--gap-threshold", "0"), ("--gap-margin", "-0.1"),
    ("--pose-loss-weight", "-1"), ("--matcher-d", "0"), ("--matcher-k", "0"), ("--emb-dims", "0"), ("--seed", "-1"),
    ("--num-workers", "-1"), ("--threads", "0"), ("--num-src", "0"), ("--num-tgt", "-5"), ("--mvp-points", "0"),
    ("--max-train-pairs", "0"), ("--max-test-pairs", "0"),
]  # fmt: skip
COMPARE_BAD = [("--eval-batch-size", "0"), ("--ir-threshold", "0"), ("--epochs", "0"), ("--batch-size", "0")]
BENCH_BAD = [("--sizes", "0,256"), ("--sizes", ","), ("--dims", "-1"), ("--batches", "x"), ("--iters", "0"),
             ("--k", "0"), ("--repeats", "0")]  # fmt: skip


@pytest.mark.parametrize(("command", "option", "value"), [("train", *c) for c in TRAIN_BAD]
                         + [("compare", *c) for c in COMPARE_BAD] + [("bench", *c) for c in BENCH_BAD])  # fmt: skip
def test_out_of_range_option_is_a_parser_error_naming_it(tmp_path, capsys, command, option, value):
    argv = [command, option, value]
    if command != "bench":
        argv += ["--out", str(tmp_path / "out")]
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert f"argument {option}" in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()  # nothing ran


def test_synthetic_frames_zero_is_rejected(capsys):
    with pytest.raises(SystemExit):
        main(["train", "--synthetic-frames", "0", "3"])
    assert "argument --synthetic-frames" in capsys.readouterr().err


@pytest.mark.parametrize(("option", "value", "attr", "parsed"),
                         [("--epochs", "1", "epochs", 1), ("--lr-decay", "1", "lr_decay", 1.0),
                          ("--lr-decay", "0.5", "lr_decay", 0.5), ("--gap-margin", "0", "gap_margin", 0.0),
                          ("--seed", "0", "seed", 0), ("--num-workers", "0", "num_workers", 0)])  # fmt: skip
def test_boundary_values_are_accepted(option, value, attr, parsed):
    args = build_parser().parse_args(["train", option, value])
    assert getattr(args, attr) == parsed
    bench = build_parser().parse_args(["bench", "--sizes", "8, 16", "--k", "1"])
    assert bench.sizes == [8, 16] and bench.k == 1


@pytest.mark.parametrize("field", ["epochs", "batch_size", "lr_decay_every", "save_every_steps", "stop_after_epochs"])
def test_python_api_rejects_the_same_ranges(tmp_path, field):
    pytest.importorskip("learning3d")
    from imatcher_core.experiments.train.config import TrainConfig
    from imatcher_core.experiments.train.loop import train

    with pytest.raises(ValueError, match=field):
        train(TrainConfig(**{field: 0}, out_dir=str(tmp_path / "o"), cache_dir=str(tmp_path / "c")))
    with pytest.raises(ValueError, match="lr_decay"):
        train(TrainConfig(lr_decay=0.0, out_dir=str(tmp_path / "o"), cache_dir=str(tmp_path / "c")))
    assert not (tmp_path / "o").exists() and not (tmp_path / "c").exists()


def test_runtime_error_is_one_line_without_traceback(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("IMATCHER_DEBUG", raising=False)
    argv = ["train", "--data", f"tudl:{tmp_path / 'missing'}", "--out", str(tmp_path / "o"), "--no-progress"]
    assert main(argv) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("imatcher train: error: ") and "missing" in err
    assert "\n" not in err and "Traceback" not in err
    with pytest.raises(Exception, match="missing"):  # --debug (after or before the command) shows the exception
        main([*argv, "--debug"])
    with pytest.raises(Exception, match="missing"):
        main(["--debug", *argv])
    monkeypatch.setenv("IMATCHER_DEBUG", "1")
    with pytest.raises(Exception, match="missing"):
        main(argv)


@pytest.mark.parametrize("argv", [["compare", "--seeds", "0", str(2**64)], ["train", "--seed", str(2**32)]])
def test_seeds_beyond_what_the_generators_take_are_a_parser_error(argv, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_:
        main([*argv, "--out", str(tmp_path / "out")])
    assert exit_.value.code == 2 and "must be an integer <= 4294967295" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_seeds_are_range_checked_in_python_too():
    from imatcher_core.experiments.compare.command import compare
    from imatcher_core.experiments.train.config import TrainConfig

    with pytest.raises(ValueError, match=r"seeds must be a non-empty list of integers in \[0, 4294967295\]"):
        compare(TrainConfig(), seeds=[2**64])


def test_each_adapter_trains_on_its_own_benchmark_by_default():
    from imatcher_core.experiments.train.config import TrainConfig, data_spec_for

    assert data_spec_for(TrainConfig(adapter="logdesc", preset="mvp")) == "synthetic-mvp"
    assert data_spec_for(TrainConfig(adapter="dcp")) == "synthetic-tudl"
    assert data_spec_for(TrainConfig(adapter="logdesc", preset="mvp", data="tudl:/x")) == "tudl:/x"
