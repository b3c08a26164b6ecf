"""``imatcher data-stats``: how many points the gap loss's ground truth labels matched, per pair.

The gap loss (MDGAT) labels a source point matched when its nearest target point under the GT
pose is closer than the match radius (:func:`imatcher_core.correspondences.ground_truth_matches`).
Source and target points are drawn independently (TUD-L: 512 scan points and 1024 draws, with
replacement, of the model's vertices; MVP-RG: farthest-point keypoints of two partial scans), so a
source point that truly lies on the other cloud's surface is about one target sampling step away
from its nearest target point, and much more where the model's vertices are sparse (large flat
faces): a radius below that step labels truly overlapping points unmatched.

Neither upstream protocol gives a radius for these sets (DiffusionReg trains TUD-L with a pose
loss; LoGDesc releases no training code; MDGAT's radius is for KITTI LiDAR keypoints in metres), so
the default is set from the point density (ours): :data:`RADIUS_FACTOR` times the median distance
from a source point to its nearest target point under the GT (the target's sampling step as the
source sees it), over the first :data:`DENSITY_PAIRS` training pairs (:func:`default_match_radius`).
Being a median, it is not pulled up by the truly non-overlapping points of partial scans. The mean
nearest-neighbour spacing of the (distinct) target points is printed too; it understates the step on
meshes whose vertices cluster. The command prints, per radius, the mean and worst matched fraction
of the source points over the pairs, and the default radius for the spec.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor
from torch.utils.data import Dataset

from ...correspondences import ground_truth_matches
from ...geometry import apply_transform
from ...gt_rotation import RotationStats
from ...precision import exact_cdist
from ..argtypes import int_at_least
from .resolve import DataOptions, parse_data_spec, resolve_data

__all__ = ["DENSITY_PAIRS", "RADIUS_FACTOR", "MatchedStats", "add_arguments", "default_match_radius",
           "matched_fractions", "mean_spacing", "median_gt_distance", "rotation_stats", "run"]

#: The default gap-loss radius in units of the median source -> nearest-target GT distance (ours).
RADIUS_FACTOR = 2.0
#: Training pairs read to measure the density.
DENSITY_PAIRS = 16


@dataclass
class MatchedStats:
    """Matched fraction of the source points of each pair at one radius."""

    radius: float
    fractions: list[float]

    @property
    def mean(self) -> float:
        """Mean over the pairs."""
        return sum(self.fractions) / max(len(self.fractions), 1)

    @property
    def worst(self) -> float:
        """Lowest over the pairs."""
        return min(self.fractions) if self.fractions else float("nan")


def _pairs(dataset: Dataset, count: int | None) -> list[dict[str, Any]]:
    n = len(dataset)  # type: ignore[arg-type]
    n = n if count is None else min(n, int(count))
    return [dataset[i] for i in range(n)]


def _item(item: dict[str, Any]) -> tuple[Tensor, Tensor, Tensor]:
    src, tgt = torch.as_tensor(item["src"])[None].double(), torch.as_tensor(item["tgt"])[None].double()
    return src, tgt, torch.as_tensor(item["transform"])[None].double()


def mean_spacing(dataset: Dataset, pairs: int | None = DENSITY_PAIRS) -> float:
    """Mean distance from each distinct target point to its nearest other one, over the first pairs.

    Args:
        dataset: pairs (dicts with ``tgt (N, 3)``); repeated points (draws with replacement) count once.
        pairs: how many pairs to read (None: all).

    Returns:
        The mean spacing, in the units of the points.
    """
    values = []
    for item in _pairs(dataset, pairs):
        tgt = torch.unique(torch.as_tensor(item["tgt"]).double(), dim=0)[None]
        if tgt.shape[1] < 2:
            continue
        d = exact_cdist(tgt, tgt)[0]
        d.fill_diagonal_(float("inf"))
        values.append(d.min(dim=1).values.mean())
    if not values:
        raise ValueError("the dataset has no pair with two distinct target points: cannot measure its spacing")
    return float(torch.stack(values).mean())


def median_gt_distance(dataset: Dataset, pairs: int | None = DENSITY_PAIRS) -> float:
    """Median distance from a source point (moved by the GT) to its nearest target point, over the first pairs.

    Args:
        dataset: pairs (dicts with ``src (M, 3)``, ``tgt (N, 3)``, ``transform (4, 4)`` src -> tgt).
        pairs: how many pairs to read (None: all).

    Returns:
        The median, in the units of the points.
    """
    values = []
    for item in _pairs(dataset, pairs):
        src, tgt, gt = _item(item)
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


def matched_fractions(dataset: Dataset, radii: list[float], pairs: int | None = None) -> list[MatchedStats]:
    """Share of source points with a GT match within each radius, per pair.

    Args:
        dataset: pairs (dicts with ``src (M, 3)``, ``tgt (N, 3)``, ``transform (4, 4)`` src -> tgt).
        radii: match radii, in the units of the points.
        pairs: how many pairs to read (None: all).

    Returns:
        One :class:`MatchedStats` per radius.
    """
    out = [MatchedStats(float(r), []) for r in radii]
    for item in _pairs(dataset, pairs):
        src, tgt, gt = _item(item)
        for stats in out:
            gt0, _ = ground_truth_matches(src, tgt, gt, stats.radius)
            stats.fractions.append(float((gt0 >= 0).double().mean()))
    return out


def rotation_stats(dataset: Dataset) -> RotationStats | None:
    """The GT-rotation statistics of a loader (through ``Subset`` and ``ConcatDataset`` wrappers), or None."""
    stats = getattr(dataset, "rotation_stats", None)
    if isinstance(stats, RotationStats):
        return stats
    if hasattr(dataset, "dataset"):  # Subset
        return rotation_stats(dataset.dataset)  # type: ignore[attr-defined]
    parts = [rotation_stats(d) for d in getattr(dataset, "datasets", ())]  # ConcatDataset
    parts = [p for p in parts if p is not None]
    if not parts:
        return None
    total = RotationStats()
    for part in parts:
        total.read += part.read
        total.projected += part.projected
        total.files += part.files
        total.largest_error = max(total.largest_error, part.largest_error)
    return total


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``imatcher data-stats``."""
    p.add_argument("--data", default=None,
                   help="tudl:PATH | mvp:PATH | synthetic-tudl | synthetic-mvp (default: synthetic-tudl)")
    p.add_argument("--radius", type=float, nargs="+", default=None,
                   help="match radii to report (default: 0.05, 0.1 and the spec's default radius)")
    p.add_argument("--pairs", type=int_at_least(1), default=64, help="pairs to read (default 64)")
    p.add_argument("--split", choices=("train", "test"), default="train")
    p.add_argument("--num-src", type=int_at_least(1), default=None, help="source points per pair (TUD-L default 512)")
    p.add_argument("--num-tgt", type=int_at_least(1), default=None, help="target points per pair (TUD-L default 1024)")
    p.add_argument("--mvp-points", type=int_at_least(1), default=None, help="MVP-RG keypoints per cloud (default 768)")
    p.add_argument("--cache-dir", default=None, help="where synthetic sets are generated")


