"""Rigid geometry: the one Procrustes primitive every solver and adapter calls, and SE(3) helpers.

Conventions: a transform ``T`` is a homogeneous ``(..., 4, 4)`` matrix acting on row points as
``p' = p @ R^T + t``; ``weighted_procrustes(src, tgt, w)`` returns the ``T`` that maps ``src`` onto
``tgt``.

References:
    Kabsch, "A solution for the best rotation to relate two sets of vectors", 1976.
    Umeyama, "Least-squares estimation of transformation parameters between two point patterns", 1991.
"""

from __future__ import annotations

import math
from typing import overload

import torch
from torch import Tensor

from ._checks import (
    any_flagged,
    check,
    check_finite,
    check_same_device_dtype,
    check_shape,
    nonfinite_flag,
    reads_values,
)
from .precision import exact_matmul

__all__ = [
    "apply_transform",
    "axis_angle_to_matrix",
    "compose_transforms",
    "invert_transform",
    "make_transform",
    "masked_centroid",
    "procrustes_unchecked",
    "random_rotation",
    "random_transform",
    "recentre_transform",
    "rotation_angle",
    "special_procrustes",
    "weighted_procrustes",
]


class _SpecialProcrustes(torch.autograd.Function):
    """R = argmax_{R in SO(3)} tr(R^T M), with a backward that stays finite for repeated singular values.

    The plain SVD backward divides by ``s_i^2 - s_j^2`` and is infinite whenever two singular values
    coincide (symmetric point sets), although the rotation itself is unique. Differentiating the
    polar decomposition ``M = R P`` instead gives ``dL/dM = R V C V^T`` with
    ``C = F * (B - B^T)``, ``B = V^T R^T G V`` and ``F_ij = 1 / (s'_i + s'_j)`` where ``s'`` are the
    signed singular values (the last one carries ``det``). The denominators vanish only when the
    rotation is genuinely not unique (collinear or coincident points); they are clamped there, and
    such items are reported invalid by :func:`weighted_procrustes`.
    """

    @staticmethod
    def forward(ctx, m: Tensor) -> Tensor:  # type: ignore[override]
        u, s, vh = torch.linalg.svd(m)
        det = torch.det(exact_matmul(u, vh))
        sign = torch.where(det < 0, -torch.ones_like(det), torch.ones_like(det))
        d = torch.ones_like(s)
        d[..., -1] = sign
        r = exact_matmul(u * d[..., None, :], vh)
        ctx.save_for_backward(r, vh, s * d)
        return r

    @staticmethod
    def backward(ctx, grad_r: Tensor) -> Tensor:  # type: ignore[override]
        r, vh, s_signed = ctx.saved_tensors
        v = vh.transpose(-1, -2)
        b = exact_matmul(exact_matmul(vh, r.transpose(-1, -2)), exact_matmul(grad_r, v))
        denom = s_signed[..., :, None] + s_signed[..., None, :]
        scale = s_signed.abs().amax(dim=-1, keepdim=True)[..., None].clamp_min(torch.finfo(r.dtype).tiny)
        floor = scale * (1e3 * torch.finfo(r.dtype).eps)
        denom = torch.where(denom.abs() < floor, floor, denom)
        c = (b - b.transpose(-1, -2)) / denom
        return exact_matmul(exact_matmul(r, v), exact_matmul(c, vh))


def special_procrustes(m: Tensor) -> Tensor:
    """Closest rotation to a matrix: ``argmax_{R in SO(3)} tr(R^T M)`` (reflection-safe).

    Args:
        m: :math:`(..., 3, 3)` matrices.

    Returns:
        :math:`(..., 3, 3)` rotation matrices (det = +1).
    """
    check_shape(m, ["*"] * (m.dim() - 2) + [3, 3], "m")
    batch_shape = m.shape[:-2]
    r = _SpecialProcrustes.apply(m.reshape(-1, 3, 3))
    return r.reshape(*batch_shape, 3, 3)


