"""Tests for imatcher_core.metrics on hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from imatcher_core.correspondences import Correspondences
from imatcher_core.geometry import axis_angle_to_matrix, make_transform, random_transform
from imatcher_core.metrics import (
    alignment_error,
    correspondence_inlier_ratio,
    feature_matching_recall,
    inlier_ratio,
    mvp_recall,
    mvp_rmse,
    registration_errors,
    registration_recall,
    relative_rotation_error,
    relative_translation_error,
    summarize_registration,
    tudl_errors,
    tudl_map,
)

DTYPES = [torch.float32, torch.float64]


def _rot_z(deg: float, dtype: torch.dtype) -> torch.Tensor:
    return axis_angle_to_matrix(torch.tensor([0.0, 0.0, math.radians(deg)], dtype=torch.float64)).to(dtype)


def _transform(rot: torch.Tensor, t: list[float]) -> torch.Tensor:
    return make_transform(rot, torch.tensor(t, dtype=rot.dtype))


# ----------------------------------------------------------------------------- inlier ratio / FMR


def _ir_fixture(dtype):
    src = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=dtype)
    transform = _transform(torch.eye(3, dtype=dtype), [1.0, 0.0, 0.0])
    tgt = src + torch.tensor([1.0, 0.0, 0.0], dtype=dtype)
    tgt[1, 1] += 0.2  # outlier (0.2 > 0.1)
    tgt[2, 2] += 0.05  # inlier
    return src, tgt, transform


@pytest.mark.parametrize("dtype", DTYPES)
def test_inlier_ratio_hand_made(dtype):
    src, tgt, transform = _ir_fixture(dtype)
    ir = inlier_ratio(src, tgt, transform, 0.1)
    assert ir.shape == () and ir.dtype == dtype
    assert ir.item() == pytest.approx(0.75)
    mask = torch.tensor([True, False, True, True])
    assert inlier_ratio(src, tgt, transform, 0.1, mask=mask).item() == pytest.approx(1.0)
    weights = torch.tensor([1.0, 3.0, 0.0, 0.0], dtype=dtype)
    assert inlier_ratio(src, tgt, transform, 0.1, weights=weights).item() == pytest.approx(0.25)
    assert inlier_ratio(src, tgt, transform, 0.3).item() == pytest.approx(1.0)
    # The pose matters: under the identity only nothing is within 0.1.
    assert inlier_ratio(src, tgt, torch.eye(4, dtype=dtype), 0.1).item() == 0.0


@pytest.mark.parametrize("dtype", DTYPES)
def test_inlier_ratio_batched_equals_loop(dtype):
    gen = torch.Generator().manual_seed(0)
    b, c = 4, 50
    src = torch.rand(b, c, 3, generator=gen, dtype=dtype)
    transform = random_transform(b, dtype=dtype, generator=gen)
    tgt = torch.einsum("bij,bcj->bci", transform[:, :3, :3], src) + transform[:, None, :3, 3]
    tgt = tgt + 0.1 * torch.randn(b, c, 3, generator=gen, dtype=dtype)
    mask = torch.rand(b, c, generator=gen) > 0.3
    mask[3] = False  # an item without correspondences gives 0
    ir = inlier_ratio(src, tgt, transform, 0.1, mask=mask)
    assert ir.shape == (b,) and ir.dtype == dtype
    for i in range(3):
        one = inlier_ratio(src[i][mask[i]], tgt[i][mask[i]], transform[i], 0.1)
        assert one.item() == pytest.approx(ir[i].item())
        assert 0.0 < ir[i] < 1.0
    assert ir[3] == 0.0


def test_inlier_ratio_empty_and_errors():
    eye = torch.eye(4)
    assert inlier_ratio(torch.zeros(0, 3), torch.zeros(0, 3), eye, 0.1).item() == 0.0
    src = torch.rand(5, 3)
    with pytest.raises(ValueError, match="tgt_corr"):
        inlier_ratio(src, torch.rand(4, 3), eye, 0.1)
    with pytest.raises(ValueError, match="transform"):
        inlier_ratio(src, src, torch.eye(4)[None], 0.1)
    with pytest.raises(ValueError, match="threshold"):
        inlier_ratio(src, src, eye, -1.0)
    with pytest.raises(ValueError, match="mask"):
        inlier_ratio(src, src, eye, 0.1, mask=torch.ones(5))
    with pytest.raises(ValueError, match="weights"):
        inlier_ratio(src, src, eye, 0.1, weights=-torch.ones(5))
    with pytest.raises(ValueError, match="src_corr"):
        inlier_ratio(torch.full((5, 3), float("nan")), src, eye, 0.1)
    with pytest.raises(ValueError, match="dtype"):
        inlier_ratio(src, src.double(), eye, 0.1)


def test_correspondence_inlier_ratio():
    dtype = torch.float64
    src = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [2, 0, 0]], [[0.0, 0, 0], [5, 0, 0], [9, 9, 9]]], dtype=dtype)
    tgt = src.clone()
    eye = torch.eye(4, dtype=dtype).expand(2, 4, 4)
    # item 0: (0,0) inlier, (1,2) outlier; item 1: (1,1) inlier, (0,1) outlier, (2,2) inlier.
    corr = Correspondences(
        batch_idx=torch.tensor([0, 0, 1, 1, 1]),
        src_idx=torch.tensor([0, 1, 1, 0, 2]),
        tgt_idx=torch.tensor([0, 2, 1, 1, 2]),
        scores=torch.ones(5, dtype=dtype),
        shape=(2, 3, 3),
    )
    ir = correspondence_inlier_ratio(corr, src, tgt, eye, 0.1)
    assert ir.tolist() == pytest.approx([0.5, 2 / 3])
    empty = Correspondences(*(torch.zeros(0, dtype=torch.long),) * 3, torch.zeros(0, dtype=dtype), (2, 3, 3))
    assert correspondence_inlier_ratio(empty, src, tgt, eye, 0.1).tolist() == [0.0, 0.0]
    with pytest.raises(ValueError, match="corr"):
        wrong = Correspondences(corr.batch_idx, corr.src_idx, corr.tgt_idx, corr.scores, (2, 3, 4))
        correspondence_inlier_ratio(wrong, src, tgt, eye, 0.1)


def test_feature_matching_recall():
    assert feature_matching_recall([0.01, 0.05, 0.2, 0.0]) == pytest.approx(0.5)  # >= is inclusive
    assert feature_matching_recall(torch.tensor([0.01, 0.05, 0.2, 0.0]), tau=0.1) == pytest.approx(0.25)
    with pytest.raises(ValueError, match="empty"):
        feature_matching_recall([])
    with pytest.raises(ValueError, match="inlier_ratios"):
        feature_matching_recall(torch.rand(2, 2))
    with pytest.raises(ValueError, match="tau"):
        feature_matching_recall([0.1], tau=0.0)


# ----------------------------------------------------------------------------- RRE / RTE / RMSE


@pytest.mark.parametrize("dtype", DTYPES)
def test_rre_hand_made(dtype):
    r_est = torch.stack([_rot_z(90, dtype), _rot_z(180, dtype), torch.eye(3, dtype=dtype), _rot_z(-30, dtype)])
    r_gt = torch.eye(3, dtype=dtype).expand(4, 3, 3)
    rre = relative_rotation_error(r_est, r_gt)
    assert rre.dtype == dtype and rre.shape == (4,)
    tol = 1e-3 if dtype == torch.float32 else 1e-9
    assert rre.tolist() == pytest.approx([90.0, 180.0, 0.0, 30.0], abs=tol)
    # Relative: 90 deg vs 60 deg about the same axis is 30 deg; 4x4 transforms work too.
    t_est = _transform(_rot_z(90, dtype), [1.0, 2.0, 3.0])
    t_gt = _transform(_rot_z(60, dtype), [0.0, 0.0, 0.0])
    assert relative_rotation_error(t_est, t_gt).item() == pytest.approx(30.0, abs=tol)


@pytest.mark.parametrize("dtype", DTYPES)
def test_rte_hand_made(dtype):
    rte = relative_translation_error(torch.tensor([[3.0, 4.0, 0.0], [1, 1, 1]], dtype=dtype),
                                     torch.tensor([[0.0, 0.0, 0.0], [1, 1, 1]], dtype=dtype))
    assert rte.dtype == dtype and rte.tolist() == pytest.approx([5.0, 0.0])


def test_non_finite_estimates_are_failures():
    r_est = torch.stack([torch.eye(3), torch.full((3, 3), float("nan"))])
    rre = relative_rotation_error(r_est, torch.eye(3).expand(2, 3, 3))
    assert rre[0] == 0.0 and rre[1] == float("inf")
    rte = relative_translation_error(torch.tensor([[0.0, 0, 0], [float("nan"), 0, 0]]), torch.zeros(2, 3))
    assert rte[1] == float("inf")
    pts = torch.rand(2, 5, 3)
    t_est = torch.eye(4).repeat(2, 1, 1)
    t_est[1, 0, 3] = float("inf")
    err = alignment_error(pts, t_est, torch.eye(4).expand(2, 4, 4))
    assert err[0] == 0.0 and err[1] == float("inf")
    assert registration_recall(rmse=err) == 0.5


def test_pose_error_bad_inputs():
    with pytest.raises(ValueError, match="R_gt"):
        relative_rotation_error(torch.eye(3)[None], torch.eye(3)[None].expand(2, 3, 3))
    with pytest.raises(ValueError, match="R_est"):
        relative_rotation_error(torch.eye(2), torch.eye(2))
    with pytest.raises(ValueError, match="R_gt"):
        relative_rotation_error(torch.eye(3), torch.full((3, 3), float("nan")))
    with pytest.raises(TypeError, match="R_est"):
        relative_rotation_error(np.eye(3), torch.eye(3))
    with pytest.raises(ValueError, match="t_est"):
        relative_translation_error(torch.zeros(2, 2), torch.zeros(2, 2))
    with pytest.raises(ValueError, match="dtype"):
        relative_translation_error(torch.zeros(2, 3), torch.zeros(2, 3, dtype=torch.float64))


@pytest.mark.parametrize("dtype", DTYPES)
def test_alignment_error_mean_and_rms(dtype):
    pts = torch.tensor([[[1.0, 0.0, 0.0], [2.0, 0.0, 0.0]]], dtype=dtype)
    t_gt = torch.eye(4, dtype=dtype)[None]
    t_est = _transform(_rot_z(180, dtype), [0.0, 0.0, 0.0])[None]  # moves p to -p: d = 2, 4
    mean = alignment_error(pts, t_est, t_gt)
    rms = alignment_error(pts, t_est, t_gt, reduction="rms")
    assert mean.dtype == dtype and mean.shape == (1,)
    assert mean.item() == pytest.approx(3.0, rel=1e-6)
    assert rms.item() == pytest.approx(math.sqrt(10.0), rel=1e-6)
    assert mvp_rmse(pts, t_est, t_gt).item() == pytest.approx(3.0, rel=1e-6)
    mask = torch.tensor([[True, False]])
    assert mvp_rmse(pts, t_est, t_gt, mask=mask).item() == pytest.approx(2.0, rel=1e-6)
    # A pure translation offset gives its length whatever the points.
    shift = _transform(torch.eye(3, dtype=dtype), [0.0, 0.3, 0.4])[None]
    assert alignment_error(pts, shift, t_gt, reduction="rms").item() == pytest.approx(0.5, rel=1e-6)


def test_alignment_error_bad_inputs():
    pts = torch.rand(2, 5, 3)
    eye = torch.eye(4).expand(2, 4, 4)
    with pytest.raises(ValueError, match="T_est"):
        alignment_error(pts, eye[:1], eye)
    with pytest.raises(ValueError, match="reduction"):
        alignment_error(pts, eye, eye, reduction="max")
    with pytest.raises(ValueError, match="mask"):
        alignment_error(pts, eye, eye, mask=torch.zeros(2, 5, dtype=torch.bool))
    with pytest.raises(ValueError, match="T_gt"):
        alignment_error(pts, eye, torch.full((2, 4, 4), float("nan")))


def test_registration_recall_conventions():
    assert registration_recall(rmse=[0.1, 0.19, 0.2, 0.5]) == pytest.approx(0.5)  # strict <
    assert registration_recall(rmse=[0.1, 0.19, 0.2, 0.5], rmse_threshold=0.3) == pytest.approx(0.75)
    rre = torch.tensor([1.0, 4.9, 6.0, 1.0])
    rte = torch.tensor([1.0, 1.0, 1.0, 2.5])
    assert registration_recall(rre=rre, rte=rte, convention="kitti") == pytest.approx(0.5)
    assert registration_recall(rre=rre, rte=rte, convention="kitti", rte_threshold=3.0) == pytest.approx(0.75)
    assert registration_recall(rre=rre, rte=rte, convention="kitti", rre_threshold=10.0,
                               rte_threshold=3.0) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="rmse"):
        registration_recall(rre=rre, rte=rte)
    with pytest.raises(ValueError, match="rre and rte"):
        registration_recall(rre=rre, convention="kitti")
    with pytest.raises(ValueError, match="convention"):
        registration_recall(rmse=[0.1], convention="modelnet")
    with pytest.raises(ValueError, match="same shape"):
        registration_recall(rre=rre, rte=rte[:2], convention="kitti")


def test_mvp_recall():
    assert mvp_recall([0.05, 0.1, 0.2]) == pytest.approx(1 / 3)  # 0.1 is not < 0.1
    assert mvp_recall(torch.tensor([0.05, 0.1, 0.2]), threshold=0.15) == pytest.approx(2 / 3)


# ----------------------------------------------------------------------------- TUD-L


@pytest.mark.parametrize("dtype", DTYPES)
def test_tudl_translation_is_squared_cm(dtype):
    eye = torch.eye(3, dtype=dtype).expand(3, 3, 3)
    # 1 mm, 3-4-5 cm and 2 cm, in units of 256 mm.
    t_est = torch.tensor([[1.0, 0, 0], [30.0, 40.0, 0], [0, 0, -20.0]], dtype=dtype) / 256.0
    t_gt = torch.zeros(3, 3, dtype=dtype)
    rot, sq = tudl_errors(eye, t_est, eye, t_gt)
    assert rot.tolist() == pytest.approx([0.0, 0.0, 0.0], abs=1e-3)
    assert sq.dtype == dtype
    assert sq.tolist() == pytest.approx([0.01, 25.0, 4.0], rel=1e-5)
    _, dist = tudl_errors(eye, t_est, eye, t_gt, convention="euclidean")
    assert dist.tolist() == pytest.approx([0.1, 5.0, 2.0], rel=1e-5)
    # Another length unit: translations in mm.
    _, dist_mm = tudl_errors(eye, t_est * 256.0, eye, t_gt, length_unit_mm=1.0, convention="euclidean")
    assert dist_mm.tolist() == pytest.approx([0.1, 5.0, 2.0], rel=1e-5)


def test_tudl_rotation_error():
    dtype = torch.float64
    r_est = axis_angle_to_matrix(torch.tensor([[math.radians(10.0), 0, 0]], dtype=dtype))
    rot, _ = tudl_errors(r_est, torch.zeros(1, 3, dtype=dtype), torch.eye(3, dtype=dtype)[None],
                         torch.zeros(1, 3, dtype=dtype))
    assert rot.item() == pytest.approx(10.0)
    with pytest.raises(ValueError, match="convention"):
        tudl_errors(r_est, torch.zeros(1, 3, dtype=dtype), r_est, torch.zeros(1, 3, dtype=dtype), convention="l1")
    with pytest.raises(ValueError, match="t_est"):
        tudl_errors(r_est, torch.zeros(2, 3, dtype=dtype), r_est, torch.zeros(1, 3, dtype=dtype))


ROT = [1.0, 5.0, 7.0, 10.0, 15.0, 20.0, 30.0, 4.99]
TRANS = [0.5, 1.0, 1.5, 2.0, 4.0, 5.0, 6.0, 0.0]


def test_tudl_map_hand_made():
    out = tudl_map(torch.tensor(ROT), torch.tensor(TRANS))
    assert list(out) == ["mAP_R@5", "mAP_R@10", "mAP_R@20", "mAP_t@1cm", "mAP_t@2cm", "mAP_t@5cm"]
    assert out["mAP_R@5"] == pytest.approx(2 / 8)
    assert out["mAP_R@10"] == pytest.approx(4 / 8)
    assert out["mAP_R@20"] == pytest.approx(7 / 8)  # the last threshold is inclusive, as np.histogram
    assert out["mAP_t@1cm"] == pytest.approx(2 / 8)
    assert out["mAP_t@2cm"] == pytest.approx(4 / 8)
    assert out["mAP_t@5cm"] == pytest.approx(7 / 8)
    strict = tudl_map(ROT, TRANS, last_inclusive=False)
    assert strict["mAP_R@20"] == pytest.approx(6 / 8) and strict["mAP_t@5cm"] == pytest.approx(6 / 8)
    custom = tudl_map(ROT, TRANS, rot_thresholds=(2.5,), trans_thresholds=(0.25, 100))
    assert custom == pytest.approx({"mAP_R@2.5": 1 / 8, "mAP_t@0.25cm": 1 / 8, "mAP_t@100cm": 1.0})


def test_tudl_map_matches_cumulative_histogram():
    rng = np.random.default_rng(0)
    rot = rng.uniform(0, 40, 600)
    trans = rng.exponential(3.0, 600)
    out = tudl_map(torch.from_numpy(rot), torch.from_numpy(trans))
    r_hist = np.cumsum(np.histogram(rot, [0, 5, 10, 20])[0]) / 600
    t_hist = np.cumsum(np.histogram(trans, [0, 1, 2, 5])[0]) / 600
    assert [out["mAP_R@5"], out["mAP_R@10"], out["mAP_R@20"]] == pytest.approx(r_hist.tolist())
    assert [out["mAP_t@1cm"], out["mAP_t@2cm"], out["mAP_t@5cm"]] == pytest.approx(t_hist.tolist())


def test_tudl_map_bad_inputs():
    with pytest.raises(ValueError, match="same length"):
        tudl_map(ROT, TRANS[:3])
    with pytest.raises(ValueError, match="increasing"):
        tudl_map(ROT, TRANS, rot_thresholds=(10, 5))
    with pytest.raises(ValueError, match="rot_thresholds"):
        tudl_map(ROT, TRANS, rot_thresholds=(-1,))
    with pytest.raises(ValueError, match="NaN"):
        tudl_map([float("nan")], [1.0])


# ----------------------------------------------------------------------------- summaries


@pytest.mark.parametrize("dtype", DTYPES)
def test_summarize_registration(dtype):
    b = 4
    t_gt = torch.eye(4, dtype=dtype).repeat(b, 1, 1)
    t_est = t_gt.clone()
    t_est[1, :3, :3] = _rot_z(90, dtype)  # RRE 90: fails KITTI
    t_est[2, :3, 3] = torch.tensor([3.0, 0.0, 0.0], dtype=dtype)  # RTE 3: fails KITTI
    t_est[3, :3, 3] = torch.tensor([0.05, 0.0, 0.0], dtype=dtype)
    src = torch.tensor([[1.0, 0.0, 0.0], [2.0, 0.0, 0.0]], dtype=dtype).expand(b, 2, 3)
    out = summarize_registration(t_est, t_gt, src, inlier_ratios=[0.5, 0.01, 0.1, 0.2])
    assert out["num_pairs"] == 4
    assert out["RRE"] == pytest.approx(90.0 / 4, rel=1e-5)
    assert out["RTE"] == pytest.approx(3.05 / 4, rel=1e-5)
    assert out["RR_kitti"] == pytest.approx(0.5)
    # rotation by 90 deg about z moves (1,0,0),(2,0,0) by sqrt(2), 2 sqrt(2): mean 1.5 sqrt(2).
    assert out["L_RMSE"] == pytest.approx((1.5 * math.sqrt(2) + 3.0 + 0.05) / 4, rel=1e-5)
    assert out["RMS"] == pytest.approx((math.sqrt(5.0) + 3.0 + 0.05) / 4, rel=1e-5)
    assert out["RR_3dmatch"] == pytest.approx(0.5)
    assert out["recall_mvp"] == pytest.approx(0.5)
    assert out["IR"] == pytest.approx(0.81 / 4)
    assert out["FMR"] == pytest.approx(0.75)
    assert all(isinstance(v, float) for v in out.values())
    assert "tudl/mAP_R@5" not in out


def test_summarize_registration_tudl_and_pooling():
    dtype = torch.float64
    t_gt = torch.eye(4, dtype=dtype).repeat(2, 1, 1)
    t_est = t_gt.clone()
    t_est[0, :3, 3] = torch.tensor([30.0, 40.0, 0.0], dtype=dtype) / 256  # 5 cm, 25 "cm" squared
    t_est[1, :3, :3] = _rot_z(7, dtype)
    t_est[1, :3, 3] = torch.tensor([0.0, 0.0, 12.0], dtype=dtype) / 256  # 1.2 cm, 1.44 squared
    out = summarize_registration(t_est, t_gt, tudl_length_unit_mm=256.0)
    assert out["tudl/rot_err_deg"] == pytest.approx(3.5)
    assert out["tudl/trans_err_cm2"] == pytest.approx((25 + 1.44) / 2)
    assert out["tudl/trans_err_cm"] == pytest.approx((5 + 1.2) / 2)
    assert out["tudl/mAP_R@5"] == pytest.approx(0.5) and out["tudl/mAP_R@10"] == pytest.approx(1.0)
    assert out["tudl/mAP_t@1cm"] == 0.0 and out["tudl/mAP_t@2cm"] == pytest.approx(0.5)
    assert out["tudl/mAP_t@5cm"] == pytest.approx(0.5)  # 25 > 5
    assert out["tudl_euclidean/mAP_t@5cm"] == pytest.approx(1.0)  # 5 <= 5 (last bin closed)
    assert out["tudl_euclidean/mAP_t@2cm"] == pytest.approx(0.5)
    # Per-pair errors concatenate across batches.
    errs = registration_errors(t_est, t_gt)
    assert set(errs) == {"rre", "rte"} and errs["rre"].shape == (2,)


def test_summarize_bad_inputs():
    eye = torch.eye(4).expand(2, 4, 4)
    with pytest.raises(ValueError, match="inlier_ratios"):
        summarize_registration(eye, eye, inlier_ratios=[0.1])
    with pytest.raises(ValueError, match="T_gt"):
        summarize_registration(eye, eye[:1])
    with pytest.raises(ValueError, match="rmse_reduction"):
        summarize_registration(eye, eye, torch.rand(2, 3, 3), rmse_reduction="median")
