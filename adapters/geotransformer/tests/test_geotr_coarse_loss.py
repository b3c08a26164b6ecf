"""L_oc (:func:`overlap_circle_loss`) is upstream's ``CoarseMatchingLoss``: value and gradient.

A direct formula written here, element by element (every entry of a row in both log-sum-exps, weight 0 off
the positives / negatives), on hand-made cases; and, when ``IMATCHER_GEOTRANSFORMER_SRC`` names a checkout,
upstream's own ``CoarseMatchingLoss`` of its 3DMatch experiment.
"""

from __future__ import annotations

import math
import os
import sys
import types
from pathlib import Path

import pytest
import torch
from imatcher_geotransformer import overlap_circle_loss

MARGINS = {"positive_margin": 0.1, "negative_margin": 1.4, "positive_optimal": 0.1, "negative_optimal": 1.4,
           "log_scale": 24.0, "positive_overlap": 0.1}  # fmt: skip


def _direct(ref: torch.Tensor, src: torch.Tensor, overlaps: torch.Tensor) -> torch.Tensor:
    """The formula, one anchor at a time with Python sums (no masking tricks)."""
    m = MARGINS
    s = m["log_scale"]
    n_ref, n_src = overlaps.shape
    # upstream's feature distance of unit vectors: sqrt(2 - 2 a.b) (its gradient, not that of |a - b|)
    d = [[(2.0 - 2.0 * (ref[i] * src[j]).sum()).sqrt() for j in range(n_src)] for i in range(n_ref)]

    def logits(i: int, j: int) -> tuple[torch.Tensor, torch.Tensor]:
        o = float(overlaps[i, j])
        dij = d[i][j]
        dv = dij.item()
        w_pos = math.sqrt(o) * max(0.0, dv - m["positive_optimal"]) if o > m["positive_overlap"] else 0.0
        w_neg = max(0.0, m["negative_optimal"] - dv) if o == 0 else 0.0
        return s * (dij - m["positive_margin"]) * w_pos, s * (m["negative_margin"] - dij) * w_neg

    def anchor(entries: list[tuple[int, int]]) -> torch.Tensor:
        pos = torch.logsumexp(torch.stack([logits(i, j)[0] for i, j in entries]), 0)
        neg = torch.logsumexp(torch.stack([logits(i, j)[1] for i, j in entries]), 0)
        return torch.nn.functional.softplus(pos + neg) / s

    def has_both(entries: list[tuple[int, int]]) -> bool:
        o = [float(overlaps[i, j]) for i, j in entries]
        return any(v > m["positive_overlap"] for v in o) and any(v == 0 for v in o)

    rows = [[(i, j) for j in range(n_src)] for i in range(n_ref)]
    cols = [[(i, j) for i in range(n_ref)] for j in range(n_src)]
    row_loss = torch.stack([anchor(e) for e in rows if has_both(e)]).mean()
    col_loss = torch.stack([anchor(e) for e in cols if has_both(e)]).mean()
    return (row_loss + col_loss) / 2


def _case(seed: int, n_ref: int = 5, n_src: int = 6) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    ref = torch.nn.functional.normalize(torch.randn(n_ref, 8, generator=g, dtype=torch.float64), dim=1)
    src = torch.nn.functional.normalize(torch.randn(n_src, 8, generator=g, dtype=torch.float64), dim=1)
    # overlaps: positives (> 0.1), a weak pair (0 < o <= 0.1: neither positive nor negative), negatives (0)
    idx = torch.tensor([[0, 0], [1, 1], [2, 2], [2, 3], [3, 4], [0, 5], [4, 4]])
    ov = torch.tensor([0.8, 0.3, 0.05, 0.6, 0.9, 0.08, 0.2], dtype=torch.float64)
    return ref, src, idx, ov


