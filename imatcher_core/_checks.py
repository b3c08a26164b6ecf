"""One validation helper for every public boundary of the package.

Errors name the offending argument and show the expected against the actual shape, as
kornia's ``KORNIA_CHECK_SHAPE`` does. All checks raise ``ValueError`` (or ``TypeError`` for a
non-tensor) and never ``assert``: they stay active under ``python -O``.

Host reads: checks of shapes, dtypes and devices read only metadata. Checks of values (NaN/Inf,
empty masks, coordinate scale) read a tensor on the host, which on a GPU is a synchronisation of
the stream: they are skipped while ``torch.compile`` traces (:func:`reads_values`), and the
``*_flags`` forms compute their verdict as a tensor without reading it, so that a caller can fuse
several checks into one read (:func:`any_flagged`; what :class:`~imatcher_core.IMatcher` does).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from typing import cast

import torch

from .gt_rotation import ROTATION_TOLERANCE, RotationProjectedWarning, exact_tolerance, repair_rotations

__all__ = [
    "any_flagged",
    "check",
    "check_coordinate_scale",
    "check_finite",
    "check_mask",
    "check_points",
    "check_rigid_transform",
    "check_same_device_dtype",
    "check_shape",
    "coordinate_scale_flags",
    "empty_mask_flag",
    "nonfinite_flag",
    "reads_values",
]


def check(condition: bool, message: str) -> None:
    """Raise ``ValueError(message)`` when ``condition`` is false."""
    if not condition:
        raise ValueError(message)


def check_shape(
    x: object, dims: Sequence[str | int], name: str, sizes: dict[str, int] | None = None
) -> dict[str, int]:
    """Check that ``x`` is a tensor whose shape matches ``dims``.

    Args:
        x: the value to check.
        dims: one entry per dimension: an int (that exact size), a letter (a named size, which must
            agree with earlier uses of the same letter in ``sizes``) or ``"*"`` (anything).
        name: the argument's name, used in the error message.
        sizes: named sizes seen so far; updated in place and returned.

    Returns:
        The dictionary of named sizes, including the ones bound by ``x``.

    Raises:
        TypeError: ``x`` is not a tensor.
        ValueError: wrong number of dimensions or a size that does not match.
    """
    sizes = {} if sizes is None else sizes
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")

    def expected() -> str:  # formatted on failure only: formatting a size would fix it in a compiled graph
        return "(" + ", ".join(str(d) for d in dims) + ")"

    if x.dim() != len(dims):
        raise ValueError(f"{name} must have shape {expected()}, got {tuple(x.shape)}")
    for axis, (want, got) in enumerate(zip(dims, x.shape)):
        if want == "*":
            continue
        if isinstance(want, int):
            if got != want:
                raise ValueError(
                    f"{name} must have shape {expected()}, got {tuple(x.shape)} (dim {axis} should be {want})"
                )
            continue
        if want in sizes and sizes[want] != got:
            raise ValueError(
                f"{name} must have shape {expected()} with {want}={sizes[want]} (from the other inputs), "
                f"got {tuple(x.shape)}"
            )
        sizes[want] = got  # not int(got): that would fix a dynamic size of a compiled graph
    return sizes


def reads_values() -> bool:
    """Whether value checks may read tensors on the host: False while ``torch.compile`` traces.

    A compiled graph cannot branch on a tensor's value without breaking (and synchronising); the
    compiled module checks shapes, dtypes and devices only (validate its inputs upstream).
    """
    return not torch.compiler.is_compiling()


def any_flagged(flags: Sequence[torch.Tensor]) -> bool:
    """Whether any of the 0-dim or 1-dim bool ``flags`` is set: one host read (one sync on a GPU) for all."""
    if not flags:
        return False
    return bool(torch.cat([f.reshape(-1) for f in flags]).any())


def nonfinite_flag(x: torch.Tensor) -> torch.Tensor:
    """0-dim bool, True when ``x`` may hold NaN or Inf (its sum is not finite); no host read.

    A finite sum proves every element finite (NaN and Inf propagate into it); an overflow of
    finite values also gives a non-finite sum, so a set flag calls for :func:`check_finite`.
    """
    if not x.is_floating_point() or x.numel() == 0:
        return torch.zeros((), dtype=torch.bool, device=x.device)
    return ~torch.isfinite(x.sum())


def check_finite(x: torch.Tensor, name: str) -> None:
    """Raise when ``x`` holds NaN or Inf (skipped while ``torch.compile`` traces).

    A finite sum proves every element finite (NaN and Inf propagate into it); only a non-finite
    sum, which an overflow of finite values can also give, pays for the element-wise test. The sum
    is about 20x cheaper than ``isfinite(x).all()``. Cost: one host read (one sync on a GPU).
    """
    if not x.is_floating_point() or x.numel() == 0 or not reads_values():
        return
    if not bool(nonfinite_flag(x)):
        return
    if not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name} contains NaN or Inf values")


def check_same_device_dtype(named: dict[str, torch.Tensor | None], dtype: bool = True) -> None:
    """Raise when the given (non-None) floating tensors live on different devices or dtypes."""
    items = [(k, v) for k, v in named.items() if v is not None]
    if not items:
        return
    ref_name, ref = items[0]
    for k, v in items[1:]:
        if v.device != ref.device:
            raise ValueError(f"{k} is on {v.device} but {ref_name} is on {ref.device}: use one device")
        if dtype and v.is_floating_point() and ref.is_floating_point() and v.dtype != ref.dtype:
            raise ValueError(f"{k} has dtype {v.dtype} but {ref_name} has {ref.dtype}: use one dtype")


def empty_mask_flag(mask: torch.Tensor) -> torch.Tensor:
    """``(B,)`` bool, True for the batch items of a ``(B, N)`` mask without any valid point; no host read."""
    return ~mask.any(dim=1)


def check_mask(
    mask: torch.Tensor | None, batch: int, n: int, name: str, device: torch.device, *, check_empty: bool = True
) -> torch.Tensor:
    """Validate an optional ``(B, N)`` boolean validity mask and return it (all-True if ``None``).

    Raises when the mask has the wrong shape or dtype, lives on another device, or marks a batch
    item as having no valid point (an empty cloud). The last needs a host read: ``check_empty=False``
    leaves it to the caller (:func:`empty_mask_flag`); it is skipped while ``torch.compile`` traces.
    """
    if mask is None:
        return torch.ones(batch, n, dtype=torch.bool, device=device)
    check_shape(mask, [batch, n], name)
    if mask.dtype != torch.bool:
        raise ValueError(f"{name} must be a bool tensor, got {mask.dtype}")
    if mask.device != device:
        raise ValueError(f"{name} is on {mask.device} but the points are on {device}")
    if not check_empty or not reads_values():
        return mask
    empty = empty_mask_flag(mask)
    if bool(empty.any()):
        items = empty.nonzero().flatten().tolist()
        raise ValueError(f"{name} marks no valid point in batch item(s) {items}: empty cloud")
    return mask


def check_points(x: object, name: str, letter: str, sizes: dict[str, int]) -> dict[str, int]:
    """Check a ``(B, N, 3)`` float point cloud: shape, dtype, non-empty, finite."""
    check_shape(x, ["B", letter, 3], name, sizes)
    x = cast(torch.Tensor, x)
    if not x.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got {x.dtype}")
    if x.shape[1] == 0:
        raise ValueError(f"{name} is an empty cloud (0 points)")
    check_finite(x, name)
    return sizes


#: A cloud's coordinates must resolve ``2**-COORDINATE_BITS`` of its extent (see
#: :func:`check_coordinate_scale`; for float32, clouds up to about 32 000 times their extent from
#: the origin).
COORDINATE_BITS = 8


def coordinate_scale_flags(
    points: torch.Tensor, mask: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The quantities of :func:`check_coordinate_scale`, per batch item, without a host read.

    Args:
        points: :math:`(B, N, 3)` float.
        mask: :math:`(B, N)` bool, False for padded points (ignored), or None.

    Returns:
        ``(overflow, coarse, offset, extent)``, each :math:`(B,)`: the two failures (bool) and the
        largest absolute coordinate and the extent (float64).
    """
    with torch.no_grad():
        info = torch.finfo(points.dtype)
        x = points.detach()
        if mask is None:
            low, high = torch.aminmax(x, dim=1)  # (B, 3) each, one pass
        else:
            valid = mask[..., None]
            high, low = x.masked_fill(~valid, -math.inf).amax(1), x.masked_fill(~valid, math.inf).amin(1)
        high, low = high.double(), low.double()
        extent = (high - low).amax(1)  # (B,) longest side of the box; -inf for an item without a valid point
        # The largest |x| is the largest |bound| of the box (0 for an item without a valid point).
        offset = torch.maximum(high.abs(), low.abs()).amax(1).masked_fill(extent < 0, 0.0)  # (B,)
        overflow = offset > math.sqrt(info.max) / 4
        coarse = (extent > 0) & (offset * info.eps > extent * 2.0**-COORDINATE_BITS)
    return overflow, coarse, offset, extent