@overload
def weighted_procrustes(
    src: Tensor, tgt: Tensor, weights: Tensor | None = ..., *, eps: float = ..., return_valid: bool = False
) -> Tensor: ...
@overload
def weighted_procrustes(
    src: Tensor, tgt: Tensor, weights: Tensor | None = ..., *, eps: float = ..., return_valid: bool = True
) -> tuple[Tensor, Tensor]: ...
def weighted_procrustes(
    src: Tensor,
    tgt: Tensor,
    weights: Tensor | None = None,
    *,
    eps: float = 1e-6,
    return_valid: bool = False,
) -> Tensor | tuple[Tensor, Tensor]:
    """Weighted rigid (Kabsch/Umeyama) alignment of paired points, batched and degenerate-safe.

    Minimises ``sum_i w_i ||R src_i + t - tgt_i||^2`` with weights normalised to sum to one.

    Degenerate items give the identity transform and ``valid = False``, with finite (zero)
    gradients: all weights zero, all weighted points coincident, or collinear points (rotation
    about the line is undetermined). An item is degenerate when its weight sum is below ``eps`` or
    when its second singular value of the weighted covariance is below ``max(eps, 64 * machine eps)``
    times the first.

    Args:
        src: :math:`(B, M, 3)` source points.
        tgt: :math:`(B, M, 3)` target points paired row by row with ``src``.
        weights: :math:`(B, M)` non-negative weights, or ``None`` for uniform weights.
        eps: degeneracy threshold (relative, see above).
        return_valid: also return the per-item validity flag.

    Returns:
        :math:`(B, 4, 4)` transforms mapping ``src`` onto ``tgt``; with ``return_valid`` also a
        :math:`(B,)` bool tensor, False for degenerate items.
    """
    sizes = check_shape(src, ["B", "M", 3], "src")
    check_shape(tgt, ["B", "M", 3], "tgt", sizes)
    check_same_device_dtype({"src": src, "tgt": tgt, "weights": weights})
    check(src.is_floating_point(), f"src must be floating point, got {src.dtype}")
    if weights is None:
        weights = torch.ones(src.shape[:2], dtype=src.dtype, device=src.device)
    check_shape(weights, [sizes["B"], sizes["M"]], "weights")
    # One host read for the value checks (none while torch.compile traces); the detailed ones when it flags.
    suspicious = reads_values() and any_flagged(
        [nonfinite_flag(src), nonfinite_flag(tgt), nonfinite_flag(weights), (weights < 0).any()]
    )
    if suspicious:
        check_finite(src, "src")
        check_finite(tgt, "tgt")
        check_finite(weights, "weights")
        check(bool((weights >= 0).all()), "weights must be non-negative")

    transform, valid = procrustes_unchecked(src, tgt, weights, eps)
    if return_valid:
        return transform, valid
    return transform


def procrustes_unchecked(src: Tensor, tgt: Tensor, weights: Tensor, eps: float = 1e-6) -> tuple[Tensor, Tensor]:
    """:func:`weighted_procrustes` without input validation (for internal hot paths).

    Args:
        src: :math:`(B, M, 3)` source points.
        tgt: :math:`(B, M, 3)` their targets.
        weights: :math:`(B, M)` non-negative.
        eps: degeneracy threshold (total weight, spread, collinearity).

    Returns:
        ``(transform (B, 4, 4), valid (B,) bool)``.
    """
    total = weights.sum(dim=1, keepdim=True)  # (B, 1)
    has_weight = total.squeeze(1) > eps
    w = weights / total.clamp_min(eps)  # (B, M)
    src_c = (w[..., None] * src).sum(dim=1)  # (B, 3)
    tgt_c = (w[..., None] * tgt).sum(dim=1)
    src0 = src - src_c[:, None]
    tgt0 = tgt - tgt_c[:, None]
    cov = exact_matmul((src0 * w[..., None]).transpose(1, 2), tgt0)  # (B, 3, 3) = sum_i w_i x_i y_i^T

    sv = torch.linalg.svdvals(cov.detach())
    spread = sv[:, 0] > eps * eps
    rel = max(eps, 64 * torch.finfo(src.dtype).eps)  # float32 round-off alone reaches ~1e-7
    non_collinear = sv[:, 1] > rel * sv[:, 0].clamp_min(torch.finfo(src.dtype).tiny)
    valid = has_weight & spread & non_collinear

    # Degenerate items get a well-conditioned stand-in before the SVD so that neither the forward
    # nor the backward ever sees them; their result is then replaced by the identity.
    eye = torch.eye(3, dtype=src.dtype, device=src.device).expand_as(cov)
    safe_cov = torch.where(valid[:, None, None], cov, eye)
    rot = special_procrustes(safe_cov.transpose(1, 2))  # R = argmax tr(R^T cov^T)
    rot = torch.where(valid[:, None, None], rot, eye)
    trans = tgt_c - exact_matmul(rot, src_c[..., None]).squeeze(-1)
    trans = torch.where(valid[:, None], trans, torch.zeros_like(trans))
    transform = make_transform(rot, trans)
    return transform, valid


