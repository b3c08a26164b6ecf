"""Registration and matching metrics, with the conventions of the benchmarks iMatcher reports on.

Units: rotation errors are in degrees; translation errors and point distances are in the units
of the inputs (metres for 3DMatch/KITTI, MVP-RG's normalised units), except the TUD-L ones
which are converted to centimetres. Transforms are :math:`(..., 4, 4)` and map source onto
target (see :mod:`imatcher_core.geometry`).

Per-pair functions take and return tensors (computed in float64, returned in the input dtype);
recalls and the summaries return python floats. A non-finite *estimate* (a failed solver) is not
an input error: its per-pair errors are ``inf`` and it counts as a failure in every recall, so a
mean over such pairs is ``inf``. Ground truth and points must be finite.

Conventions (see ``shared/reference/upstream.md``):
    - GeoTransformer: IR = fraction of correspondences with residual < 0.1 m (KITTI 1.0 m) under
      the GT pose; FMR = share of pairs with IR >= 0.05; RR (3DMatch) = "RMSE" < 0.2 m, where its
      evaluator's "RMSE" is the *mean* distance between the source points moved by the estimate
      and by the GT; RR (KITTI) = RRE < 5 deg and RTE < 2 m.
    - MVP-RG: RRE, RTE, L_RMSE = mean_i ||(R p_i + t) - (R_gt p_i + t_gt)|| (a mean distance, not a
      root mean square), recall = L_RMSE < 0.1.
    - TUD-L (DiffusionReg): rotation error in degrees, translation error = the *squared* distance
      in cm (labelled cm), "mAP" = fraction of pooled pairs below each threshold (cumulative
      histogram, not average precision).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import Literal

import torch
from torch import Tensor

from ._checks import check, check_finite, check_same_device_dtype, check_shape
from .correspondences import Correspondences
from .geometry import apply_transform, rotation_angle

__all__ = [
    "alignment_error",
    "correspondence_inlier_ratio",
    "feature_matching_recall",
    "inlier_ratio",
    "mvp_recall",
    "mvp_rmse",
    "registration_errors",
    "registration_recall",
    "relative_rotation_error",
    "relative_translation_error",
    "summarize_registration",
    "tudl_errors",
    "tudl_map",
]

_INF = float("inf")


# ----------------------------------------------------------------------------- validation helpers


def _check_positive(value: object, name: str) -> float:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    check(ok, f"{name} must be a number, got {type(value).__name__}")
    value = float(value)  # type: ignore[arg-type]
    check(0 < value < _INF, f"{name} must be positive and finite, got {value}")
    return value


def _check_float(x: object, name: str) -> Tensor:
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    check(x.is_floating_point(), f"{name} must be a floating-point tensor, got {x.dtype}")
    return x


def _check_rotations(est: object, gt: object, names: tuple[str, str]) -> None:
    """Both ``(..., 3, 3)`` (or both ``(..., 4, 4)``) with the same shape; GT finite."""
    est, gt = _check_float(est, names[0]), _check_float(gt, names[1])
    check(est.dim() >= 2 and est.shape[-2:] in ((3, 3), (4, 4)),
          f"{names[0]} must have shape (..., 3, 3) or (..., 4, 4), got {tuple(est.shape)}")
    check(gt.shape == est.shape, f"{names[1]} must have the shape of {names[0]} {tuple(est.shape)}, "
          f"got {tuple(gt.shape)}")
    check_same_device_dtype({names[0]: est, names[1]: gt})
    check_finite(gt, names[1])


def _fraction(success: Tensor) -> float:
    check(success.numel() > 0, "no pairs to compute a recall over (empty input)")
    return float(success.double().mean())


def _as_1d(x: object, name: str) -> Tensor:
    """A ``(P,)`` float tensor from a tensor or a sequence of numbers."""
    if not isinstance(x, Tensor):
        x = torch.as_tensor(x, dtype=torch.float64)
    x = _check_float(x, name)
    check_shape(x, ["P"], name)
    check(x.numel() > 0, f"{name} is empty")
    check(not bool(torch.isnan(x).any()), f"{name} contains NaN values")
    return x


def _estimate_ok(transform: Tensor) -> Tensor:
    """(...,) bool: True where a (..., k, k) estimate is entirely finite."""
    return torch.isfinite(transform).flatten(-2).all(-1)


# ----------------------------------------------------------------------------- correspondences


def inlier_ratio(
    src_corr: Tensor,
    tgt_corr: Tensor,
    transform: Tensor,
    threshold: float,
    mask: Tensor | None = None,
    weights: Tensor | None = None,
) -> Tensor:
    """Fraction of correspondences with ``||T · src - tgt|| < threshold`` under the GT pose.

    Args:
        src_corr: :math:`(C, 3)` or :math:`(B, C, 3)` source end of each correspondence.
        tgt_corr: same shape, target end.
        transform: :math:`(4, 4)` or :math:`(B, 4, 4)` ground-truth transform, source -> target.
        threshold: inlier radius in point units (0.1 m on 3DMatch, 1.0 m on KITTI).
        mask: :math:`(C,)` / :math:`(B, C)` bool, False for padding.
        weights: :math:`(C,)` / :math:`(B, C)` non-negative weights (a weighted ratio).

    Returns:
        0-d or :math:`(B,)` tensor in ``[0, 1]``; an item without (weighted) correspondences
        gives 0.
    """
    batched = isinstance(src_corr, Tensor) and src_corr.dim() == 3
    lead: list[str | int] = ["B", "C"] if batched else ["C"]
    sizes = check_shape(src_corr, [*lead, 3], "src_corr")
    check_shape(tgt_corr, [*lead, 3], "tgt_corr", sizes)
    check_shape(transform, ([sizes["B"]] if batched else []) + [4, 4], "transform")
    check_same_device_dtype({"src_corr": src_corr, "tgt_corr": tgt_corr, "transform": transform})
    for name, x in (("src_corr", src_corr), ("tgt_corr", tgt_corr), ("transform", transform)):
        _check_float(x, name)
        check_finite(x, name)
    threshold = _check_positive(threshold, "threshold")
    w = torch.ones(src_corr.shape[:-1], dtype=torch.float64, device=src_corr.device)
    if mask is not None:
        check_shape(mask, list(src_corr.shape[:-1]), "mask")
        check(mask.dtype == torch.bool, f"mask must be a bool tensor, got {mask.dtype}")
        w = w * mask
    if weights is not None:
        check_shape(weights, list(src_corr.shape[:-1]), "weights")
        _check_float(weights, "weights")
        check_finite(weights, "weights")
        check(bool((weights >= 0).all()), "weights must be non-negative")
        w = w * weights.double()
    residual = (apply_transform(transform.double(), src_corr.double()) - tgt_corr.double()).norm(dim=-1)
    total = w.sum(-1)
    inliers = (w * (residual < threshold)).sum(-1)
    ratio = torch.where(total > 0, inliers / total.clamp_min(torch.finfo(torch.float64).tiny), 0.0)
    return ratio.to(src_corr.dtype)


def correspondence_inlier_ratio(
    corr: Correspondences, src_xyz: Tensor, tgt_xyz: Tensor, transform: Tensor, threshold: float
) -> Tensor:
    """Per-item inlier ratio of flat correspondences (e.g. from ``topk_correspondences``).

    Args:
        corr: pairs indexing ``src_xyz`` rows and ``tgt_xyz`` rows.
        src_xyz: :math:`(B, M, 3)` source points.
        tgt_xyz: :math:`(B, N, 3)` target points.
        transform: :math:`(B, 4, 4)` ground-truth transform, source -> target.
        threshold: inlier radius in point units.

    Returns:
        :math:`(B,)` inlier ratios; 0 for an item without correspondences.
    """
    sizes = check_shape(src_xyz, ["B", "M", 3], "src_xyz")
    check_shape(tgt_xyz, ["B", "N", 3], "tgt_xyz", sizes)
    b, m, n = sizes["B"], sizes["M"], sizes["N"]
    check(tuple(corr.shape) == (b, m, n),
          f"corr comes from a (B, M, N) = {tuple(corr.shape)} score matrix but the clouds give {(b, m, n)}")
    counts = corr.counts()
    c = int(counts.max()) if len(corr) else 0
    # Scatter the flat pairs into a padded (B, C) layout: slot = rank of the pair within its item.
    start = torch.cumsum(counts, 0) - counts
    slot = torch.arange(len(corr), device=corr.batch_idx.device) - start[corr.batch_idx]
    src_pad = src_xyz.new_zeros(b, max(c, 1), 3)
    tgt_pad = tgt_xyz.new_zeros(b, max(c, 1), 3)
    valid = torch.zeros(b, max(c, 1), dtype=torch.bool, device=src_xyz.device)
    src_pad[corr.batch_idx, slot] = src_xyz[corr.batch_idx, corr.src_idx]
    tgt_pad[corr.batch_idx, slot] = tgt_xyz[corr.batch_idx, corr.tgt_idx]
    valid[corr.batch_idx, slot] = True
    return inlier_ratio(src_pad, tgt_pad, transform, threshold, mask=valid)


def feature_matching_recall(inlier_ratios: Tensor | Sequence[float], tau: float = 0.05) -> float:
    """Share of pairs whose inlier ratio is at least ``tau`` (GeoTransformer's FMR).

    Args:
        inlier_ratios: :math:`(P,)` per-pair inlier ratios.
        tau: inlier-ratio threshold (inclusive ``>=``).
    """
    ir = _as_1d(inlier_ratios, "inlier_ratios")
    tau = _check_positive(tau, "tau")
    return _fraction(ir >= tau)


# ----------------------------------------------------------------------------- pose errors


def relative_rotation_error(R_est: Tensor, R_gt: Tensor) -> Tensor:
    """Geodesic rotation error ``arccos((tr(R_est^T R_gt) - 1) / 2)`` in degrees.

    Args:
        R_est: :math:`(..., 3, 3)` estimated rotations (or :math:`(..., 4, 4)` transforms).
        R_gt: same shape, ground truth.

    Returns:
        :math:`(...)` errors in degrees in ``[0, 180]``; ``inf`` for non-finite estimates.
    """
    _check_rotations(R_est, R_gt, ("R_est", "R_gt"))
    err = rotation_angle(R_est.double(), R_gt.double(), degrees=True)
    err = torch.where(_estimate_ok(R_est), err, _INF)
    return err.to(R_est.dtype)


def relative_translation_error(t_est: Tensor, t_gt: Tensor) -> Tensor:
    """Euclidean translation error ``||t_est - t_gt||`` in the units of the inputs.

    Args:
        t_est: :math:`(..., 3)` estimated translations.
        t_gt: same shape, ground truth.

    Returns:
        :math:`(...)` errors; ``inf`` for non-finite estimates.
    """
    t_est, t_gt = _check_float(t_est, "t_est"), _check_float(t_gt, "t_gt")
    ok_shape = t_est.dim() >= 1 and t_est.shape[-1] == 3
    check(ok_shape, f"t_est must have shape (..., 3), got {tuple(t_est.shape)}")
    check(t_gt.shape == t_est.shape, f"t_gt must have the shape of t_est {tuple(t_est.shape)}, "
          f"got {tuple(t_gt.shape)}")
    check_same_device_dtype({"t_est": t_est, "t_gt": t_gt})
    check_finite(t_gt, "t_gt")
    err = (t_est.double() - t_gt.double()).norm(dim=-1)
    err = torch.where(torch.isfinite(t_est).all(-1), err, _INF)
    return err.to(t_est.dtype)


def alignment_error(
    points: Tensor,
    T_est: Tensor,
    T_gt: Tensor,
    mask: Tensor | None = None,
    reduction: Literal["mean", "rms"] = "mean",
) -> Tensor:
    """Distance between the points moved by the estimate and by the ground truth.

    ``d_i = ||T_est · p_i - T_gt · p_i||``; ``reduction="mean"`` gives ``mean_i d_i`` (MVP-RG's
    L_RMSE and GeoTransformer's evaluator "RMSE": a mean distance), ``"rms"`` gives the true root
    mean square ``sqrt(mean_i d_i^2)`` (the official 3DMatch protocol, over GT correspondences).

    Args:
        points: :math:`(B, N, 3)` source points (the frame the transforms act on).
        T_est: :math:`(B, 4, 4)` estimated transforms.
        T_gt: :math:`(B, 4, 4)` ground-truth transforms.
        mask: :math:`(B, N)` bool, False for padded points (each item needs one valid point).
        reduction: ``"mean"`` or ``"rms"``.

    Returns:
        :math:`(B,)` errors in point units; ``inf`` for non-finite estimates.
    """
    sizes = check_shape(points, ["B", "N", 3], "points")
    check_shape(T_est, [sizes["B"], 4, 4], "T_est")
    check_shape(T_gt, [sizes["B"], 4, 4], "T_gt")
    check_same_device_dtype({"points": points, "T_est": T_est, "T_gt": T_gt})
    for name, x in (("points", points), ("T_est", T_est), ("T_gt", T_gt)):
        _check_float(x, name)
    check_finite(points, "points")
    check_finite(T_gt, "T_gt")
    check(reduction in ("mean", "rms"), f"reduction must be 'mean' or 'rms', got {reduction!r}")
    if mask is None:
        mask = torch.ones(points.shape[:2], dtype=torch.bool, device=points.device)
    check_shape(mask, [sizes["B"], sizes["N"]], "mask")
    check(mask.dtype == torch.bool, f"mask must be a bool tensor, got {mask.dtype}")
    check(bool(mask.any(1).all()), "mask marks no valid point in some batch item")
    ok = _estimate_ok(T_est)
    safe_est = torch.where(ok[:, None, None], T_est, T_gt).double()
    p = points.double()
    d = (apply_transform(safe_est, p) - apply_transform(T_gt.double(), p)).norm(dim=-1)
    w = mask.double()
    if reduction == "mean":
        err = (d * w).sum(1) / w.sum(1)
    else:
        err = ((d.square() * w).sum(1) / w.sum(1)).sqrt()
    return torch.where(ok, err, _INF).to(points.dtype)


def registration_recall(
    *,
    rmse: Tensor | Sequence[float] | None = None,
    rre: Tensor | Sequence[float] | None = None,
    rte: Tensor | Sequence[float] | None = None,
    convention: Literal["3dmatch", "kitti"] = "3dmatch",
    rmse_threshold: float = 0.2,
    rre_threshold: float = 5.0,
    rte_threshold: float = 2.0,
) -> float:
    """Share of successfully registered pairs.

    - ``"3dmatch"``: success iff ``rmse < rmse_threshold`` (0.2 m). ``rmse`` is whatever
      :func:`alignment_error` reduction the protocol uses: GeoTransformer's evaluator uses the
      mean distance over the source points (``"mean"``), the official 3DMatch protocol a true
      RMS over GT correspondences (``"rms"``).
    - ``"kitti"``: success iff ``rre < rre_threshold`` (5 deg) and ``rte < rte_threshold`` (2 m).

    Args:
        rmse: :math:`(P,)` per-pair alignment errors (for ``"3dmatch"``).
        rre: :math:`(P,)` rotation errors in degrees (for ``"kitti"``).
        rte: :math:`(P,)` translation errors (for ``"kitti"``).
        convention: ``"3dmatch"`` or ``"kitti"``.
        rmse_threshold: strict upper bound on ``rmse`` (``"3dmatch"``).
        rre_threshold: strict upper bound on ``rre``, degrees (``"kitti"``).
        rte_threshold: strict upper bound on ``rte`` (``"kitti"``).

    Returns:
        The recall in ``[0, 1]``.
    """
    if convention == "3dmatch":
        check(rmse is not None, "registration_recall(convention='3dmatch') needs rmse")
        err = _as_1d(rmse, "rmse")
        return _fraction(err < _check_positive(rmse_threshold, "rmse_threshold"))
    if convention == "kitti":
        check(rre is not None and rte is not None,
              "registration_recall(convention='kitti') needs rre and rte")
        r, t = _as_1d(rre, "rre"), _as_1d(rte, "rte")
        check(r.shape == t.shape,
              f"rre and rte must have the same shape, got {tuple(r.shape)} and {tuple(t.shape)}")
        ok = (r < _check_positive(rre_threshold, "rre_threshold")) & (
            t < _check_positive(rte_threshold, "rte_threshold")
        )
        return _fraction(ok)
    raise ValueError(f"convention must be '3dmatch' or 'kitti', got {convention!r}")


# ----------------------------------------------------------------------------- MVP-RG


def mvp_rmse(src: Tensor, T_est: Tensor, T_gt: Tensor, mask: Tensor | None = None) -> Tensor:
    """MVP-RG's L_RMSE: ``mean_i ||(R p_i + t) - (R_gt p_i + t_gt)||`` (a mean distance).

    Args:
        src: :math:`(B, N, 3)` source points.
        T_est: :math:`(B, 4, 4)` estimated transforms, source -> target.
        T_gt: :math:`(B, 4, 4)` ground-truth transforms.
        mask: :math:`(B, N)` bool, False for padded points.

    Returns:
        :math:`(B,)` errors in point units.
    """
    return alignment_error(src, T_est, T_gt, mask=mask, reduction="mean")


def mvp_recall(rmse: Tensor | Sequence[float], threshold: float = 0.1) -> float:
    """MVP-RG registration recall: share of pairs with ``L_RMSE < threshold``."""
    return _fraction(_as_1d(rmse, "rmse") < _check_positive(threshold, "threshold"))


# ----------------------------------------------------------------------------- TUD-L


def tudl_errors(
    R_est: Tensor,
    t_est: Tensor,
    R_gt: Tensor,
    t_gt: Tensor,
    length_unit_mm: float = 256.0,
    convention: Literal["diffusionreg", "euclidean"] = "diffusionreg",
) -> tuple[Tensor, Tensor]:
    """TUD-L pose errors as DiffusionReg reports them, or with a true distance.

    Translations are in normalised units (``length_unit_mm`` mm each; DiffusionReg divides mm by
    256) and are converted to cm: ``Δ = (t_est - t_gt) · length_unit_mm / 10``. With
    ``"diffusionreg"`` the translation error is ``sum(Δ²)``, the *squared* distance (cm², labelled
    "cm" upstream); with ``"euclidean"`` it is ``||Δ||`` in cm.

    Args:
        R_est: :math:`(B, 3, 3)` estimated rotations.
        t_est: :math:`(B, 3)` estimated translations (normalised units).
        R_gt: :math:`(B, 3, 3)` ground-truth rotations.
        t_gt: :math:`(B, 3)` ground-truth translations.
        length_unit_mm: millimetres per normalised unit.
        convention: ``"diffusionreg"`` (squared) or ``"euclidean"``.

    Returns:
        ``(rot_err_deg, trans_err_cm)``, both :math:`(B,)`.
    """
    sizes = check_shape(R_est, ["B", 3, 3], "R_est")
    check_shape(R_gt, [sizes["B"], 3, 3], "R_gt")
    check_shape(t_est, [sizes["B"], 3], "t_est")
    check_shape(t_gt, [sizes["B"], 3], "t_gt")
    check_same_device_dtype({"R_est": R_est, "t_est": t_est, "R_gt": R_gt, "t_gt": t_gt})
    scale = _check_positive(length_unit_mm, "length_unit_mm") / 10.0
    check(convention in ("diffusionreg", "euclidean"),
          f"convention must be 'diffusionreg' or 'euclidean', got {convention!r}")
    rot = relative_rotation_error(R_est, R_gt)
    dist_cm = relative_translation_error(t_est, t_gt).double() * scale
    trans = dist_cm.square() if convention == "diffusionreg" else dist_cm
    return rot, trans.to(t_est.dtype)


def tudl_map(
    rot_err_deg: Tensor | Sequence[float],
    trans_err_cm: Tensor | Sequence[float],
    rot_thresholds: Sequence[float] = (5.0, 10.0, 20.0),
    trans_thresholds: Sequence[float] = (1.0, 2.0, 5.0),
    last_inclusive: bool = True,
) -> dict[str, float]:
    """DiffusionReg's TUD-L "mAP": the fraction of pooled pairs below each threshold.

    A cumulative histogram, not an average precision. The upstream code bins with
    ``numpy.histogram`` over ``[0, t_1, ..., t_K]``, whose last bin is closed: so an error equal to
    the *largest* threshold counts (``<=``) and the others are strict (``<``);
    ``last_inclusive=False`` makes all of them strict. Pass the translation errors of the
    convention you report (:func:`tudl_errors`).

    Args:
        rot_err_deg: :math:`(P,)` rotation errors in degrees.
        trans_err_cm: :math:`(P,)` translation errors in cm (or cm² for the DiffusionReg convention).
        rot_thresholds: strictly increasing positive thresholds in degrees.
        trans_thresholds: strictly increasing positive thresholds in cm.
        last_inclusive: count errors equal to the largest threshold, as upstream.

    Returns:
        ``{"mAP_R@5": ..., "mAP_R@10": ..., "mAP_R@20": ..., "mAP_t@1cm": ..., ...}``.
    """
    rot = _as_1d(rot_err_deg, "rot_err_deg")
    trans = _as_1d(trans_err_cm, "trans_err_cm")
    check(rot.shape == trans.shape,
          f"rot_err_deg and trans_err_cm must have the same length, got {rot.numel()} and {trans.numel()}")
    out = {}
    for key, err, thresholds, fmt in (
        ("rot_thresholds", rot, rot_thresholds, "mAP_R@{:g}"),
        ("trans_thresholds", trans, trans_thresholds, "mAP_t@{:g}cm"),
    ):
        values = [_check_positive(t, key) for t in thresholds]
        check(len(values) > 0, f"{key} is empty")
        increasing = all(a < b for a, b in itertools.pairwise(values))
        check(increasing, f"{key} must be strictly increasing, got {values}")
        for i, thr in enumerate(values):
            below = err <= thr if (last_inclusive and i == len(values) - 1) else err < thr
            out[fmt.format(thr)] = _fraction(below & (err >= 0))
    return out


# ----------------------------------------------------------------------------- summaries


def registration_errors(
    T_est: Tensor, T_gt: Tensor, src_xyz: Tensor | None = None, src_mask: Tensor | None = None
) -> dict[str, Tensor]:
    """Per-pair errors, to pool across batches before summarising.

    Args:
        T_est: :math:`(B, 4, 4)` estimated transforms, source -> target.
        T_gt: :math:`(B, 4, 4)` ground-truth transforms.
        src_xyz: :math:`(B, N, 3)` source points, for the point-based errors (optional).
        src_mask: :math:`(B, N)` bool, False for padded source points.

    Returns:
        ``{"rre": (B,) deg, "rte": (B,)}`` plus, with ``src_xyz``, ``"l_rmse"`` (mean distance,
        :func:`mvp_rmse`) and ``"rms"`` (root mean square), both :math:`(B,)` in point units.
    """
    sizes = check_shape(T_est, ["B", 4, 4], "T_est")
    check_shape(T_gt, [sizes["B"], 4, 4], "T_gt")
    out = {
        "rre": relative_rotation_error(T_est[:, :3, :3], T_gt[:, :3, :3]),
        "rte": relative_translation_error(T_est[:, :3, 3], T_gt[:, :3, 3]),
    }
    if src_xyz is not None:
        out["l_rmse"] = alignment_error(src_xyz, T_est, T_gt, src_mask, reduction="mean")
        out["rms"] = alignment_error(src_xyz, T_est, T_gt, src_mask, reduction="rms")
    return out


def summarize_registration(
    T_est: Tensor,
    T_gt: Tensor,
    src_xyz: Tensor | None = None,
    src_mask: Tensor | None = None,
    inlier_ratios: Tensor | Sequence[float] | None = None,
    *,
    rre_threshold: float = 5.0,
    rte_threshold: float = 2.0,
    rmse_threshold: float = 0.2,
    rmse_reduction: Literal["mean", "rms"] = "mean",
    mvp_threshold: float = 0.1,
    fmr_tau: float = 0.05,
    tudl_length_unit_mm: float | None = None,
) -> dict[str, float]:
    """Means and recalls over all the given pairs (concatenate batches first to pool them).

    Keys, always: ``num_pairs``, ``RRE`` (mean, deg), ``RTE`` (mean, input units), ``RR_kitti``
    (RRE < ``rre_threshold`` and RTE < ``rte_threshold``).
    With ``src_xyz``: ``L_RMSE`` (mean of the MVP-RG mean distance), ``RMS`` (mean of the true
    RMS), ``RR_3dmatch`` (the ``rmse_reduction`` error < ``rmse_threshold``; "mean" follows
    GeoTransformer's evaluator), ``recall_mvp`` (L_RMSE < ``mvp_threshold``).
    With ``inlier_ratios`` (:math:`(P,)`, one per pair): ``IR`` (mean), ``FMR`` (IR >= ``fmr_tau``).
    With ``tudl_length_unit_mm`` (the translations are then in those units): ``tudl/rot_err_deg``,
    ``tudl/trans_err_cm2`` (DiffusionReg's squared distance), ``tudl/trans_err_cm`` (Euclidean)
    means, the ``tudl/mAP_*`` fractions of :func:`tudl_map` in the DiffusionReg convention and
    ``tudl_euclidean/mAP_t@*`` with the Euclidean translation error.

    The thresholds default to 3DMatch/KITTI values in metres: set them for your dataset's units.
    A non-finite estimate makes the error means ``inf`` and counts as a failure.

    Args:
        T_est: :math:`(B, 4, 4)` estimated transforms, source -> target.
        T_gt: :math:`(B, 4, 4)` ground-truth transforms.
        src_xyz: :math:`(B, N, 3)` source points (optional).
        src_mask: :math:`(B, N)` bool, False for padded source points.
        inlier_ratios: :math:`(B,)` per-pair inlier ratios (optional).
        rre_threshold: RRE bound of ``RR_kitti``, degrees.
        rte_threshold: RTE bound of ``RR_kitti``.
        rmse_threshold: error bound of ``RR_3dmatch``.
        rmse_reduction: ``"mean"`` (GeoTransformer's evaluator) or ``"rms"`` for ``RR_3dmatch``.
        mvp_threshold: L_RMSE bound of ``recall_mvp``.
        fmr_tau: inlier-ratio threshold of ``FMR``.
        tudl_length_unit_mm: millimetres per input length unit, for the TUD-L keys (None: none).

    Returns:
        A flat dict of python floats.
    """
    errors = registration_errors(T_est, T_gt, src_xyz, src_mask)
    rre, rte = errors["rre"], errors["rte"]
    out: dict[str, float] = {
        "num_pairs": float(rre.numel()),
        "RRE": float(rre.double().mean()),
        "RTE": float(rte.double().mean()),
        "RR_kitti": registration_recall(
            rre=rre, rte=rte, convention="kitti", rre_threshold=rre_threshold, rte_threshold=rte_threshold
        ),
    }
    if src_xyz is not None:
        out["L_RMSE"] = float(errors["l_rmse"].double().mean())
        out["RMS"] = float(errors["rms"].double().mean())
        check(rmse_reduction in ("mean", "rms"),
              f"rmse_reduction must be 'mean' or 'rms', got {rmse_reduction!r}")
        chosen = errors["l_rmse"] if rmse_reduction == "mean" else errors["rms"]
        out["RR_3dmatch"] = registration_recall(
            rmse=chosen, convention="3dmatch", rmse_threshold=rmse_threshold
        )
        out["recall_mvp"] = mvp_recall(errors["l_rmse"], threshold=mvp_threshold)
    if inlier_ratios is not None:
        ir = _as_1d(inlier_ratios, "inlier_ratios")
        check(ir.numel() == rre.numel(), f"inlier_ratios must have one entry per pair ({rre.numel()}), "
              f"got {ir.numel()}")
        out["IR"] = float(ir.double().mean())
        out["FMR"] = feature_matching_recall(ir, tau=fmr_tau)
    if tudl_length_unit_mm is not None:
        out.update(_tudl_summary(T_est, T_gt, tudl_length_unit_mm))
    return out


def _tudl_summary(T_est: Tensor, T_gt: Tensor, length_unit_mm: float) -> dict[str, float]:
    args = (T_est[:, :3, :3], T_est[:, :3, 3], T_gt[:, :3, :3], T_gt[:, :3, 3])
    rot, sq = tudl_errors(*args, length_unit_mm=length_unit_mm, convention="diffusionreg")
    _, dist = tudl_errors(*args, length_unit_mm=length_unit_mm, convention="euclidean")
    out = {
        "tudl/rot_err_deg": float(rot.double().mean()),
        "tudl/trans_err_cm2": float(sq.double().mean()),
        "tudl/trans_err_cm": float(dist.double().mean()),
    }
    out.update({f"tudl/{k}": v for k, v in tudl_map(rot, sq).items()})
    out.update({f"tudl_euclidean/{k}": v for k, v in tudl_map(rot, dist).items() if k.startswith("mAP_t")})
    return out
