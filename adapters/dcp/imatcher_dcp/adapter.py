"""Swap the matching layer of a DCP model (learning3d, WangYueFt/dcp, DiffusionReg) for iMatcher.

DCP's matching lives in its ``SVDHead``: ``forward(src_embedding (B,C,M), tgt_embedding (B,C,N),
src, tgt) -> (R (B,3,3), t (B,3))`` with points ``(B,3,M)`` (learning3d's head takes ``(B,M,3)``
when its ``input_shape == "bnc"`` and permutes; the patched head mirrors whichever layout the
given head uses). :func:`patch` gives that head instance a per-instance subclass whose forward
runs the chosen matcher and a weighted Procrustes; the contract (inputs and ``(R, t)``) is
unchanged, so the rest of the model and its losses keep working.

Matchers:

* ``"softmax"``: DCP's own row-softmax of ``srcᵀtgt/√C``, soft correspondences, uniform weights
  (equal to the unpatched head to ~1e-7).
* ``"sinkhorn"``: the paper's "DCP (Sink.)": RPMNet's slack Sinkhorn (5 iterations) on the same
  logits ``srcᵀtgt/√C``.
* ``"imatcher"``: :class:`~imatcher_core.IMatcher` (``input_dim = C``, ``feature_dim``/``k`` from the
  preset) on the points ``(B,M,3)`` and the embeddings transposed to ``(B,M,C)``.

Pose: in training, weighted Procrustes over the soft correspondences (soft target
``S·tgt / rowsum``, weight ``rowsum``); in evaluation (``model.eval()``) with ``estimator="mutual_top1"``,
mutual top-1 selection then weighted Procrustes with the kept pairs' scores as weights
(:func:`imatcher_core.pose.mutual_top1_procrustes`; the paper's protocol binarises S, the score weights
are ours); an item with fewer than 3 pairs gets the identity (``weighted_procrustes``'s degenerate path,
no exception). ``"mutual_top1"`` is the default for ``"imatcher"`` (the paper's object-centric protocol)
and for ``"sinkhorn"`` (our choice: the paper says nothing about the Sinkhorn arms' pose; the same
estimator as the iMatcher arm keeps the A/B about the matcher).

Device: everything follows the model's device. Note that learning3d's ``DGCNN`` (its
``get_graph_feature``) builds its indices on ``cuda`` whenever CUDA is available, whatever device
the input is on, so a learning3d DCP on the CPU of a CUDA machine fails inside DGCNN (not in this
adapter); WangYueFt/dcp and DiffusionReg hard-code ``cuda`` in their DGCNN.
"""

from __future__ import annotations

import inspect
import math
from typing import Any

import torch
from torch import Tensor, nn

from imatcher_core.geometry import weighted_procrustes
from imatcher_core.matcher import IMatcherConfig
from imatcher_core.plugin import AdapterPreset, check_choice, check_preset_or_config, place_like
from imatcher_core.plugin.adapter import Adapter, PatchPlan
from imatcher_core.plugin.kit import check_config_overrides, supported_root, unsupported_model
from imatcher_core.plugin.layer import DUSTBINS, MATCHERS, MatchingLayer, resolve_estimator
from imatcher_core.plugin.patching import original_class

__all__ = ["ADAPTER", "CONSTRUCTION_TARGETS", "DEFAULT_ESTIMATORS", "ESTIMATOR_LABELS", "FLAVORS", "PRESETS", "SIZES",
           "detect", "is_patched", "patch", "patched", "unpatch"]

TAG = "dcp"

#: The DCP implementations this adapter recognises (by structure), with how each is called.
FLAVORS = {
    "learning3d": "learning3d.models.DCP: forward(template, source) on (B,N,3) -> dict with est_T",
    "wangyueft": "WangYueFt/dcp model.DCP: forward(src, tgt) on (B,3,N) -> (R_ab, t_ab, R_ba, t_ba)",
    "diffusionreg": "Jiang-HB/DiffusionReg modules.DCP.dcp.DCP: forward(data dict) -> (R, t)",
}

#: What ``estimator="default"`` means per matcher: mutual top-1 for the iMatcher (the paper's protocol) and, our
#: choice, for DCP (Sink.) too (the paper gives no pose rule for the Sinkhorn arms); DCP's own for ``"softmax"``.
DEFAULT_ESTIMATORS = {"softmax": "native", "sinkhorn": "mutual_top1", "imatcher": "mutual_top1"}
#: Short names of the evaluation estimators, for result tables.
ESTIMATOR_LABELS = {"mutual_top1": "mutual top-1 + weighted Procrustes", "native": "DCP soft solve"}

