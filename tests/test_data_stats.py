"""The gap loss's GT match radius: matched fractions, the density-based default, ``imatcher data-stats``."""

from __future__ import annotations

import pytest
import torch

from imatcher_core.experiments.cli import SUBCOMMANDS, build_parser
from imatcher_core.experiments.datasets import stats as data_stats
from imatcher_core.experiments.testing import tiny_train_config
from imatcher_core.experiments.train import radius
from imatcher_core.geometry import apply_transform, random_transform


class _Pairs(torch.utils.data.Dataset):
    """Source points on a grid plane; target = the grid at ``step`` spacing, offset by half a step, GT-moved."""

    def __init__(self, step: float, count: int = 3) -> None:
        self.items = []
        g = torch.Generator().manual_seed(0)
        for _ in range(count):
            xs = torch.arange(10, dtype=torch.float64) * step
            grid = torch.stack(torch.meshgrid(xs, xs, indexing="ij"), -1).reshape(-1, 2)
            tgt_local = torch.cat([grid, torch.zeros(len(grid), 1, dtype=torch.float64)], 1)
            src = tgt_local[:50] + torch.tensor([step / 2, 0.0, 0.0], dtype=torch.float64)  # half a step off
            gt = random_transform(1, generator=g).double()[0]
            tgt = apply_transform(gt[None], torch.cat([tgt_local, tgt_local[:5]])[None])[0]  # with repeats
            self.items.append({"src": src, "tgt": tgt, "transform": gt})

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> dict:
        return self.items[i]


def test_density_measures_and_default_radius():
    ds = _Pairs(step=0.1)
    assert data_stats.mean_spacing(ds) == pytest.approx(0.1, rel=1e-6)  # repeated points count once
    assert radius.median_gt_distance(ds) == pytest.approx(0.05, rel=1e-6)
    assert radius.default_match_radius(ds) == pytest.approx(radius.RADIUS_FACTOR * 0.05, rel=1e-6)


def test_matched_fractions_per_radius():
    ds = _Pairs(step=0.1)
    tight, default = data_stats.matched_fractions(ds, [0.04, radius.default_match_radius(ds)])
    assert tight.mean == 0.0 and tight.worst == 0.0  # every source point is half a step from the target
    assert default.mean == 1.0 and default.worst == 1.0 and len(default.fractions) == 3


def test_empty_dataset_is_a_clear_error():
    with pytest.raises(ValueError, match="no pairs"):
        radius.median_gt_distance(_Pairs(0.1, count=0))


def test_data_stats_command(tmp_path, capsys, monkeypatch):
    assert "data-stats" in SUBCOMMANDS
    args = build_parser().parse_args(["data-stats", "--num-src", "32", "--num-tgt", "64", "--pairs", "2",
                                      "--radius", "0.05", "0.1", "--cache-dir", str(tmp_path)])
    real = data_stats.DataOptions  # a tiny synthetic set: smaller generator sizes

    monkeypatch.setattr(data_stats, "DataOptions", lambda **kw: real(synth_train_frames=1, synth_test_frames=1,
                                                                     synth_image_size=(160, 120), **kw))
    assert args._run(args) == 0
    out = capsys.readouterr().out
    assert "default radius" in out and "| 0.0500 |" in out and "| 0.1000 |" in out
    assert "matched (worst)" in out


def test_training_uses_the_data_default_radius(tmp_path):
    pytest.importorskip("learning3d")
    from imatcher_core.experiments.datasets.resolve import resolve_data
    from imatcher_core.experiments.train.config import TrainConfig, resolve_hparams
    from imatcher_core.experiments.train.setup import set_up

    cfg = tiny_train_config(tmp_path / "cache", tmp_path / "run", epochs=1, batch_size=2,
                            data_options={"num_tgt": 32, "synth_train_frames": 1, "max_rotation_deg": None})
    opts = cfg.data_options
    from imatcher_core.experiments.train.config import load_adapter

    assert resolve_hparams(cfg, load_adapter("dcp"))["gap_threshold"] is None  # no preset radius
    run = set_up(cfg, None, None, None)
    bundle = resolve_data(None, opts, cache_dir=tmp_path / "cache")
    assert run.hp["gap_threshold"] == pytest.approx(radius.default_match_radius(bundle.train))
    fixed = set_up(TrainConfig(**{**cfg.__dict__, "gap_threshold": 0.07}), None, None, None)
    assert fixed.hp["gap_threshold"] == 0.07
    tighter = set_up(TrainConfig(**{**cfg.__dict__, "gap_radius_factor": 1.0}), None, None, None)
    assert tighter.hp["gap_threshold"] == pytest.approx(run.hp["gap_threshold"] / radius.RADIUS_FACTOR)
    with pytest.raises(ValueError, match="gap_radius_factor"):
        set_up(TrainConfig(**{**cfg.__dict__, "gap_radius_factor": 0.0}), None, None, None)


