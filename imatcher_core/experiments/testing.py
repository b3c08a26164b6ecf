"""Test support for the experiments: a training configuration that runs in seconds, and toy pairs."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch

from ..plugin.trainer import hook
from . import registry
from .datasets.options import DataOptions
from .train.config import TrainConfig, load_adapter

__all__ = ["tiny_train_config", "toy_pairs"]


def tiny_train_config(cache: str | Path, out: str | Path, **overrides: Any) -> TrainConfig:
    """A :class:`~imatcher_core.experiments.train.config.TrainConfig` that trains in seconds on the CPU.

    The default adapter (:func:`.registry.default_adapter`, the first bundled one) with iMatcher on the built-in
    synthetic TUD-L set at its smallest: 2 training / 1 test frame
    per object at 160 x 120, 32 source points, GT rotations <= 30 degrees, 16-wide embeddings,
    d = 16, k = 4, 2 epochs of batch 4, no progress bars. ``cache`` holds the generated set, ``out``
    the run; ``overrides`` replace any field (``epochs=1``, ``matcher="sinkhorn"``, ...).
    ``data_options`` may be a :class:`~.datasets.DataOptions` (used as it is) or a mapping of the
    fields that differ from these (``data_options={"num_tgt": 32}``).
    """
    opts = DataOptions(num_src=32, synth_train_frames=2, synth_test_frames=1, synth_image_size=(160, 120),
                       max_rotation_deg=30.0)  # fmt: skip
    if isinstance(overrides.get("data_options"), Mapping):
        overrides["data_options"] = replace(opts, **overrides["data_options"])
    fields: dict[str, Any] = dict(adapter=registry.default_adapter(), matcher="imatcher", data_options=opts,
                                  epochs=2, batch_size=4, model_overrides={"emb_dims": 16},
                                  matcher_config={"feature_dim": 16, "k": 4},
                                  out_dir=str(out), cache_dir=str(cache), progress=False)  # fmt: skip
    fields.update(overrides)
    return TrainConfig(**fields)


def toy_pairs(adapter: str, count: int = 2, points: int = 32) -> list[dict[str, torch.Tensor]]:
    """``count`` fixed registration pairs of an ellipsoid surface: ``src (M, 3)``, ``tgt (M, 3)``, ``transform (4, 4)``.

    ``tgt`` is ``src`` under a random small rigid motion, shuffled; the pairs of an adapter that declares
    ``NEEDS_NORMALS`` carry unit ``src_normals`` / ``tgt_normals``. The same pairs on every call (a fixed generator).
    """
    from ..geometry import apply_transform, random_transform

    needs_normals = bool(hook(load_adapter(adapter), "NEEDS_NORMALS"))
    gen = torch.Generator().manual_seed(7)
    out = []
    for _ in range(count):
        d = torch.randn(points, 3, generator=gen)
        src = 0.5 * d / d.norm(dim=1, keepdim=True) * torch.tensor([1.0, 0.6, 0.3])
        T = random_transform(1, max_angle=0.5, max_translation=0.1, generator=gen)[0]
        perm = torch.randperm(points, generator=gen)
        item = {"src": src, "tgt": apply_transform(T[None], src[None])[0][perm], "transform": T}
        if needs_normals:
            n = src / src.norm(dim=1, keepdim=True)
            item["src_normals"], item["tgt_normals"] = n, (n @ T[:3, :3].T)[perm]
        out.append(item)
    return out