#: Paper defaults ("Training parameters" table). TUD-L DCP: d=256, k=12, batch 16, 20 epochs, Adam 1e-4.
PRESETS: dict[str, AdapterPreset] = {
    "tudl": AdapterPreset(
        name="tudl", matcher=IMatcherConfig(feature_dim=256,
        k=12), epochs=20, batch_size=16, lr=1e-4, emb_dims=512,
    ),
}

#: The size presets of ``imatcher train/compare --size NAME`` (``--quick`` is ``--size quick``): TrainConfig
#: (``"train"``) and DataOptions (``"data"``) overrides applied before the command line's own options, in
#: place of the paper's preset sizes (:data:`PRESETS`, for GPUs).
#:
#: * ``quick``: small clouds, a small synthetic TUD-L set and few epochs, so that a full Sinkhorn-vs-iMatcher
#:   comparison finishes in minutes on 2 CPU cores. Sized for run time (never tuned on the test pairs), except
#:   the matcher width: the paper's d = 256, since d = 64 (a run-time choice until 0.2) lost at every IR budget
#:   on the validation split (``benchmarks/matching_budgets/effects_dcp.md``).
#: * ``cpu``: <= 15 minutes of training per arm on 2 CPU cores. Against quick: 10 epochs (not 6) and 100 test
#:   pairs (not 60); the same training set, backbone and the paper's d. The width was chosen on the validation
#:   split (``--eval-split val``, ``benchmarks/matching_budgets/effects_dcp.md``): d = 256 against quick's
#:   former 64 raised every IR budget significantly over 3 seeds (IR@250 +0.060, IR@500 +0.048,
#:   IR@1000 +0.036); no other change did. The epochs are what the budget leaves: with 1 quiet thread
#:   (``benchmarks/cpu_preset/time_epoch.py --size cpu``) the iMatcher arm is the slower one, ~95 s per
#:   epoch at d = 256, so 10 epochs are ~16 min with 1 thread, less with both cores. Longer training helps
#:   both arms on the validation split (the sweep's ``epochs30``, d = 64, 3 seeds) but does not fit the budget.
SIZES: dict[str, dict[str, dict[str, Any]]] = {
    "quick": {
        "train": {"epochs": 6, "batch_size": 8, "model_overrides": {"emb_dims": 64},
                  "matcher_config": {"feature_dim": 256, "k": 12}},
        "data": {"num_src": 192, "synth_train_frames": 60, "synth_test_frames": 15,
                 "synth_image_size": (320, 240), "max_rotation_deg": 45.0},
    },
    "cpu": {
        "train": {"epochs": 10, "batch_size": 8, "model_overrides": {"emb_dims": 64},
                  "matcher_config": {"feature_dim": 256, "k": 12}},
        "data": {"num_src": 192, "synth_train_frames": 60, "synth_test_frames": 25,
                 "synth_image_size": (320, 240), "max_rotation_deg": 45.0},
    },
}

# ----------------------------------------------------------------------------------------------
# Detection


_SUPPORTED = "DCP models with head='svd' from "


def _unsupported(net: object, why: str) -> TypeError:
    return unsupported_model(TAG, net, why, FLAVORS, _SUPPORTED)


def detect(net: object) -> str:
    """Which DCP implementation ``net`` is, from its structure (attributes and signatures).

    A supported model has ``emb_nn``, ``pointer`` and an SVD ``head`` (a module with a (3, 3)
    ``reflect`` tensor and ``emb_dims``, called as ``head(src_emb, tgt_emb, src, tgt)``); the
    flavour follows from the model's ``forward`` signature.

    Args:
        net: the model (parallel wrappers are unwrapped).

    Returns:
        One of :data:`FLAVORS`.

    Raises:
        TypeError: not a supported DCP (the message lists what is supported).
    """
    net = supported_root(TAG, net, ("emb_nn", "pointer", "head"), FLAVORS, _SUPPORTED)
    head = net.head
    reflect = getattr(head, "reflect", None)
    if not isinstance(reflect, Tensor) or tuple(reflect.shape) != (3, 3) or not hasattr(head, "emb_dims"):
        raise _unsupported(net, "its head is not DCP's SVDHead (no (3, 3) 'reflect' and 'emb_dims'; head='mlp'?)")
    params = list(inspect.signature(original_class(net).forward).parameters.values())[1:]
    names = [p.name for p in params]
    if names[:2] == ["template", "source"]:
        return "learning3d"
    if names == ["data"]:
        return "diffusionreg"
    if params and params[0].kind is inspect.Parameter.VAR_POSITIONAL:
        return "wangyueft"
    raise _unsupported(net, f"unrecognised forward signature {names}")


