"""Per-instance patch of a GeoTransformer experiment model: iMatcher as the fine-level matcher.

How it hooks into the real ``experiments/*/model.py`` ``GeoTransformer.forward`` (see README):
the dense matching is inline in ``forward``::

    feats_list = self.backbone(feats, data_dict)                      # feats_f = feats_list[0]
    ...patch points/feats/masks gathered with index_select...
    matching_scores = einsum(ref_knn_feats, src_knn_feats) / sqrt(C)
    matching_scores = self.optimal_transport(matching_scores, ref_knn_masks, src_knn_masks)
    output_dict['matching_scores'] = matching_scores
    with torch.no_grad():
        matching_scores = matching_scores[:, :-1, :-1]                # use_dustbin=False
        ... = self.fine_matching(ref_knn_points, src_knn_points, ref_knn_masks, src_knn_masks,
                                 matching_scores, node_corr_scores)

iMatcher needs the patch points and features, which ``optimal_transport`` does not receive. The
patch swaps the classes of four modules of *this instance* (``imatcher_core.plugin.patching``):

* the model: ``forward`` opens a per-call session (a ``ContextVar``: thread- and re-entrancy-safe)
  holding ``data_dict``, runs the original ``forward``, then writes iMatcher's
  ``(P, K+1, K+1)`` log-scores into ``output_dict['matching_scores']`` (what ``FineMatchingLoss``
  reads);
* ``backbone``: records its output (``feats_list[0]`` are the fine features);
* ``optimal_transport``: records the scores and masks and returns a placeholder
  ``(P, K+1, K+1)`` tensor (no Sinkhorn is run);
* ``fine_matching``: receives the patch points and masks; checks that its score argument is the
  placeholder (the data flow above), recovers each valid slot's fine-point index by exact row
  lookup of the patch points in the fine cloud, gathers the features, checks that they reproduce
  the recorded scores exactly (else raises), runs iMatcher batched over all patch pairs (chunked,
  with gradients when the model's forward had them), and calls the original
  ``LocalGlobalRegistration`` with the iMatcher log-scores (it exponentiates them).

In ``matcher="sinkhorn"`` mode only ``optimal_transport`` changes: it runs the same learnable
Sinkhorn (same ``alpha``, iterations) device-agnostically and chunked; outputs equal the original.
"""

from __future__ import annotations

import contextlib
import contextvars
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from imatcher_core._checks import check_rigid_transform
from imatcher_core.matcher import MASKED_LOG_SCORE, IMatcher, IMatcherConfig
from imatcher_core.plugin import Adapter, PatchPlan, Target, matcher_config, place_like, unwrap_parallel
from imatcher_core.plugin.kit import check_config_overrides, check_preset_or_config

from .dense import (
    DEFAULT_MAX_CHUNK_ELEMENTS,
    imatcher_dense_matching,
    lookup_rows,
    scores_from_feats,
    sinkhorn_dense_matching,
)
from .evaluation import overhead_clock, stopwatch
from .records import correspondence_records

__all__ = ["ADAPTER", "MATCHERS", "TAG", "detect", "is_patched", "patch", "patched", "unpatch"]

TAG = "geotransformer"
MATCHERS = ("imatcher", "sinkhorn")
#: The iMatcher presets ``patch(preset=...)`` takes (the paper's rows of this setting).
_PRESETS = ("3dmatch", "kitti")
_REQUIRED = ("backbone", "optimal_transport", "fine_matching")


@dataclass
class _Session:
    """State of one forward call of one patched model."""

    owners: frozenset[int]  # ids of the patched modules of this model
    data_dict: dict[str, Any]
    grad_enabled: bool
    backbone_out: Any = None
    scores: Tensor | None = None
    ref_masks: Tensor | None = None
    src_masks: Tensor | None = None
    ot_grad_enabled: bool = False
    placeholder: Tensor | None = None
    result: Tensor | None = None
    matcher: IMatcher | None = None


_SESSION: contextvars.ContextVar[_Session | None] = contextvars.ContextVar("imatcher_geotransformer", default=None)


def _session_for(module: nn.Module) -> _Session | None:
    session = _SESSION.get()
    return session if session is not None and id(module) in session.owners else None



