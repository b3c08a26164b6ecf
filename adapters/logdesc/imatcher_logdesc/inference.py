"""What ``imatcher register`` needs to know of LoGDesc beyond the trainer protocol."""

from __future__ import annotations

from dataclasses import fields
from typing import Any

from .inputs import InputSettings

__all__ = ["min_points"]


def min_points(preset: str, model_overrides: dict[str, Any]) -> int:
    """The fewest points a cloud may have: the ``patch_points`` neighbours of each keypoint's local frame."""
    names = {f.name for f in fields(InputSettings)}
    return InputSettings(**{k: v for k, v in model_overrides.items() if k in names}).patch_points
