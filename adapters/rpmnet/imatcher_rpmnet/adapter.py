"""Swap the Sinkhorn step of an RPMNet model (learning3d, yewzijian/RPMNet) for iMatcher.

RPMNet iterates: predict ``beta, alpha`` from the current (transformed) source and the reference,
extract 96-d PPF features, affinity ``-beta (d_feat - alpha)``, slack Sinkhorn -> soft
assignment ``perm (B,J,K)``, weighted reference ``perm @ ref / rowsum``, rigid solve from the
*original* source with weights ``rowsum``, then move the source by the detached estimate for the
next iteration. :func:`patch` gives the model instance a per-instance subclass whose ``forward``
(and learning3d's ``spam``) run that loop with the chosen matcher in place of the Sinkhorn step,
on the PPF features and the current transformed source. Nothing global is patched
(``learning3d.models.rpmnet.sinkhorn`` is untouched; other instances keep the original).

Outputs are the model's own: learning3d's dict (``est_R``, ``est_t``, ``est_T``,
``transformed_source``, ``perm_matrices_init``, ``perm_matrices``, ``weighted_template``, ``beta``,
``alpha``, ``transforms``) or the original's ``(transforms, endpoints)``; every ``perm_matrices``
entry has row and column sums <= 1 (slack Sinkhorn; iMatcher's ``S``), so RPMNet's losses
(including its inlier loss on ``1 - sums``) read them unchanged.

Rigid solve (``solver``): by default ``"procrustes"``, :func:`imatcher_core.geometry.weighted_procrustes`
on ``(source, weighted reference, rowsum)`` replaces RPMNet's ``compute_rigid_transform``, whose
``assert det > 0`` turns a NaN into an AssertionError and whose SVD backward is infinite for
repeated singular values; it differs from RPMNet's only by RPMNet's ``+1e-5`` in the weight
normalisation (measured <= 1e-6 on the parity test). ``solver="native"`` calls the model module's
own ``compute_rigid_transform`` instead (bit-level parity of the native Sinkhorn path).

Matchers: ``"sinkhorn"``, RPMNet's own slack Sinkhorn (``imatcher_core.sinkhorn.rpm_sinkhorn``
with the model's ``num_sk_iter`` and ``add_slack``; equal to the unpatched model), and
``"imatcher"`` (:class:`~imatcher_core.IMatcher`, ``feature_dim=96`` preset, ``input_dim`` = PPF
width).

Evaluation pose (``estimator``, :data:`imatcher_core.plugin.layer.ESTIMATORS`): ``"mutual_top1"``
solves each iteration from the mutual top-1 pairs of the assignment with a weighted Procrustes, the
kept pairs weighted by their scores (the paper's object-centric protocol binarises S; the score weights
are ours, :func:`imatcher_core.pose.mutual_top1_procrustes`); ``"native"`` is RPMNet's soft solve (the
rigid solve above on ``perm @ ref / rowsum`` with weights ``rowsum``). ``"default"``: ``"mutual_top1"``
for the iMatcher (the paper's protocol), ``"native"`` for RPMNet's Sinkhorn (our choice: the paper says
nothing about the Sinkhorn arms' pose; RPMNet's own estimator keeps that arm the published RPMNet). Training always uses
the soft solve. ``binarize=True/False`` is the older spelling of ``"mutual_top1"``/``"native"``.

Device: everything follows the model's device (learning3d's PPFNet and RPMNet are device-agnostic).
"""

from __future__ import annotations

import inspect
import sys
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from imatcher_core.geometry import invert_transform, make_transform, weighted_procrustes
from imatcher_core.matcher import IMatcherConfig
from imatcher_core.plugin import (
    AdapterPreset,
    check_choice,
    check_config_overrides,
    check_preset_or_config,
    supported_root,
)
from imatcher_core.plugin.adapter import Adapter, PatchPlan
from imatcher_core.plugin.kit import place_like, unsupported_model
from imatcher_core.plugin.layer import (
    DUSTBINS,
    MatchingLayer,
    resolve_estimator,
)
from imatcher_core.plugin.patching import PatchRecord, get_patch, original_class
from imatcher_core.pose import mutual_top1_procrustes

