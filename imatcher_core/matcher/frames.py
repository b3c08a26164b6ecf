"""Local frames of a pair of clouds: the matcher computes on coordinates near the origin.

Distances written as ``|a|^2 + |b|^2 - 2 a.b`` (the fused path's GEMMs, ``torch.cdist``) lose
``|a|^2 * eps`` to cancellation: float32 clouds 40-80 m from the origin (KITTI) get centimetre
errors, clouds at 1e3-1e4 units wrong nearest neighbours. Every output of the matcher except the
pre-alignment is invariant under a translation of either cloud (with the GT transform adjusted), so
:class:`~.layer.IMatcher` expresses each cloud relative to its own (masked) centroid before any
geometry and maps the pre-alignment back at the end:

* ``x' = x - o_s``, ``y' = y - o_t`` (exact in floating point when the offset dominates the extent);
* ``gt' = T(-o_t) . gt . T(o_s)`` (:func:`~imatcher_core.geometry.recentre_transform`, in float64);
* the returned pre-alignment ``T = T(o_t) . T' . T(-o_s)``.

The origins are constants (detached): the outputs are translation-invariant, so their gradient
with respect to the points is the same either way. Inputs whose magnitude leaves float32 nothing
to resolve are rejected at the matcher's boundary (:func:`imatcher_core._checks.check_coordinate_scale`,
part of its one fused validation read).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ..geometry import recentre_transform
from .fused import centroid

__all__ = ["LocalFrames"]


@dataclass(frozen=True)
class LocalFrames:
    """The origins of the source and target frames of one batch of pairs."""

    src_origin: Tensor  # (B, 3) masked centroid of the source, detached
    tgt_origin: Tensor  # (B, 3) masked centroid of the target, detached

    @classmethod
    def of(cls, src_xyz: Tensor, tgt_xyz: Tensor, src_mask: Tensor | None, tgt_mask: Tensor | None) -> LocalFrames:
        """The centroid frames of ``src_xyz (B, M, 3)`` and ``tgt_xyz (B, N, 3)`` (masks None: every point real)."""
        with torch.no_grad():
            src_origin = centroid(src_xyz.detach(), src_mask)
            tgt_origin = centroid(tgt_xyz.detach(), tgt_mask)
        return cls(src_origin, tgt_origin)

    def localise(self, src_xyz: Tensor, tgt_xyz: Tensor) -> tuple[Tensor, Tensor]:
        """The clouds in their local frames: ``(B, M, 3), (B, N, 3)``."""
        return src_xyz - self.src_origin[:, None], tgt_xyz - self.tgt_origin[:, None]

    def to_local(self, transform: Tensor | None) -> Tensor | None:
        """A source -> target transform ``(B, 4, 4)`` of the input frames in the local frames (None stays None)."""
        if transform is None:
            return None
        return recentre_transform(transform, self.src_origin.to(transform.dtype), self.tgt_origin.to(transform.dtype))

    def to_input(self, transform: Tensor) -> Tensor:
        """A source -> target transform ``(B, 4, 4)`` of the local frames in the input frames."""
        return recentre_transform(transform, -self.src_origin.to(transform.dtype), -self.tgt_origin.to(transform.dtype))

    def pre_alignment(
        self, transform: Tensor, *, repositioned: bool, local_gt: Tensor | None, gt: Tensor | None
    ) -> Tensor:
        """The pre-alignment to report, in the input frames: ``(B, 4, 4)``.

        ``gt`` itself when the warp was the GT (``transform is local_gt``, bit for bit); the
        identity unchanged without repositioning (no warp was used); else :meth:`to_input`.
        """
        if gt is not None and transform is local_gt:
            return gt
        if not repositioned:
            return transform
        return self.to_input(transform)
