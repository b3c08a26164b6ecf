"""Test support for the experiments: a training configuration that runs in seconds."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from .datasets import DataOptions
from .train import TrainConfig

__all__ = ["tiny_train_config"]


def tiny_train_config(cache: str | Path, out: str | Path, **overrides: Any) -> TrainConfig:
    """A :class:`~imatcher_core.experiments.train.TrainConfig` that trains in seconds on the CPU.

    DCP with iMatcher on the built-in synthetic TUD-L set at its smallest: 2 training / 1 test frame
    per object at 160 x 120, 32 source points, 16-wide embeddings, d = 16, k = 4, 2 epochs of batch 4,
    no progress bars. ``cache`` holds the generated set, ``out`` the run; ``overrides`` replace any
    field (``epochs=1``, ``matcher="sinkhorn"``, ...).
    """
    opts = DataOptions(num_src=32, synth_train_frames=2, synth_test_frames=1, synth_image_size=(160, 120),
                       max_rotation_deg=30.0)  # fmt: skip
    fields: dict[str, Any] = dict(adapter="dcp", matcher="imatcher", data_options=opts, epochs=2, batch_size=4,
                                  model_overrides={"emb_dims": 16}, matcher_config={"feature_dim": 16, "k": 4},
                                  out_dir=str(out), cache_dir=str(cache), progress=False)  # fmt: skip
    fields.update(overrides)
    return TrainConfig(**fields)
