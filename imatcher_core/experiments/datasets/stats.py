"""``imatcher data-stats``: how many points the gap loss's ground truth labels matched, per pair.

The gap loss (MDGAT) labels a source point matched when its nearest target point under the GT
pose is closer than the match radius (:func:`imatcher_core.correspondences.ground_truth_matches`).
Source and target points are drawn independently (TUD-L: 512 scan points and 1024 draws, with
replacement, of the model's vertices; MVP-RG: farthest-point keypoints of two partial scans), so a
source point that truly lies on the other cloud's surface is about one target sampling step away
from its nearest target point, and much more where the model's vertices are sparse (large flat
faces): a radius below that step labels truly overlapping points unmatched.

The default radius training uses is :func:`imatcher_core.experiments.train.radius.default_match_radius`
(from the point density). The mean nearest-neighbour spacing of the (distinct) target points is printed
too; it understates the step on meshes whose vertices cluster. The command prints, per radius, the
mean and worst matched fraction of the source points over the pairs, and the default radius for the spec.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import torch
from torch.utils.data import Dataset

from ...correspondences import ground_truth_matches
from ...gt_rotation import RotationStats
from ...precision import exact_cdist
from ..argtypes import int_at_least
from ..train.radius import DENSITY_PAIRS, RADIUS_FACTOR, as_batch, first_pairs, median_gt_distance
from .options import DataOptions, parse_data_spec
from .resolve import resolve_data

__all__ = ["MatchedStats", "add_arguments", "matched_fractions", "mean_spacing", "rotation_stats", "run"]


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


def mean_spacing(dataset: Dataset, pairs: int | None = DENSITY_PAIRS) -> float:
    """Mean distance from each distinct target point to its nearest other one, over the first pairs.

    Args:
        dataset: pairs (dicts with ``tgt (N, 3)``); repeated points (draws with replacement) count once.
        pairs: how many pairs to read (None: all).

    Returns:
        The mean spacing, in the units of the points.
    """
    values = []
    for item in first_pairs(dataset, pairs):
        tgt = torch.unique(torch.as_tensor(item["tgt"]).double(), dim=0)[None]
        if tgt.shape[1] < 2:
            continue
        d = exact_cdist(tgt, tgt)[0]
        d.fill_diagonal_(float("inf"))
        values.append(d.min(dim=1).values.mean())
    if not values:
        raise ValueError("the dataset has no pair with two distinct target points: cannot measure its spacing")
    return float(torch.stack(values).mean())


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
    for item in first_pairs(dataset, pairs):
        src, tgt, gt = as_batch(item)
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
