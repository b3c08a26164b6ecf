"""Pose estimators of the published scene-level evaluator over a pair's dense correspondences: RANSAC, weighted SVD.

* ``lgr``: the model's own pose (its local-to-global registration); nothing to compute here.
* ``ransac``: our batched torch RANSAC with the settings of upstream's
  ``registration_with_ransac_from_correspondences`` (open3d's ``registration_ransac_based_on_correspondence``,
  point-to-point): inlier distance 0.05 m, 3 correspondences per hypothesis, at most ``iterations`` hypotheses
  (the paper's tables: 50,000) and open3d's convergence rule (stop once
  ``log(1 - 0.999) / log(1 - fitness^3)`` hypotheses have been tried, checked per chunk of hypotheses); the best
  hypothesis has the most inliers, ties to the lower inlier RMSE (open3d's order); no refit on the inliers
  (open3d's correspondence RANSAC has none).
* ``svd``: one weighted Procrustes over every correspondence with its score (upstream's ``weighted_procrustes``).

Both solve with the project's Procrustes (:func:`~imatcher_core.geometry.procrustes_unchecked`): a degenerate
(collinear) sample gives no hypothesis, a degenerate SVD input the identity.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ...geometry import procrustes_unchecked

__all__ = ["RANSAC_DISTANCE", "RANSAC_ITERATIONS", "RANSAC_SAMPLE", "SCENE_ESTIMATORS", "ransac_pose", "svd_pose"]

#: The evaluation's pose estimators (``lgr``: the model's own).
SCENE_ESTIMATORS = ("lgr", "ransac", "svd")
RANSAC_DISTANCE = 0.05
RANSAC_SAMPLE = 3
RANSAC_ITERATIONS = 50_000
RANSAC_CONFIDENCE = 0.999


def _distinct_triples(count: int, size: int, generator: torch.Generator) -> Tensor:
    """``(count, 3)`` indices into ``size`` items, three distinct ones per row, uniformly."""
    i0 = torch.randint(size, (count,), generator=generator)
    i1 = torch.randint(size - 1, (count,), generator=generator)
    i1 = i1 + (i1 >= i0).long()
    lo, hi = torch.minimum(i0, i1), torch.maximum(i0, i1)
    i2 = torch.randint(size - 2, (count,), generator=generator)
    i2 = i2 + (i2 >= lo).long()
    i2 = i2 + (i2 >= hi).long()
    return torch.stack([i0, i1, i2], dim=1)


@torch.no_grad()
def ransac_pose(
    src: Tensor,
    ref: Tensor,
    *,
    distance: float = RANSAC_DISTANCE,
    iterations: int = RANSAC_ITERATIONS,
    confidence: float = RANSAC_CONFIDENCE,
    seed: int = 0,
    max_chunk_elements: int = 1 << 22,
) -> Tensor:
    """RANSAC over paired points (module docstring): the pose mapping ``src`` onto ``ref``.

    Args:
        src: :math:`(C, 3)` source correspondence points.
        ref: :math:`(C, 3)` their reference points.
        distance: inlier distance (upstream: 0.05 m).
        iterations: most hypotheses.
        confidence: open3d's convergence confidence.
        seed: the sampling seed (a CPU generator: the same samples on every device).
        max_chunk_elements: hypotheses x correspondences per inlier count.

    Returns:
        :math:`(4, 4)`, ``src.dtype`` (the inlier test runs in it: float32 correspondences are tested in float32,
        centred on their means); the identity when fewer than 3 correspondences or no valid hypothesis.

    Raises:
        ValueError: ``src`` / ``ref`` are not paired :math:`(C, 3)`, or ``iterations < 1``.
    """
    if src.dim() != 2 or src.shape[-1] != 3 or ref.shape != src.shape:
        raise ValueError(f"src and ref must both be (C, 3), got {tuple(src.shape)} and {tuple(ref.shape)}")
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    c = src.shape[0]
    best = torch.eye(4, dtype=src.dtype, device=src.device)
    if c < RANSAC_SAMPLE:
        return best
    # centred copies (accuracy of the inlier test in float32 far from the origin); poses mapped back at the end
    src_o, ref_o = src.mean(0), ref.mean(0)
    src0, ref0 = src - src_o, ref - ref_o
    gen = torch.Generator().manual_seed(int(seed))
    chunk = max(1, min(iterations, max_chunk_elements // c))
    best_key, best0 = (0, -math.inf), None  # (inliers, -inlier RMSE), centred pose
    done, needed = 0, float(iterations)
    while done < min(iterations, needed):
        n = min(chunk, iterations - done)
        idx = _distinct_triples(n, c, gen).to(src.device)
        hyps, valid = procrustes_unchecked(src0[idx], ref0[idx], src.new_ones(n, RANSAC_SAMPLE))
        moved = torch.baddbmm(hyps[:, None, :3, 3], src0[None].expand(n, c, 3), hyps[:, :3, :3].transpose(1, 2))
        sq = (moved - ref0).square().sum(-1)  # (n, C)
        inl = (sq < distance * distance) & valid[:, None]
        count = inl.sum(1)
        rmse = ((sq * inl).sum(1) / count.clamp_min(1)).sqrt()
        key = count.double() * 1e9 - rmse.double()  # most inliers, then the lowest RMSE
        j = int(key.argmax())
        cand = (int(count[j]), -float(rmse[j]))
        if cand[0] > 0 and cand > best_key:
            best_key, best0 = cand, hyps[j]
            fitness = cand[0] / c
            needed = (math.log(1.0 - confidence) / math.log(1.0 - fitness**RANSAC_SAMPLE)
                      if fitness < 1.0 else 0.0)  # fmt: skip
        done += n
    if best0 is not None:  # x -> R (x - s) + r + t
        best = best0.clone()
        best[:3, 3] = best0[:3, 3] + ref_o - best0[:3, :3] @ src_o
    return best


def svd_pose(src: Tensor, ref: Tensor, scores: Tensor) -> Tensor:
    """One weighted Procrustes over every correspondence (upstream's ``svd`` estimator).

    Args:
        src: :math:`(C, 3)` source points.
        ref: :math:`(C, 3)` reference points.
        scores: :math:`(C,)` non-negative weights.

    Returns:
        :math:`(4, 4)` (the identity for no correspondence or a degenerate set).
    """
    if src.shape[0] == 0:
        return torch.eye(4, dtype=src.dtype, device=src.device)
    return procrustes_unchecked(src[None], ref[None], scores.to(src.dtype)[None])[0][0]