def _owners(root: nn.Module) -> frozenset[int]:
    """Ids of the modules patched for ``root`` (computed per call, so copies and replicas work)."""
    return frozenset(id(getattr(root, name)) for name in _REQUIRED) | {id(root)}


# ------------------------------------------------------------------------------------------------
# Overridden methods (bound to the per-instance classes; they call the original via super()).


def _model_forward(self: nn.Module, data_dict: dict[str, Any], *args: Any, **kwargs: Any) -> dict[str, Any]:
    session = _Session(
        owners=_owners(self), data_dict=data_dict, grad_enabled=torch.is_grad_enabled(),
        matcher=getattr(self, "imatcher", None),
    )
    token = _SESSION.set(session)
    try:
        output = super(type(self), self).forward(data_dict, *args, **kwargs)
    finally:
        _SESSION.reset(token)
    if session.placeholder is not None and session.result is None:
        raise RuntimeError(
            "imatcher_geotransformer: optimal_transport ran but fine_matching never consumed its scores; "
            "this model's forward does not follow GeoTransformer's dense-matching data flow"
        )
    if session.result is not None and isinstance(output, dict):
        output["matching_scores"] = session.result
    return output


def _backbone_forward(self: nn.Module, *args: Any, **kwargs: Any) -> Any:
    out = super(type(self), self).forward(*args, **kwargs)
    session = _session_for(self)
    if session is not None:
        session.backbone_out = out
    return out


def _ot_forward(self: nn.Module, scores: Tensor, row_masks: Tensor | None = None,
                col_masks: Tensor | None = None) -> Tensor:
    options = self._imatcher_options
    session = _session_for(self)
    if options["matcher"] == "sinkhorn" or session is None:
        return sinkhorn_dense_matching(
            self, scores, row_masks, col_masks, chunk_size=options["chunk_size"],
            max_chunk_elements=options["max_chunk_elements"],
        )
    p, k_ref, k_src = scores.shape
    session.scores = scores.detach()
    session.ref_masks = row_masks if row_masks is not None else scores.new_ones(p, k_ref, dtype=torch.bool)
    session.src_masks = col_masks if col_masks is not None else scores.new_ones(p, k_src, dtype=torch.bool)
    session.ot_grad_enabled = torch.is_grad_enabled()
    session.placeholder = scores.new_full((p, k_ref + 1, k_src + 1), MASKED_LOG_SCORE)
    return session.placeholder


def _fine_level(data_dict: dict[str, Any], num_fine: int) -> tuple[Tensor, int]:
    """The stacked fine cloud and the reference length: the level whose size matches the features."""
    points, lengths = data_dict.get("points"), data_dict.get("lengths")
    if points is None or lengths is None:
        raise RuntimeError("imatcher_geotransformer: data_dict lacks 'points'/'lengths' (stacked-mode collation)")
    for level_points, level_lengths in zip(points, lengths):
        if level_points.shape[0] == num_fine:
            return level_points.detach(), int(level_lengths[0])
    raise RuntimeError(
        f"imatcher_geotransformer: no level of data_dict['points'] has {num_fine} points (the number of fine "
        f"features from the backbone); levels have {[int(p.shape[0]) for p in points]}"
    )


def _patch_feats(knn_points: Tensor, knn_masks: Tensor, cloud: Tensor, feats: Tensor, side: str) -> Tensor:
    """Fine features of each valid patch slot, found by exact lookup of its point in ``cloud``."""
    index, found = lookup_rows(cloud, knn_points[knn_masks])
    if not bool(found.all()):
        raise RuntimeError(
            f"imatcher_geotransformer: {int((~found).sum())} {side} patch points are not points of the fine cloud; "
            "the model's patch points do not come from data_dict['points'] as in GeoTransformer"
        )
    out = feats.new_zeros(*knn_masks.shape, feats.shape[-1])
    out[knn_masks] = feats[index]
    return out


