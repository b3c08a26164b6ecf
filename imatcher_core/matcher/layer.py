"""The iMatcher layer: local-to-global geometric-consistency matching (paper, section "Proposed Method").

:class:`IMatcher` runs the paper's steps in order; each step calls either the plain definition
(:mod:`.reference`, one function per equation) or the optimised kernels (:mod:`.fused`, the
default), chosen by ``IMatcherConfig.implementation``. The two compute the same function
(``tests/test_matcher.py`` checks values and gradients). The parameter-holding blocks are
:class:`LocalConsistency` (GCNN, h1), :class:`SpatialCompatibility` (sigma, h2) and
:class:`MatchabilityHead` (h3) (:mod:`.blocks`); the results :mod:`.results`; the input checks
:mod:`.validation` (one host read per call; none with ``IMatcherConfig(validate=False)`` or under
``torch.compile``).

Shapes: ``B`` batch, ``M`` source points, ``N`` target points, ``D`` input feature width, ``d`` the
matcher width (``IMatcherConfig.feature_dim``), ``k`` graph neighbours.

Choices where the paper is silent:

* Input projection: ``Linear(D, d)`` when ``D != d`` (or when the GCNN is ablated), identity
  otherwise (the paper writes F in R^{M x D} but feeds d-wide features to the GCNN).
* kNN graph: neighbours in descriptor space exclude the point itself; padded points never enter.
* GroupNorm in h1: 8 groups (``num_groups``), statistics over all real (point, neighbour) edges of
  one cloud and the channels of a group (PyTorch's GroupNorm on a ``(C, M, k)`` map, restricted to
  real points); a point without any real neighbour pools to 0.
* Guided Procrustes (the paper: "a differentiable weighted SVD" guided by S_hat): soft targets
  ``y_bar_i = sum_j P_ij y_j / sum_j P_ij`` with ``P`` the dual softmax of ``S_hat``, weights
  ``w_i = sum_j P_ij`` (high for confident, mutual rows); a degenerate estimate is reported in
  ``pre_alignment_valid``.
* The target side of the bilateral matching mirrors the source side (the paper: "in the same way").
* ``sigma = exp(log_sigma)``, learned, initialised to ``sigma_init``.
* BatchNorm in h2 pools the real points of both clouds (one set of statistics per forward);
  :meth:`IMatcher.forward_chunked` keeps that for a batch processed in slices (GeoTransformer's
  patch chunks): one set of statistics and one running update over all slices.
* h3 has ReLU between its four layers and no normalisation (the paper names no activation).
* Ablations (the paper gives the rows, not the replacements): without the GCNN, S_hat comes from
  the input projection alone; without bilateral matching, the paired feature ``h^{X<-Y}`` is a
  linear map of the point's own descriptor (LightGlue-style matchability); without global
  consistency, ``v_hat`` is dropped from h3's input (alpha is still reported); without
  repositioning, pairs are the top-1 scores of S_hat both ways (the paper's "top-1 score search").
* Padding (batches of clouds of different sizes): padded points take no part in any softmax, mean
  (alpha averages over the real points, ``j = i`` included, as the paper's sum over all M) or
  statistic; padded rows/columns of S hold ``MASKED_LOG_SCORE`` in the log domain (0 in S).
* Precision: under ``torch.autocast`` the layer runs in its parameters' dtype (half-precision
  inputs are cast up); on the fused path the learned GEMMs follow
  ``torch.set_float32_matmul_precision`` while the geometry stays in full float32
  (:mod:`imatcher_core.precision`). Parameters in float16/bfloat16 (``.half()``,
  ``.bfloat16()``) raise a ``ValueError`` naming the dtype (float32 and float64 only).
* Frames: each cloud is expressed relative to its own masked centroid before any geometry (the
  GT transform with them, the pre-alignment mapped back; :mod:`.frames`), so float32 results do
  not depend on where the clouds lie; clouds too far from the origin for their dtype to resolve
  (``|x| eps`` above 1/256 of the extent) or with overflowing squares raise a ``ValueError``
  naming the argument. A degenerate guided Procrustes falls back to the identity of the local
  frames, i.e. the translation aligning the centroids (``pre_alignment_valid`` False).
* A batch of 0 pairs gives a :class:`MatchResult` of batch size 0 (connected to the inputs and
  parameters, zero gradients).

Where we deviate from the paper:

* Only when chosen, ``IMatcherConfig(score_scale="sqrt_d")``: initial scores
  ``S_hat = <h_i, h_j> / sqrt(d)`` (the DCP/GeoTransformer scaling; at d = 256 it divides the dual
  softmax's initial logits by 16). The default, ``"none"``, is the paper's ``S_hat_ij = (h_i)^T h_j``.
  Every use of S_hat (the guided Procrustes and the dual softmax of the final S) sees the chosen one.
* Distances in FOSC are ``sqrt(max(d^2, eps))`` (eps the dtype's), so that the gradient stays
  finite at 0: distances below ``sqrt(eps)`` read as ``sqrt(eps)``.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from .._checks import (
    check,
)
from ..assignment import (
    MASKED_LOG_SCORE,
    DualSoftmax,
    log_dual_softmax_assignment,
    masked_dual_softmax,
    pair_mask_or_none,
)
from ..geometry import apply_transform
from ..precision import autocast_enabled
from . import fused, reference
from .blocks import LocalConsistency, MatchabilityHead, SpatialCompatibility
from .config import ABLATIONS, PRESETS, IMatcherConfig
from .frames import LocalFrames
from .fused import spatial_consistency
from .results import MatchResult, MatchState, empty_result, mask_or_ones
from .validation import validate_inputs

__all__ = [
    "ABLATIONS",
    "MASKED_LOG_SCORE",
    "PRESETS",
    "IMatcher",
    "IMatcherConfig",
    "LocalConsistency",
    "MatchResult",
    "MatchState",
    "MatchabilityHead",
    "SpatialCompatibility",
    "log_dual_softmax_assignment",
    "spatial_consistency",
]


# ----------------------------------------------------------------------------------------------
# The layer


def _lift_half(t: Tensor | None, dtype: torch.dtype) -> Tensor | None:
    """``t`` cast to ``dtype`` when it is a float16/bfloat16 tensor (what autocast hands the matcher), else ``t``."""
    half = isinstance(t, Tensor) and t.dtype in (torch.float16, torch.bfloat16)
    return t.to(dtype) if half else t


class IMatcher(nn.Module):
    """iMatcher: a drop-in replacement for a Sinkhorn layer that returns a soft assignment S.

    Example:
        >>> import torch
        >>> from imatcher_core import IMatcher, IMatcherConfig
        >>> matcher = IMatcher(IMatcherConfig(feature_dim=32, k=4)).eval()
        >>> src, tgt = torch.randn(2, 40, 3), torch.randn(2, 50, 3)
        >>> out = matcher(src, tgt, torch.randn(2, 40, 32), torch.randn(2, 50, 32))
        >>> out.scores.shape, out.src_matchability.shape
        (torch.Size([2, 40, 50]), torch.Size([2, 40]))
    """

    def __init__(self, config: IMatcherConfig | None = None, **overrides: Any) -> None:
        super().__init__()
        config = config or IMatcherConfig()
        if overrides:
            config = config.replace(**overrides)
        self.config = config
        d = config.feature_dim
        in_dim = config.input_dim or d
        self.input_proj: nn.Module = nn.Linear(in_dim, d) if (in_dim != d or not config.use_gcnn) else nn.Identity()
        self.local = LocalConsistency(d, config.k, config.num_groups) if config.use_gcnn else None
        # Bilateral matching: W [h_i, h_i~] + b (Eq. imatcher_linear_proj); ablated: W h_i + b.
        self.pair_proj = nn.Linear(2 * d if config.use_bilateral else d, d)
        self.compat = SpatialCompatibility(d, config.sigma_init) if config.use_global_consistency else None
        head_in = d * (2 if config.use_global_consistency else 1)
        self.matchability = MatchabilityHead(head_in, d)

    # -- validation ------------------------------------------------------------------------
    def _validate(
        self,
        src_xyz: Tensor,
        tgt_xyz: Tensor,
        src_feats: Tensor,
        tgt_feats: Tensor,
        src_mask: Tensor | None,
        tgt_mask: Tensor | None,
        gt_transform: Tensor | None,
    ) -> tuple[Tensor | None, Tensor | None, Tensor | None]:
        """:func:`.validation.validate_inputs`: the masks as given (None: all real) and the GT, near-rotations exact."""
        return validate_inputs(self, src_xyz, tgt_xyz, src_feats, tgt_feats, src_mask, tgt_mask, gt_transform)


    # -- the paper's steps -------------------------------------------------------------------
    @property
    def is_fused(self) -> bool:
        """Whether the steps run the optimised kernels (:mod:`.fused`) rather than :mod:`.reference`."""
        return self.config.implementation == "fused"

    def describe(self, feats: Tensor, mask: Tensor | None) -> Tensor:
        """Step 1, local descriptors h_hat: ``(B, M, D)`` features -> contiguous ``(B, M, d)`` (zeros on padding).

        ``mask`` None: every point is real (the fused path then skips every masking pass).
        """
        x = self.input_proj(feats)
        if self.is_fused:
            if self.local is not None:
                x = fused.local_consistency(self.local, x, mask)  # may be a (B, M, d) view of channels-first memory
            return fused.masked_descriptors(x, mask)
        mask = mask_or_ones(mask, feats)
        if self.local is not None:
            x = reference.local_consistency(self.local, x, mask)
        return x * mask[..., None].to(x.dtype)

    def describe_pair(
        self, src_feats: Tensor, tgt_feats: Tensor, src_mask: Tensor | None, tgt_mask: Tensor | None
    ) -> tuple[Tensor, Tensor]:
        """Step 1 for both clouds: ``(B, M, D), (B, N, D) -> (B, M, d), (B, N, d)``."""
        if self.is_fused:
            return fused.describe_pair(self.describe, src_feats, tgt_feats, src_mask, tgt_mask)
        return self.describe(src_feats, src_mask), self.describe(tgt_feats, tgt_mask)

    def pairs(
        self,
        src_xyz: Tensor,
        tgt_xyz: Tensor,
        s_hat: Tensor | None,
        dual: DualSoftmax | None,
        src_mask: Tensor | None,
        tgt_mask: Tensor | None,
        gt_transform: Tensor | None,
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Step 2, repositioning + bilateral 3D nearest neighbours (or the top-1 scores of S_hat when ablated).

        Args:
            src_xyz: :math:`(B, M, 3)`.
            tgt_xyz: :math:`(B, N, 3)`.
            s_hat: :math:`(B, M, N)`; may be None when the GT transform warps (not read then).
            dual: the shared dual-softmax normalisers (fused path), None on the reference path (or
                with ``s_hat``).
            src_mask: :math:`(B, M)` or None (every point real).
            tgt_mask: :math:`(B, N)` or None.
            gt_transform: :math:`(B, 4, 4)` or None; replaces the estimate in training.

        Returns:
            ``transform (B, 4, 4)``, ``valid (B,)`` bool, ``src_pairs (B, M)``, ``tgt_pairs (B, N)`` long.
        """
        cfg = self.config
        valid = torch.ones(src_xyz.shape[0], dtype=torch.bool, device=src_xyz.device)
        if not cfg.use_repositioning:
            transform = torch.eye(4, dtype=src_xyz.dtype, device=src_xyz.device).repeat(src_xyz.shape[0], 1, 1)
            if dual is not None:
                return transform, valid, *fused.top1_pairs(s_hat, dual)
            return transform, valid, *reference.top1_pairs(
                s_hat, mask_or_ones(src_mask, src_xyz), mask_or_ones(tgt_mask, tgt_xyz)
            )
        if self.training and gt_transform is not None and cfg.use_gt_in_training:
            transform = gt_transform
        elif dual is not None:
            transform, valid = fused.guided_procrustes(src_xyz, tgt_xyz, dual, src_mask, cfg.procrustes_eps)
        else:
            transform, valid = reference.guided_procrustes(
                src_xyz, tgt_xyz, s_hat, mask_or_ones(src_mask, src_xyz), mask_or_ones(tgt_mask, tgt_xyz),
                cfg.procrustes_eps,
            )
        warped = apply_transform(transform, src_xyz)
        if self.is_fused:
            return transform, valid, *fused.mutual_nearest(warped, tgt_xyz, src_mask, tgt_mask)
        return transform, valid, *reference.bilateral_nearest(
            warped, tgt_xyz, mask_or_ones(src_mask, src_xyz), mask_or_ones(tgt_mask, tgt_xyz)
        )

    def consistency(
        self, src_xyz: Tensor, tgt_xyz: Tensor, src_pairs: Tensor, tgt_pairs: Tensor, src_mask: Tensor | None,
        tgt_mask: Tensor | None,
    ) -> tuple[Tensor, Tensor]:
        """Step 3, FOSC alpha of both clouds, ``(B, M)`` and ``(B, N)`` (Eq. imatcher_alpha_mean).

        Always reported; differentiable only when global consistency is enabled (sigma is learned).
        """
        gather = fused.gather_rows if self.is_fused else reference.batch_gather
        alpha = spatial_consistency if self.is_fused else reference.fosc_alpha
        if not self.is_fused:
            src_mask, tgt_mask = mask_or_ones(src_mask, src_xyz), mask_or_ones(tgt_mask, tgt_xyz)
        sigma = (
            self.compat.sigma
            if self.compat is not None
            else torch.tensor(self.config.sigma_init, device=src_xyz.device)
        )
        with torch.set_grad_enabled(torch.is_grad_enabled() and self.compat is not None):
            src_alpha = alpha(src_xyz, gather(tgt_xyz, src_pairs), src_mask, sigma)
            tgt_alpha = alpha(tgt_xyz, gather(src_xyz, tgt_pairs), tgt_mask, sigma)
        return src_alpha, tgt_alpha

    def initial_scores(
        self, src_desc: Tensor, tgt_desc: Tensor, src_mask: Tensor | None, tgt_mask: Tensor | None
    ) -> tuple[Tensor, DualSoftmax | None]:
        """S_hat ``(B, M, N)`` (Eq. imatcher_eq_intermediate_matrix) and, on the fused path, its shared normalisers."""
        if self.is_fused:
            s_hat = fused.initial_scores(src_desc, tgt_desc, self.config.score_scale)
            return s_hat, masked_dual_softmax(s_hat, src_mask, tgt_mask)
        return reference.initial_scores(src_desc, tgt_desc, self.config.score_scale), None

    @property
    def batch_statistics(self) -> bool:
        """Whether h2's BatchNorms normalise with the statistics of their input (training mode).

        Then the samples of a batch are not independent: a batch processed in slices must go through
        :meth:`forward_chunked` to be normalised as one.
        """
        return self.compat is not None and any(n.training or n.running_var is None for n in self.compat.norms)

    def prepare(
        self,
        src_xyz: Tensor,
        tgt_xyz: Tensor,
        src_feats: Tensor,
        tgt_feats: Tensor,
        src_mask: Tensor | None,
        tgt_mask: Tensor | None,
        gt_transform: Tensor | None,
        *,
        keep_scores: bool = True,
    ) -> MatchState:
        """Stage A, steps 1-3 (descriptors, S_hat, repositioning + bilateral pairs, alpha) on checked inputs.

        Each sample of the batch independently of the others (h2, whose BatchNorm couples them in
        training, is :meth:`encode_consistency`).

        Args:
            src_xyz: :math:`(B, M, 3)`.
            tgt_xyz: :math:`(B, N, 3)`.
            src_feats: :math:`(B, M, D)`.
            tgt_feats: :math:`(B, N, D)`.
            src_mask: :math:`(B, M)` bool (as :meth:`forward` checks them), or None: every point real (no
                masking pass; an all-True mask computes the same function).
            tgt_mask: :math:`(B, N)` bool or None.
            gt_transform: :math:`(B, 4, 4)` or None.
            keep_scores: keep S_hat and its normalisers in the state; else only per-point tensors are
                kept and :meth:`finish` recomputes them.

        Returns:
            The :class:`MatchState`.
        """
        cfg = self.config
        # Each cloud relative to its centroid (float32 distances far from the origin; see .frames).
        frames = LocalFrames.of(src_xyz, tgt_xyz, src_mask, tgt_mask)
        given_gt, gt_transform = gt_transform, frames.to_local(gt_transform)
        src_xyz, tgt_xyz = frames.localise(src_xyz, tgt_xyz)

        # 1. Local consistency (GCNN) -> S_hat; the fused path shares its dual-softmax normalisers.
        src_desc, tgt_desc = self.describe_pair(src_feats, tgt_feats, src_mask, tgt_mask)
        warp_with_gt = cfg.use_repositioning and self.training and gt_transform is not None and cfg.use_gt_in_training
        s_hat, dual = None, None
        if keep_scores or not warp_with_gt:  # step 2 reads S_hat unless it warps with the GT
            s_hat, dual = self.initial_scores(src_desc, tgt_desc, src_mask, tgt_mask)

        # 2. Repositioning (guided Procrustes) + bilateral 3D nearest neighbours.
        transform, valid, src_pairs, tgt_pairs = self.pairs(
            src_xyz, tgt_xyz, s_hat, dual, src_mask, tgt_mask, gt_transform
        )

        # 3. Global consistency: FOSC alpha.
        src_alpha, tgt_alpha = self.consistency(src_xyz, tgt_xyz, src_pairs, tgt_pairs, src_mask, tgt_mask)
        return MatchState(
            src_mask=src_mask, tgt_mask=tgt_mask, src_desc=src_desc, tgt_desc=tgt_desc, transform=transform,
            valid=valid, src_pairs=src_pairs, tgt_pairs=tgt_pairs, src_alpha=src_alpha, tgt_alpha=tgt_alpha,
            initial_scores=s_hat if keep_scores else None, dual=dual if keep_scores else None,
            frames=frames, given_gt=given_gt, local_gt=gt_transform,
        )  # fmt: skip

    def encode_consistency(self, alpha: Tensor, mask: Tensor | None) -> Tensor | None:
        """Stage B, h2: ``v_hat (B, L, d)`` of alpha ``(B, L)`` on its real points; None without global consistency.

        In training, one BatchNorm call per layer: one set of statistics over every real point passed
        in, and one running-statistics update, whatever ``B`` and ``L`` hold.
        """
        if self.compat is None:
            return None
        if self.is_fused:
            return fused.h2_encode(self.compat.linears, self.compat.norms, alpha, mask)
        return reference.h2(self.compat.linears, self.compat.norms, alpha, mask_or_ones(mask, alpha))

    def matchability_logits(
        self, src_desc: Tensor, tgt_desc: Tensor, src_pairs: Tensor, tgt_pairs: Tensor, v_hat: Tensor | None
    ) -> tuple[Tensor, Tensor]:
        """Step 4, logits of tau^X ``(B, M)`` and tau^Y ``(B, N)``: h3 of ``[v_hat_i, W [h_i, h_i~] + b]``.

        Args:
            src_desc: :math:`(B, M, d)` h_hat^X.
            tgt_desc: :math:`(B, N, d)` h_hat^Y.
            src_pairs: :math:`(B, M)` long, the target paired with each source point (i~).
            tgt_pairs: :math:`(B, N)` long.
            v_hat: :math:`(B, M + N, d)` h2 of both clouds' alpha (:meth:`encode_consistency`), or
                None without global consistency.

        Returns:
            ``(src_logit, tgt_logit)``.
        """
        impl = fused if self.is_fused else reference
        return impl.matchability_logits(
            self.pair_proj, self.matchability.mlp, src_desc, tgt_desc, src_pairs, tgt_pairs, v_hat,
            self.config.use_bilateral,
        )  # fmt: skip

    def finish(self, state: MatchState, v_hat: Tensor | None) -> MatchResult:
        """Stage C, steps 4-5: matchability tau and the fusion S of Eq. (imatcher_eq_softmax).

        Args:
            state: :meth:`prepare`'s output.
            v_hat: :math:`(B, M + N, d)`, :meth:`encode_consistency` of ``state.consistency_input()``
                (alone or concatenated with other states'), or None.

        Returns:
            The :class:`MatchResult`.
        """
        src_mask, tgt_mask = state.src_mask, state.tgt_mask
        s_hat, dual = state.initial_scores, state.dual
        if s_hat is None:
            s_hat, dual = self.initial_scores(state.src_desc, state.tgt_desc, src_mask, tgt_mask)

        # 4. Matchability tau = Sigmoid(h3([h2(alpha), h^{X<-Y}])) (Eq. imatcher_eq_tau).
        src_logit, tgt_logit = self.matchability_logits(
            state.src_desc, state.tgt_desc, state.src_pairs, state.tgt_pairs, v_hat
        )

        # 5. Fusion: S = (tau^X tau^Y^T) o softmax_row(S_hat) o softmax_col(S_hat) (Eq. imatcher_eq_softmax).
        if dual is not None:
            log_scores = log_dual_softmax_assignment(
                s_hat, F.logsigmoid(src_logit), F.logsigmoid(tgt_logit), src_mask, tgt_mask, normalisers=dual
            )
        else:
            log_scores = reference.final_log_scores(
                s_hat, src_logit, tgt_logit, mask_or_ones(src_mask, src_logit[..., None]),
                mask_or_ones(tgt_mask, tgt_logit[..., None]),
            )  # fmt: skip
        pair_mask = pair_mask_or_none(src_mask, tgt_mask, s_hat) if dual is None else dual.pair_mask

        def real(x: Tensor, mask: Tensor | None, fill: float) -> Tensor:
            return x if mask is None else x.masked_fill(~mask, fill)

        return MatchResult(
            scores=log_scores.exp(),
            log_scores=log_scores,
            initial_scores=s_hat if pair_mask is None else s_hat.masked_fill(~pair_mask, 0.0),
            src_matchability=real(torch.sigmoid(src_logit), src_mask, 0.0),
            tgt_matchability=real(torch.sigmoid(tgt_logit), tgt_mask, 0.0),
            src_consistency=state.src_alpha,
            tgt_consistency=state.tgt_alpha,
            pre_alignment=state.frames.pre_alignment(
                state.transform, repositioned=self.config.use_repositioning, local_gt=state.local_gt, gt=state.given_gt
            ),
            pre_alignment_valid=state.valid,
            src_pairs=real(state.src_pairs, src_mask, -1),
            tgt_pairs=real(state.tgt_pairs, tgt_mask, -1),
            src_descriptors=state.src_desc,
            tgt_descriptors=state.tgt_desc,
            src_mask=mask_or_ones(src_mask, state.src_alpha),
            tgt_mask=mask_or_ones(tgt_mask, state.tgt_alpha),
        )

    def forward_chunked(
        self,
        src_xyz: Tensor,
        tgt_xyz: Tensor,
        src_feats: Tensor,
        tgt_feats: Tensor,
        *,
        src_mask: Tensor | None = None,
        tgt_mask: Tensor | None = None,
        gt_transform: Tensor | None = None,
        chunk_size: int,
        reduce: Callable[[MatchResult, slice], Any] | None = None,
        recompute: bool = False,
    ) -> list[Any]:
        """:meth:`forward` over slices of ``chunk_size`` samples of the batch, as one batch.

        With batch statistics (:attr:`batch_statistics`, training), h2 runs once over the alphas of
        every slice: its BatchNorm takes one set of statistics over all real points of the batch and
        updates its running statistics once, whatever ``chunk_size``; steps 1-3 and 4-5 run per slice
        (:meth:`prepare`, :meth:`finish`), keeping only per-point tensors between them. Otherwise
        each slice is an independent :meth:`forward`.

        Args:
            src_xyz: :math:`(B, M, 3)`.
            tgt_xyz: :math:`(B, N, 3)`.
            src_feats: :math:`(B, M, D)`.
            tgt_feats: :math:`(B, N, D)`.
            src_mask: :math:`(B, M)` bool or None.
            tgt_mask: :math:`(B, N)` bool or None.
            gt_transform: :math:`(B, 4, 4)` or None.
            chunk_size: samples per slice (>= 1).
            reduce: ``reduce(result, batch_slice)`` applied to each slice's :class:`MatchResult` as
                soon as it is computed (so that only what it returns is kept); default: the result.
            recompute: with autograd and batch statistics, keep none of steps 1-3's activations (the
                GCNN's ``k``-times-larger edge maps) for the backward: each slice's :meth:`prepare`
                runs under ``torch.utils.checkpoint`` and is recomputed, one slice at a time, in the
                backward. Training memory then grows with one slice's edge maps instead of every
                slice's, for one more forward of steps 1-3; the same outputs and gradients. A single
                slice is not recomputed (nothing to gain).

        Returns:
            One entry per slice, in batch order.
        """
        if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1:
            raise ValueError(f"chunk_size must be a positive int, got {chunk_size!r}")
        check(isinstance(src_xyz, Tensor) and src_xyz.dim() >= 1, "src_xyz must be a (B, M, 3) tensor")
        slices = [slice(start, start + chunk_size) for start in range(0, src_xyz.shape[0], chunk_size)]
        if not slices:  # an empty batch has no slices
            return []
        reduce = reduce or (lambda result, _: result)

        def part(t: Tensor | None, sl: slice) -> Tensor | None:
            return None if t is None else t[sl]

        if not self.batch_statistics:  # the samples are independent: one forward per slice
            return [
                reduce(self(src_xyz[sl], tgt_xyz[sl], src_feats[sl], tgt_feats[sl], src_mask=part(src_mask, sl),
                            tgt_mask=part(tgt_mask, sl), gt_transform=part(gt_transform, sl)), sl)
                for sl in slices
            ]  # fmt: skip
        device_type = src_xyz.device.type
        no_autocast = autocast_enabled(device_type)  # as forward: step out of autocast, lift half inputs
        if no_autocast:
            dtype = next(self.parameters()).dtype
            src_xyz, tgt_xyz, src_feats, tgt_feats, gt_transform = (
                _lift_half(t, dtype) for t in (src_xyz, tgt_xyz, src_feats, tgt_feats, gt_transform)
            )
        with torch.autocast(device_type, enabled=False) if no_autocast else contextlib.nullcontext():
            src_mask, tgt_mask, gt_transform = self._validate(
                src_xyz, tgt_xyz, src_feats, tgt_feats, src_mask, tgt_mask, gt_transform
            )
            keep = len(slices) == 1
            checkpointed = recompute and torch.is_grad_enabled() and len(slices) > 1  # one slice: nothing to gain

            def prepare(*args: Any, keep_scores: bool) -> MatchState:
                if checkpointed:  # nothing saved for the backward: recomputed there, one slice at a time
                    return checkpoint(self.prepare, *args, keep_scores=keep_scores, use_reentrant=False)
                return self.prepare(*args, keep_scores=keep_scores)

            states = [
                prepare(src_xyz[sl], tgt_xyz[sl], src_feats[sl], tgt_feats[sl], part(src_mask, sl),
                        part(tgt_mask, sl), part(gt_transform, sl), keep_scores=keep)
                for sl in slices
            ]  # fmt: skip
            alpha, mask = zip(*(state.consistency_input() for state in states), strict=True)
            both_mask = None if mask[0] is None else torch.cat(mask)  # the same for every slice: None or a tensor
            v_hat = self.encode_consistency(torch.cat(alpha), both_mask)  # one BatchNorm call per layer
            v_parts = v_hat.split([state.src_alpha.shape[0] for state in states]) if v_hat is not None else None
        outputs = []
        for i, sl in enumerate(slices):
            with torch.autocast(device_type, enabled=False) if no_autocast else contextlib.nullcontext():
                result = self.finish(states[i], None if v_parts is None else v_parts[i])
            outputs.append(reduce(result, sl))
            states[i] = None  # type: ignore[call-overload]
            del result
        return outputs

    def forward(
        self,
        src_xyz: Tensor,
        tgt_xyz: Tensor,
        src_feats: Tensor,
        tgt_feats: Tensor,
        *,
        src_mask: Tensor | None = None,
        tgt_mask: Tensor | None = None,
        gt_transform: Tensor | None = None,
    ) -> MatchResult:
        """Match two batched clouds.

        Args:
            src_xyz: :math:`(B, M, 3)` source points X.
            tgt_xyz: :math:`(B, N, 3)` target points Y.
            src_feats: :math:`(B, M, D)` source features F^X.
            tgt_feats: :math:`(B, N, D)` target features F^Y.
            src_mask: :math:`(B, M)` bool, False for padded points (default all True).
            tgt_mask: :math:`(B, N)` bool.
            gt_transform: :math:`(B, 4, 4)` ground-truth src -> tgt; in training mode it replaces
                the estimated pre-alignment (paper: avoids early divergence). Ignored in eval.

        Returns:
            A :class:`MatchResult`; ``scores`` is the final S of Eq. (imatcher_eq_softmax).

        Under ``torch.autocast`` the matcher steps out of it and runs in its parameters' dtype
        (float16/bfloat16 inputs are cast up): autocast would run the Procrustes SVD and the 3D
        distances in half precision. For lower-precision GEMMs in the learned layers with exact
        geometry, use ``torch.set_float32_matmul_precision`` (:mod:`imatcher_core.precision`).
        """
        device_type = src_xyz.device.type if isinstance(src_xyz, Tensor) else "cpu"
        if autocast_enabled(device_type):
            dtype = next(self.parameters()).dtype
            with torch.autocast(device_type, enabled=False):
                return self.forward(
                    _lift_half(src_xyz, dtype), _lift_half(tgt_xyz, dtype), _lift_half(src_feats, dtype),
                    _lift_half(tgt_feats, dtype), src_mask=src_mask, tgt_mask=tgt_mask,
                    gt_transform=_lift_half(gt_transform, dtype),
                )  # fmt: skip
        src_mask, tgt_mask, gt_transform = self._validate(
            src_xyz, tgt_xyz, src_feats, tgt_feats, src_mask, tgt_mask, gt_transform
        )
        if src_xyz.shape[0] == 0:
            return empty_result(self, src_xyz, tgt_xyz, src_feats, tgt_feats, mask_or_ones(src_mask, src_xyz),
                                mask_or_ones(tgt_mask, tgt_xyz))  # fmt: skip
        # Stage A: steps 1-3 (descriptors, S_hat, pairs, alpha); B: h2 (one BatchNorm call); C: steps 4-5.
        state = self.prepare(src_xyz, tgt_xyz, src_feats, tgt_feats, src_mask, tgt_mask, gt_transform)
        v_hat = self.encode_consistency(*state.consistency_input())
        return self.finish(state, v_hat)
