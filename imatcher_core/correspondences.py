"""Point correspondences: ground-truth matches from a known pose, and binarised score matrices.

Conventions: a score matrix ``scores`` has shape :math:`(B, M, N)`, rows index source points and
columns target points; higher is better. Selected pairs are returned flat, as GeoTransformer
does, in a :class:`Correspondences` (one entry per pair, with its batch index). Transforms map
source onto target (see :mod:`imatcher_core.geometry`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ._checks import (
    check,
    check_coordinate_scale,
    check_finite,
    check_mask,
    check_points,
    check_same_device_dtype,
    check_shape,
    reads_values,
)
from .geometry import apply_transform, masked_centroid, recentre_transform
from .precision import exact_cdist

__all__ = [
    "Correspondences",
    "ground_truth_matches",
    "mutual_topk",
    "topk_correspondences",
]

_DEFAULT_CHUNK = 2048


@dataclass(frozen=True)
class Correspondences:
    """Selected pairs of a batched score matrix, stored flat.

    Attributes:
        batch_idx: :math:`(C,)` long, the batch item of each pair.
        src_idx: :math:`(C,)` long, row (source point) index.
        tgt_idx: :math:`(C,)` long, column (target point) index.
        scores: :math:`(C,)` the score of each pair, dtype of the score matrix.
        shape: ``(B, M, N)``, the shape of the score matrix the pairs come from.
    """

    batch_idx: Tensor
    src_idx: Tensor
    tgt_idx: Tensor
    scores: Tensor
    shape: tuple[int, int, int]

    def __len__(self) -> int:
        return int(self.batch_idx.numel())

    def mask(self) -> Tensor:
        """Dense :math:`(B, M, N)` bool tensor, True at the selected pairs."""
        out = torch.zeros(self.shape, dtype=torch.bool, device=self.batch_idx.device)
        out[self.batch_idx, self.src_idx, self.tgt_idx] = True
        return out

    def counts(self) -> Tensor:
        """:math:`(B,)` long, the number of pairs selected in each batch item."""
        return torch.bincount(self.batch_idx, minlength=self.shape[0])


def _check_threshold(value: float, name: str) -> float:
    check(isinstance(value, (int, float)) and not isinstance(value, bool), f"{name} must be a number")
    check(value == value and abs(value) != float("inf"), f"{name} must be finite, got {value}")
    return float(value)


def _check_positive_int(value: object, name: str) -> None:
    ok = isinstance(value, int) and not isinstance(value, bool) and value >= 1
    check(ok, f"{name} must be an int >= 1, got {value!r}")


def _nearest(
    query: Tensor, ref: Tensor, query_mask: Tensor, ref_mask: Tensor, chunk: int
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Nearest valid ``ref`` point of each ``query`` point, and nearest valid query of each ref point.

    Returns ``(dist_q, idx_q, dist_r, idx_r)``: :math:`(B, M)` and :math:`(B, N)`; entries of
    invalid points are meaningless (the caller masks them). The search uses ``cdist`` (its
    matrix-multiply form is fast but loses precision to cancellation); the returned distances are
    recomputed exactly for the chosen pairs.
    """
    b, m, _ = query.shape
    n = ref.shape[1]
    origin = query.new_zeros(b, 3)  # the caller passes both clouds in local frames
    inf = torch.tensor(float("inf"), dtype=query.dtype, device=query.device)
    idx_q = torch.empty(b, m, dtype=torch.long, device=query.device)
    best_r = torch.full((b, n), float("inf"), dtype=query.dtype, device=query.device)
    idx_r = torch.zeros(b, n, dtype=torch.long, device=query.device)
    for start in range(0, m, chunk):
        q = query[:, start : start + chunk]
        d = exact_cdist(q, ref, origin)  # (B, c, N)
        d = torch.where(query_mask[:, start : start + chunk, None] & ref_mask[:, None, :], d, inf)
        idx_q[:, start : start + chunk] = d.argmin(dim=2)
        col_val, col_idx = d.min(dim=1)  # (B, N)
        better = col_val < best_r  # strict: an earlier chunk wins ties
        best_r = torch.where(better, col_val, best_r)
        idx_r = torch.where(better, col_idx + start, idx_r)
    gather = torch.gather
    dist_q = (query - gather(ref, 1, idx_q[..., None].expand(-1, -1, 3))).norm(dim=-1)
    dist_r = (ref - gather(query, 1, idx_r[..., None].expand(-1, -1, 3))).norm(dim=-1)
    return dist_q, idx_q, dist_r, idx_r