__all__ = ["ADAPTER", "CONSTRUCTION_TARGETS", "DEFAULT_ESTIMATORS", "ESTIMATOR_LABELS", "FLAVORS", "MATCHERS",
           "PRESETS", "SIZES", "SOLVERS", "detect", "is_patched", "patch", "patched", "unpatch"]

TAG = "rpmnet"
_EPS = 1e-5  # RPMNet's denominator guard in the weighted reference
_SPAM_ATTRIBUTES = ("beta", "alpha", "feat_source", "feat_template", "affinity", "perm_matrix")

#: The RPMNet implementations this adapter recognises (by structure).
FLAVORS = {
    "learning3d": "learning3d.models.RPMNet: forward(template, source, max_iterations) -> dict",
    "yewzijian": (
        "yewzijian/RPMNet models.rpmnet.RPMNet(EarlyFusion): forward(data, num_iter) -> (transforms, endpoints)"
    ),
}
MATCHERS = ("sinkhorn", "imatcher")
SOLVERS = ("procrustes", "native")
#: What ``estimator="default"`` means per matcher: the paper's protocol for the iMatcher; for Sinkhorn our choice,
#: RPMNet's own soft solve (the paper gives no pose rule for the Sinkhorn arms).
DEFAULT_ESTIMATORS = {"imatcher": "mutual_top1", "sinkhorn": "native"}
#: Short names of the evaluation estimators, for result tables.
ESTIMATOR_LABELS = {"mutual_top1": "mutual top-1 + weighted Procrustes", "native": "RPMNet soft solve"}

#: Paper defaults ("Training parameters"): TUD-L RPMNet d=96, k=12, batch 16, 30 epochs, Adam 1e-4;
#: RPMNet's 2 training / 5 evaluation iterations.
PRESETS: dict[str, AdapterPreset] = {
    "tudl": AdapterPreset(
        name="tudl", matcher=IMatcherConfig(feature_dim=96,
        k=12), epochs=30, batch_size=16, lr=1e-4, emb_dims=96, train_iterations=2, eval_iterations=5,
    ),
}

#: The size presets of ``imatcher train/compare --size NAME`` (``--quick`` is ``--size quick``): TrainConfig
#: (``"train"``) and DataOptions (``"data"``) overrides applied before the command line's own options, in
#: place of the paper's preset sizes (:data:`PRESETS`, for GPUs).
#:
#: * ``quick``: small clouds, a small synthetic TUD-L set and few epochs, so that a full Sinkhorn-vs-iMatcher
#:   comparison finishes in minutes on 2 CPU cores; sized for run time (never tuned on the test pairs), at the
#:   paper's matcher width d = 96.
#: * ``cpu``: <= 15 minutes of training per arm on 2 CPU cores. Against quick: 15 epochs (not 6) and 100 test
#:   pairs (not 60); the same training set and backbone. d = 256 did better on the validation split, 3 seeds,
#:   on the procedural objects (``benchmarks/matching_budgets/effects_rpmnet.md``) and on the real TUD-L
#:   models (``effects_rpmnet_real.md``), but the paper gives RPMNet d = 96, so that stays and d = 256 is an
#:   option (``--matcher-d 256``). The epochs are what the budget leaves: with 1 quiet thread
#:   (``benchmarks/cpu_preset/time_epoch.py --size cpu``) the iMatcher arm is the slower one, ~60 s per epoch
#:   at d = 96, so 15 epochs are ~15 min with 1 thread, less with both cores.
SIZES: dict[str, dict[str, dict[str, Any]]] = {
    "quick": {
        "train": {"epochs": 6, "batch_size": 8, "model_overrides": {"num_neighbors": 32},
                  "matcher_config": {"feature_dim": 96, "k": 12}},
        "data": {"num_src": 128, "num_tgt": 256, "synth_train_frames": 40, "synth_test_frames": 15,
                 "synth_image_size": (320, 240), "max_rotation_deg": 45.0},
    },
    "cpu": {
        "train": {"epochs": 15, "batch_size": 8, "model_overrides": {"num_neighbors": 32},
                  "matcher_config": {"feature_dim": 96, "k": 12}},
        "data": {"num_src": 128, "num_tgt": 256, "synth_train_frames": 40, "synth_test_frames": 25,
                 "synth_image_size": (320, 240), "max_rotation_deg": 45.0},
    },
}

