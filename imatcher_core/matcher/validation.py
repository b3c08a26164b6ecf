"""Input validation of :class:`~imatcher_core.IMatcher` at its public boundary, in one host read.

Shapes, dtypes, devices and sizes are metadata (free, and guards of a compiled graph); the values
need a host read, fused into one per call (:func:`validate_inputs`). Autocast's half-precision inputs are
lifted to the parameters' dtype by :func:`lift_half`.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from .._checks import (
    any_flagged,
    check,
    check_coordinate_scale,
    check_finite,
    check_mask,
    check_rigid_transform,
    check_same_device_dtype,
    check_shape,
    coordinate_scale_flags,
    empty_mask_flag,
    nonfinite_flag,
    reads_values,
)

__all__ = ["SUPPORTED_DTYPES", "lift_half", "validate_inputs"]

#: Parameter dtypes :class:`IMatcher` runs in (``.half()`` / ``.bfloat16()`` raise a clear error).
SUPPORTED_DTYPES = (torch.float32, torch.float64)


def feature_limit(feats: Tensor) -> float:
    """The largest feature magnitude whose products stay finite: ``sqrt(max / D) / 4`` of the dtype.

    The matcher's descriptor kNN (squared distances ``|a|^2 + |b|^2 - 2 a.b``) and ``S_hat`` sum ``D``
    products of two features; beyond this bound they overflow to Inf, and the scores turn to noise.
    """
    width = max(int(feats.shape[-1]), 1)
    return math.sqrt(torch.finfo(feats.dtype).max / width) / 4.0


def lift_half(t: Tensor | None, dtype: torch.dtype) -> Tensor | None:
    """``t`` cast to ``dtype`` when it is a float16/bfloat16 tensor (what autocast hands the matcher), else ``t``."""
    half = isinstance(t, Tensor) and t.dtype in (torch.float16, torch.bfloat16)
    return t.to(dtype) if half else t


def validate_inputs(
    matcher: nn.Module,
    src_xyz: Tensor,
    tgt_xyz: Tensor,
    src_feats: Tensor,
    tgt_feats: Tensor,
    src_mask: Tensor | None,
    tgt_mask: Tensor | None,
    gt_transform: Tensor | None,
) -> tuple[Tensor | None, Tensor | None, Tensor | None]:
    """Check the inputs at the public boundary; returns the masks as given (None: every point real) and the GT.

    Shapes, dtypes, devices and sizes are metadata, always checked (no tensor is read). The values
    (NaN/Inf in any input, a mask row without a valid point, coordinates too large for their dtype
    to resolve the cloud) are checked when ``IMatcherConfig.validate`` is True and ``torch.compile``
    is not tracing: one fused set of reductions (a sum per input, a min/max per cloud; about one
    pass over the inputs) and **one** host read per call, a synchronisation on a GPU; only when
    that read flags something do the detailed checks run, which raise naming the argument. A
    ``gt_transform`` adds the rigidity check's own reads (training only) and comes back with its
    near-rotations made exact (:func:`imatcher_core._checks.check_rigid_transform`; as given when
    values are not checked).
    """
    b, m, n = _check_metadata(matcher, src_xyz, tgt_xyz, src_feats, tgt_feats, gt_transform)
    masks = ((src_mask, m, "src_mask"), (tgt_mask, n, "tgt_mask"))
    for mask, size, name in masks:
        if mask is not None:
            check_mask(mask, b, size, name, src_xyz.device, check_empty=False)
    values = matcher.config.validate and reads_values()
    clouds = ((src_xyz, "src_xyz", src_mask), (tgt_xyz, "tgt_xyz", tgt_mask))
    feats = ((src_feats, "src_feats"), (tgt_feats, "tgt_feats"))
    suspicious = values and b > 0 and _values_flagged(clouds, feats, masks)  # the one host read
    if suspicious:  # the detailed checks, in order: they raise naming the argument
        for x, name in ((src_xyz, "src_xyz"), (tgt_xyz, "tgt_xyz"), *feats):
            check_finite(x, name)
        for mask, size, name in masks:
            if mask is not None:
                check_mask(mask, b, size, name, src_xyz.device)
    if gt_transform is not None:
        gt_transform = _checked_gt(gt_transform, b, values)
    if suspicious:
        for xyz, name, mask in clouds:
            check_coordinate_scale(xyz, name, mask)
        for f, name in feats:
            _check_feature_scale(f, name)
    return src_mask, tgt_mask, gt_transform


def _check_metadata(
    matcher: nn.Module, src_xyz: Tensor, tgt_xyz: Tensor, src_feats: Tensor, tgt_feats: Tensor,
    gt_transform: Tensor | None,
) -> tuple[int, int, int]:
    """Shapes, dtypes, devices and sizes of the clouds and features, and ``k`` (no tensor read): ``(B, M, N)``."""
    sizes: dict[str, int] = {}
    param = next(matcher.parameters())
    check(
        param.dtype in SUPPORTED_DTYPES,
        f"the IMatcher parameters are {param.dtype}: the matcher runs in float32 or float64 only (its SVD and "
        f"fused kernels have no half-precision form); keep the model in float32 and run it under "
        f"torch.autocast(..., dtype={param.dtype}) instead of .half()/.bfloat16() (the matcher steps out of it)",
    )
    check_shape(src_xyz, ["B", "M", 3], "src_xyz", sizes)
    check_shape(tgt_xyz, ["B", "N", 3], "tgt_xyz", sizes)
    check_shape(src_feats, ["B", "M", "D"], "src_feats", sizes)
    check_shape(tgt_feats, ["B", "N", "D"], "tgt_feats", sizes)
    check_same_device_dtype(
        {
            "src_xyz": src_xyz,
            "tgt_xyz": tgt_xyz,
            "src_feats": src_feats,
            "tgt_feats": tgt_feats,
            "gt_transform": gt_transform,
        }
    )
    if src_feats.dtype != param.dtype or src_feats.device != param.device:
        raise ValueError(
            f"src_feats is {src_feats.dtype} on {src_feats.device} but the IMatcher parameters are "
            f"{param.dtype} on {param.device}: move the module with .to(...)"
        )
    expected_d = matcher.config.input_dim or matcher.config.feature_dim
    # Messages are formatted only on failure: formatting a size would fix it in a compiled graph.
    if sizes["D"] != expected_d:
        raise ValueError(
            f"src_feats/tgt_feats have width {sizes['D']} but the matcher expects {expected_d} "
            f"(set IMatcherConfig.input_dim={sizes['D']} to add a projection)"
        )
    for x, name in ((src_xyz, "src_xyz"), (tgt_xyz, "tgt_xyz")):
        check(x.is_floating_point(), f"{name} must be a floating-point tensor, got {x.dtype}")
        if x.shape[1] == 0:
            raise ValueError(f"{name} is an empty cloud (0 points)")
    b, m, n = sizes["B"], sizes["M"], sizes["N"]
    k = matcher.config.k
    if matcher.local is not None:
        if not k < m:
            raise ValueError(f"k={k} must be smaller than the number of source points M={m} (src_xyz)")
        if not k < n:
            raise ValueError(f"k={k} must be smaller than the number of target points N={n} (tgt_xyz)")
    return b, m, n


def _values_flagged(
    clouds: tuple[tuple[Tensor, str, Tensor | None], ...],
    feats: tuple[tuple[Tensor, str], ...],
    masks: tuple[tuple[Tensor | None, int, str], ...],
) -> bool:
    """Whether any value needs the detailed checks: non-finite inputs, empty masks, coarse or huge scales.

    One fused set of reductions and **one** host read.
    """
    flags = [nonfinite_flag(x) for x, _, _ in clouds] + [nonfinite_flag(f) for f, _ in feats]
    flags += [empty_mask_flag(mask) for mask, _, _ in masks if mask is not None]
    for xyz, _, mask in clouds:
        overflow, coarse, _, _ = coordinate_scale_flags(xyz, mask)
        flags.append(overflow | coarse)
    limit = feature_limit(feats[0][0])
    flags += [f.abs().amax() > limit for f, _ in feats if f.numel()]
    return any_flagged(flags)


def _checked_gt(gt_transform: Tensor, b: int, values: bool) -> Tensor:
    """``gt_transform (B, 4, 4)``: rigid with its near-rotations made exact when values are read, else its metadata."""
    if values:
        return check_rigid_transform(gt_transform, "gt_transform", b)
    check_shape(gt_transform, [b, 4, 4], "gt_transform")
    check(gt_transform.is_floating_point(), f"gt_transform must be a floating-point tensor, got {gt_transform.dtype}")
    return gt_transform


def _check_feature_scale(f: Tensor, name: str) -> None:
    """Raise naming ``name`` when the features are too large for their products to stay finite (a host read)."""
    largest = float(f.abs().amax()) if f.numel() else 0.0
    if largest > feature_limit(f):
        raise ValueError(
            f"{name} has values of magnitude {largest:.3g}: inner products and squared distances of "
            f"{f.shape[-1]}-wide descriptors overflow {f.dtype} beyond {feature_limit(f):.3g}, and the scores "
            "would be noise; normalise or rescale the features (a backbone's outputs are usually O(1))"
        )
