"""The trainer protocol (imatcher_core.plugin.trainer): the model, the pose, and the kit's record-based rest."""

from __future__ import annotations

from typing import Any

from torch import Tensor, nn

from imatcher_core.plugin import check_build_options
from imatcher_core.plugin.trainer import moved_source_l1_pose_loss

from . import upstream
from .adapter import ADAPTER
from .presets import PRESETS


def build_model(preset: str = "toy", **overrides: Any) -> nn.Module:
    """The unpatched ToyRegNet of ``preset`` (``width`` overrides its ``emb_dims``), in training mode."""
    check_build_options(preset, PRESETS, overrides, ("width",))
    width = int(overrides.get("width", PRESETS[preset].emb_dims))
    return upstream.baseline().ToyRegNet(width=width).train()


def estimate(net: nn.Module, src: Tensor, tgt: Tensor, **_: Any) -> Tensor:
    """(B, 4, 4) the pose of (B, M, 3) ``src`` onto (B, N, 3) ``tgt`` (normals unused)."""
    return net(src, tgt)


set_ground_truth = ADAPTER.set_ground_truth
training_loss = ADAPTER.training_loss
last_match = ADAPTER.last_match
inlier_ratio = ADAPTER.inlier_ratio
pose_loss = moved_source_l1_pose_loss