def masked_centroid(points: Tensor, mask: Tensor | None = None) -> Tensor:
    """Mean of the valid points of each item: ``(B, N, 3)``, ``(B, N)`` bool or None -> ``(B, 3)``.

    An item without a valid point gives the origin.
    """
    if mask is None:
        return points.mean(dim=1) if points.shape[1] else points.new_zeros(points.shape[0], points.shape[-1])
    weight = mask.to(points.dtype)[..., None]  # (B, N, 1)
    total = torch.where(mask[..., None], points, torch.zeros_like(points)).sum(dim=1)
    return total / weight.sum(dim=1).clamp_min(1.0)


def _wide_dtype(t: Tensor) -> torch.dtype:
    """float64 for float32 (and float64) tensors where the device has it, else the tensor's dtype."""
    return torch.float64 if t.dtype in (torch.float32, torch.float64) and t.device.type != "mps" else t.dtype


def recentre_transform(transform: Tensor, src_origin: Tensor, tgt_origin: Tensor) -> Tensor:
    """A transform between clouds re-expressed relative to new origins: ``T(-o_t) . T . T(o_s)``.

    If ``T`` maps source points ``x`` onto target points ``y``, the result maps ``x - o_s`` onto
    ``y - o_t``: the rotation is unchanged and ``t' = R o_s + t - o_t``. That sum of large terms is
    computed in float64 (for float32 inputs, where the device has it) and rounded once, so a
    transform between two clouds far from the origin keeps its float32 accuracy relative to them.
    ``recentre_transform(T', -o_s, -o_t)`` undoes it.

    Args:
        transform: :math:`(B, 4, 4)` rigid transforms, source -> target.
        src_origin: :math:`(B, 3)` the source's new origin ``o_s``.
        tgt_origin: :math:`(B, 3)` the target's new origin ``o_t``.

    Returns:
        :math:`(B, 4, 4)` in ``transform``'s dtype (differentiable in all three inputs).
    """
    wide = _wide_dtype(transform)
    rot = transform[..., :3, :3]
    t = transform[..., :3, 3].to(wide)
    moved = exact_matmul(rot.to(wide), src_origin.to(wide)[..., None]).squeeze(-1)
    trans = (moved + t - tgt_origin.to(wide)).to(transform.dtype)
    return make_transform(rot, trans)


def make_transform(rotation: Tensor, translation: Tensor) -> Tensor:
    """Assemble :math:`(..., 4, 4)` homogeneous transforms from :math:`(..., 3, 3)` and :math:`(..., 3)`."""
    batch = rotation.shape[:-2]
    out = torch.zeros(*batch, 4, 4, dtype=rotation.dtype, device=rotation.device)
    out[..., :3, :3] = rotation
    out[..., :3, 3] = translation
    out[..., 3, 3] = 1.0
    return out


def apply_transform(transform: Tensor, points: Tensor) -> Tensor:
    """Apply :math:`(..., 4, 4)` (or :math:`(..., 3, 4)`) transforms to :math:`(..., N, 3)` points."""
    rot = transform[..., :3, :3]
    trans = transform[..., :3, 3]
    return exact_matmul(points, rot.transpose(-1, -2)) + trans[..., None, :]


def compose_transforms(first: Tensor, second: Tensor) -> Tensor:
    """The transform applying ``first`` then ``second``: ``second @ first``, :math:`(..., 4, 4)`."""
    return exact_matmul(second, first)


def invert_transform(transform: Tensor) -> Tensor:
    """Inverse of rigid :math:`(..., 4, 4)` transforms (uses ``R^T``, not a general inverse)."""
    rot_t = transform[..., :3, :3].transpose(-1, -2)
    trans = -exact_matmul(rot_t, transform[..., :3, 3:]).squeeze(-1)
    return make_transform(rot_t, trans)


