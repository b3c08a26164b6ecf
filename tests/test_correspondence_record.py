"""The kit's record of a model whose matching ends in dense correspondences, and its inlier ratio."""

from __future__ import annotations

import pytest
import torch

from imatcher_core.geometry import apply_transform, random_transform
from imatcher_core.plugin import CorrespondenceRecord, record_correspondence_inlier_ratio


def _record(own_gt: bool = False) -> tuple[CorrespondenceRecord, torch.Tensor]:
    gen = torch.Generator().manual_seed(0)
    T = random_transform(2, generator=gen, dtype=torch.float64)
    src = torch.rand(4, 3, generator=gen, dtype=torch.float64)
    tgt = apply_transform(T[:1], src[None])[0]
    tgt[:1] += torch.tensor([0.3, 0.0, 0.0], dtype=torch.float64)  # one of four 0.3 off: 3 / 4 within 0.1
    empty = torch.zeros(0, 3, dtype=torch.float64)
    record = CorrespondenceRecord("imatcher", [tgt, empty], [src, empty], [torch.ones(4), torch.ones(0)],
                                  own_gt=[T[0], T[1]] if own_gt else None)  # fmt: skip
    return record, T


def test_the_share_within_the_radius_per_pair_zero_without_correspondences():
    record, T = _record()
    assert len(record) == 2 and [p[0].shape[0] for p in record.pairs()] == [4, 0]
    ir = record_correspondence_inlier_ratio(record, T, 0.1)
    assert ir.dtype == torch.float64 and ir.tolist() == [0.75, 0.0]
    assert record_correspondence_inlier_ratio(record, T, 0.5).tolist() == [1.0, 0.0]


def test_the_records_own_gt_judges_its_pairs():
    record, T = _record(own_gt=True)
    wrong = torch.eye(4, dtype=torch.float64).expand(2, 4, 4)
    assert record_correspondence_inlier_ratio(record, wrong, 0.1).tolist() == [0.75, 0.0]
    plain, _ = _record()
    assert record_correspondence_inlier_ratio(plain, wrong, 0.1)[0] < 0.75


def test_lists_of_other_lengths_and_a_wrong_batch_are_refused():
    record, T = _record()
    with pytest.raises(ValueError, match="one entry per pair"):
        CorrespondenceRecord("imatcher", record.tgt_xyz, record.src_xyz[:1], record.scores)
    with pytest.raises(ValueError, match="gt_transform has 1 items, the record 2 pairs"):
        record_correspondence_inlier_ratio(record, T[:1], 0.1)
