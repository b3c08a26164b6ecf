"""``imatcher_core.load`` on a LoGDesc run (the stand-in checkout): MVP-RG-sized clouds, the keypoints' matches."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

import imatcher_core
from imatcher_core.data import DatasetFormatError
from imatcher_core.experiments.train.config import TrainConfig
from imatcher_core.plugin.testing import isolated_import_path

STANDIN = Path(__file__).parent / "standin"


def test_register_with_a_logdesc_run(tmp_path, monkeypatch):
    from imatcher_core.experiments.datasets.options import DataOptions
    from imatcher_core.experiments.train.loop import train

    monkeypatch.setenv("IMATCHER_LOGDESC_SRC", str(STANDIN))
    torch.set_num_threads(1)
    cfg = TrainConfig(adapter="logdesc", preset="mvp", data="synthetic-mvp", epochs=1, batch_size=2, lr=3e-3,
                      data_options=DataOptions(synth_mvp_train=6, synth_mvp_test=3, synth_mvp_points=48),
                      model_overrides={"num_keypoints": 24, "patch_points": 12, "descriptor_dim": 12},
                      matcher_config={"feature_dim": 16, "k": 4}, out_dir=str(tmp_path / "run"),
                      cache_dir=str(tmp_path / "cache"), progress=False, threads=1)  # fmt: skip
    with isolated_import_path(STANDIN, ("models",)):
        train(cfg)
        registrar = imatcher_core.load(tmp_path / "run")
        assert registrar.plan.kind == "mvp" and registrar.plan.num_src == 48 and registrar.plan.min_points == 12
        pts = np.random.default_rng(0).normal(size=(100, 3)) * 0.4
        T, corr, scores = registrar.register(pts, pts @ np.diag([1.0, -1.0, -1.0]) + 0.05)
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6)
        assert len(corr) == len(scores) > 0 and corr.max() < 100
        with pytest.raises(DatasetFormatError, match="needs at least 12"):
            registrar.register(pts[:8], pts[:8])
