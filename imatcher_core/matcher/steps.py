"""The iMatcher steps behind one interface: the plain definition or the optimised kernels, chosen once.

:class:`MatcherSteps` names each step of the paper (Sec. 4 "Proposed Method"; equations numbered
as in the compiled paper) with one call signature; :class:`ReferenceSteps` (:mod:`.reference`) and
:class:`FusedSteps` (:mod:`.fused`) implement it. :class:`~imatcher_core.IMatcher` picks one from
``IMatcherConfig.implementation`` at construction (:func:`steps_for`) and calls its steps in the
paper's order; they compute the same function (``tests/test_matcher.py`` checks values and gradients).

The steps take masks ``(B, L)`` bool or None (every point real: the fused kernels then skip every
masking pass; the reference fills an all-True mask). The initial scores come with their shared
dual-softmax normalisers on the fused path (a :class:`~imatcher_core.assignment.DualSoftmax`) and
None on the reference path; each step reads what its path produced.

Shapes: ``B`` batch, ``M`` source points, ``N`` target points, ``d`` the matcher width.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Protocol

from torch import Tensor, nn

from ..assignment import DualSoftmax, masked_dual_softmax
from . import fused, reference
from .reference import EdgeConvWeights
from .results import mask_or_ones

__all__ = ["STEPS", "FusedSteps", "MatcherSteps", "ReferenceSteps", "steps_for"]

#: ``describe(feats (B, L, D), mask) -> (B, L, d)``: the input projection and step 1 for one cloud.
Describe = Callable[[Tensor, Tensor | None], Tensor]


class MatcherSteps(Protocol):
    """The paper's steps, one method each, in order (what :class:`~imatcher_core.IMatcher` calls)."""

    name: str  # the IMatcherConfig.implementation value

    def local_consistency(self, block: EdgeConvWeights | None, feats: Tensor, mask: Tensor | None) -> Tensor:
        """Step 1, Eqs. (3)-(4): EdgeConv descriptors ``h_hat (B, L, d)`` of ``feats (B, L, d)``, 0 on padding.

        ``block`` None (the GCNN ablated): the features as they are, padding zeroed.
        """
        ...

    def describe_pair(
        self, describe: Describe, src_feats: Tensor, tgt_feats: Tensor, src_mask: Tensor | None,
        tgt_mask: Tensor | None,
    ) -> tuple[Tensor, Tensor]:
        """Step 1 for both clouds through ``describe``: ``(B, M, d), (B, N, d)``."""
        ...

    def initial_scores(
        self, src_desc: Tensor, tgt_desc: Tensor, src_mask: Tensor | None, tgt_mask: Tensor | None,
        score_scale: str,
    ) -> tuple[Tensor, DualSoftmax | None]:
        """Step 1, Eq. (5): ``S_hat (B, M, N)`` and its dual-softmax normalisers (None on the reference path)."""
        ...

    def weighted_procrustes(
        self, src_xyz: Tensor, tgt_xyz: Tensor, s_hat: Tensor, dual: DualSoftmax | None, src_mask: Tensor | None,
        tgt_mask: Tensor | None, eps: float,
    ) -> tuple[Tensor, Tensor]:
        """Step 2, Eq. (6): the repositioning transform ``(B, 4, 4)`` guided by S_hat and ``valid (B,)`` bool."""
        ...

    def bilateral_nearest(
        self, warped_src: Tensor, tgt_xyz: Tensor, src_mask: Tensor | None, tgt_mask: Tensor | None
    ) -> tuple[Tensor, Tensor]:
        """Step 2, Eq. (7) both ways: the 3D nearest target of each warped source point and vice versa.

        Returns ``src_pairs (B, M)``, ``tgt_pairs (B, N)`` long.
        """
        ...

    def top1_pairs(
        self, s_hat: Tensor, dual: DualSoftmax | None, src_mask: Tensor | None, tgt_mask: Tensor | None
    ) -> tuple[Tensor, Tensor]:
        """Step 2 ablated (no repositioning): the top-1 scores of S_hat both ways, ``(B, M)``, ``(B, N)`` long."""
        ...

    def spatial_compatibility(
        self, src_xyz: Tensor, tgt_xyz: Tensor, src_pairs: Tensor, tgt_pairs: Tensor, src_mask: Tensor | None,
        tgt_mask: Tensor | None, sigma: Tensor,
    ) -> tuple[Tensor, Tensor]:
        """Step 3, Eqs. (10)-(14): first-order spatial compatibility alpha of both clouds, ``(B, M)``, ``(B, N)``."""
        ...

    def encode_compatibility(
        self, linears: Sequence[nn.Linear], norms: Sequence[nn.BatchNorm1d], alpha: Tensor, mask: Tensor | None
    ) -> Tensor:
        """Step 3, Eq. (15): h2, ``v_hat (B, L, d)`` of ``alpha (B, L)``, 0 on padding."""
        ...

    def matchability_logits(
        self, pair_proj: nn.Linear, h3: nn.Sequential, src_desc: Tensor, tgt_desc: Tensor, src_pairs: Tensor,
        tgt_pairs: Tensor, v_hat: Tensor | None, bilateral: bool,
    ) -> tuple[Tensor, Tensor]:
        """Step 4, Eqs. (8)-(9), (16)-(17): the logits of tau^X ``(B, M)`` and tau^Y ``(B, N)``."""
        ...

    def final_log_scores(
        self, s_hat: Tensor, dual: DualSoftmax | None, src_logit: Tensor, tgt_logit: Tensor,
        src_mask: Tensor | None, tgt_mask: Tensor | None,
    ) -> Tensor:
        """Step 5, Eqs. (18)-(19): ``log S (B, M, N)``, the matchability matrix times the dual softmax of S_hat."""
        ...


