"""Pose estimators of the published scene-level evaluator over a pair's dense correspondences: RANSAC, weighted SVD.

* ``lgr``: the model's own pose (its local-to-global registration); nothing to compute here.
* ``ransac``: our batched torch RANSAC with the settings of upstream's
  ``registration_with_ransac_from_correspondences`` (open3d's ``registration_ransac_based_on_correspondence``,
  point-to-point) and each benchmark's settings of upstream's experiment configs (:data:`RANSAC_SETTINGS`:
  3DMatch 0.05 m and 3 correspondences per hypothesis, KITTI 0.3 m and 4), at most ``iterations`` hypotheses
  (the paper's tables: 50,000) and open3d's convergence rule (stop once
  ``log(1 - 0.999) / log(1 - fitness^n)`` hypotheses of ``n`` points have been tried, checked per chunk); the best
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

__all__ = ["RANSAC_DISTANCE", "RANSAC_ITERATIONS", "RANSAC_SAMPLE", "RANSAC_SETTINGS", "SCENE_ESTIMATORS",
           "ransac_pose", "svd_pose"]  # fmt: skip

#: The evaluation's pose estimators (``lgr``: the model's own).
SCENE_ESTIMATORS = ("lgr", "ransac", "svd")
RANSAC_DISTANCE = 0.05
RANSAC_SAMPLE = 3
RANSAC_ITERATIONS = 50_000
RANSAC_CONFIDENCE = 0.999
#: ``(inlier distance in metres, correspondences per hypothesis)`` of each scene kind: upstream's
#: ``cfg.ransac.distance_threshold`` / ``cfg.ransac.num_points`` of its 3DMatch and KITTI experiments.
RANSAC_SETTINGS = {"3dmatch": (RANSAC_DISTANCE, RANSAC_SAMPLE), "kitti": (0.3, 4)}


def _distinct_samples(count: int, size: int, n: int, generator: torch.Generator) -> Tensor:
    """``(count, n)`` indices into ``size >= n`` items, ``n`` distinct ones per row, uniformly.

    The ``j``-th index is drawn from ``size - j`` values and shifted past the ``j`` already drawn (ascending),
    so every ordered ``n``-tuple of distinct indices has the same probability.
    """
    picks = torch.empty(count, 0, dtype=torch.long)
    for j in range(n):
        draw = torch.randint(size - j, (count,), generator=generator)
        for taken in picks.sort(dim=1).values.unbind(1):
            draw = draw + (draw >= taken).long()
        picks = torch.cat([picks, draw[:, None]], dim=1)
    return picks


@torch.no_grad()
def ransac_pose(
    src: Tensor,
    ref: Tensor,
    *,
    distance: float = RANSAC_DISTANCE,
    sample: int = RANSAC_SAMPLE,
    iterations: int = RANSAC_ITERATIONS,
    confidence: float = RANSAC_CONFIDENCE,
    seed: int = 0,
    max_chunk_elements: int = 1 << 22,
) -> Tensor:
    """RANSAC over paired points (module docstring): the pose mapping ``src`` onto ``ref``.

    Args:
        src: :math:`(C, 3)` source correspondence points.
        ref: :math:`(C, 3)` their reference points.
        distance: inlier distance (upstream: 0.05 m on 3DMatch, 0.3 m on KITTI; :data:`RANSAC_SETTINGS`).
        sample: correspondences per hypothesis (upstream: 3 on 3DMatch, 4 on KITTI), at least 3.
        iterations: most hypotheses.
        confidence: open3d's convergence confidence.
        seed: the sampling seed (a CPU generator: the same samples on every device).
        max_chunk_elements: hypotheses x correspondences per inlier count.

    Returns:
        :math:`(4, 4)`, ``src.dtype`` (the inlier test runs in it: float32 correspondences are tested in float32,
        centred on their means); the identity when fewer than ``sample`` correspondences or no valid hypothesis.

    Raises:
        ValueError: ``src`` / ``ref`` are not paired :math:`(C, 3)`, ``sample < 3`` or ``iterations < 1``.
    """
    if src.dim() != 2 or src.shape[-1] != 3 or ref.shape != src.shape:
        raise ValueError(f"src and ref must both be (C, 3), got {tuple(src.shape)} and {tuple(ref.shape)}")
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    if sample < 3:
        raise ValueError(f"sample must be >= 3 (a rigid pose needs three points), got {sample}")
    c = src.shape[0]
    best = torch.eye(4, dtype=src.dtype, device=src.device)
    if c < sample:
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
        idx = _distinct_samples(n, c, sample, gen).to(src.device)
        hyps, valid = procrustes_unchecked(src0[idx], ref0[idx], src.new_ones(n, sample))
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
            needed = (math.log(1.0 - confidence) / math.log(1.0 - fitness**sample)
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
