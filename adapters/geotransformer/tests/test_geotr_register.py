"""``imatcher register`` / ``imatcher_core.load`` on GeoTransformer runs: the mini model and a checkout's experiment."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

import imatcher_core
from imatcher_core.experiments.datasets.options import DataOptions
from imatcher_core.experiments.datasets.resolve import resolve_data
from imatcher_core.experiments.train.config import TrainConfig, data_options_for, data_spec_for
from imatcher_core.plugin.testing import isolated_import_path

STANDIN = Path(__file__).parent / "standin"
TINY = {"voxel_size": 0.05, "hidden_dim": 16, "output_dim": 16, "num_neighbors": 8, "num_points_in_patch": 12,
        "num_correspondences": 16, "num_targets": 16, "ground_truth_matching_radius": 0.1}  # fmt: skip
TINY_DATA = {"scene_point_limit": 500, "synth_scene_rooms": (1, 1, 1), "synth_scene_fragments": 6}


def _train(tmp_path: Path, overrides: dict) -> TrainConfig:
    from imatcher_core.experiments.train.loop import train

    torch.set_num_threads(1)
    cfg = TrainConfig(adapter="geotransformer", preset="3dmatch", epochs=1, lr=1e-3, gap_threshold=0.1,
                      data_options=DataOptions(**TINY_DATA, max_train_pairs=3, max_test_pairs=2),
                      model_overrides=overrides, matcher_config={"feature_dim": 16, "k": 4},
                      cache_dir=str(tmp_path / "cache"), out_dir=str(tmp_path / "run"), progress=False, threads=1)
    train(cfg)
    return cfg


def _check_registration(cfg: TrainConfig, run: Path) -> None:
    item = resolve_data(data_spec_for(cfg), data_options_for(cfg), cache_dir=cfg.cache_dir).test[0]
    src = np.concatenate([item["src"].numpy()] * 3)  # more points than the training limit (500)
    registrar = imatcher_core.load(run)
    assert registrar.plan.kind == "3dmatch" and registrar.plan.num_src == 500 and not registrar.plan.centre_src
    T, corr, scores = registrar.register(src, item["tgt"].numpy())
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-5)
    assert corr.shape == (len(scores), 2) and (corr[:, 0] < len(src)).all() and (corr[:, 1] < len(item["tgt"])).all()
    again, _, _ = registrar.register(src, item["tgt"].numpy())
    np.testing.assert_array_equal(again, T)  # a seeded draw, no GT anywhere: the same pose twice
    with pytest.raises(ValueError, match="uses its own pose"):
        imatcher_core.load(run, estimator="mutual_top1")


def test_mini_model_registers_scenes(tmp_path):
    cfg = _train(tmp_path, TINY)
    _check_registration(cfg, tmp_path / "run")


def test_checkout_experiment_registers_scenes(tmp_path):
    with isolated_import_path(STANDIN, ("geotransformer",)):
        cfg = _train(tmp_path, {"upstream_src": str(STANDIN), "upstream_experiment": "geotransformer.standin"})
        _check_registration(cfg, tmp_path / "run")
