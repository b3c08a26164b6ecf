"""Hostile ground truths: a non-rigid, integer or NaN ``gt_transform`` is an error naming the argument everywhere."""

from __future__ import annotations

import importlib
import math
from pathlib import Path

import pytest
import torch

from imatcher_core.matcher import IMatcher, IMatcherConfig
from imatcher_core.plugin.testing import isolated_import_path


def _rotation(b: int, dtype=torch.float32) -> torch.Tensor:
    a = torch.linspace(0.1, 1.0, b, dtype=torch.float64)
    c, s = torch.cos(a), torch.sin(a)
    T = torch.eye(4, dtype=torch.float64).repeat(b, 1, 1)
    T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = c, -s, s, c
    T[:, :3, 3] = torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64)
    return T.to(dtype)


def _bad(b: int) -> dict[str, tuple[torch.Tensor, str]]:
    """Each hostile GT and the words its error must contain."""
    good = _rotation(b)
    last_row = good.clone()
    last_row[:, 3, 0] = 0.5
    reflection = good.clone()
    reflection[:, :3, 2] *= -1
    nan = good.clone()
    nan[0, 0, 3] = math.nan
    return {
        "zeros": (torch.zeros(b, 4, 4), "not a rigid transform"),
        "x1000": (good * 1000, "not a rigid transform"),
        "bad last row": (last_row, "last row"),
        "reflection": (reflection, "det"),
        "random": (torch.randn(b, 4, 4, generator=torch.Generator().manual_seed(0)), "not a rigid transform"),
        "integer": (torch.eye(4, dtype=torch.int64).repeat(b, 1, 1), "floating-point"),
        "nan": (nan, "NaN"),
        "wrong batch": (_rotation(b + 1), "shape"),
    }


BAD = list(_bad(2))


def _pair(b=2, m=20, n=24, d=16):
    g = torch.Generator().manual_seed(0)
    return (torch.randn(b, m, 3, generator=g), torch.randn(b, n, 3, generator=g), torch.randn(b, m, d, generator=g),
            torch.randn(b, n, d, generator=g))  # fmt: skip


@pytest.mark.parametrize("case", BAD)
def test_matcher_rejects_bad_gt(case):
    torch.manual_seed(0)
    matcher = IMatcher(IMatcherConfig(feature_dim=16, k=4)).train()
    gt, words = _bad(2)[case]
    with pytest.raises(ValueError, match="gt_transform") as err:
        matcher(*_pair(), gt_transform=gt)
    assert words in str(err.value)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_matcher_accepts_rigid_gt_neighbours(dtype):
    """The neighbours that must keep working: float32/float64 rotations, one composed in float32."""
    torch.manual_seed(0)
    matcher = IMatcher(IMatcherConfig(feature_dim=16, k=4)).to(dtype).train()
    gt = _rotation(2, dtype)
    composed = gt
    for _ in range(20):  # float32 round-off of a chain of products stays within the tolerance
        composed = composed @ _rotation(2, dtype) @ torch.linalg.inv(_rotation(2, dtype))
    for t in (gt, composed, torch.eye(4, dtype=dtype).repeat(2, 1, 1)):
        out = matcher(*(x.to(dtype) for x in _pair()), gt_transform=t)
        assert torch.isfinite(out.scores).all()


@pytest.fixture(scope="module")
def dcp():
    pytest.importorskip("learning3d")
    from imatcher_core.experiments.train.build import build_patched_model
    from imatcher_core.experiments.train.config import TrainConfig

    net, _ = build_patched_model(TrainConfig(model_overrides={"emb_dims": 16},
                                             matcher_config={"feature_dim": 16, "k": 4}))  # fmt: skip
    return net


@pytest.mark.parametrize("case", BAD)
def test_dcp_set_ground_truth_gap_loss_and_inlier_ratio_reject_bad_gt(dcp, case):
    import imatcher_dcp

    gt, words = _bad(2)[case]
    if case == "wrong batch":
        gt = torch.zeros(2, 3, 4)  # set_ground_truth takes any B: a wrong shape instead
        words = "shape"
    with pytest.raises(ValueError, match="gt_transform") as err:
        imatcher_dcp.set_ground_truth(dcp, gt)
    assert words in str(err.value)
    with pytest.raises(ValueError, match="gt_transform"):
        imatcher_dcp.gap_loss(dcp, gt, 0.05)
    with pytest.raises(ValueError, match="gt_transform"):
        imatcher_dcp.inlier_ratio(dcp, gt, 0.05)


def test_dcp_training_step_with_valid_gt_still_runs(dcp):
    import imatcher_dcp

    dcp.train()
    src = torch.randn(2, 32, 3)
    gt = _rotation(2)
    tgt = src @ gt[:, :3, :3].transpose(1, 2) + gt[:, None, :3, 3]
    imatcher_dcp.set_ground_truth(dcp, gt)
    imatcher_dcp.estimate(dcp, src, tgt)
    loss = imatcher_dcp.gap_loss(dcp, gt, 0.05)
    assert torch.isfinite(loss)
    assert torch.isfinite(imatcher_dcp.inlier_ratio(dcp, gt, 0.05)).all()
    imatcher_dcp.set_ground_truth(dcp, None)


@pytest.mark.parametrize("case", ["zeros", "reflection", "integer"])
def test_rpmnet_gap_loss_rejects_bad_gt(case):
    pytest.importorskip("learning3d")
    import imatcher_rpmnet

    from imatcher_core.experiments.train.build import build_patched_model
    from imatcher_core.experiments.train.config import TrainConfig

    net, _ = build_patched_model(TrainConfig(adapter="rpmnet", model_overrides={"num_neighbors": 8},
                                             matcher_config={"feature_dim": 96, "k": 4}))  # fmt: skip
    gt, words = _bad(2)[case]
    with pytest.raises(ValueError, match="gt_transform") as err:
        imatcher_rpmnet.set_ground_truth(net, gt)
    assert words in str(err.value)
    with pytest.raises(ValueError, match="gt_transform"):
        imatcher_rpmnet.gap_loss(net, gt, 0.05)


@pytest.mark.parametrize("case", ["zeros", "x1000", "reflection", "integer", "nan"])
def test_geotransformer_fine_gap_loss_rejects_bad_gt(case):
    from imatcher_geotransformer import fine_gap_loss

    gt = _bad(1)[case][0][0]  # GeoTransformer's transform is (4, 4)
    with pytest.raises(ValueError, match="transform"):
        fine_gap_loss({}, {"transform": gt}, positive_radius=0.1)


@pytest.mark.parametrize("case", ["zeros", "random", "integer"])
def test_logdesc_training_forward_rejects_bad_gt(case):
    from imatcher_logdesc import patch

    standin = Path(__file__).resolve().parents[1] / "adapters" / "logdesc" / "tests" / "standin"
    with isolated_import_path(standin, ("models",)):
        mod = importlib.import_module("models.LoGDesc_reg")
        torch.manual_seed(0)
        model = mod.LoGDesc_reg({"descriptor_dim": 12}).double().train()
        patch(model, k=4)
        batch = mod.make_batch(3)
        b = batch["pc0"].shape[0]
        gt = _bad(b)[case][0]
        batch["T_gt"] = gt if gt.dtype == torch.int64 else gt.double()
        with pytest.raises(ValueError, match="T_gt"):
            model(batch)
        batch["T_gt"] = _rotation(b, torch.float64)
        assert torch.isfinite(model(batch)["imatcher_scores"]).all()