# ----------------------------------------------------------------------------------------------
# Detection


def _unsupported(net: object, why: str) -> TypeError:
    return unsupported_model(TAG, net, why, FLAVORS)


def detect(net: object) -> str:
    """Which RPMNet implementation ``net`` is, from its structure (attributes and signatures).

    A supported model has ``weights_net`` and ``feat_extractor`` submodules, ``compute_affinity``,
    ``add_slack`` and ``num_sk_iter``, and its class's module defines ``match_features`` and
    ``compute_rigid_transform``.

    Args:
        net: the model; a ``DataParallel`` / ``DistributedDataParallel`` is unwrapped.

    Returns:
        The flavour, a key of :data:`FLAVORS`.

    Raises:
        TypeError: not a supported RPMNet; the message lists the supported ones.
    """
    net = supported_root(TAG, net, ("weights_net", "feat_extractor"), FLAVORS)
    for attr in ("compute_affinity", "add_slack", "num_sk_iter"):
        if not hasattr(net, attr):
            raise _unsupported(net, f"no attribute {attr!r}")
    _module_functions(net)
    names = [p.name for p in list(inspect.signature(original_class(net).forward).parameters.values())[1:]]
    if names[:3] == ["template", "source", "max_iterations"] and callable(getattr(net, "spam", None)):
        return "learning3d"
    if names[:2] == ["data", "num_iter"]:
        return "yewzijian"
    raise _unsupported(net, f"unrecognised forward signature {names}")


def _module_functions(net: nn.Module) -> dict[str, Callable[..., Any]]:
    """``match_features`` and ``compute_rigid_transform`` of the module defining the model's class."""
    for cls in original_class(net).__mro__:
        module = sys.modules.get(cls.__module__)
        fns = {name: getattr(module, name, None) for name in ("match_features", "compute_rigid_transform")}
        if all(callable(f) for f in fns.values()):
            return fns  # type: ignore[return-value]
    raise _unsupported(net, "its module defines no match_features / compute_rigid_transform")


def _feature_width(extractor: nn.Module) -> int:
    """Output width of the PPF feature extractor (``emb_dims``/``feature_dim``, else its last layer)."""
    for attr in ("emb_dims", "feature_dim"):
        value = getattr(extractor, attr, None)
        if isinstance(value, int):
            return value
    width = None
    for module in extractor.modules():
        if isinstance(module, nn.Linear):
            width = module.out_features
        elif isinstance(module, nn.Conv1d | nn.Conv2d):
            width = module.out_channels
    if width is None:
        raise TypeError("cannot tell the feature extractor's output width: pass input_dim=... to patch()")
    return width


# ----------------------------------------------------------------------------------------------
# One RPMNet iteration with the chosen matcher


@dataclass
class _Step:
    beta: Tensor
    alpha: Tensor
    feat_src: Tensor
    feat_ref: Tensor
    affinity: Tensor
    perm: Tensor
    weighted_ref: Tensor


def _match_step(
    net: nn.Module,
    xyz_src_t: Tensor,
    norm_src_t: Tensor,
    xyz_ref: Tensor,
    norm_ref: Tensor,
    src_to_input: Tensor | None,
) -> _Step:
    """RPMNet's matching step on the current source, with the patched matcher for the Sinkhorn."""
    record = get_patch(net)
    layer: MatchingLayer = net.imatcher  # type: ignore[assignment]
    beta, alpha = net.weights_net([xyz_src_t, xyz_ref])
    feat_src = net.feat_extractor(xyz_src_t, norm_src_t)
    feat_ref = net.feat_extractor(xyz_ref, norm_ref)
    feat_distance = record.state["match_features"](feat_src, feat_ref)  # type: ignore[union-attr]
    affinity = net.compute_affinity(beta, feat_distance, alpha=alpha)
    perm, _ = layer.match(
        xyz_src_t,
        xyz_ref,
        feat_src,
        feat_ref,
        logits=affinity,
        n_iters=int(net.num_sk_iter),
        slack=bool(net.add_slack),
        src_to_input=src_to_input,
    )
    weighted_ref = perm @ xyz_ref / (torch.sum(perm, dim=2, keepdim=True) + _EPS)
    return _Step(beta, alpha, feat_src, feat_ref, affinity, perm, weighted_ref)


