"""The iMatcher layer: local-to-global geometric-consistency matching (paper, Sec. 4 "Proposed Method").

:class:`IMatcher` runs the paper's steps in order, equations numbered as in the compiled paper:

1. Local consistency by graph CNN (Sec. 4.1): EdgeConv descriptors ``h_hat``, Eqs. (3)-(4), and
   the initial scores ``S_hat``, Eq. (5).
2. Correspondence repositioning (Sec. 4.2): a weighted Procrustes guided by ``S_hat``, Eq. (6),
   then bilateral 3D nearest neighbours, Eq. (7).
3. First-order spatial compatibility (Sec. 4.2): ``alpha``, Eqs. (10)-(14), encoded by h2, Eq. (15).
4. Matchability (Secs. 4.2-4.3): the paired features, Eqs. (8)-(9), and ``tau``, Eqs. (16)-(17).
   The paper defines the paired features with the pairs, before alpha; they enter only h3, so
   they are computed here (the fused path folds Eq. (9)'s projection into h3's first layer).
5. Fusion (Sec. 4.3): the final ``S``, Eqs. (18)-(19).

Each step runs through one :class:`~.steps.MatcherSteps`, the plain definition (:mod:`.reference`)
or the optimised kernels (:mod:`.fused`, the default), chosen once from
``IMatcherConfig.implementation`` when the layer is built (:attr:`IMatcher.steps`). The two
compute the same function (``tests/test_matcher.py`` checks values and gradients). Batches in
slices: :mod:`.chunked`. The parameter-holding blocks are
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
  :meth:`IMatcher.forward_chunked` (:mod:`.chunked`) keeps that for a batch processed in slices (GeoTransformer's
  patch chunks): one set of statistics and one running update over all slices.
* h3 has ReLU between its four layers and no normalisation (the paper names no activation).
* Ablations (the paper gives the rows, not the replacements): without the GCNN, S_hat comes from
  the input projection alone; without bilateral matching, the paired feature ``h^{X<-Y}`` is a
  linear map of the point's own descriptor (LightGlue-style matchability); without global
  consistency, ``v_hat`` is dropped from h3's input (alpha is still reported); without
  repositioning, pairs are the top-1 scores of S_hat both ways (the paper's "top-1 score search").
* Step 2 pairs each point of either cloud with its nearest neighbour in the other: the two
  directions are computed independently, the pairs are not required to be mutual.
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
* Distances in FOSC (Eq. (11)) are ``sqrt(max(d^2, eps))`` (eps the dtype's), so that the gradient stays
  finite at 0: distances below ``sqrt(eps)`` read as ``sqrt(eps)``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor, nn

from ..assignment import (
    MASKED_LOG_SCORE,
    DualSoftmax,
    log_dual_softmax_assignment,
    pair_mask_or_none,
)
from ..geometry import apply_transform
from ..precision import autocast_enabled
from . import chunked
from .blocks import LocalConsistency, MatchabilityHead, SpatialCompatibility
from .config import ABLATIONS, PRESETS, IMatcherConfig
from .frames import LocalFrames
from .fused import spatial_consistency
from .results import MatchResult, MatchState, empty_result, mask_or_ones
from .steps import MatcherSteps, steps_for
from .validation import lift_half, validate_inputs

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
        #: The implementation of every step, chosen once: :mod:`.fused` or :mod:`.reference`.
        self.steps: MatcherSteps = steps_for(config.implementation)
        d = config.feature_dim
        in_dim = config.input_dim or d
        self.input_proj: nn.Module = nn.Linear(in_dim, d) if (in_dim != d or not config.use_gcnn) else nn.Identity()
        self.local = LocalConsistency(d, config.k, config.num_groups) if config.use_gcnn else None
        # The projection of the paired features, W [h_i, h_i~] + b (Eq. (9)); ablated: W h_i + b.
        self.pair_proj = nn.Linear(2 * d if config.use_bilateral else d, d)
        self.compat = SpatialCompatibility(d, config.sigma_init) if config.use_global_consistency else None
        head_in = d * (2 if config.use_global_consistency else 1)
        self.matchability = MatchabilityHead(head_in, d)

    @property
    def is_fused(self) -> bool:
        """Whether the steps run the optimised kernels (:mod:`.fused`) rather than :mod:`.reference`."""
        return self.steps.name == "fused"

    @property
    def batch_statistics(self) -> bool:
        """Whether h2's BatchNorms normalise with the statistics of their input (training mode).

        Then the samples of a batch are not independent: a batch processed in slices must go through
        :meth:`forward_chunked` to be normalised as one.
        """
        return self.compat is not None and any(n.training or n.running_var is None for n in self.compat.norms)

    # -- step 1 (Sec. 4.1): local consistency by graph CNN --------------------------------------
    def describe(self, feats: Tensor, mask: Tensor | None) -> Tensor:
        """Step 1, descriptors h_hat (Eqs. (3)-(4)): ``(B, M, D)`` features -> contiguous ``(B, M, d)`` (0 on padding).

        ``mask`` None: every point is real (the fused path then skips every masking pass).
        """
        return self.steps.local_consistency(self.local, self.input_proj(feats), mask)

    def describe_pair(
        self, src_feats: Tensor, tgt_feats: Tensor, src_mask: Tensor | None, tgt_mask: Tensor | None
    ) -> tuple[Tensor, Tensor]:
        """Step 1 for both clouds (through :meth:`describe`): ``(B, M, D), (B, N, D) -> (B, M, d), (B, N, d)``."""
        return self.steps.describe_pair(self.describe, src_feats, tgt_feats, src_mask, tgt_mask)

    def initial_scores(
        self, src_desc: Tensor, tgt_desc: Tensor, src_mask: Tensor | None, tgt_mask: Tensor | None
    ) -> tuple[Tensor, DualSoftmax | None]:
        """Step 1, S_hat ``(B, M, N)`` (Eq. (5)) and, on the fused path, its shared dual-softmax normalisers."""
        return self.steps.initial_scores(src_desc, tgt_desc, src_mask, tgt_mask, self.config.score_scale)

    # -- step 2 (Sec. 4.2): correspondence repositioning -----------------------------------------
    def warps_with_gt(self, gt_transform: Tensor | None) -> bool:
        """Whether step 2 warps with the ground truth (training, when given: the paper's guard) instead of Eq. (6)."""
        cfg = self.config
        return cfg.use_repositioning and self.training and gt_transform is not None and cfg.use_gt_in_training

    def repositioning(
        self,
        src_xyz: Tensor,
        tgt_xyz: Tensor,
        s_hat: Tensor | None,
        dual: DualSoftmax | None,
        src_mask: Tensor | None,
        tgt_mask: Tensor | None,
        gt_transform: Tensor | None,
    ) -> tuple[Tensor, Tensor]:
        """Step 2, the pre-alignment ``x_hat_i = R x_i + t``: a weighted Procrustes guided by S_hat (Eq. (6)).

        Args:
            src_xyz: :math:`(B, M, 3)`.
            tgt_xyz: :math:`(B, N, 3)`.
            s_hat: :math:`(B, M, N)`; may be None when the GT transform warps (not read then).
            dual: the shared dual-softmax normalisers (fused path), None on the reference path.
            src_mask: :math:`(B, M)` or None (every point real).
            tgt_mask: :math:`(B, N)` or None.
            gt_transform: :math:`(B, 4, 4)` or None; replaces the estimate in training.

        Returns:
            ``transform (B, 4, 4)`` (the identity without repositioning) and ``valid (B,)`` bool.
        """
        cfg = self.config
        valid = torch.ones(src_xyz.shape[0], dtype=torch.bool, device=src_xyz.device)
        if not cfg.use_repositioning:
            return torch.eye(4, dtype=src_xyz.dtype, device=src_xyz.device).repeat(src_xyz.shape[0], 1, 1), valid
        if self.warps_with_gt(gt_transform):
            return gt_transform, valid
        assert s_hat is not None  # prepare computes it unless the GT warps
        return self.steps.weighted_procrustes(src_xyz, tgt_xyz, s_hat, dual, src_mask, tgt_mask, cfg.procrustes_eps)

    def bilateral_pairs(
        self,
        src_xyz: Tensor,
        tgt_xyz: Tensor,
        transform: Tensor,
        s_hat: Tensor | None,
        dual: DualSoftmax | None,
        src_mask: Tensor | None,
        tgt_mask: Tensor | None,
    ) -> tuple[Tensor, Tensor]:
        """Step 2, bilateral 3D nearest neighbours of the warped clouds (Eq. (7), both ways).

        Without repositioning (the ablation), the top-1 scores of S_hat both ways.

        Returns:
            ``src_pairs (B, M)``, ``tgt_pairs (B, N)`` long.
        """
        if not self.config.use_repositioning:
            assert s_hat is not None
            return self.steps.top1_pairs(s_hat, dual, src_mask, tgt_mask)
        return self.steps.bilateral_nearest(apply_transform(transform, src_xyz), tgt_xyz, src_mask, tgt_mask)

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
        """Step 2 whole (:meth:`repositioning`, :meth:`bilateral_pairs`): ``transform, valid, src_pairs, tgt_pairs``."""
        transform, valid = self.repositioning(src_xyz, tgt_xyz, s_hat, dual, src_mask, tgt_mask, gt_transform)
        return transform, valid, *self.bilateral_pairs(src_xyz, tgt_xyz, transform, s_hat, dual, src_mask, tgt_mask)

    # -- step 3 (Sec. 4.2): first-order spatial compatibility -----------------------------------
    def spatial_compatibility(
        self, src_xyz: Tensor, tgt_xyz: Tensor, src_pairs: Tensor, tgt_pairs: Tensor, src_mask: Tensor | None,
        tgt_mask: Tensor | None,
    ) -> tuple[Tensor, Tensor]:
        """Step 3, FOSC alpha of both clouds, ``(B, M)`` and ``(B, N)`` (Eqs. (10)-(14)).

        Always reported; differentiable only when global consistency is enabled (sigma is learned).
        """
        sigma = (
            self.compat.sigma
            if self.compat is not None
            else torch.tensor(self.config.sigma_init, device=src_xyz.device)
        )
        with torch.set_grad_enabled(torch.is_grad_enabled() and self.compat is not None):
            return self.steps.spatial_compatibility(src_xyz, tgt_xyz, src_pairs, tgt_pairs, src_mask, tgt_mask, sigma)

    def encode_compatibility(self, alpha: Tensor, mask: Tensor | None) -> Tensor | None:
        """Step 3, h2 (Eq. (15)): ``v_hat (B, L, d)`` of alpha ``(B, L)`` on its real points (None without G.C.).

        In training, one BatchNorm call per layer: one set of statistics over every real point passed
        in, and one running-statistics update, whatever ``B`` and ``L`` hold.
        """
        if self.compat is None:
            return None
        return self.steps.encode_compatibility(self.compat.linears, self.compat.norms, alpha, mask)

    consistency = spatial_compatibility  # the names of these steps before they took the paper's
    encode_consistency = encode_compatibility

    # -- steps 4-5 (Secs. 4.2-4.3): matchability and fusion -------------------------------------
    def matchability_logits(
        self, src_desc: Tensor, tgt_desc: Tensor, src_pairs: Tensor, tgt_pairs: Tensor, v_hat: Tensor | None
    ) -> tuple[Tensor, Tensor]:
        """Step 4, logits of tau^X ``(B, M)`` and tau^Y ``(B, N)``: h3 of ``[v_hat_i, W [h_i, h_i~] + b]``.

        Eqs. (8)-(9) (the paired features) and (16)-(17) (h3; ``tau = Sigmoid(logit)``).

        Args:
            src_desc: :math:`(B, M, d)` h_hat^X.
            tgt_desc: :math:`(B, N, d)` h_hat^Y.
            src_pairs: :math:`(B, M)` long, the target paired with each source point (i~).
            tgt_pairs: :math:`(B, N)` long.
            v_hat: :math:`(B, M + N, d)` h2 of both clouds' alpha (:meth:`encode_compatibility`), or
                None without global consistency.

        Returns:
            ``(src_logit, tgt_logit)``.
        """
        return self.steps.matchability_logits(
            self.pair_proj, self.matchability.mlp, src_desc, tgt_desc, src_pairs, tgt_pairs, v_hat,
            self.config.use_bilateral,
        )  # fmt: skip

    # -- the paper's steps in order ---------------------------------------------------------------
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
        """Steps 1-3 up to alpha (Eqs. (3)-(7), (10)-(14)) on checked inputs, each sample on its own.

        h2 (Eq. (15)), whose BatchNorm couples the samples of a batch in training, is
        :meth:`encode_compatibility`; steps 4-5 are :meth:`finish`.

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
        # Each cloud relative to its centroid (float32 distances far from the origin; see .frames).
        frames = LocalFrames.of(src_xyz, tgt_xyz, src_mask, tgt_mask)
        given_gt, gt_transform = gt_transform, frames.to_local(gt_transform)
        src_xyz, tgt_xyz = frames.localise(src_xyz, tgt_xyz)

        # Step 1 (Sec. 4.1): descriptors by EdgeConv, Eqs. (3)-(4), and S_hat, Eq. (5).
        src_desc, tgt_desc = self.describe_pair(src_feats, tgt_feats, src_mask, tgt_mask)
        s_hat, dual = None, None
        if keep_scores or not self.warps_with_gt(gt_transform):  # step 2 reads S_hat unless it warps with the GT
            s_hat, dual = self.initial_scores(src_desc, tgt_desc, src_mask, tgt_mask)

        # Step 2 (Sec. 4.2): repositioning by weighted Procrustes, Eq. (6); bilateral nearest neighbours, Eq. (7).
        transform, valid = self.repositioning(src_xyz, tgt_xyz, s_hat, dual, src_mask, tgt_mask, gt_transform)
        src_pairs, tgt_pairs = self.bilateral_pairs(src_xyz, tgt_xyz, transform, s_hat, dual, src_mask, tgt_mask)

        # Step 3 (Sec. 4.2): first-order spatial compatibility alpha, Eqs. (10)-(14).
        src_alpha, tgt_alpha = self.spatial_compatibility(src_xyz, tgt_xyz, src_pairs, tgt_pairs, src_mask, tgt_mask)
        return MatchState(
            src_mask=src_mask, tgt_mask=tgt_mask, src_desc=src_desc, tgt_desc=tgt_desc, transform=transform,
            valid=valid, src_pairs=src_pairs, tgt_pairs=tgt_pairs, src_alpha=src_alpha, tgt_alpha=tgt_alpha,
            initial_scores=s_hat if keep_scores else None, dual=dual if keep_scores else None,
            frames=frames, given_gt=given_gt, local_gt=gt_transform,
        )  # fmt: skip

    def finish(self, state: MatchState, v_hat: Tensor | None) -> MatchResult:
        """Steps 4-5: the matchability tau (Eqs. (8)-(9), (16)-(17)) and the final S (Eqs. (18)-(19)).

        Args:
            state: :meth:`prepare`'s output.
            v_hat: :math:`(B, M + N, d)`, :meth:`encode_compatibility` of ``state.consistency_input()``
                (alone or concatenated with other states'), or None.

        Returns:
            The :class:`MatchResult`.
        """
        src_mask, tgt_mask = state.src_mask, state.tgt_mask
        s_hat, dual = state.initial_scores, state.dual
        if s_hat is None:
            s_hat, dual = self.initial_scores(state.src_desc, state.tgt_desc, src_mask, tgt_mask)

        # Step 4: tau = Sigmoid(h3([v_hat_i, W [h_i, h_i~] + b])), Eqs. (8)-(9), (16)-(17).
        src_logit, tgt_logit = self.matchability_logits(
            state.src_desc, state.tgt_desc, state.src_pairs, state.tgt_pairs, v_hat
        )

        # Step 5: S = (tau^X tau^Y^T) o Softmax_row(S_hat) o Softmax_col(S_hat), Eqs. (18)-(19), in the log domain.
        log_scores = self.steps.final_log_scores(s_hat, dual, src_logit, tgt_logit, src_mask, tgt_mask)
        pair_mask = pair_mask_or_none(src_mask, tgt_mask, s_hat)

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
        """:meth:`forward` over slices of ``chunk_size`` samples of the batch, as one batch (:mod:`.chunked`).

        The inputs as :meth:`forward` takes them (``(B, M, 3)``, ``(B, N, 3)``, ``(B, M, D)``,
        ``(B, N, D)``, masks ``(B, M)``, ``(B, N)``, ``gt_transform (B, 4, 4)``); ``chunk_size``
        samples per slice, ``reduce(result, batch_slice)`` applied to each slice's
        :class:`MatchResult`, ``recompute``: steps 1-3 recomputed in the backward. With batch
        statistics (:attr:`batch_statistics`, training) h2's BatchNorm pools every slice; see
        :func:`.chunked.forward_chunked`. Returns one entry per slice, in batch order.
        """
        return chunked.forward_chunked(
            self, src_xyz, tgt_xyz, src_feats, tgt_feats, src_mask=src_mask, tgt_mask=tgt_mask,
            gt_transform=gt_transform, chunk_size=chunk_size, reduce=reduce, recompute=recompute,
        )  # fmt: skip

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
        """Match two batched clouds: the paper's steps 1-5 in order (module docstring).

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
            A :class:`MatchResult`; ``scores`` is the final S of Eq. (19).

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
                    lift_half(src_xyz, dtype), lift_half(tgt_xyz, dtype), lift_half(src_feats, dtype),
                    lift_half(tgt_feats, dtype), src_mask=src_mask, tgt_mask=tgt_mask,
                    gt_transform=lift_half(gt_transform, dtype),
                )  # fmt: skip
        src_mask, tgt_mask, gt_transform = validate_inputs(
            self, src_xyz, tgt_xyz, src_feats, tgt_feats, src_mask, tgt_mask, gt_transform
        )
        if src_xyz.shape[0] == 0:
            return empty_result(self, src_xyz, tgt_xyz, src_feats, tgt_feats, mask_or_ones(src_mask, src_xyz),
                                mask_or_ones(tgt_mask, tgt_xyz))  # fmt: skip
        # Steps 1-3 (Secs. 4.1-4.2): descriptors and S_hat, Eqs. (3)-(5); repositioning and bilateral
        # pairs, Eqs. (6)-(7); alpha, Eqs. (10)-(14). Each sample on its own.
        state = self.prepare(src_xyz, tgt_xyz, src_feats, tgt_feats, src_mask, tgt_mask, gt_transform)
        # Step 3's h2, Eq. (15): its BatchNorm pools every real point of the batch (forward_chunked: of every slice).
        v_hat = self.encode_compatibility(*state.consistency_input())
        # Steps 4-5 (Secs. 4.2-4.3): tau, Eqs. (8)-(9), (16)-(17); the final S, Eqs. (18)-(19).
        return self.finish(state, v_hat)