def _fine_matching_forward(self: nn.Module, ref_knn_points: Tensor, src_knn_points: Tensor, ref_knn_masks: Tensor,
                           src_knn_masks: Tensor, score_mat: Tensor, global_scores: Tensor, *args: Any,
                           **kwargs: Any) -> Any:
    base = super(type(self), self).forward
    session = _session_for(self)
    if session is None or session.placeholder is None:
        return base(ref_knn_points, src_knn_points, ref_knn_masks, src_knn_masks, score_mat, global_scores,
                    *args, **kwargs)
    options = self._imatcher_options
    matcher = session.matcher
    if matcher is None:
        raise RuntimeError("imatcher_geotransformer: the patched model has no 'imatcher' child")
    placeholder = session.placeholder
    if score_mat.untyped_storage().data_ptr() != placeholder.untyped_storage().data_ptr():
        raise RuntimeError("imatcher_geotransformer: fine_matching did not receive optimal_transport's output")
    feats_list = session.backbone_out
    if not isinstance(feats_list, list | tuple) or not isinstance(feats_list[0], Tensor):
        raise RuntimeError("imatcher_geotransformer: the backbone output is not a list of feature tensors")
    feats_f = feats_list[0]
    cloud, ref_length = _fine_level(session.data_dict, feats_f.shape[0])

    clock = overhead_clock()  # open only while the runner times the evaluation
    t0 = stopwatch(ref_knn_points) if clock is not None else 0.0
    with torch.set_grad_enabled(session.ot_grad_enabled):
        ref_feats = _patch_feats(ref_knn_points, ref_knn_masks, cloud[:ref_length], feats_f[:ref_length], "reference")
        src_feats = _patch_feats(src_knn_points, src_knn_masks, cloud[ref_length:], feats_f[ref_length:], "source")
        if options["verify"]:
            recovered = scores_from_feats(ref_feats.detach(), src_feats.detach())
            expected = session.scores
            tol = 1e-4 * max(1.0, float(expected.abs().max()) if expected.numel() else 1.0)
            if recovered.shape != expected.shape or not torch.allclose(recovered, expected, rtol=1e-4, atol=tol):
                raise RuntimeError(
                    "imatcher_geotransformer: the recovered patch features do not reproduce the model's fine scores "
                    "(duplicate fine points, or a forward hook altering the backbone output?); "
                    "pass verify=False to skip this check"
                )
        if clock is not None:  # the look-ups and the check: the patch's own work, reported apart
            clock.append((stopwatch(ref_knn_points) - t0) * 1000.0)
        gt = session.data_dict.get("transform") if matcher.training else None
        if gt is not None:  # before any dtype conversion: an integer GT is an error, not a cast
            gt = check_rigid_transform(gt[None] if isinstance(gt, Tensor) and gt.dim() == 2 else gt,
                                       'data_dict["transform"]', 1)[0]  # fmt: skip
        result = imatcher_dense_matching(
            matcher, ref_knn_points, src_knn_points, ref_feats.to(_param_dtype(matcher)),
            src_feats.to(_param_dtype(matcher)), ref_knn_masks, src_knn_masks,
            gt_transform=None if gt is None else gt.detach().to(ref_knn_points),
            chunk_size=options["chunk_size"], max_chunk_elements=options["max_chunk_elements"],
        ).to(placeholder.dtype)
    session.result = result
    handed = result.detach()
    if score_mat.shape[1:] == placeholder.shape[1:]:  # use_dustbin=True hands the full matrix
        scores_in = handed
    else:
        scores_in = handed[:, : score_mat.shape[1], : score_mat.shape[2]]
    with _threshold(self, options["confidence_threshold"]):
        return base(ref_knn_points, src_knn_points, ref_knn_masks, src_knn_masks, scores_in, global_scores,
                    *args, **kwargs)


@contextlib.contextmanager
def _threshold(fine_matching: nn.Module, value: float | None) -> Iterator[None]:
    """The registration's ``confidence_threshold`` set to ``value`` for one call (``None``: left as it is)."""
    if value is None:
        yield
        return
    if not hasattr(fine_matching, "confidence_threshold"):
        raise RuntimeError("imatcher_geotransformer: confidence_threshold given, but the model's fine_matching has "
                           "no confidence_threshold attribute (not GeoTransformer's LocalGlobalRegistration)")
    saved = fine_matching.confidence_threshold
    fine_matching.confidence_threshold = value
    try:
        yield
    finally:
        fine_matching.confidence_threshold = saved


def _param_dtype(module: nn.Module) -> torch.dtype:
    return next(module.parameters()).dtype


# ------------------------------------------------------------------------------------------------
# Public API