def axis_angle_to_matrix(axis_angle: Tensor) -> Tensor:
    """Rodrigues' formula: :math:`(..., 3)` axis-angle vectors to :math:`(..., 3, 3)` rotations.

    Finite at (and differentiable near) the zero rotation.
    """
    angle = axis_angle.norm(dim=-1, keepdim=True)  # (..., 1)
    small = angle < 1e-8
    safe_angle = torch.where(small, torch.ones_like(angle), angle)
    axis = axis_angle / safe_angle
    x, y, z = axis.unbind(-1)
    zero = torch.zeros_like(x)
    k = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(*axis.shape[:-1], 3, 3)
    sin = torch.sin(angle)[..., None]
    cos = torch.cos(angle)[..., None]
    eye = torch.eye(3, dtype=axis_angle.dtype, device=axis_angle.device).expand_as(k)
    rot = eye + sin * k + (1 - cos) * exact_matmul(k, k)
    # First-order expansion near zero keeps the gradient exact there.
    ax = axis_angle
    k0 = torch.stack(
        [zero, -ax[..., 2], ax[..., 1], ax[..., 2], zero, -ax[..., 0], -ax[..., 1], ax[..., 0], zero], dim=-1
    ).reshape(k.shape)
    return torch.where(small[..., None], eye + k0, rot)


def random_rotation(
    batch: int,
    *,
    max_angle: float | None = None,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
    generator: torch.Generator | None = None,
) -> Tensor:
    """Random rotations, :math:`(B, 3, 3)`.

    Args:
        batch: number of rotations B.
        max_angle: ``None`` draws uniformly (Haar measure) over SO(3) from normalised Gaussian
            quaternions; a value in radians draws a uniformly random axis and an angle
            ``U[0, max_angle]``, as the MVP-RG / RPMNet protocols do.
        dtype: as for ``torch.randn``.
        device: as for ``torch.randn``.
        generator: as for ``torch.randn``.
    """
    gen_device = generator.device if generator is not None else device
    if max_angle is None:
        q = torch.randn(batch, 4, dtype=torch.float64, device=gen_device, generator=generator)
        q = q / q.norm(dim=1, keepdim=True)
        w, x, y, z = q.unbind(1)
        rot = torch.stack(
            [
                1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
                2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
                2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
            ],
            dim=1,
        ).reshape(batch, 3, 3)
    else:
        axis = torch.randn(batch, 3, dtype=torch.float64, device=gen_device, generator=generator)
        axis = axis / axis.norm(dim=1, keepdim=True)
        angle = torch.rand(batch, 1, dtype=torch.float64, device=gen_device, generator=generator) * max_angle
        rot = axis_angle_to_matrix(axis * angle)
    return rot.to(dtype=dtype, device=device if device is not None else rot.device)


def random_transform(
    batch: int,
    *,
    max_angle: float | None = math.pi,
    max_translation: float = 0.5,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
    generator: torch.Generator | None = None,
) -> Tensor:
    """Random rigid transforms :math:`(B, 4, 4)`.

    A rotation as in :func:`random_rotation` and a translation of random direction and length
    ``U[0, max_translation]`` (the MVP-RG ``random_pose``).
    """
    rot = random_rotation(batch, max_angle=max_angle, dtype=torch.float64, device=device, generator=generator)
    gen_device = generator.device if generator is not None else device
    direction = torch.randn(batch, 3, dtype=torch.float64, device=gen_device, generator=generator)
    direction = direction / direction.norm(dim=1, keepdim=True)
    length = torch.rand(batch, 1, dtype=torch.float64, device=gen_device, generator=generator) * max_translation
    out = make_transform(rot, (direction * length).to(rot.device))
    return out.to(dtype=dtype, device=device if device is not None else out.device)


def rotation_angle(rot_a: Tensor, rot_b: Tensor, degrees: bool = True) -> Tensor:
    """Geodesic angle between rotations: ``arccos((tr(R_a^T R_b) - 1) / 2)``, :math:`(...)`.

    Args:
        rot_a: :math:`(..., 3, 3)` rotations (or the rotation blocks of 4x4 transforms).
        rot_b: :math:`(..., 3, 3)` likewise.
        degrees: the angle in degrees (else radians).
    """
    rot_a = rot_a[..., :3, :3]
    rot_b = rot_b[..., :3, :3]
    trace = exact_matmul(rot_a.transpose(-1, -2), rot_b).diagonal(dim1=-2, dim2=-1).sum(-1)
    cos = ((trace - 1) / 2).clamp(-1.0, 1.0)
    angle = torch.arccos(cos)
    return torch.rad2deg(angle) if degrees else angle
