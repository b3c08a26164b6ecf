"""The mini model's local-to-global registration: upstream's degenerate branch (Procrustes on all)."""

from __future__ import annotations

import math

import torch
from imatcher_geotransformer import build_model
from imatcher_geotransformer.registration import LocalGlobalRegistration

from imatcher_core.geometry import apply_transform


def _pose() -> torch.Tensor:
    a = math.radians(25.0)
    T = torch.eye(4, dtype=torch.float64)
    T[:2, :2] = torch.tensor([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]], dtype=torch.float64)
    T[:3, 3] = torch.tensor([0.3, -0.2, 0.1], dtype=torch.float64)
    return T


def _patches(per_patch: int, patches: int = 4, k: int = 4):
    """``patches`` patch pairs, each with ``per_patch`` confident diagonal matches consistent with one pose."""
    g = torch.Generator().manual_seed(0)
    src = torch.rand(patches, k, 3, generator=g, dtype=torch.float64) * 2.0
    ref = apply_transform(_pose(), src)
    log_scores = torch.full((patches, k, k), math.log(1e-4), dtype=torch.float64)
    for p in range(patches):
        for i in range(per_patch):
            log_scores[p, i, i] = math.log(0.9)
    masks = torch.ones(patches, k, dtype=torch.bool)
    return ref, src, masks, log_scores


def test_degenerate_input_gives_the_procrustes_of_all_correspondences():
    lgr = LocalGlobalRegistration(k=1, acceptance_radius=0.1, confidence_threshold=0.05, correspondence_threshold=3)
    ref, src, masks, scores = _patches(per_patch=2)  # 8 correspondences, no patch pair with 3
    ref_c, src_c, corr_scores, T = lgr(ref, src, masks, masks, scores, torch.ones(4))
    assert ref_c.shape == (8, 3) and torch.allclose(T, _pose(), atol=1e-9)


def test_regular_branch_and_empty_input():
    lgr = LocalGlobalRegistration(k=1, acceptance_radius=0.1)
    ref, src, masks, scores = _patches(per_patch=4)
    T = lgr(ref, src, masks, masks, scores, torch.ones(4))[3]
    assert torch.allclose(T, _pose(), atol=1e-9)
    none = torch.full_like(scores, math.log(1e-4))
    ref_c, _, _, T0 = lgr(ref, src, masks, masks, none, torch.ones(4))
    assert ref_c.shape == (0, 3) and torch.equal(T0, torch.eye(4, dtype=torch.float64))


def test_the_mini_model_uses_it():
    net = build_model("3dmatch")
    assert isinstance(net.fine_matching, LocalGlobalRegistration)
    assert net.fine_matching.confidence_threshold == 0.05 and net.fine_matching.k > 0