def detect(model: nn.Module) -> None:
    """Check that ``model`` (unwrapped) is a GeoTransformer experiment model.

    Raises:
        ValueError: a child module ``backbone``, ``optimal_transport`` or ``fine_matching`` is missing.
    """
    missing = [name for name in _REQUIRED if not isinstance(getattr(model, name, None), nn.Module)]
    if missing:
        raise ValueError(f"{type(model).__name__} is not a GeoTransformer model: missing child module(s) {missing}")


def _options(root: nn.Module, matcher: str, *, k: int | None = None, feature_dim: int | None = None,
             config: IMatcherConfig | None = None, chunk_size: int | None = None,
             max_chunk_elements: int = DEFAULT_MAX_CHUNK_ELEMENTS, verify: bool = True,
             confidence_threshold: float | None = None) -> dict[str, Any]:  # fmt: skip
    if confidence_threshold is not None:
        if matcher != "imatcher":
            raise ValueError("confidence_threshold sets the fine matching's threshold on the iMatcher's scores: "
                             "matcher='imatcher' only (the Sinkhorn arm keeps the model's own)")  # fmt: skip
        value = float(confidence_threshold)
        if not 0.0 <= value < 1.0:
            raise ValueError(f"confidence_threshold must be in [0, 1), got {confidence_threshold!r}")
        confidence_threshold = value
    return {"k": k, "feature_dim": feature_dim, "config": config, "chunk_size": chunk_size,
            "max_chunk_elements": max_chunk_elements, "verify": verify,
            "confidence_threshold": confidence_threshold}  # fmt: skip


def _build(root: nn.Module, options: dict[str, Any], imatcher: nn.Module | None) -> PatchPlan:
    """``optimal_transport`` always; with iMatcher also ``backbone``, ``fine_matching`` and the child ``imatcher``.

    The patched submodules read the options from their per-instance class (``_imatcher_options``).
    """
    own = {"_imatcher_options": options}
    targets: list[Target] = [(root.optimal_transport, {"forward": _ot_forward, **own}, {})]
    root_children: dict[str, nn.Module] = {}
    if options["matcher"] == "imatcher":
        module = imatcher
        if module is None:
            module = IMatcher(_make_config(root, options["k"], options["feature_dim"], options["config"]))
        # follow the model's device, dtype and mode (patching after model.eval() stays eval)
        root_children["imatcher"] = place_like(module, next(root.parameters(), None), root.training)
        targets += [
            (root.backbone, {"forward": _backbone_forward}, {}),
            (root.fine_matching, {"forward": _fine_matching_forward, **own}, {}),
        ]
    targets.append((root, {"forward": _model_forward}, root_children))
    return PatchPlan(targets)


#: The class ``imatcher run`` patches as it is built: ``experiments/<name>/model.py``'s ``GeoTransformer``
#: (``create_model(cfg)``), imported as ``model`` by the experiment's ``trainval.py`` / ``test.py``.
CONSTRUCTION_TARGETS = ("model:GeoTransformer",)

#: The kit's record machinery (``last_match``, ``inlier_ratio``, ``set_ground_truth``) over the dense
#: correspondences, the GT kept as given (:mod:`.records` says why).
ADAPTER = Adapter(tag=TAG, matchers=MATCHERS, detect=detect, options=_options, build=_build,
                  construction_targets=CONSTRUCTION_TARGETS, matcher_options=True, records=correspondence_records,
                  gt_as_given=True)