@torch.no_grad()
def ground_truth_matches(
    src_xyz: Tensor,
    tgt_xyz: Tensor,
    transform: Tensor,
    threshold: float,
    src_mask: Tensor | None = None,
    tgt_mask: Tensor | None = None,
    mutual: bool = False,
    chunk_size: int = _DEFAULT_CHUNK,
) -> tuple[Tensor, Tensor]:
    """Ground-truth matches by nearest neighbour under the ground-truth pose (MDGAT style).

    ``gt0[b, i]`` is the index of the valid target point nearest to ``T_b · src_i`` when that
    distance is strictly below ``threshold``, else -1; ``gt1[b, j]`` is the index of the valid
    source point whose transformed position is nearest to ``tgt_j``, under the same rule. The two
    directions are independent (several sources may point at one target) unless ``mutual`` is
    set, which keeps only the pairs with ``gt1[gt0[i]] == i`` (and symmetrically). Padded points
    (mask False) get -1 and are never chosen as a neighbour. Exact distance ties resolve to one of
    the tied indices (no guarantee which). Distances are computed with both clouds relative to
    their own centroids (and the transform with them), so they keep float32 accuracy far from the
    origin.

    Args:
        src_xyz: :math:`(B, M, 3)` source points.
        tgt_xyz: :math:`(B, N, 3)` target points.
        transform: :math:`(B, 4, 4)` ground-truth transform, source -> target.
        threshold: match radius, in the units of the points (strict ``<``).
        src_mask: :math:`(B, M)` bool, True for real points; ``None`` for all real.
        tgt_mask: :math:`(B, N)` bool, True for real points; ``None`` for all real.
        mutual: keep only mutual nearest neighbours.
        chunk_size: source rows per distance block; memory is ``B * chunk_size * N``.

    Returns:
        ``(gt0, gt1)``: :math:`(B, M)` and :math:`(B, N)` long tensors, -1 for unmatched.

    Raises:
        ValueError: bad shapes, non-finite values, or coordinates too large for the dtype
            (:func:`imatcher_core._checks.check_coordinate_scale`); the message names the argument.
    """
    sizes = check_points(src_xyz, "src_xyz", "M", {})
    check_points(tgt_xyz, "tgt_xyz", "N", sizes)
    check_shape(transform, [sizes["B"], 4, 4], "transform")
    check_same_device_dtype({"src_xyz": src_xyz, "tgt_xyz": tgt_xyz, "transform": transform})
    check_finite(transform, "transform")
    threshold = _check_threshold(threshold, "threshold")
    check(threshold > 0, f"threshold must be positive, got {threshold}")
    _check_positive_int(chunk_size, "chunk_size")
    b, m, n = sizes["B"], sizes["M"], sizes["N"]
    src_mask = check_mask(src_mask, b, m, "src_mask", src_xyz.device)
    tgt_mask = check_mask(tgt_mask, b, n, "tgt_mask", tgt_xyz.device)

    check_coordinate_scale(src_xyz, "src_xyz", src_mask)
    check_coordinate_scale(tgt_xyz, "tgt_xyz", tgt_mask)
    # Both clouds relative to their centroids (float32 distances far from the origin), the GT with them.
    src_origin, tgt_origin = masked_centroid(src_xyz, src_mask), masked_centroid(tgt_xyz, tgt_mask)
    moved = apply_transform(recentre_transform(transform, src_origin, tgt_origin), src_xyz - src_origin[:, None])
    dist0, idx0, dist1, idx1 = _nearest(moved, tgt_xyz - tgt_origin[:, None], src_mask, tgt_mask, chunk_size)
    ok0 = src_mask & (dist0 < threshold)
    ok1 = tgt_mask & (dist1 < threshold)
    minus_one = torch.full_like(idx0, -1)
    gt0 = torch.where(ok0, idx0, minus_one)
    gt1 = torch.where(ok1, idx1, torch.full_like(idx1, -1))
    if mutual:
        gt0, gt1 = _keep_mutual(gt0, gt1)
    return gt0, gt1


