"""The one rule for ground-truth rotations as datasets publish them: near rotations are projected, others refused.

Published poses are rounded. BOP19's TUD-L test targets store ``cam_R_m2c`` with an orthonormality
error ``max |R^T R - I|`` of median 3.1e-3 and up to 7.8e-3 (600 poses); files written with 8
significant digits are near 1e-8, float32 arrays near 1e-7. A loader that demanded float
precision would refuse the real dataset; one that took the matrices as they are would feed the gap
loss, the metrics and the pre-alignment a slightly scaled, sheared "rotation".

So every place ground truth enters (the TUD-L and MVP-RG loaders, ``gt_transform`` of the matcher,
the gap loss and each adapter's ``set_ground_truth``-style entry) applies :func:`repair_rotations`:

* ``max |R^T R - I| <= exact_tolerance(dtype)`` (1e-6 in float64, 1e-5 in lower precision): kept
  bit for bit, already a rotation at its precision;
* up to :data:`ROTATION_TOLERANCE` (2e-2, 2.5 times the worst published TUD-L pose, ours): replaced
  by the nearest rotation (polar decomposition by SVD in float64, det +1) and counted, so that callers can say how many
  and how far;
* beyond it (a matrix scaled by more than about 1 %, sheared, random), ``det R <= 0`` (a reflection
  or a degenerate matrix), NaN or Inf: refused, and the caller's message names the item.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = [
    "ROTATION_TOLERANCE",
    "RotationProjectedWarning",
    "RotationRepair",
    "RotationStats",
    "exact_tolerance",
    "repair_rotations",
]

ROTATION_TOLERANCE = 2e-2
"""Largest orthonormality error ``max |R^T R - I|`` accepted (and projected) in ground truth (ours).

Real annotations reach ~1e-2 (BOP19 TUD-L: up to 7.8e-3); a uniform scale ``s`` gives about
``2 |s - 1|``, so matrices scaled by more than 1 % are refused.
"""


class RotationProjectedWarning(UserWarning):
    """Ground-truth rotations were not orthonormal to their precision and were replaced by the nearest rotation."""


def exact_tolerance(dtype: torch.dtype) -> float:
    """Orthonormality error up to which a rotation is kept as it is: 1e-6 for float64, else 1e-5."""
    return 1e-6 if dtype == torch.float64 else 1e-5


@dataclass(frozen=True)
class RotationRepair:
    """What :func:`repair_rotations` found and did, for ``M`` matrices.

    Attributes:
        rotations: :math:`(M, 3, 3)` float64, the matrices with the projected ones replaced.
        error: :math:`(M,)` float64, each input's ``max |R^T R - I|`` (NaN for a non-finite matrix).
        det: :math:`(M,)` float64, each input's determinant.
        projected: :math:`(M,)` bool, replaced by the nearest rotation.
        refused: :math:`(M,)` bool, not a rotation under the rule (see the module docstring).
    """

    rotations: Tensor
    error: Tensor
    det: Tensor
    projected: Tensor
    refused: Tensor

    def reason(self, i: int, tol: float = ROTATION_TOLERANCE) -> str:
        """Why item ``i`` is refused, in words (for an error message)."""
        err, det = float(self.error[i]), float(self.det[i])
        if not (err == err and det == det):  # NaN
            return "non-finite entries (NaN or inf)"
        if det < 0 and err <= tol:
            kind = "a reflection"
        elif det <= 0:
            kind = "det <= 0"
        else:
            kind = "not orthonormal"
        return f"not a rotation matrix ({kind}: max |R^T R - I| = {err:.3g}, det = {det:.4g}, tolerance {tol:g})"

    def summary(self, what: str) -> str:
        """One line saying how many of ``what`` were projected and the largest error among them."""
        count = int(self.projected.sum())
        worst = float(self.error[self.projected].max()) if count else 0.0
        return (f"{what}: {count} of {self.projected.numel()} rotation(s) were not orthonormal to their precision "
                f"(largest max |R^T R - I| = {worst:.3g}, accepted up to {ROTATION_TOLERANCE:g}) and were replaced "
                f"by the nearest rotation")


@dataclass
class RotationStats:
    """How many ground-truth rotations a dataset read, and how many it projected (``imatcher data-stats``).

    Attributes:
        read: rotations read.
        projected: of those, replaced by the nearest rotation.
        largest_error: the largest ``max |R^T R - I|`` among the projected ones (0 when none).
        files: files with at least one projected rotation.
    """

    read: int = 0
    projected: int = 0
    largest_error: float = 0.0
    files: int = 0

    def add(self, repair: RotationRepair | None) -> None:
        """Count one file's :class:`RotationRepair` (None: a file without rotations)."""
        if repair is None:
            return
        count = int(repair.projected.sum())
        self.read += repair.projected.numel()
        if count:
            self.projected += count
            self.files += 1
            self.largest_error = max(self.largest_error, float(repair.error[repair.projected].max()))

    def describe(self) -> str:
        """One line for a report."""
        if not self.projected:
            return f"GT rotations: {self.read} read, all orthonormal to float64 precision"
        return (f"GT rotations: {self.read} read, {self.projected} projected to the nearest rotation in {self.files} "
                f"file(s) (largest max |R^T R - I| = {self.largest_error:.3g}, accepted up to {ROTATION_TOLERANCE:g})")


def _nearest_rotation(m: Tensor) -> Tensor:
    """:math:`(M, 3, 3)` the rotation nearest to each matrix in Frobenius norm: ``U diag(1, 1, det) V^T``.

    Ground truth needs no gradient, so this is the plain SVD form (the differentiable one, safe for
    repeated singular values, is :func:`imatcher_core.geometry.special_procrustes`).
    """
    u, _, vh = torch.linalg.svd(m)
    d = torch.ones(m.shape[0], 3, dtype=m.dtype, device=m.device)
    d[:, 2] = torch.sign(torch.linalg.det(u @ vh))
    return (u * d[:, None, :]) @ vh


def repair_rotations(
    rotations: Tensor, exact_tol: float | None = None, tol: float = ROTATION_TOLERANCE
) -> RotationRepair:
    """Classify and project near-rotations (see the module docstring for the rule).

    Args:
        rotations: :math:`(M, 3, 3)` floating matrices (any dtype and device; computed in float64).
        exact_tol: error up to which a matrix is kept as it is (None: :func:`exact_tolerance` of the
            input's dtype).
        tol: the largest error that is projected rather than refused.

    Returns:
        A :class:`RotationRepair`; ``rotations`` in it is float64 on the input's device.
    """
    if exact_tol is None:
        exact_tol = exact_tolerance(rotations.dtype)
    r = rotations.detach().to(torch.float64)
    eye = torch.eye(3, dtype=r.dtype, device=r.device)
    finite = torch.isfinite(r).flatten(1).all(dim=1)
    safe = torch.where(finite[:, None, None], r, eye)
    error = (safe.transpose(1, 2) @ safe - eye).abs().amax(dim=(1, 2))
    det = torch.linalg.det(safe)
    error = torch.where(finite, error, torch.full_like(error, float("nan")))
    det = torch.where(finite, det, torch.full_like(det, float("nan")))
    refused = ~finite | ~(error <= tol) | ~(det > 0)
    projected = ~refused & (error > exact_tol)
    if r.shape[0] and bool(projected.any()):
        keep = projected[:, None, None]
        r = torch.where(keep, _nearest_rotation(torch.where(keep, safe, eye)), r)
    return RotationRepair(r, error, det, projected, refused)