# ----------------------------------------------------------------------------------------------
# The patched methods


def _points_bn3(head: nn.Module, points: Tensor) -> Tensor:
    """The head's point argument as ``(B, N, 3)`` (learning3d ``input_shape="bnc"`` or ``(B, 3, N)``)."""
    return points if getattr(head, "input_shape", "bcn") == "bnc" else points.transpose(1, 2)


def _patched_head_forward(self: nn.Module, *inputs: Tensor) -> tuple[Tensor, Tensor]:
    """DCP head contract: ``(src_emb (B,C,M), tgt_emb (B,C,N), src, tgt) -> (R (B,3,3), t (B,3))``."""
    src_emb, tgt_emb, src, tgt = inputs[:4]
    layer: MatchingLayer = self.imatcher  # type: ignore[assignment]
    src_xyz, tgt_xyz = _points_bn3(self, src), _points_bn3(self, tgt)
    d_k = src_emb.size(1)
    logits = torch.matmul(src_emb.transpose(2, 1).contiguous(), tgt_emb) / math.sqrt(d_k)
    feats = (src_emb.transpose(1, 2), tgt_emb.transpose(1, 2)) if layer.matcher == "imatcher" else (None, None)
    # With cycle=True the model calls the head a second time, target onto source.
    scores, _ = layer.match(src_xyz, tgt_xyz, *feats, logits=logits, reversed=len(layer.records) % 2 == 1)
    if layer.matcher == "softmax" and not layer.use_binarized:
        # Rows sum to one: DCP's own solve, uniform weights and its soft correspondences
        # tgt @ scoresᵀ, in its operation order (parity with the unpatched head to ~3e-7).
        corr = torch.matmul(tgt_xyz.transpose(1, 2), scores.transpose(2, 1).contiguous()).transpose(1, 2)
        transform = weighted_procrustes(src_xyz, corr)
    else:
        transform, _ = layer.solve(scores, src_xyz, tgt_xyz)
    return transform[:, :3, :3], transform[:, :3, 3]


def _patched_root_forward(self: nn.Module, *args: Any, **kwargs: Any) -> Any:
    """The model's own forward, after clearing the previous pass's match records."""
    self.head.imatcher.begin()  # type: ignore[union-attr]
    return super(type(self), self).forward(*args, **kwargs)


# ----------------------------------------------------------------------------------------------
# Public API


def _options(net: nn.Module, matcher: str, *, preset: str | None = None, config: IMatcherConfig | None = None,
             binarize: bool | None = None, estimator: str = "default", dustbin: str = "unassigned",
             **overrides: Any) -> dict[str, Any]:  # fmt: skip
    check_preset_or_config(preset, config, PRESETS)
    check_config_overrides(overrides, exclude=("input_dim",))
    chosen = resolve_estimator(estimator, DEFAULT_ESTIMATORS[matcher], binarize)
    check_choice("dustbin", dustbin, DUSTBINS)
    base: dict[str, Any] = {"preset": next(iter(PRESETS))} if config is None and preset is None else {"preset": preset}
    if config is not None:
        base["config"] = config
    return {**base, "binarize": chosen == "mutual_top1", "dustbin": dustbin, **overrides}


def _build(net: nn.Module, options: dict[str, Any], imatcher: nn.Module | None) -> PatchPlan:
    """The head's matcher (child ``head.imatcher``) and forward, and the root's forward."""
    head, matcher = net.head, options["matcher"]
    cfg = None
    if matcher == "imatcher":
        overrides = {k: v for k, v in options.items() if k not in ("matcher", "preset", "config", "binarize",
                                                                    "dustbin")}  # fmt: skip
        base = options.get("config") or PRESETS[options["preset"]].matcher
        cfg = base.replace(input_dim=int(head.emb_dims), **overrides)
    layer = MatchingLayer(matcher, cfg, binarize=options["binarize"], dustbin=options["dustbin"])
    layer = place_like(layer, head.reflect, net.training)
    targets = [
        (head, {"forward": _patched_head_forward}, {"imatcher": layer}),
        (net, {"forward": _patched_root_forward}, {}),
    ]
    return PatchPlan(targets, {"layer": layer})