def _keep_mutual(gt0: Tensor, gt1: Tensor) -> tuple[Tensor, Tensor]:
    """Drop the non-mutual entries of a pair of match vectors (-1 = unmatched)."""
    rows = torch.arange(gt0.shape[1], device=gt0.device).expand_as(gt0)
    cols = torch.arange(gt1.shape[1], device=gt1.device).expand_as(gt1)
    back0 = torch.gather(gt1, 1, gt0.clamp_min(0))  # gt1[gt0[i]]
    back1 = torch.gather(gt0, 1, gt1.clamp_min(0))  # gt0[gt1[j]]
    keep0 = (gt0 >= 0) & (back0 == rows)
    keep1 = (gt1 >= 0) & (back1 == cols)
    return torch.where(keep0, gt0, -1), torch.where(keep1, gt1, -1)


def _check_scores(
    scores: Tensor, src_mask: Tensor | None, tgt_mask: Tensor | None
) -> tuple[Tensor, Tensor]:
    """Validate a score matrix and its masks; return the (B, M, N) bool of usable entries."""
    sizes = check_shape(scores, ["B", "M", "N"], "scores")
    check(scores.is_floating_point(), f"scores must be floating point, got {scores.dtype}")
    if reads_values():  # a host read; skipped while torch.compile traces
        check(not bool(torch.isnan(scores).any()), "scores contains NaN values")
    b, m, n = sizes["B"], sizes["M"], sizes["N"]
    check(m > 0 and n > 0, f"scores must have at least one row and column, got {tuple(scores.shape)}")
    src_mask = _optional_mask(src_mask, b, m, "src_mask", scores.device)
    tgt_mask = _optional_mask(tgt_mask, b, n, "tgt_mask", scores.device)
    usable = src_mask[:, :, None] & tgt_mask[:, None, :] & (scores > float("-inf"))
    neg_inf = torch.tensor(float("-inf"), dtype=scores.dtype, device=scores.device)
    return torch.where(usable, scores, neg_inf), usable


def _optional_mask(mask: Tensor | None, b: int, n: int, name: str, device: torch.device) -> Tensor:
    """Like ``check_mask`` but an all-padded item is allowed (it simply selects nothing)."""
    if mask is None:
        return torch.ones(b, n, dtype=torch.bool, device=device)
    check_shape(mask, [b, n], name)
    check(mask.dtype == torch.bool, f"{name} must be a bool tensor, got {mask.dtype}")
    check(mask.device == device, f"{name} is on {mask.device} but scores are on {device}")
    return mask


def _topk_members(masked: Tensor, k: int, dim: int) -> Tensor:
    """True where an entry is among the top-k along ``dim`` (ties at the k-th value all count)."""
    kk = min(k, masked.shape[dim])
    kth = masked.topk(kk, dim=dim).values.narrow(dim, kk - 1, 1)
    return masked >= kth


def _mutual_mask(
    scores: Tensor, k: int, threshold: float | None, src_mask: Tensor | None, tgt_mask: Tensor | None
) -> Tensor:
    """(B, M, N) bool of the mutual top-k entries above ``threshold`` (validates the inputs)."""
    _check_positive_int(k, "k")
    masked, usable = _check_scores(scores, src_mask, tgt_mask)
    keep = usable & _topk_members(masked, k, 2) & _topk_members(masked, k, 1)
    if threshold is not None:
        keep = keep & (masked > _check_threshold(threshold, "threshold"))
    return keep