def _patched_spam(self: nn.Module, xyz_template: Tensor, norm_template: Tensor, xyz_source: Tensor,
                  norm_source: Tensor) -> Tensor:
    """learning3d's ``spam`` contract: sets beta, alpha, feat_*, affinity, perm_matrix; returns weighted template."""
    step = _match_step(self, xyz_source, norm_source, xyz_template, norm_template,
                       get_patch(self).state.get("src_to_input"))  # type: ignore[union-attr]
    self.beta, self.alpha = step.beta, step.alpha
    self.feat_source, self.feat_template = step.feat_src, step.feat_ref
    self.affinity, self.perm_matrix = step.affinity, step.perm
    return step.weighted_ref


def _solve(net: nn.Module, step: _Step, xyz_src: Tensor, xyz_ref: Tensor) -> Tensor:
    """(B, 3, 4) source -> reference from the step, with the configured solver."""
    record = get_patch(net)
    layer: MatchingLayer = net.imatcher  # type: ignore[assignment]
    if layer.use_binarized:
        transform, _, _ = mutual_top1_procrustes(layer.binarized_scores(step.perm), xyz_src, xyz_ref)
        return transform[:, :3, :]
    weights = torch.sum(step.perm, dim=2)
    if record.options["solver"] == "native":  # type: ignore[union-attr]
        native = record.state["compute_rigid_transform"]  # type: ignore[union-attr]
        return native(xyz_src, step.weighted_ref, weights=weights)
    return weighted_procrustes(xyz_src, step.weighted_ref, weights)[:, :3, :]


def _iterate(net: nn.Module, xyz_src: Tensor, norm_src: Tensor, xyz_ref: Tensor, norm_ref: Tensor,
             num_iter: int, use_spam: bool) -> dict[str, list[Any]]:
    """RPMNet's iteration loop (the detach between iterations kept); returns per-iteration lists."""
    layer: MatchingLayer = net.imatcher  # type: ignore[assignment]
    state = get_patch(net).state  # type: ignore[union-attr]
    layer.begin()
    xyz_src_t, norm_src_t = xyz_src, norm_src
    src_to_input = None
    out: dict[str, list[Any]] = {k: [] for k in ("transforms", "gamma", "perm", "weighted", "beta", "alpha")}
    for _ in range(num_iter):
        if use_spam:
            state["src_to_input"] = src_to_input
            try:
                weighted = net.spam(xyz_ref, norm_ref, xyz_src_t, norm_src_t)
            finally:
                state["src_to_input"] = None
            step = _Step(net.beta, net.alpha, net.feat_source, net.feat_template, net.affinity, net.perm_matrix,
                         weighted)
        else:
            step = _match_step(net, xyz_src_t, norm_src_t, xyz_ref, norm_ref, src_to_input)
        transform = _solve(net, step, xyz_src, xyz_ref)  # (B, 3, 4)
        rot, trans = transform[..., :3, :3].detach(), transform[..., :3, 3].detach()
        xyz_src_t = torch.matmul(xyz_src, rot.transpose(-1, -2)) + trans[..., None, :]
        norm_src_t = norm_src @ rot.transpose(-1, -2)
        src_to_input = invert_transform(make_transform(rot, trans))
        out["transforms"].append(transform)
        out["gamma"].append(torch.exp(step.affinity))
        out["perm"].append(step.perm)
        out["weighted"].append(step.weighted_ref)
        out["beta"].append(step.beta.detach().cpu().numpy())
        out["alpha"].append(step.alpha.detach().cpu().numpy())
    return out


def _patched_forward_learning3d(
    self: nn.Module, template: Tensor, source: Tensor, max_iterations: int = 1
) -> dict[str, Any]:
    """learning3d's ``RPMNet.forward`` contract, with the patched matcher and solver."""
    xyz_template, norm_template = self.split_normals(template)
    xyz_source, norm_source = self.split_normals(source)
    out = _iterate(self, xyz_source, norm_source, xyz_template, norm_template, max_iterations, use_spam=True)
    last = out["transforms"][-1]
    est_t4 = make_transform(last[:, :3, :3], last[:, :3, 3])
    est_r, est_t = est_t4[:, :3, :3], est_t4[:, :3, 3]
    transformed = torch.bmm(est_r, source[:, :, :3].permute(0, 2, 1)).permute(0, 2, 1) + est_t.unsqueeze(1)
    return {
        "est_R": est_r,
        "est_t": est_t,
        "est_T": est_t4,
        "transformed_source": transformed,
        "perm_matrices_init": out["gamma"],
        "perm_matrices": out["perm"],
        "weighted_template": out["weighted"],
        "beta": np.stack(out["beta"], axis=0),
        "alpha": np.stack(out["alpha"], axis=0),
        "transforms": out["transforms"],
    }