class ReferenceSteps:
    """:class:`MatcherSteps` by the plain definition, :mod:`.reference` (``implementation="reference"``)."""

    name = "reference"

    def local_consistency(self, block: EdgeConvWeights | None, feats: Tensor, mask: Tensor | None) -> Tensor:
        """:meth:`MatcherSteps.local_consistency` (:func:`.reference.local_consistency`)."""
        mask = mask_or_ones(mask, feats)
        x = feats if block is None else reference.local_consistency(block, feats, mask)
        return x * mask[..., None].to(x.dtype)

    def describe_pair(
        self, describe: Describe, src_feats: Tensor, tgt_feats: Tensor, src_mask: Tensor | None,
        tgt_mask: Tensor | None,
    ) -> tuple[Tensor, Tensor]:
        """:meth:`MatcherSteps.describe_pair`: one cloud at a time."""
        return describe(src_feats, src_mask), describe(tgt_feats, tgt_mask)

    def initial_scores(
        self, src_desc: Tensor, tgt_desc: Tensor, src_mask: Tensor | None, tgt_mask: Tensor | None,
        score_scale: str,
    ) -> tuple[Tensor, DualSoftmax | None]:
        """:meth:`MatcherSteps.initial_scores` (:func:`.reference.initial_scores`; no normalisers)."""
        return reference.initial_scores(src_desc, tgt_desc, score_scale), None

    def weighted_procrustes(
        self, src_xyz: Tensor, tgt_xyz: Tensor, s_hat: Tensor, dual: DualSoftmax | None, src_mask: Tensor | None,
        tgt_mask: Tensor | None, eps: float,
    ) -> tuple[Tensor, Tensor]:
        """:meth:`MatcherSteps.weighted_procrustes` (:func:`.reference.guided_procrustes`)."""
        return reference.guided_procrustes(
            src_xyz, tgt_xyz, s_hat, mask_or_ones(src_mask, src_xyz), mask_or_ones(tgt_mask, tgt_xyz), eps
        )

    def bilateral_nearest(
        self, warped_src: Tensor, tgt_xyz: Tensor, src_mask: Tensor | None, tgt_mask: Tensor | None
    ) -> tuple[Tensor, Tensor]:
        """:meth:`MatcherSteps.bilateral_nearest` (:func:`.reference.bilateral_nearest`)."""
        return reference.bilateral_nearest(
            warped_src, tgt_xyz, mask_or_ones(src_mask, warped_src), mask_or_ones(tgt_mask, tgt_xyz)
        )

    def top1_pairs(
        self, s_hat: Tensor, dual: DualSoftmax | None, src_mask: Tensor | None, tgt_mask: Tensor | None
    ) -> tuple[Tensor, Tensor]:
        """:meth:`MatcherSteps.top1_pairs` (:func:`.reference.top1_pairs`)."""
        return reference.top1_pairs(s_hat, mask_or_ones(src_mask, s_hat), mask_or_ones(tgt_mask, s_hat.mT))

    def spatial_compatibility(
        self, src_xyz: Tensor, tgt_xyz: Tensor, src_pairs: Tensor, tgt_pairs: Tensor, src_mask: Tensor | None,
        tgt_mask: Tensor | None, sigma: Tensor,
    ) -> tuple[Tensor, Tensor]:
        """:meth:`MatcherSteps.spatial_compatibility` (:func:`.reference.spatial_compatibility`)."""
        src_mask, tgt_mask = mask_or_ones(src_mask, src_xyz), mask_or_ones(tgt_mask, tgt_xyz)
        src_alpha = reference.spatial_compatibility(src_xyz, reference.gather_rows(tgt_xyz, src_pairs), src_mask, sigma)
        tgt_alpha = reference.spatial_compatibility(tgt_xyz, reference.gather_rows(src_xyz, tgt_pairs), tgt_mask, sigma)
        return src_alpha, tgt_alpha

    def encode_compatibility(
        self, linears: Sequence[nn.Linear], norms: Sequence[nn.BatchNorm1d], alpha: Tensor, mask: Tensor | None
    ) -> Tensor:
        """:meth:`MatcherSteps.encode_compatibility` (:func:`.reference.encode_compatibility`)."""
        return reference.encode_compatibility(linears, norms, alpha, mask_or_ones(mask, alpha))

    def matchability_logits(
        self, pair_proj: nn.Linear, h3: nn.Sequential, src_desc: Tensor, tgt_desc: Tensor, src_pairs: Tensor,
        tgt_pairs: Tensor, v_hat: Tensor | None, bilateral: bool,
    ) -> tuple[Tensor, Tensor]:
        """:meth:`MatcherSteps.matchability_logits` (:func:`.reference.matchability_logits`)."""
        return reference.matchability_logits(pair_proj, h3, src_desc, tgt_desc, src_pairs, tgt_pairs, v_hat, bilateral)

    def final_log_scores(
        self, s_hat: Tensor, dual: DualSoftmax | None, src_logit: Tensor, tgt_logit: Tensor,
        src_mask: Tensor | None, tgt_mask: Tensor | None,
    ) -> Tensor:
        """:meth:`MatcherSteps.final_log_scores` (:func:`.reference.final_log_scores`)."""
        return reference.final_log_scores(
            s_hat, src_logit, tgt_logit, mask_or_ones(src_mask, src_logit[..., None]),
            mask_or_ones(tgt_mask, tgt_logit[..., None]),
        )  # fmt: skip


