"""The match record of a model whose matching ends in dense correspondences (:class:`CorrespondenceRecord`).

A coarse-to-fine model (a fine matching per superpoint pair, then a registration) yields, per pair of clouds,
a flat list of correspondences with confidences rather than one score matrix, so a :class:`~.record.MatchRecord`
does not describe its last match. Its adapter's ``records`` hook (:class:`~.adapter.Adapter`) returns one
:class:`CorrespondenceRecord` per forward instead; :meth:`~.adapter.Adapter.last_match` then gives it and
:meth:`~.adapter.Adapter.inlier_ratio` computes :func:`record_correspondence_inlier_ratio` from it. Such a model
trains with its own loss (the adapter's ``training_loss``), not the gap loss of the score-matrix records.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from .._checks import check

__all__ = ["CorrespondenceRecord", "record_correspondence_inlier_ratio"]


@dataclass
class CorrespondenceRecord:
    """The dense correspondences of each pair of a forward pass (clouds of their own sizes: one entry per pair).

    Attributes:
        matcher: which matcher produced them (``"sinkhorn"``, ``"imatcher"``, ...).
        tgt_xyz: per pair, :math:`(C_b, 3)` the target (reference) end of each correspondence.
        src_xyz: per pair, :math:`(C_b, 3)` the source end.
        scores: per pair, :math:`(C_b,)` the correspondences' confidences.
        own_gt: per pair, :math:`(4, 4)` the GT (source -> target) of the clouds as the model itself saw them,
            when its forward moved them (a training-time augmentation); the IR is then judged against these.
            None: the caller's GT.
    """

    matcher: str
    tgt_xyz: list[Tensor]
    src_xyz: list[Tensor]
    scores: list[Tensor]
    own_gt: list[Tensor] | None = None

    def __post_init__(self) -> None:
        """Check that every per-pair list has one entry per pair."""
        sizes = {len(self.tgt_xyz), len(self.src_xyz), len(self.scores)}
        if self.own_gt is not None:
            sizes.add(len(self.own_gt))
        check(len(sizes) == 1, f"a CorrespondenceRecord needs one entry per pair in every list, got {sorted(sizes)}")

    def __len__(self) -> int:
        """The number of pairs."""
        return len(self.src_xyz)

    def pairs(self) -> list[tuple[Tensor, Tensor, Tensor]]:
        """``(tgt_xyz (C, 3), src_xyz (C, 3), scores (C,))`` of each pair."""
        return list(zip(self.tgt_xyz, self.src_xyz, self.scores))


@torch.no_grad()
def record_correspondence_inlier_ratio(record: CorrespondenceRecord, gt_transform: Tensor, threshold: float) -> Tensor:
    """:math:`(B,)` share of each pair's correspondences within ``threshold`` under the GT (0 for a pair without any).

    The residual is ``|tgt - (R src + t)|`` in the points' dtype, with the record's :attr:`~CorrespondenceRecord.own_gt`
    where it has them, else ``gt_transform``.

    Args:
        record: the forward's correspondences.
        gt_transform: :math:`(B, 4, 4)` GT, source -> target (B = the record's pairs).
        threshold: inlier radius, in the units of the points.

    Returns:
        :math:`(B,)` float64, on the CPU (one value per pair, read back as the evaluation's per-pair numbers).
    """
    check(gt_transform.shape[0] == len(record), f"gt_transform has {gt_transform.shape[0]} items, the record "
          f"{len(record)} pairs")  # fmt: skip
    out = []
    for b, (tgt, src, _) in enumerate(record.pairs()):
        if tgt.shape[0] == 0:
            out.append(torch.zeros((), dtype=torch.float64))
            continue
        t = (record.own_gt[b] if record.own_gt is not None else gt_transform[b]).to(src)
        residual = (tgt - (src @ t[:3, :3].T + t[:3, 3])).norm(dim=-1)
        out.append((residual < threshold).double().mean().cpu())
    return torch.stack(out)