def _patched_forward_original(self: nn.Module, data: dict, num_iter: int = 1) -> tuple[list[Tensor], dict]:
    """yewzijian/RPMNet's ``forward(data, num_iter)`` contract, with the patched matcher and solver."""
    xyz_ref, norm_ref = data["points_ref"][:, :, :3], data["points_ref"][:, :, 3:6]
    xyz_src, norm_src = data["points_src"][:, :, :3], data["points_src"][:, :, 3:6]
    out = _iterate(self, xyz_src, norm_src, xyz_ref, norm_ref, num_iter, use_spam=False)
    endpoints = {
        "perm_matrices_init": out["gamma"],
        "perm_matrices": out["perm"],
        "weighted_ref": out["weighted"],
        "beta": np.stack(out["beta"], axis=0),
        "alpha": np.stack(out["alpha"], axis=0),
    }
    return out["transforms"], endpoints


# ----------------------------------------------------------------------------------------------
# Public API


def _options(net: nn.Module, matcher: str, *, preset: str | None = None, config: IMatcherConfig | None = None,
             binarize: bool | None = None, estimator: str = "default", solver: str = "procrustes",
             dustbin: str = "unassigned", **overrides: Any) -> dict[str, Any]:  # fmt: skip
    check_preset_or_config(preset, config, PRESETS)
    check_choice("solver", solver, SOLVERS)
    check_config_overrides(overrides)
    chosen = resolve_estimator(estimator, DEFAULT_ESTIMATORS[matcher], binarize)
    check_choice("dustbin", dustbin, DUSTBINS)
    base: dict[str, Any] = {"preset": next(iter(PRESETS))} if config is None and preset is None else {"preset": preset}
    if config is not None:
        base["config"] = config
    return {**base, "binarize": chosen == "mutual_top1", "solver": solver, "dustbin": dustbin, **overrides}


def _build(net: nn.Module, options: dict[str, Any], imatcher: nn.Module | None) -> PatchPlan:
    """The matcher (child ``imatcher``) and the flavour's patched forward (and learning3d's ``spam``)."""
    flavor, matcher = detect(net), options["matcher"]
    cfg = None
    if matcher == "imatcher":
        config = {k: v for k, v in options.items()
                  if k not in ("matcher", "preset", "config", "binarize", "solver", "dustbin")}  # fmt: skip
        base = options.get("config") or PRESETS[options["preset"]].matcher
        cfg = base.replace(**{"input_dim": _feature_width(net.feat_extractor), **config})
    layer = MatchingLayer(matcher, cfg, binarize=options["binarize"], dustbin=options["dustbin"])
    layer = place_like(layer, next(net.parameters(), None), net.training)
    methods: dict[str, Callable[..., Any]]
    if flavor == "learning3d":
        methods = {"forward": _patched_forward_learning3d, "spam": _patched_spam}
    else:
        methods = {"forward": _patched_forward_original}
    state = {
        **_module_functions(net),
        "layer": layer,
        "flavor": flavor,
        "saved_attributes": {a: net.__dict__[a] for a in _SPAM_ATTRIBUTES if a in net.__dict__},
    }
    return PatchPlan([(net, methods, {"imatcher": layer})], state)


def _restore_attributes(net: nn.Module, record: PatchRecord) -> None:
    """learning3d's ``spam`` caches its last outputs as plain attributes: put back what was there."""
    for attr in _SPAM_ATTRIBUTES:
        net.__dict__.pop(attr, None)
    net.__dict__.update(record.state.get("saved_attributes", {}))


