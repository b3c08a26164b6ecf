"""The gap loss's default match radius, from the training data's point density.

The gap loss (MDGAT) labels a source point matched when its nearest target point under the GT
pose is closer than the match radius (:func:`imatcher_core.correspondences.ground_truth_matches`).
Neither upstream protocol gives a radius for the object sets (DiffusionReg trains TUD-L with a pose
loss; the MVP-RG baseline releases no training code; MDGAT's radius is for KITTI LiDAR keypoints in metres), so
the default is set from the point density (ours): :data:`RADIUS_FACTOR` times the median distance
from a source point to its nearest target point under the GT (the target's sampling step as the
source sees it), over the first :data:`DENSITY_PAIRS` training pairs (:func:`default_match_radius`).
Being a median, it is not pulled up by the truly non-overlapping points of partial scans.
``imatcher data-stats`` (:mod:`imatcher_core.experiments.datasets.stats`) shows what it labels.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor
from torch.utils.data import Dataset

from ...geometry import apply_transform
from ...precision import exact_cdist

__all__ = ["DENSITY_PAIRS", "RADIUS_FACTOR", "as_batch", "default_match_radius", "first_pairs", "median_gt_distance"]

#: The default gap-loss radius in units of the median source -> nearest-target GT distance (ours).
RADIUS_FACTOR = 2.0
#: Training pairs read to measure the density.
DENSITY_PAIRS = 16


def first_pairs(dataset: Dataset, count: int | None) -> list[dict[str, Any]]:
    """The first ``count`` items of ``dataset`` (None: all)."""
    n = len(dataset)  # type: ignore[arg-type]
    n = n if count is None else min(n, int(count))
    return [dataset[i] for i in range(n)]


def as_batch(item: dict[str, Any]) -> tuple[Tensor, Tensor, Tensor]:
    """``src (1, M, 3)``, ``tgt (1, N, 3)``, ``transform (1, 4, 4)`` of one dataset item, in float64."""
    src, tgt = torch.as_tensor(item["src"])[None].double(), torch.as_tensor(item["tgt"])[None].double()
    return src, tgt, torch.as_tensor(item["transform"])[None].double()


def median_gt_distance(dataset: Dataset, pairs: int | None = DENSITY_PAIRS) -> float:
    """Median distance from a source point (moved by the GT) to its nearest target point, over the first pairs.

    Args:
        dataset: pairs (dicts with ``src (M, 3)``, ``tgt (N, 3)``, ``transform (4, 4)`` src -> tgt).
        pairs: how many pairs to read (None: all).

    Returns:
        The median, in the units of the points.
    """
    values = []
    for item in first_pairs(dataset, pairs):
        src, tgt, gt = as_batch(item)
        values.append(exact_cdist(apply_transform(gt, src), tgt)[0].min(dim=1).values)
    if not values:
        raise ValueError("the dataset has no pairs: cannot measure its point density")
    return float(torch.cat(values).median())


def default_match_radius(dataset: Dataset, pairs: int | None = DENSITY_PAIRS, factor: float = RADIUS_FACTOR) -> float:
    """The default GT match radius of the gap loss for ``dataset``: ``factor`` x :func:`median_gt_distance`.

    Read at epoch 0: training items are drawn per ``(seed, epoch, index)``, so a set left at another epoch
    (the second arm of a ``compare`` reads it after the first arm's training, a resumed run mid-way) would
    give another radius. A set with ``set_epoch`` is set to epoch 0; the training loop sets each epoch
    before it reads the set, so nothing else changes.
    """
    if hasattr(dataset, "set_epoch"):
        dataset.set_epoch(0)
    return float(factor) * median_gt_distance(dataset, pairs)
