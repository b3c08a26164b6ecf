"""Point subsampling: farthest point sampling and seeded random sampling (numpy)."""

from __future__ import annotations

import numpy as np

__all__ = ["farthest_point_sampling", "random_indices"]


def farthest_point_sampling(
    points: np.ndarray, num: int, *, start: int | None = 0, rng: np.random.Generator | None = None
) -> np.ndarray:
    """Greedy farthest point sampling, vectorised over the points (one pass per chosen point).

    Each step keeps, for every point, its squared distance to the nearest chosen point and picks
    the point where that distance is largest: ``O(N * num)`` work in ``num`` numpy passes over
    contiguous per-coordinate buffers (no temporaries are allocated inside the loop).

    Args:
        points: :math:`(N, D)` points.
        num: number of points to choose, ``1 <= num <= N``.
        start: index of the first chosen point; ``None`` draws it from ``rng``.
        rng: generator used when ``start`` is ``None``.

    Returns:
        :math:`(num,)` int64 indices into ``points``, distinct, in the order chosen.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[0] == 0:
        raise ValueError(f"points must have shape (N, D) with N > 0, got {pts.shape}")
    n, dim = pts.shape
    if not 1 <= num <= n:
        raise ValueError(f"num must be in [1, {n}], got {num}")
    if start is None:
        start = int((rng if rng is not None else np.random.default_rng()).integers(n))
    if not 0 <= start < n:
        raise ValueError(f"start must be in [0, {n}), got {start}")
    coords = np.ascontiguousarray(pts.T)  # (D, N)
    chosen = np.empty(num, dtype=np.int64)
    chosen[0] = start
    min_d2 = np.full(n, np.inf)
    acc, buf = np.empty(n), np.empty(n)
    cur = start
    for i in range(1, num + 1):
        np.subtract(coords[0], coords[0, cur], out=acc)
        np.multiply(acc, acc, out=acc)
        for d in range(1, dim):
            np.subtract(coords[d], coords[d, cur], out=buf)
            np.multiply(buf, buf, out=buf)
            np.add(acc, buf, out=acc)
        np.minimum(min_d2, acc, out=min_d2)
        if i == num:
            break
        cur = int(np.argmax(min_d2))
        chosen[i] = cur
    return chosen


def random_indices(
    num_available: int, num: int, rng: np.random.Generator, *, replace: bool | None = None
) -> np.ndarray:
    """Seeded random subset (or multiset) of ``range(num_available)``.

    Args:
        num_available: size of the pool, > 0.
        num: number of indices to draw.
        rng: the generator (the caller seeds it, e.g. per item and epoch).
        replace: ``True`` draws with replacement, ``False`` without (needs
            ``num <= num_available``), ``None`` draws without replacement when the pool is large
            enough and with replacement otherwise.

    Returns:
        :math:`(num,)` int64 indices.
    """
    if num_available <= 0:
        raise ValueError(f"cannot sample from an empty pool (num_available={num_available})")
    if num < 0:
        raise ValueError(f"num must be >= 0, got {num}")
    if replace is None:
        replace = num > num_available
    if not replace and num > num_available:
        raise ValueError(f"cannot draw {num} of {num_available} without replacement")
    if replace:
        return rng.integers(0, num_available, size=num, dtype=np.int64)
    return rng.permutation(num_available)[:num].astype(np.int64)