def check_coordinate_scale(points: torch.Tensor, name: str, mask: torch.Tensor | None = None) -> None:
    """Raise when a cloud's coordinates are too large for its dtype to resolve its geometry.

    Per batch item, over the valid points, with ``|x|`` the largest absolute coordinate, ``e`` the
    cloud's extent (the longest side of its bounding box) and ``eps``/``max`` the dtype's:

    * overflow: ``|x| > sqrt(max) / 4`` (float32: about 4.6e18): squares of the coordinates, and
      squared distances of the uncentred points, overflow to Inf (NaN downstream);
    * resolution: ``e > 0`` and ``|x| * eps > e * 2**-COORDINATE_BITS``: the dtype's step at that
      offset (float32 at 1e4: about 1e-3) is more than 1/256 of the cloud's own extent, so its
      geometry is mostly rounding. A cloud whose points all coincide (``e = 0``) is a defined
      degenerate case and passes.

    One host read (skipped while ``torch.compile`` traces); :func:`coordinate_scale_flags` gives
    the verdict without it.

    Args:
        points: :math:`(B, N, 3)` float, finite.
        name: the argument's name, used in the message.
        mask: :math:`(B, N)` bool, False for padded points (ignored), or None.

    Raises:
        ValueError: naming ``name``, the batch item, the offset and the extent.
    """
    if points.numel() == 0 or not points.is_floating_point() or not reads_values():
        return
    info = torch.finfo(points.dtype)
    overflow, coarse, offset, extent = coordinate_scale_flags(points, mask)
    bad = overflow | coarse
    if not bool(bad.any()):
        return
    item = int(bad.nonzero()[0, 0])
    off, ext = float(offset[item]), float(extent[item])
    if bool(overflow[item]):
        raise ValueError(
            f"{name} has coordinates of magnitude {off:.3g} (batch item {item}): their squares overflow "
            f"{points.dtype} (largest magnitude {math.sqrt(info.max) / 4:.3g}); rescale or re-centre the clouds"
        )
    raise ValueError(
        f"{name} lies {off:.3g} from the origin but spans only {ext:.3g} (batch item {item}): "
        f"{points.dtype} resolves steps of {off * info.eps:.3g} there, more than 1/{2**COORDINATE_BITS} of the "
        f"cloud's extent; subtract a nearby point (in float64) before casting, or pass float64 clouds"
    )