def _from_mask(scores: Tensor, keep: Tensor) -> Correspondences:
    b, i, j = keep.nonzero(as_tuple=True)
    shape = (int(scores.shape[0]), int(scores.shape[1]), int(scores.shape[2]))
    return Correspondences(b, i, j, scores[b, i, j], shape)


@torch.no_grad()
def mutual_topk(
    scores: Tensor,
    k: int = 1,
    threshold: float | None = 0.0,
    src_mask: Tensor | None = None,
    tgt_mask: Tensor | None = None,
) -> Correspondences:
    """Binarise a score matrix by mutual top-k selection (the paper uses ``k = 1``).

    Entry ``(i, j)`` of item ``b`` is kept iff it is among the top-k of row ``i`` (over valid
    columns) AND among the top-k of column ``j`` (over valid rows) AND ``score > threshold``.
    "Among the top-k" means fewer than ``k`` valid entries are strictly greater, so entries tied
    at the k-th value are all kept (deterministic; with ``k = 1`` a row with two equal maxima can
    yield two pairs). Masked rows/columns and ``-inf`` entries are never selected; a ``k`` larger
    than a row or column keeps every entry along it.

    Args:
        scores: :math:`(B, M, N)` scores, higher is better (probabilities or log-probabilities).
        k: number of top entries per row and per column.
        threshold: minimum score (strict ``>``); the default 0.0 suits probabilities, use
            ``None`` (no threshold) or a log value for log-scores.
        src_mask: :math:`(B, M)` bool, True for real rows.
        tgt_mask: :math:`(B, N)` bool, True for real columns.

    Returns:
        The selected pairs, ordered by (batch, row, column).
    """
    keep = _mutual_mask(scores, k, threshold, src_mask, tgt_mask)
    return _from_mask(scores, keep)


@torch.no_grad()
def topk_correspondences(
    scores: Tensor,
    num: int,
    mutual: bool = False,
    k: int = 1,
    threshold: float | None = None,
    src_mask: Tensor | None = None,
    tgt_mask: Tensor | None = None,
) -> Correspondences:
    """The ``num`` highest-scoring pairs of each batch item (for IR vs. number kept: 250...5000).

    Candidates are every valid entry, or, with ``mutual``, the entries kept by
    :func:`mutual_topk` with the same ``k``; entries at or below ``threshold`` are dropped. An
    item with fewer candidates than ``num`` returns all of them. Pairs are ordered by batch item,
    then by decreasing score; ties at the cut are broken arbitrarily.

    Args:
        scores: :math:`(B, M, N)` scores, higher is better.
        num: pairs to keep per item (>= 1).
        mutual: restrict candidates to mutual top-k pairs.
        k: the ``k`` of the mutual selection (ignored unless ``mutual``).
        threshold: minimum score (strict ``>``), ``None`` for none.
        src_mask: :math:`(B, M)` bool, True for real rows.
        tgt_mask: :math:`(B, N)` bool, True for real columns.

    Returns:
        The selected pairs, at most ``num`` per item.
    """
    _check_positive_int(num, "num")
    if mutual:
        keep = _mutual_mask(scores, k, threshold, src_mask, tgt_mask)
    else:
        masked, keep = _check_scores(scores, src_mask, tgt_mask)
        if threshold is not None:
            keep = keep & (masked > _check_threshold(threshold, "threshold"))
    b, m, n = scores.shape
    neg_inf = torch.tensor(float("-inf"), dtype=scores.dtype, device=scores.device)
    flat = torch.where(keep, scores, neg_inf).reshape(b, m * n)
    flat_keep = keep.reshape(b, m * n)
    top = flat.topk(min(num, m * n), dim=1)  # sorted, descending
    chosen = torch.gather(flat_keep, 1, top.indices)  # (B, K): False where candidates ran out
    batch = torch.arange(b, device=scores.device)[:, None].expand_as(top.indices)[chosen]
    idx = top.indices[chosen]
    return Correspondences(batch, idx // n, idx % n, top.values[chosen], (int(b), int(m), int(n)))
