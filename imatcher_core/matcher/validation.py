"""Input validation of :class:`~imatcher_core.IMatcher` at its public boundary, in one host read.

Shapes, dtypes, devices and sizes are metadata (free, and guards of a compiled graph); the values
need a host read, fused into one per call (:func:`validate_inputs`).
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

__all__ = ["SUPPORTED_DTYPES", "validate_inputs"]

#: Parameter dtypes :class:`IMatcher` runs in (``.half()`` / ``.bfloat16()`` raise a clear error).
SUPPORTED_DTYPES = (torch.float32, torch.float64)


def feature_limit(feats: Tensor) -> float:
    """The largest feature magnitude whose products stay finite: ``sqrt(max / D) / 4`` of the dtype.

    The matcher's descriptor kNN (squared distances ``|a|^2 + |b|^2 - 2 a.b``) and ``S_hat`` sum ``D``
    products of two features; beyond this bound they overflow to Inf, and the scores turn to noise.
    """
    width = max(int(feats.shape[-1]), 1)
    return math.sqrt(torch.finfo(feats.dtype).max / width) / 4.0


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
    masks = ((src_mask, m, "src_mask"), (tgt_mask, n, "tgt_mask"))
    for mask, size, name in masks:
        if mask is not None:
            check_mask(mask, b, size, name, src_xyz.device, check_empty=False)
    values = matcher.config.validate and reads_values()
    suspicious = False
    if values and b > 0:
        flags = [nonfinite_flag(x) for x in (src_xyz, tgt_xyz, src_feats, tgt_feats)]
        flags += [empty_mask_flag(mask) for mask, _, _ in masks if mask is not None]
        for xyz, mask in ((src_xyz, src_mask), (tgt_xyz, tgt_mask)):
            overflow, coarse, _, _ = coordinate_scale_flags(xyz, mask)
            flags.append(overflow | coarse)
        limit = feature_limit(src_feats)
        flags += [f.abs().amax() > limit for f in (src_feats, tgt_feats) if f.numel()]
        suspicious = any_flagged(flags)  # the one host read
    if suspicious:  # the detailed checks, in order: they raise naming the argument
        for x, name in ((src_xyz, "src_xyz"), (tgt_xyz, "tgt_xyz"), (src_feats, "src_feats"),
                        (tgt_feats, "tgt_feats")):  # fmt: skip
            check_finite(x, name)
        for mask, size, name in masks:
            if mask is not None:
                check_mask(mask, b, size, name, src_xyz.device)
    if gt_transform is not None:
        if values:
            gt_transform = check_rigid_transform(gt_transform, "gt_transform", b)
        else:
            check_shape(gt_transform, [b, 4, 4], "gt_transform")
            check(gt_transform.is_floating_point(),
                  f"gt_transform must be a floating-point tensor, got {gt_transform.dtype}")  # fmt: skip
    if suspicious:
        check_coordinate_scale(src_xyz, "src_xyz", src_mask)
        check_coordinate_scale(tgt_xyz, "tgt_xyz", tgt_mask)
        for f, name in ((src_feats, "src_feats"), (tgt_feats, "tgt_feats")):
            largest = float(f.abs().amax()) if f.numel() else 0.0
            if largest > feature_limit(f):
                raise ValueError(
                    f"{name} has values of magnitude {largest:.3g}: inner products and squared distances of "
                    f"{f.shape[-1]}-wide descriptors overflow {f.dtype} beyond {feature_limit(f):.3g}, and the scores "
                    "would be noise; normalise or rescale the features (a backbone's outputs are usually O(1))"
                )
    return src_mask, tgt_mask, gt_transform