_WARNED_PROJECTED: set[str] = set()


def check_rigid_transform(
    x: object, name: str, batch: int | None = None, *, tol: float | None = None, project: bool = True
) -> torch.Tensor:
    """Check a ``(B, 4, 4)`` rigid transform and return it with near-rotations made exact.

    Ground truth arrives rounded (published poses reach ``max |R^T R - I|`` ~1e-2), so the rotation
    block follows :func:`imatcher_core.gt_rotation.repair_rotations`, the rule every loader uses too:
    kept as it is when orthonormal to the dtype's precision, replaced by the nearest rotation (SVD in
    float64, det +1; a warning, once per argument name) up to ``tol``, refused beyond it. Zeros, a
    scaled matrix, a reflection, a random matrix, a bad last row and an integer tensor all raise.

    Args:
        x: the value to check.
        name: the argument's name, used in the error message.
        batch: the expected batch size B (None: any).
        tol: the largest orthonormality error accepted (None:
            :data:`~imatcher_core.gt_rotation.ROTATION_TOLERANCE`).
        project: False: check only, and return ``x`` itself even when a rotation block is only near-exact
            (no copy, no warning), for a caller that must keep the values as given.

    Returns:
        ``x`` itself when every rotation block is exact to its precision, else a copy (same dtype
        and device) whose projected rotation blocks are exact rotations.

    Raises:
        TypeError: ``x`` is not a tensor.
        ValueError: wrong shape, a non-floating dtype, NaN/Inf, or a transform that is not rigid
            (the message names the first offending batch item).
    """
    check_shape(x, ["B" if batch is None else batch, 4, 4], name)
    x = cast(torch.Tensor, x)
    if not x.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got {x.dtype}")
    check_finite(x, name)
    if x.shape[0] == 0:
        return x
    tol = ROTATION_TOLERANCE if tol is None else tol
    t = x.detach().to(torch.float64)
    repair = repair_rotations(t[:, :3, :3], exact_tolerance(x.dtype), tol)
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=t.dtype, device=t.device)
    row_error = (t[:, 3] - bottom).abs().amax(dim=1)
    scaled = repair.refused & (repair.error > tol)
    problems = [
        (scaled, f"its rotation block is not orthonormal (max |R^T R - I| above {tol:g})"),
        (repair.refused & ~scaled, "its rotation block has det <= 0 (a reflection or a degenerate matrix)"),
        (row_error > tol, "its last row is not [0, 0, 0, 1]"),
    ]
    flags = torch.stack([bad.any() for bad, _ in problems] + [repair.projected.any()]).tolist()  # one sync
    for (bad, what), raised in zip(problems, flags):
        if raised:
            item = int(bad.nonzero()[0, 0])
            raise ValueError(f"{name} is not a rigid transform: in batch item {item}, {what}")
    if not flags[-1] or not project:
        return x
    if name not in _WARNED_PROJECTED:
        _WARNED_PROJECTED.add(name)
        warnings.warn(repair.summary(name) + " (said once per argument name)", RotationProjectedWarning, stacklevel=2)
    out = x.clone()
    out[:, :3, :3] = repair.rotations.to(x.dtype)
    return out