def run(args: argparse.Namespace) -> int:
    """Run ``imatcher data-stats``: print the matched fractions per radius; returns the exit status."""
    opts = DataOptions(num_tgt=1024)
    for key in ("num_src", "num_tgt", "mvp_points"):
        if getattr(args, key, None) is not None:
            setattr(opts, key, getattr(args, key))
    kind, path = parse_data_spec(args.data)
    density_split = "train"
    if kind == "tudl" and not (Path(path).expanduser() / opts.train_split).is_dir():  # type: ignore[arg-type]
        if args.split != "test":
            raise SystemExit(f"imatcher data-stats: {Path(path) / opts.train_split} not found: this BOP folder has no "
                             f"training split; pass --split test to read its '{opts.test_split}' split")
        opts.train_split = opts.test_split  # a test-only download: the density is measured on the split read
        density_split = opts.test_split
    bundle = resolve_data(args.data, opts, cache_dir=args.cache_dir)
    spacing = mean_spacing(bundle.train)
    step = median_gt_distance(bundle.train)
    default = round(RADIUS_FACTOR * step, 4)
    radii = list(args.radius) if args.radius else sorted({0.05, 0.1, default})
    dataset = bundle.train if args.split == "train" else bundle.test
    stats = matched_fractions(dataset, radii, args.pairs)
    count = len(stats[0].fractions) if stats else 0
    tgt_points = opts.num_tgt if bundle.kind == "tudl" else opts.mvp_points
    print(f"data {bundle.spec} ({args.split}, {count} pairs; {opts.num_src if bundle.kind == 'tudl' else tgt_points} "
          f"src / {tgt_points} tgt points): median GT distance to the nearest target point {step:.4f}, "
          f"target spacing {spacing:.4f}; default radius {RADIUS_FACTOR:g} x {step:.4f} = {default:.4f}"
          + ("" if density_split == "train" else f" (measured on '{density_split}': the folder has no training split)"))
    for name, part in (("train", bundle.train), ("test", bundle.test)):
        found = rotation_stats(part)
        if found is not None:
            print(f"{name}: {found.describe()}")
    print()
    print("| radius | matched (mean) | matched (worst) |")
    print("|---:|---:|---:|")
    for s in stats:
        mark = " (default)" if abs(s.radius - default) < 1e-9 else ""
        print(f"| {s.radius:.4f}{mark} | {100 * s.mean:.1f} % | {100 * s.worst:.1f} % |")
    return 0
