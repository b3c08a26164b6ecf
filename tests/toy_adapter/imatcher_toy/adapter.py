"""The patch: ToyRegNet's ``match`` (and its evaluation ``solve``) through the kit's :class:`MatchingLayer`.

The layer runs the chosen matcher on the baseline's points and descriptors (``"imatcher"``) or on its logits
(``"sinkhorn"``: the kit's slack Sinkhorn) and records the step, so the kit's ``Adapter`` gives this adapter
``set_ground_truth`` / ``training_loss`` / ``last_match`` / ``inlier_ratio`` with nothing written here.
"""

from __future__ import annotations

import math
from typing import Any

from torch import Tensor, nn

from imatcher_core.matcher import IMatcherConfig
from imatcher_core.plugin import (
    Adapter,
    MatchingLayer,
    PatchPlan,
    check_choice,
    check_config_overrides,
    check_preset_or_config,
    place_like,
)
from imatcher_core.plugin.kit import supported_root
from imatcher_core.plugin.layer import DUSTBINS, resolve_estimator

from .presets import DEFAULT_ESTIMATORS, MATCHERS, PRESETS

TAG = "toy"
FLAVORS = {"toy_baseline": "toy_baseline.ToyRegNet: forward(src, tgt) on (B,N,3) -> (B,4,4)"}


def detect(net: object) -> str:
    """``"toy_baseline"`` for a ToyRegNet (by structure); TypeError otherwise."""
    supported_root(TAG, net, ("encoder",), FLAVORS)
    return "toy_baseline"


def _match(self: nn.Module, src: Tensor, tgt: Tensor, src_feats: Tensor, tgt_feats: Tensor) -> Tensor:
    layer: MatchingLayer = self.imatcher  # type: ignore[assignment]
    logits = src_feats @ tgt_feats.transpose(1, 2) / math.sqrt(self.width)
    scores, _ = layer.match(src, tgt, src_feats, tgt_feats, logits=logits)
    return scores


def _solve(self: nn.Module, scores: Tensor, src: Tensor, tgt: Tensor) -> Tensor:
    if self.imatcher.use_binarized:  # evaluation with the mutual top-1 estimator
        return self.imatcher.solve(scores, src, tgt)[0]
    return super(type(self), self).solve(scores, src, tgt)


def _forward(self: nn.Module, src: Tensor, tgt: Tensor) -> Tensor:
    self.imatcher.begin()  # one record per forward
    return super(type(self), self).forward(src, tgt)


def _options(net: nn.Module | None, matcher: str, *, preset: str | None = None, config: IMatcherConfig | None = None,
             estimator: str = "default", dustbin: str = "unassigned", **overrides: Any) -> dict[str, Any]:  # fmt: skip
    check_preset_or_config(preset, config, PRESETS)  # the kit's rule: preset= or config=, not both
    check_config_overrides(overrides, exclude=("input_dim",))
    check_choice("dustbin", dustbin, DUSTBINS)
    chosen = resolve_estimator(estimator, DEFAULT_ESTIMATORS[matcher])
    base = {"config": config} if config is not None else {"preset": preset or next(iter(PRESETS))}
    return {**base, "binarize": chosen == "mutual_top1", "dustbin": dustbin, **overrides}


def _build(net: nn.Module, options: dict[str, Any], imatcher: nn.Module | None) -> PatchPlan:
    cfg = None
    if options["matcher"] == "imatcher":
        skip = ("matcher", "preset", "config", "binarize", "dustbin")
        overrides = {k: v for k, v in options.items() if k not in skip}
        base = options.get("config") or PRESETS[options["preset"]].matcher
        cfg = base.replace(input_dim=net.width, **overrides)
    layer = MatchingLayer(options["matcher"], cfg, binarize=options["binarize"], dustbin=options["dustbin"])
    layer = place_like(layer, next(net.parameters()), net.training)
    methods = {"forward": _forward, "match": _match, "solve": _solve}
    return PatchPlan([(net, methods, {"imatcher": layer})], {"layer": layer})


ADAPTER = Adapter(tag=TAG, matchers=MATCHERS, detect=detect, options=_options, build=_build, matcher_options=True)


def patch(net: nn.Module, matcher: str = "imatcher", **options: Any) -> nn.Module:
    """Swap ToyRegNet's matching step for ``matcher`` (``"imatcher"`` or ``"sinkhorn"``), in place and reversibly."""
    return ADAPTER.patch(net, matcher, **options)


unpatch, is_patched, patched = ADAPTER.unpatch, ADAPTER.is_patched, ADAPTER.patched