def test_the_radius_factor_option_and_old_checkpoints():
    from imatcher_core.experiments.cli import build_parser
    from imatcher_core.experiments.train.command import config_from_args
    from imatcher_core.experiments.train.config import TrainConfig
    from imatcher_core.experiments.train.config import comparable as _comparable

    argv = ["train", "--adapter", "dcp", "--quick"]
    assert config_from_args(build_parser().parse_args(argv)).gap_radius_factor == radius.RADIUS_FACTOR
    cfg = config_from_args(build_parser().parse_args([*argv, "--gap-radius-factor", "1"]))
    assert cfg.gap_radius_factor == 1.0
    old = TrainConfig().to_dict()
    del old["gap_radius_factor"]  # a checkpoint from before the option resumes as the default
    assert _comparable(old) == _comparable(TrainConfig().to_dict())
    assert _comparable(old) != _comparable(TrainConfig(gap_radius_factor=1.0).to_dict())


def test_the_default_radius_does_not_depend_on_the_epoch_the_set_was_left_at(tmp_path):
    """Both arms of a compare read one training set, the second after the first trained on it."""
    pytest.importorskip("learning3d")
    from imatcher_core.experiments.datasets.resolve import resolve_data
    from imatcher_core.experiments.train.setup import set_up

    cfg = tiny_train_config(tmp_path / "cache", tmp_path / "run", epochs=1, batch_size=2,
                            data_options={"num_tgt": 32, "max_rotation_deg": None})
    opts = cfg.data_options
    bundle = resolve_data(None, opts, cache_dir=tmp_path / "cache")
    at_zero = radius.default_match_radius(bundle.train)
    bundle.train.set_epoch(3)  # where the first arm's training left it
    at_three = radius.RADIUS_FACTOR * radius.median_gt_distance(bundle.train)
    assert at_three != pytest.approx(at_zero, rel=1e-9)  # the epochs draw other points
    run = set_up(cfg, bundle, None, None)
    assert run.hp["gap_threshold"] == pytest.approx(at_zero, rel=1e-12)


def test_data_stats_reads_a_test_only_bop_folder_and_counts_projected_rotations(tmp_path, capsys):
    import json
    import warnings

    from imatcher_core.data.synthetic import write_synthetic_tudl
    from imatcher_core.gt_rotation import RotationProjectedWarning

    root = write_synthetic_tudl(tmp_path / "tudl", num_frames_per_object=2, objects=[1], seed=0,
                                image_size=(160, 120))  # fmt: skip
    gt_file = next(root.rglob("scene_gt.json"))
    data = json.loads(gt_file.read_text())
    for insts in data.values():  # rounded as published: 3 significant digits
        for inst in insts:
            inst["cam_R_m2c"] = [float(f"{v:.2e}") for v in inst["cam_R_m2c"]]
    gt_file.write_text(json.dumps(data))
    base = ["data-stats", "--data", f"tudl:{root}", "--num-src", "32", "--num-tgt", "64", "--pairs", "2"]
    args = build_parser().parse_args(base)
    with pytest.raises(SystemExit, match="no training split; pass --split test"):
        args._run(args)
    args = build_parser().parse_args([*base, "--split", "test"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RotationProjectedWarning)
        assert args._run(args) == 0
    out = capsys.readouterr().out
    assert "measured on 'test'" in out and "GT rotations: 2 read, 2 projected to the nearest rotation" in out


@pytest.mark.parametrize("bad", [["--pairs", "0"], ["--pairs", "-3"], ["--num-src", "0"]])
def test_data_stats_refuses_empty_counts(bad, capsys):
    with pytest.raises(SystemExit):
        build_parser().parse_args(["data-stats", *bad])
    assert "must be" in capsys.readouterr().err