class FusedSteps:
    """:class:`MatcherSteps` by the optimised kernels, :mod:`.fused` (``implementation="fused"``, the default)."""

    name = "fused"

    def local_consistency(self, block: EdgeConvWeights | None, feats: Tensor, mask: Tensor | None) -> Tensor:
        """:meth:`MatcherSteps.local_consistency` (:func:`.fused.local_consistency`), contiguous."""
        x = feats if block is None else fused.local_consistency(block, feats, mask)  # may be a view (channels-first)
        return fused.masked_descriptors(x, mask)

    def describe_pair(
        self, describe: Describe, src_feats: Tensor, tgt_feats: Tensor, src_mask: Tensor | None,
        tgt_mask: Tensor | None,
    ) -> tuple[Tensor, Tensor]:
        """:meth:`MatcherSteps.describe_pair` (:func:`.fused.describe_pair`: small same-sized clouds as one batch)."""
        return fused.describe_pair(describe, src_feats, tgt_feats, src_mask, tgt_mask)

    def initial_scores(
        self, src_desc: Tensor, tgt_desc: Tensor, src_mask: Tensor | None, tgt_mask: Tensor | None,
        score_scale: str,
    ) -> tuple[Tensor, DualSoftmax | None]:
        """:meth:`MatcherSteps.initial_scores` (:func:`.fused.initial_scores`) with the shared normalisers."""
        s_hat = fused.initial_scores(src_desc, tgt_desc, score_scale)
        return s_hat, masked_dual_softmax(s_hat, src_mask, tgt_mask)

    def weighted_procrustes(
        self, src_xyz: Tensor, tgt_xyz: Tensor, s_hat: Tensor, dual: DualSoftmax | None, src_mask: Tensor | None,
        tgt_mask: Tensor | None, eps: float,
    ) -> tuple[Tensor, Tensor]:
        """:meth:`MatcherSteps.weighted_procrustes` (:func:`.fused.guided_procrustes`, from ``dual``)."""
        assert dual is not None  # initial_scores' on this path
        return fused.guided_procrustes(src_xyz, tgt_xyz, dual, src_mask, eps)

    def bilateral_nearest(
        self, warped_src: Tensor, tgt_xyz: Tensor, src_mask: Tensor | None, tgt_mask: Tensor | None
    ) -> tuple[Tensor, Tensor]:
        """:meth:`MatcherSteps.bilateral_nearest` (:func:`.fused.bilateral_nearest`)."""
        return fused.bilateral_nearest(warped_src, tgt_xyz, src_mask, tgt_mask)

    def top1_pairs(
        self, s_hat: Tensor, dual: DualSoftmax | None, src_mask: Tensor | None, tgt_mask: Tensor | None
    ) -> tuple[Tensor, Tensor]:
        """:meth:`MatcherSteps.top1_pairs` (:func:`.fused.top1_pairs`, from ``dual``)."""
        assert dual is not None
        return fused.top1_pairs(s_hat, dual)

    def spatial_compatibility(
        self, src_xyz: Tensor, tgt_xyz: Tensor, src_pairs: Tensor, tgt_pairs: Tensor, src_mask: Tensor | None,
        tgt_mask: Tensor | None, sigma: Tensor,
    ) -> tuple[Tensor, Tensor]:
        """:meth:`MatcherSteps.spatial_compatibility` (:func:`.fused.spatial_compatibility`)."""
        src_alpha = fused.spatial_compatibility(src_xyz, fused.gather_rows(tgt_xyz, src_pairs), src_mask, sigma)
        tgt_alpha = fused.spatial_compatibility(tgt_xyz, fused.gather_rows(src_xyz, tgt_pairs), tgt_mask, sigma)
        return src_alpha, tgt_alpha

    def encode_compatibility(
        self, linears: Sequence[nn.Linear], norms: Sequence[nn.BatchNorm1d], alpha: Tensor, mask: Tensor | None
    ) -> Tensor:
        """:meth:`MatcherSteps.encode_compatibility` (:func:`.fused.encode_compatibility`)."""
        return fused.encode_compatibility(linears, norms, alpha, mask)

    def matchability_logits(
        self, pair_proj: nn.Linear, h3: nn.Sequential, src_desc: Tensor, tgt_desc: Tensor, src_pairs: Tensor,
        tgt_pairs: Tensor, v_hat: Tensor | None, bilateral: bool,
    ) -> tuple[Tensor, Tensor]:
        """:meth:`MatcherSteps.matchability_logits` (:func:`.fused.matchability_logits`)."""
        return fused.matchability_logits(pair_proj, h3, src_desc, tgt_desc, src_pairs, tgt_pairs, v_hat, bilateral)

    def final_log_scores(
        self, s_hat: Tensor, dual: DualSoftmax | None, src_logit: Tensor, tgt_logit: Tensor,
        src_mask: Tensor | None, tgt_mask: Tensor | None,
    ) -> Tensor:
        """:meth:`MatcherSteps.final_log_scores` (:func:`.fused.final_log_scores`, from ``dual``)."""
        assert dual is not None
        return fused.final_log_scores(s_hat, src_logit, tgt_logit, src_mask, tgt_mask, dual)


#: One instance per ``IMatcherConfig.implementation`` value (the steps hold no state).
STEPS: dict[str, MatcherSteps] = {"fused": FusedSteps(), "reference": ReferenceSteps()}


def steps_for(implementation: str) -> MatcherSteps:
    """The :class:`MatcherSteps` of an ``IMatcherConfig.implementation`` value (``"fused"`` or ``"reference"``)."""
    if implementation not in STEPS:
        raise ValueError(f"implementation must be one of {tuple(STEPS)}, got {implementation!r}")
    return STEPS[implementation]