#: The classes ``imatcher run`` patches as they are built: learning3d's, and yewzijian/RPMNet's base class
#: (``src/train.py`` imports ``models.rpmnet``; its ``RPMNetEarlyFusion`` is patched after its own ``__init__``).
CONSTRUCTION_TARGETS = ("learning3d.models.rpmnet:RPMNet", "models.rpmnet:RPMNet")

ADAPTER = Adapter(tag=TAG, matchers=MATCHERS, detect=detect, options=_options, build=_build,
                  on_unpatch=_restore_attributes, main_record=-1, construction_targets=CONSTRUCTION_TARGETS,
                  matcher_options=True)


def patch(
    net: nn.Module,
    matcher: str = "imatcher",
    *,
    preset: str | None = None,
    config: IMatcherConfig | None = None,
    binarize: bool | None = None,
    estimator: str = "default",
    solver: str = "procrustes",
    dustbin: str = "unassigned",
    **overrides: Any,
) -> nn.Module:
    """Replace the Sinkhorn step of an RPMNet model, in place and reversibly.

    Per instance and idempotent (same options: no change; other options: the previous patch is
    replaced, with fresh iMatcher weights). The matcher is registered as ``net.imatcher`` (a
    :class:`~imatcher_core.plugin.MatchingLayer`; iMatcher weights under
    ``imatcher.imatcher.`` in ``state_dict``); a checkpoint of the unpatched model still loads.

    Args:
        net: a learning3d or yewzijian/RPMNet model (or a ``DataParallel`` /
            ``DistributedDataParallel`` holding one).
        matcher: ``"imatcher"`` or ``"sinkhorn"`` (RPMNet's own).
        preset: a key of :data:`PRESETS` (the iMatcher's ``feature_dim`` and ``k``; default ``"tudl"``).
        config: a full :class:`~imatcher_core.IMatcherConfig` instead of a preset (not both: the kit's rule,
            :func:`~imatcher_core.plugin.check_preset_or_config`).
        binarize: older spelling of ``estimator``: True ``"mutual_top1"``, False ``"native"``.
        estimator: the evaluation pose: ``"default"`` (``"mutual_top1"`` for the iMatcher,
            ``"native"`` for Sinkhorn), ``"mutual_top1"`` (mutual top-1 pairs + weighted
            Procrustes, each iteration) or ``"native"`` (RPMNet's soft solve).
        solver: ``"procrustes"`` (weighted_procrustes, default) or ``"native"`` (the model's
            ``compute_rigid_transform``).
        dustbin: the dustbin of the iMatcher's gap loss in training (:data:`~imatcher_core.plugin.layer.DUSTBINS`):
            ``"unassigned"`` (default, ``log(1 - sum S)``), or ours ``"learned"`` (a learned scalar
            ``imatcher.bin_score``) or ``"none"``; ``"imatcher"`` only, evaluation unchanged.
        **overrides: :class:`~imatcher_core.IMatcherConfig` fields changing the preset's or ``config``'s
            (``k=...``, ``feature_dim=...``, ``input_dim=...`` when the PPF width cannot be read); used by
            ``"imatcher"`` only.

    Returns:
        ``net`` (patched).

    Raises:
        TypeError: unsupported model, or unknown option. ValueError: unknown matcher/preset/solver/
        estimator, ``binarize`` contradicting ``estimator``, or the model is patched by another adapter.
    """
    return ADAPTER.patch(net, matcher, preset=preset, config=config, binarize=binarize, estimator=estimator,
                         solver=solver, dustbin=dustbin, **overrides)


unpatch, is_patched, patched = ADAPTER.unpatch, ADAPTER.is_patched, ADAPTER.patched

#: The trainer protocol's names that live in :mod:`.training` now (``imatcher_rpmnet.<name>`` still has them all).
_MOVED = ("build_model", "estimate", "gap_loss", "inlier_ratio", "last_match", "last_matches", "NEEDS_NORMALS",
          "pose_loss", "set_ground_truth", "training_loss", "WARM_IMPORTS")


def __getattr__(name: str) -> object:
    if name in _MOVED:
        raise AttributeError(f"imatcher_rpmnet.adapter.{name} moved: use imatcher_rpmnet.{name} "
                             f"(imatcher_rpmnet.training.{name})")  # fmt: skip
    raise AttributeError(f"module 'imatcher_rpmnet.adapter' has no attribute {name!r}")


