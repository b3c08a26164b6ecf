"""What ``imatcher register`` needs to know of DCP beyond the trainer protocol."""

from __future__ import annotations

from typing import Any

__all__ = ["min_points"]

#: The neighbours of learning3d's DGCNN edge convolutions (``get_graph_feature``'s ``k``).
DGCNN_NEIGHBOURS = 20


def min_points(preset: str, model_overrides: dict[str, Any]) -> int:
    """The fewest points a cloud may have for the model :func:`~.adapter.build_model` builds: DGCNN's 20 neighbours."""
    return DGCNN_NEIGHBOURS
