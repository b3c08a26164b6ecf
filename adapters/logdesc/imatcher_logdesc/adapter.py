"""Per-instance patch of LoGDesc's registration model (``models/LoGDesc_reg.py``, ``LoGDesc_reg``).

In the real ``LoGDesc_reg.forward`` the matcher is the *module-level* function
``log_optimal_transport(scores, self.bin_score, iters=self.config['sinkhorn_iterations'])`` applied
to ``scores = einsum(final_proj(desc0), final_proj(desc1)) / sqrt(descriptor_dim)``; the output
dict then carries ``scores`` ((B, N+1, M+1) log with dustbin), ``matches0/1``,
``matching_scores0/1``, ``desc0/1`` (the final descriptors, (B, D, N)) and ``keypoints0/1``.

Patching the module-level function would change every instance, so this adapter never touches it.
Instead the instance's class is swapped (:mod:`imatcher_core.plugin.patching`) for one whose ``forward``

1. runs the original forward with ``sinkhorn_iterations = 0`` for this call only (an instance
   attribute, restored afterwards; skips the 50 wasted iterations and their autograd memory),
2. runs iMatcher (child module ``imatcher``, float64 like the model by default; the inputs are
   cast to its dtype and its scores back) on the final descriptors ``desc0/desc1`` and keypoints
   ``keypoints0/1`` of the output (the matcher expresses each cloud relative to its centroid, so
   keypoints far from the origin keep float32 accuracy),
3. writes back ``scores`` = iMatcher's ``log S`` bordered by the unassigned-mass dustbin
   (:func:`imatcher_core.losses.unassigned_log_scores`) and re-extracts ``matches0/1`` and
   ``matching_scores0/1`` with LoGDesc's rule (row/column argmax including the dustbin).

``matcher="sinkhorn"`` recomputes the scores with :func:`imatcher_core.sinkhorn.log_optimal_transport`
(same ``bin_score`` and iterations): the outputs equal the unpatched model's (parity check).

Matches in evaluation (``estimator``, :data:`imatcher_core.plugin.layer.ESTIMATORS`): with
``"mutual_top1"`` (the default for the iMatcher: the paper's object-centric protocol) an evaluation
forward (``model.eval()``) writes ``matches0/1`` and ``matching_scores0/1`` from the mutual
top-1 pairs of the soft assignment (the scores without the dustbin), so that a weighted Procrustes
on them (:func:`imatcher_logdesc.estimate_transform`) is the paper's estimator (with the kept pairs'
scores as weights: ours); with ``"native"`` (the default for Sinkhorn: our choice, LoGDesc's own rule,
since the paper gives no pose rule for the Sinkhorn arms) they come from LoGDesc's rule (row/column
argmax against the dustbin). Training forwards always use LoGDesc's rule. The output's ``"estimator"`` names the
rule used (``"mutual_top1"`` or ``"native"``).
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor, nn

from imatcher_core._checks import check_rigid_transform
from imatcher_core.geometry import masked_centroid, recentre_transform
from imatcher_core.matcher import IMatcher, IMatcherConfig
from imatcher_core.plugin import (
    Adapter,
    AdapterPreset,
    MatchRecord,
    PatchPlan,
    PatchRecord,
    check_config_overrides,
    get_patch,
    matcher_config,
    place_like,
)
from imatcher_core.plugin.kit import check_preset_or_config
from imatcher_core.plugin.layer import resolve_estimator
from imatcher_core.pose import mutual_top1_mask
from imatcher_core.sinkhorn import log_optimal_transport

__all__ = ["ADAPTER", "DEFAULT_ESTIMATORS", "MATCHERS", "PRESETS", "SIZES", "TAG", "detect", "extract_matches",
           "extract_mutual_matches",
           "is_patched", "patch", "patched", "unpatch"]

TAG = "logdesc"
MATCHERS = ("imatcher", "sinkhorn")
#: What ``estimator="default"`` means per matcher: the paper's protocol for the iMatcher; for Sinkhorn our choice,
#: LoGDesc's own rule (the paper gives no pose rule for the Sinkhorn arms).
DEFAULT_ESTIMATORS = {"imatcher": "mutual_top1", "sinkhorn": "native"}
#: The paper's MVP-RG row ("Training parameters"): 200 epochs, batch 1, Adam 1e-4, d = 256, k = 12, gap loss.
#: GT match radius 0.05: the paper and LoGDesc give none (LoGDesc ships no training code); 0.05 is the
#: MVP-RG inlier radius of :mod:`imatcher_core.experiments.evaluate.objects`, about the spacing of 768 farthest
#: points on MVP-RG's unit-sphere objects. ``emb_dims``: LoGDesc's ``descriptor_dim``.
PRESETS: dict[str, AdapterPreset] = {
    "mvp": AdapterPreset(name="mvp", matcher=IMatcherConfig(feature_dim=256, k=12), epochs=200, batch_size=1,
                         lr=1e-4, match_threshold=0.05, emb_dims=132, data="synthetic-mvp"),
}

#: The size presets of ``imatcher train/compare --size NAME`` (``--quick`` is ``--size quick``): TrainConfig
#: (``"train"``) and DataOptions (``"data"``) overrides applied before the command line's own options, in
#: place of the paper's preset sizes (:data:`PRESETS`). ``quick``: a small synthetic MVP set, one GNN layer
#: pair and few epochs, minutes on 2 CPU cores; d = 64 for run time (the paper: 256; not measured on a
#: validation split). No ``cpu`` size.
SIZES: dict[str, dict[str, dict[str, Any]]] = {
    "quick": {
        "train": {"epochs": 3, "batch_size": 4,
                  "model_overrides": {"L": 1, "num_keypoints": 64, "patch_points": 32},
                  "matcher_config": {"feature_dim": 64, "k": 12}},
        "data": {"synth_mvp_train": 32, "synth_mvp_test": 16, "synth_mvp_points": 256, "max_rotation_deg": 45.0},
    },
}


def extract_matches(log_scores: Tensor) -> dict[str, Tensor]:
    """LoGDesc's match extraction from ``(B, N+1, M+1)`` log-scores with a dustbin.

    Row ``i`` is matched to ``argmax_j`` over all ``M+1`` columns unless that is the dustbin;
    confidence ``exp(max)`` (0 when unmatched); symmetrically for columns.

    Returns:
        ``matches0 (B, N)``, ``matches1 (B, M)`` long (-1 = unmatched), ``matching_scores0 (B, N)``,
        ``matching_scores1 (B, M)``.
    """
    max0 = log_scores[:, :-1, :].max(2)
    max1 = log_scores[:, :, :-1].max(1)
    valid0 = max0.indices < log_scores.shape[2] - 1
    valid1 = max1.indices < log_scores.shape[1] - 1
    zero = log_scores.new_tensor(0.0)
    return {
        "matches0": torch.where(valid0, max0.indices, max0.indices.new_tensor(-1)),
        "matches1": torch.where(valid1, max1.indices, max1.indices.new_tensor(-1)),
        "matching_scores0": torch.where(valid0, max0.values.exp(), zero),
        "matching_scores1": torch.where(valid1, max1.values.exp(), zero),
    }


def extract_mutual_matches(log_scores: Tensor) -> dict[str, Tensor]:
    """Mutual top-1 matches from ``(B, N+1, M+1)`` log-scores with a dustbin (the dustbin is ignored).

    Pair ``(i, j)`` is kept when ``j`` is row ``i``'s argmax and ``i`` column ``j``'s argmax over
    the real entries (score above 0); confidence ``exp(score)``. The paper's binarisation.

    Returns:
        The keys of :func:`extract_matches`: ``matches0 (B, N)``, ``matches1 (B, M)`` (-1 =
        unmatched), ``matching_scores0 (B, N)``, ``matching_scores1 (B, M)``.
    """
    scores = log_scores[:, :-1, :-1].exp()
    keep = mutual_top1_mask(scores)
    any0, any1 = keep.any(2), keep.any(1)
    idx0, idx1 = keep.to(torch.uint8).argmax(2), keep.to(torch.uint8).argmax(1)
    zero = scores.new_tensor(0.0)
    return {
        "matches0": torch.where(any0, idx0, idx0.new_tensor(-1)),
        "matches1": torch.where(any1, idx1, idx1.new_tensor(-1)),
        "matching_scores0": torch.where(any0, (scores * keep).amax(2), zero),
        "matching_scores1": torch.where(any1, (scores * keep).amax(1), zero),
    }


def _forward(self: nn.Module, data: dict[str, Any], *args: Any, **kwargs: Any) -> dict[str, Any]:
    record = get_patch(self)
    assert record is not None
    options = record.options
    config = self.config
    if options["matcher"] == "imatcher" and options["skip_sinkhorn"]:
        self.config = {**config, "sinkhorn_iterations": 0}
    try:
        output = super(type(self), self).forward(data, *args, **kwargs)
    finally:
        self.config = config
    desc0, desc1 = output["desc0"], output["desc1"]  # (B, D, N), (B, D, M)
    if options["matcher"] == "sinkhorn":
        scores = torch.einsum("bdn,bdm->bnm", desc0, desc1) / math.sqrt(config["descriptor_dim"])
        log_scores = log_optimal_transport(scores, self.bin_score, config["sinkhorn_iterations"])
    else:
        kpts0, kpts1 = output["keypoints0"][..., :3], output["keypoints1"][..., :3]
        gt = data.get("T_gt") if self.imatcher.training else None
        dtype = next(self.imatcher.parameters()).dtype  # the matcher's (options["dtype"]); LoGDesc's is float64
        if gt is not None:  # before the cast to the matcher's dtype: an integer GT is an error
            gt = check_rigid_transform(gt, 'data["T_gt"]', kpts0.shape[0])
        # Each cloud relative to its centroid in the model's own dtype (float64) before any cast to the
        # matcher's: keypoints far from the origin keep their resolution in a float32 matcher.
        origin0, origin1 = masked_centroid(kpts0), masked_centroid(kpts1)
        kpts0, kpts1 = kpts0 - origin0[:, None], kpts1 - origin1[:, None]
        if gt is not None:
            gt = recentre_transform(gt.to(device=kpts0.device, dtype=kpts0.dtype), origin0, origin1)
        result = self.imatcher(
            kpts0.to(dtype), kpts1.to(dtype), desc0.transpose(1, 2).to(dtype), desc1.transpose(1, 2).to(dtype),
            gt_transform=None if gt is None else gt.to(dtype=dtype),
        )
        log_scores = result.with_dustbin(eps=options["eps"]).to(desc0.dtype)
        output["imatcher_scores"] = result.scores.to(desc0.dtype)
    output["scores"] = log_scores
    rule = "native" if self.training else options["estimator"]
    output.update(extract_mutual_matches(log_scores) if rule == "mutual_top1" else extract_matches(log_scores))
    output["estimator"] = rule
    record.state["output"] = output  # the last forward, for the trainer (gap_loss, last_match)
    return output


def detect(model: nn.Module) -> None:
    """Check that ``model`` (unwrapped) is a ``LoGDesc_reg``.

    Raises:
        ValueError: an attribute ``final_proj``, ``bin_score`` or ``config`` is missing.
    """
    for name in ("final_proj", "bin_score", "config"):
        if not hasattr(model, name):
            raise ValueError(f"{type(model).__name__} is not a LoGDesc_reg model: missing attribute {name!r}")


def _options(root: nn.Module, matcher: str, *, k: int | None = None, feature_dim: int | None = None,
             config: IMatcherConfig | None = None, dtype: torch.dtype = torch.float64, skip_sinkhorn: bool = True,
             eps: float = 1e-6, estimator: str = "default", preset: str | None = None,
             **overrides: Any) -> dict[str, Any]:  # fmt: skip
    check_preset_or_config(preset, config, PRESETS)
    check_config_overrides(overrides, exclude=("input_dim",))
    return {"k": k, "feature_dim": feature_dim, "config": config, "dtype": dtype, "skip_sinkhorn": skip_sinkhorn,
            "eps": eps, "estimator": resolve_estimator(estimator, DEFAULT_ESTIMATORS[matcher]), "preset": preset,
            "overrides": dict(sorted(overrides.items()))}


def _build(root: nn.Module, options: dict[str, Any], imatcher: nn.Module | None) -> PatchPlan:
    """The patched ``forward``, and with iMatcher the child ``imatcher`` (in ``options["dtype"]``)."""
    children: dict[str, nn.Module] = {}
    if options["matcher"] == "imatcher":
        if imatcher is None:
            width = int(root.config["descriptor_dim"])
            base = options["config"] or (PRESETS[options["preset"]].matcher if options["preset"] else None)
            base = (base or IMatcherConfig.preset("mvp_rg")).replace(**options["overrides"])
            imatcher = IMatcher(matcher_config(base, "mvp_rg", k=options["k"], width=width,
                                              feature_dim=options["feature_dim"]))
        children["imatcher"] = place_like(imatcher, root.bin_score, root.training, dtype=options["dtype"])
    return PatchPlan([(root, {"forward": _forward}, children)])


#: The class ``imatcher run`` patches as it is built (the checkout's ``models/LoGDesc_reg.py``).
CONSTRUCTION_TARGETS = ("models.LoGDesc_reg:LoGDesc_reg",)



def _records(root: nn.Module, record: PatchRecord) -> list[MatchRecord]:
    """The last forward's one matching step: the keypoints (input frame) and log S without the dustbin row/column.

    LoGDesc's scores come from its own transport (the Sinkhorn arm's learned bin), so the kit's record is built
    from them (:meth:`~imatcher_core.plugin.MatchRecord.of_scores`) rather than by a ``MatchingLayer``.
    """
    output = record.state.get("output")
    if output is None:
        raise ValueError("no forward pass since the model was patched: run the model first")
    return [MatchRecord.of_scores(record.options["matcher"], output["scores"][:, :-1, :-1],
                                  output["keypoints0"][..., :3], output["keypoints1"][..., :3])]  # fmt: skip


ADAPTER = Adapter(tag=TAG, matchers=MATCHERS, detect=detect, options=_options, build=_build,
                  construction_targets=CONSTRUCTION_TARGETS, matcher_options=True, records=_records)


def patch(
    model: nn.Module, matcher: str = "imatcher", *, k: int | None = None, feature_dim: int | None = None,
    config: IMatcherConfig | None = None,
    imatcher: IMatcher | None = None,
    dtype: torch.dtype = torch.float64,
    skip_sinkhorn: bool = True,
    eps: float = 1e-6,
    estimator: str = "default",
    preset: str | None = None,
    **overrides: Any,
) -> nn.Module:
    """Replace LoGDesc_reg's Sinkhorn with iMatcher on one model instance.

    Args:
        model: a ``LoGDesc_reg`` (``final_proj``, ``bin_score``, ``config`` dict); ``DataParallel``
            / ``DistributedDataParallel`` wrappers are unwrapped.
        matcher: ``"imatcher"`` or ``"sinkhorn"`` (the original transport, for parity checks).
        k: iMatcher graph neighbours (default: preset ``mvp_rg``, 12).
        feature_dim: iMatcher's width d (default: preset ``mvp_rg``, 256).
        config: a full :class:`IMatcherConfig`; ``input_dim`` is set to ``descriptor_dim`` (132)
            when it differs from ``feature_dim`` (256 in the MVP-RG preset).
        imatcher: an existing (e.g. trained) iMatcher to use.
        dtype: the iMatcher's dtype; LoGDesc runs in float64.
        skip_sinkhorn: run the original forward with 0 Sinkhorn iterations (its output is replaced).
        eps: smallest unassigned mass of the dustbin entries.
        estimator: the matches of an evaluation forward: ``"mutual_top1"`` (mutual top-1 pairs of
            the assignment, the paper's), ``"native"`` (LoGDesc's rule against the dustbin) or
            ``"default"`` (:data:`DEFAULT_ESTIMATORS`: mutual top-1 for the iMatcher, LoGDesc's
            rule for Sinkhorn).
        preset: a key of :data:`PRESETS` (the trainer's): its iMatcher ``feature_dim`` and ``k``
            (the same as the default ``mvp_rg`` configuration).
        **overrides: :class:`IMatcherConfig` field overrides (``feature_dim=64``, ...; not ``input_dim``).

    Returns:
        ``model``, patched in place; the iMatcher is the child ``imatcher``. Patching again with the
        same options (and no ``imatcher``) is a no-op; other options re-patch.

    Raises:
        ValueError: unknown matcher or estimator, not a LoGDesc_reg, or a model patched by another adapter.
    """
    return ADAPTER.patch(model, matcher, imatcher=imatcher, k=k, feature_dim=feature_dim, config=config, dtype=dtype,
                         skip_sinkhorn=skip_sinkhorn, eps=eps, estimator=estimator, preset=preset, **overrides)


unpatch = ADAPTER.unpatch
is_patched = ADAPTER.is_patched
patched = ADAPTER.patched
