"""Mutual top-1 pose: the kept pairs weighted by their scores (ours, the default) or all by 1 (the paper's).

The paper binarises S by mutual top-1 selection and solves the pose from the kept pairs; the project's
``imatcher_core.pose.mutual_top1_procrustes`` weights each kept pair by its score instead
(``binarize=True`` gives the paper's 0/1 weights). This script measures what the weights change when
some kept pairs are wrong, on controlled pairs: an ellipsoid-surface object (semi-axes 10 / 6 / 3 cm),
a random rigid motion, ``--pairs`` kept pairs per item of which ``--outliers`` (a fraction) point at a
random other target point, inliers with Gaussian noise ``--noise`` (m). The kept pairs' scores are
uniform in (0, 1) for inliers and uniform in (0, r) for outliers, r = 1 (the scores say nothing about
which pair is wrong), 0.5 and 0.25 (wrong pairs score lower, as a trained matcher's do). Every kept pair
is the mutual top-1 of its row and column, so both solves see the same pairs. Prints a markdown table:
mean and median RRE (deg) over ``--items`` items per row, both weightings on the same items.

    python benchmarks/faithfulness/pose_weights.py
    python benchmarks/faithfulness/pose_weights.py --outliers 0.5 --pairs 40
"""

from __future__ import annotations

import argparse

import torch

from imatcher_core.geometry import apply_transform, random_transform
from imatcher_core.metrics import relative_rotation_error
from imatcher_core.pose import mutual_top1_procrustes


def kept_pairs(items: int, pairs: int, outliers: float, noise: float, ratio: float, seed: int = 0):
    """``(scores (B, K, K), src (B, K, 3), tgt (B, K, 3), T_gt (B, 4, 4))``: pair i is row i and column i."""
    gen = torch.Generator().manual_seed(seed)
    d = torch.randn(items, pairs, 3, generator=gen, dtype=torch.float64)
    src = 0.1 * d / d.norm(dim=-1, keepdim=True) * torch.tensor([1.0, 0.6, 0.3], dtype=torch.float64)
    T = random_transform(items, dtype=torch.float64, generator=gen)
    tgt = apply_transform(T, src) + noise * torch.randn(items, pairs, 3, generator=gen, dtype=torch.float64)
    wrong = torch.rand(items, pairs, generator=gen) < outliers
    other = torch.randint(0, pairs, (items, pairs), generator=gen)
    moved = torch.gather(tgt, 1, other[..., None].expand(-1, -1, 3))
    tgt = torch.where(wrong[..., None], moved, tgt)
    score = torch.rand(items, pairs, generator=gen, dtype=torch.float64).clamp_min(1e-3)
    score = torch.where(wrong, score * ratio, score)
    scores = torch.diag_embed(score)  # every kept pair is the mutual top-1 of its row and column
    return scores, src, tgt, T


def main() -> None:
    """Print the table of the module docstring."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--items", type=int, default=500)
    p.add_argument("--pairs", type=int, default=24, help="kept mutual pairs per item")
    p.add_argument("--outliers", type=float, default=0.3, help="fraction of wrong kept pairs")
    p.add_argument("--noise", type=float, default=0.002, help="inlier noise (m)")
    args = p.parse_args()
    print(f"{args.items} items, {args.pairs} kept pairs each, {args.outliers:.0%} wrong, inlier noise "
          f"{args.noise * 1000:g} mm\n")
    print("| outlier scores | RRE (°) score weights: mean / median | RRE (°) 0/1 weights (paper): mean / median |")
    print("|---|---:|---:|")
    for ratio in (1.0, 0.5, 0.25):
        scores, src, tgt, T = kept_pairs(args.items, args.pairs, args.outliers, args.noise, ratio)
        row = []
        for binarize in (False, True):
            est, _, _ = mutual_top1_procrustes(scores, src, tgt, binarize=binarize)
            rre = relative_rotation_error(est[:, :3, :3], T[:, :3, :3])
            row.append(f"{rre.mean():.2f} / {rre.median():.2f}")
        print(f"| U(0, {ratio:g}) (inliers U(0, 1)) | {row[0]} | {row[1]} |")


if __name__ == "__main__":
    main()