def patch(
    model: nn.Module, matcher: str = "imatcher", *, k: int | None = None, feature_dim: int | None = None,
    config: IMatcherConfig | None = None,
    imatcher: IMatcher | None = None,
    chunk_size: int | None = None,
    max_chunk_elements: int = DEFAULT_MAX_CHUNK_ELEMENTS,
    verify: bool = True,
    allow_untrained: bool = False,
    preset: str | None = None,
    confidence_threshold: float | None = None,
    **config_overrides: Any,
) -> nn.Module:
    """Replace the fine-level dense matching of one GeoTransformer model instance.

    Args:
        model: a GeoTransformer experiment model (``backbone``, ``optimal_transport``,
            ``fine_matching`` children; ``DataParallel`` / ``DistributedDataParallel`` wrappers
            are unwrapped).
        matcher: ``"imatcher"`` or ``"sinkhorn"`` (GeoTransformer's own transport, run chunked and
            device-agnostically; outputs equal the unpatched model's).
        k: iMatcher's descriptor-graph neighbours; default 32 when ``num_points_in_patch >= 128``
            (KITTI, paper) else 12.
        feature_dim: iMatcher's width d (default 256, the 3DMatch / KITTI presets').
        config: a full :class:`IMatcherConfig` (``k`` then overrides its ``k``); ``input_dim`` is
            filled in from the backbone width when it differs from ``feature_dim``.
        imatcher: an existing (e.g. trained) :class:`IMatcher` to use instead of a new one.
        chunk_size: patch pairs per iMatcher/Sinkhorn call; ``None``: from ``max_chunk_elements``.
        max_chunk_elements: chunk budget in ``patches x K x K x d`` elements.
        verify: check that the recovered patch features reproduce the model's fine scores.
        allow_untrained: evaluate the iMatcher even after a checkpoint without its weights (an
            upstream GeoTransformer snapshot) was loaded; by default that evaluation raises
            (:mod:`imatcher_core.plugin.provenance`), since its scores would be random.
        preset: ``"3dmatch"`` or ``"kitti"``: the paper's iMatcher settings of that row (d = 256,
            k = 12 / 32) as the base config (the runner's ``imatcher train/compare`` passes it); ``preset`` or
            ``config``, not both (the kit's rule, :func:`~imatcher_core.plugin.check_preset_or_config`).
        confidence_threshold: (ours, iMatcher only) the fine matching's ``confidence_threshold`` on the
            iMatcher's scores, in [0, 1); ``None`` (default): the model's own (upstream's 0.05, set for its
            Sinkhorn's scores, under which the iMatcher keeps far fewer correspondences:
            ``benchmarks/geotransformer/``). Set for the registration call only; the module keeps its value.
        **config_overrides: :class:`IMatcherConfig` fields (``feature_dim``, ``k``, ...) applied to the
            base config (``config``, else ``preset``'s, else the default for the patch size).

    Returns:
        ``model``, patched in place. The iMatcher is the child ``imatcher`` of the model
        (``state_dict`` keys ``imatcher.*``), on the model's device and dtype. Patching again with
        the same options (and no ``imatcher``) is a no-op; other options re-patch.

    Raises:
        ValueError: unknown matcher, a model without the expected children, or a model patched by
        another adapter.
    """
    check_preset_or_config(preset, config, _PRESETS)
    if preset is not None or config_overrides:
        check_config_overrides(config_overrides)
        if config is None:
            if preset is None:
                num_points = getattr(unwrap_parallel(model), "num_points_in_patch", None) or 0
                preset = "kitti" if num_points >= 128 else "3dmatch"
            config = IMatcherConfig.preset(preset)
        config = config.replace(**config_overrides) if config_overrides else config
    return ADAPTER.patch(model, matcher, imatcher=imatcher, k=k, feature_dim=feature_dim, config=config,
                         chunk_size=chunk_size, max_chunk_elements=max_chunk_elements, verify=verify,
                         allow_untrained=allow_untrained, confidence_threshold=confidence_threshold)


def _make_config(root: nn.Module, k: int | None, feature_dim: int | None, config: IMatcherConfig | None
                 ) -> IMatcherConfig:
    num_points = getattr(root, "num_points_in_patch", None)
    default = "kitti" if (num_points or 0) >= 128 else "3dmatch"
    config = matcher_config(config, default, k=k, width=_fine_width(root), feature_dim=feature_dim)
    if num_points is not None and config.k >= num_points:
        raise ValueError(f"iMatcher k={config.k} must be smaller than num_points_in_patch={num_points}")
    return config


def _fine_width(root: nn.Module) -> int | None:
    """The fine feature width: the output width of the backbone's last layer, if it can be read."""
    last = None
    for m in root.backbone.modules():
        if isinstance(m, nn.Linear | nn.Conv1d):
            last = m
    if last is None:
        return None
    return last.out_features if isinstance(last, nn.Linear) else last.out_channels


unpatch = ADAPTER.unpatch
is_patched = ADAPTER.is_patched
patched = ADAPTER.patched