#: The classes ``imatcher run`` patches as they are built: learning3d, WangYueFt/dcp (``main.py`` imports
#: ``model``), Jiang-HB/DiffusionReg.
CONSTRUCTION_TARGETS = ("learning3d.models.dcp:DCP", "model:DCP", "modules.DCP.dcp:DCP")

ADAPTER = Adapter(tag=TAG, matchers=tuple(MATCHERS), detect=detect, options=_options, build=_build, main_record=0,
                  construction_targets=CONSTRUCTION_TARGETS, matcher_options=True)


def patch(
    net: nn.Module, matcher: str = "imatcher", *, preset: str | None = None, config: IMatcherConfig | None = None,
    binarize: bool | None = None, estimator: str = "default", dustbin: str = "unassigned", **overrides: Any
) -> nn.Module:
    """Replace the matching layer of a DCP model, in place and reversibly.

    Per instance (other DCP instances are untouched) and idempotent (patching again with the same
    options changes nothing; other options replace the previous patch, with fresh iMatcher
    weights). The matcher is registered as ``head.imatcher`` (a
    :class:`~imatcher_core.plugin.MatchingLayer`), so its parameters appear in
    ``state_dict`` under ``head.imatcher.imatcher.`` and move with ``.to()``; a checkpoint of the
    unpatched model (``head.reflect`` included) still loads into the patched one.

    Args:
        net: a learning3d / WangYueFt / DiffusionReg DCP with ``head='svd'`` (or a
            ``DataParallel`` / ``DistributedDataParallel`` holding one).
        matcher: ``"imatcher"``, ``"sinkhorn"`` or ``"softmax"`` (DCP's own).
        preset: a key of :data:`PRESETS` (the iMatcher's ``feature_dim`` and ``k``; default ``"tudl"``).
        config: a full :class:`~imatcher_core.IMatcherConfig` instead of a preset (not both: the kit's rule,
            :func:`~imatcher_core.plugin.check_preset_or_config`); ``input_dim`` is the head's ``emb_dims``.
        binarize: older spelling of ``estimator``: True ``"mutual_top1"``, False ``"native"``.
        estimator: the evaluation pose: ``"mutual_top1"`` (mutual top-1 pairs + weighted
            Procrustes), ``"native"`` (DCP's soft solve: soft correspondences ``S·tgt / rowsum``)
            or ``"default"`` (:data:`DEFAULT_ESTIMATORS`: ``"mutual_top1"`` for ``"imatcher"``, the
            paper's protocol, and for ``"sinkhorn"``, ours; ``"native"`` for ``"softmax"``, DCP's own).
        dustbin: the dustbin of the iMatcher's gap loss in training (:data:`~imatcher_core.plugin.layer.DUSTBINS`):
            ``"unassigned"`` (default, ``log(1 - sum S)``), or ours ``"learned"`` (a learned scalar
            ``head.imatcher.bin_score``) or ``"none"``; ``"imatcher"`` only, evaluation unchanged.
        **overrides: :class:`~imatcher_core.IMatcherConfig` fields changing the preset's or ``config``'s
            (``k=12``, ``feature_dim=...``); used by ``"imatcher"`` only. ``input_dim`` is the head's ``emb_dims``.

    Returns:
        ``net`` (patched).

    Raises:
        TypeError: unsupported model, or unknown option. ValueError: unknown matcher/preset/estimator,
        ``binarize`` contradicting ``estimator``, or the model is patched by another adapter.
    """
    return ADAPTER.patch(net, matcher, preset=preset, config=config, binarize=binarize, estimator=estimator,
                         dustbin=dustbin, **overrides)


unpatch, is_patched, patched = ADAPTER.unpatch, ADAPTER.is_patched, ADAPTER.patched

#: The trainer protocol's names that live in :mod:`.training` now (``imatcher_dcp.<name>`` still has them all).
_MOVED = ("build_model", "estimate", "gap_loss", "inlier_ratio", "last_match", "last_matches", "pose_loss",
          "SAME_SIZE_CLOUDS", "set_ground_truth", "training_loss", "WARM_IMPORTS")


def __getattr__(name: str) -> object:
    if name in _MOVED:
        raise AttributeError(f"imatcher_dcp.adapter.{name} moved: use imatcher_dcp.{name} "
                             f"(imatcher_dcp.training.{name})")  # fmt: skip
    raise AttributeError(f"module 'imatcher_dcp.adapter' has no attribute {name!r}")