def _dense(idx: torch.Tensor, ov: torch.Tensor, n_ref: int, n_src: int) -> torch.Tensor:
    out = torch.zeros(n_ref, n_src, dtype=ov.dtype)
    out[idx[:, 0], idx[:, 1]] = ov
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_value_and_gradient_equal_the_direct_formula(seed):
    ref, src, idx, ov = _case(seed)
    ref_a, src_a = ref.clone().requires_grad_(), src.clone().requires_grad_()
    ours = overlap_circle_loss({"ref_feats_c": ref_a, "src_feats_c": src_a, "gt_node_corr_indices": idx,
                                "gt_node_corr_overlaps": ov}, **MARGINS)  # fmt: skip
    ours.backward()
    ref_b, src_b = ref.clone().requires_grad_(), src.clone().requires_grad_()
    direct = _direct(ref_b, src_b, _dense(idx, ov, 5, 6))
    direct.backward()
    torch.testing.assert_close(ours, direct, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(ref_a.grad, ref_b.grad, rtol=1e-7, atol=1e-10)
    torch.testing.assert_close(src_a.grad, src_b.grad, rtol=1e-7, atol=1e-10)
    assert ref_a.grad.abs().sum() > 0


def test_non_positive_entries_count_as_exp_zero():
    """One anchor by hand: 1 positive, 1 negative, 1 entry that is neither: each LSE has three terms."""
    ref = torch.tensor([[1.0, 0.0]], dtype=torch.float64)
    angles = torch.tensor([0.9, 2.0, 0.5], dtype=torch.float64)  # feature distances 2 sin(a / 2)
    src = torch.stack([angles.cos(), angles.sin()], dim=1)
    idx, ov = torch.tensor([[0, 0], [0, 2]]), torch.tensor([0.64, 0.05], dtype=torch.float64)
    d = 2 * (angles / 2).sin()
    s = 24.0
    pos = s * (d[0] - 0.1) * 0.8 * (d[0] - 0.1)  # sqrt(0.64) = 0.8
    neg = s * (1.4 - d[1]) * max(0.0, 1.4 - float(d[1]))
    zero = torch.zeros((), dtype=torch.float64)
    row = torch.nn.functional.softplus(torch.logsumexp(torch.stack([pos, zero, zero]), 0)
                                       + torch.logsumexp(torch.stack([zero, neg, zero]), 0)) / s
    # columns: only column... none has both a positive and a negative (one reference superpoint): NaN upstream,
    # ours the row term alone
    got = overlap_circle_loss({"ref_feats_c": ref, "src_feats_c": src, "gt_node_corr_indices": idx,
                               "gt_node_corr_overlaps": ov}, **MARGINS)  # fmt: skip
    torch.testing.assert_close(got, row, rtol=1e-12, atol=1e-12)
    masked = torch.nn.functional.softplus(pos + neg) / s  # the old masked form differs
    assert abs(float(got) - float(masked)) > 1e-3


SRC = os.environ.get("IMATCHER_GEOTRANSFORMER_SRC")
EXPERIMENT = "geotransformer.3dmatch.stage4.gse.k3.max.oacl.stage2.sinkhorn"


@pytest.mark.upstream
@pytest.mark.skipif(not SRC, reason="IMATCHER_GEOTRANSFORMER_SRC not set")
def test_equals_upstream_coarse_matching_loss(monkeypatch):
    root = Path(SRC)
    names = ("geotransformer", "loss", "config")
    saved = {k: v for k, v in sys.modules.items() if k.split(".")[0] in names}
    for k in saved:
        del sys.modules[k]
    monkeypatch.syspath_prepend(str(root / "experiments" / EXPERIMENT))
    monkeypatch.syspath_prepend(str(root))
    if "ipdb" not in sys.modules:
        monkeypatch.setitem(sys.modules, "ipdb", types.ModuleType("ipdb"))
    try:
        from loss import CoarseMatchingLoss

        cfg = types.SimpleNamespace(coarse_loss=types.SimpleNamespace(**MARGINS))
        upstream = CoarseMatchingLoss(cfg)
        for seed in range(3):
            ref, src, idx, ov = _case(seed)
            ref, src, ov = ref.float(), src.float(), ov.float()
            ref_a, src_a = ref.clone().requires_grad_(), src.clone().requires_grad_()
            ref_b, src_b = ref.clone().requires_grad_(), src.clone().requires_grad_()
            data = {"gt_node_corr_indices": idx, "gt_node_corr_overlaps": ov}
            ours = overlap_circle_loss({"ref_feats_c": ref_a, "src_feats_c": src_a, **data}, **MARGINS)
            theirs = upstream({"ref_feats_c": ref_b, "src_feats_c": src_b, **data})
            ours.backward()
            theirs.backward()
            torch.testing.assert_close(ours, theirs, rtol=1e-5, atol=1e-6)
            torch.testing.assert_close(ref_a.grad, ref_b.grad, rtol=1e-4, atol=1e-5)
            torch.testing.assert_close(src_a.grad, src_b.grad, rtol=1e-4, atol=1e-5)
    finally:
        for k in [k for k in sys.modules if k.split(".")[0] in names]:
            del sys.modules[k]
        sys.modules.update(saved)
