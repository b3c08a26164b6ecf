"""The scene-level A/B's run options, and the fine matching's confidence threshold of each arm, chosen fairly.

A model whose fine matching keeps only the correspondences above a confidence threshold (a
local-to-global registration: upstream's 0.05, set for its Sinkhorn's scores) gives each matcher a different
share of its correspondences at one fixed value: the iMatcher's scores sit far below Sinkhorn's. ``imatcher
compare`` therefore sets each arm's threshold by one rule (``--confidence-threshold``):

* ``validation`` (default): each arm's own threshold from :data:`THRESHOLD_GRID`, chosen on the validation split
  (``eval_split="val"``: the data's ``val`` subset, never the test pairs) by :func:`choose_threshold`;
* ``upstream``: 0.05 for both arms; or a number: that value for both.

``--imatcher-confidence-threshold`` (an explicit value for the iMatcher arm) still wins for that arm.

The rule (:func:`choose_threshold`), the same for both arms, on the model's own pose (``lgr``):

1. for each threshold ``t``: ``R(t)``, the number of validation pairs registered, and ``Q(t)``, the mean over
   the pairs of the *inlier F1* ``2 IR(t) K(t) / (IR(t) + K(t))``, with ``K(t)`` the share of the pair's largest
   inlier count over the grid that ``t`` keeps (0 when ``t`` keeps none): high when the kept correspondences are
   mostly inliers *and* most inliers are kept, so neither starving an arm nor flooding it scores well;
2. no starving: a ``t`` whose mean ``K(t)`` is below :data:`KEEP_FLOOR` (it drops more than half of the inliers
   the model finds) is not a candidate; ``t = 0`` keeps them all, so one always remains. Without this floor a
   model with a low inlier ratio has its highest ``Q`` at a threshold that keeps one or two correspondences (IR
   near 1), and its registration falls back on every pair (ours);
3. registration decides only by a clear margin: every remaining ``t`` with ``R(t) >= max R - m``,
   ``m = max(2, ceil(10 % of the pairs))``, is a candidate (differences of one or two pairs are ties);
4. among the candidates the highest ``Q``; ties (within 1e-9) go to the larger threshold.

The record names the rule (:data:`RULE`): a choice made by another rule is never reused.

Adapters opt in with ``set_confidence_threshold(net, value)`` and ``confidence_threshold_of(net)``; others are
evaluated as they are (``rule: None``).

Re-evaluating trained arms (``--load-dir``) on another test subset or with another pose estimator does not
change the choice: it is made on the validation split with the model's own pose. The choice recorded in the
loaded folder's ``results.json`` is then reused (:func:`previous_choice`: the same model file, the same grid, the
same validation data and seed), and the record says so (``reused_from``); anything else chooses again.
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import dataclass, replace
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
from torch import nn

from ...plugin.trainer import hook
from ..argtypes import int_at_least
from ..evaluate.scene_estimators import RANSAC_ITERATIONS, SCENE_ESTIMATORS

__all__ = ["KEEP_FLOOR", "RULE", "THRESHOLD_GRID", "UPSTREAM_THRESHOLD", "SceneRunOptions", "add_scene_arguments",
           "arm_threshold", "choose_threshold", "previous_choice", "scene_run_options"]  # fmt: skip

#: The thresholds the validation rule chooses from: from keeping every mutual top-k entry (0) to half a
#: Sinkhorn row's mass (0.5), so that neither arm's choice is cut by the grid (an arm choosing the top value
#: is flagged ``at_grid_top`` in ``results.json`` and in the table's header).
THRESHOLD_GRID = (0.0, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.3, 0.5)
UPSTREAM_THRESHOLD = 0.05
#: The least mean share of the model's inliers a candidate threshold keeps (rule step 2).
KEEP_FLOOR = 0.5
#: The rule's name in the record (a recorded choice is reused only under the same rule and grid).
RULE = "inlier-F1, keeps >= 50 % of the inliers, registration margin max(2, 10 %)"


@dataclass(frozen=True)
class SceneRunOptions:
    """What ``imatcher compare`` does on the scene kinds beyond training (see the module docstring).

    Attributes:
        confidence_threshold: ``"validation"``, ``"upstream"`` or a number in ``[0, 1)`` (both arms).
        scene_estimator: the evaluation's pose: ``"lgr"`` (the model's own), ``"ransac"`` or ``"svd"``.
        ransac_iterations: RANSAC's most hypotheses.
    """

    confidence_threshold: str | float = "validation"
    scene_estimator: str = "lgr"
    ransac_iterations: int = RANSAC_ITERATIONS

    def eval_kwargs(self) -> dict[str, Any]:
        """The keywords of :func:`~.evaluate.evaluate` these options set."""
        return {"scene_estimator": self.scene_estimator, "ransac_iterations": int(self.ransac_iterations)}


def _threshold_value(text: str) -> str | float:
    if text in ("validation", "upstream"):
        return text
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected 'validation', 'upstream' or a number in [0, 1), got {text!r}") from None
    if not 0.0 <= value < 1.0:
        raise argparse.ArgumentTypeError(f"a confidence threshold must be in [0, 1), got {text!r}")
    return value


def add_scene_arguments(p: argparse.ArgumentParser) -> None:
    """``--confidence-threshold``, ``--scene-estimator``, ``--ransac-iterations`` (scene kinds)."""
    p.add_argument("--confidence-threshold", type=_threshold_value, default="validation", metavar="RULE",
                   help="scene kinds, both arms: the fine matching's confidence threshold: 'validation' (default: each "
                   "arm's own, chosen on the validation split by one rule), 'upstream' (0.05) or a number")
    p.add_argument("--scene-estimator", choices=SCENE_ESTIMATORS, default="lgr",
                   help="scene kinds: the pose evaluated: lgr (the model's own, default), ransac or svd over the "
                   "dense correspondences (the published evaluator's --method)")
    p.add_argument("--ransac-iterations", type=int_at_least(1), default=RANSAC_ITERATIONS, metavar="N",
                   help=f"scene kinds, --scene-estimator ransac: most hypotheses (default {RANSAC_ITERATIONS}, "
                   "the paper's; the table's header says the number used)")


def scene_run_options(args: argparse.Namespace) -> SceneRunOptions:
    """The :class:`SceneRunOptions` of parsed arguments (defaults for missing ones)."""
    return SceneRunOptions(getattr(args, "confidence_threshold", "validation"),
                           getattr(args, "scene_estimator", "lgr"),
                           int(getattr(args, "ransac_iterations", RANSAC_ITERATIONS)))  # fmt: skip


def choose_threshold(per_threshold: dict[float, dict[str, list[float]]]) -> tuple[float, list[dict[str, float]]]:
    """The rule of the module docstring.

    Args:
        per_threshold: for each threshold, the validation per-pair values ``ir``, ``num_corr`` and ``rr``
            (the same pairs, in the same order, for every threshold).

    Returns:
        ``(chosen threshold, one row per threshold: t, registered, inlier_f1, num_corr, candidate)``.

    Raises:
        ValueError: no threshold, or per-pair lists of different lengths.
    """
    if not per_threshold:
        raise ValueError("per_threshold is empty")
    ts = sorted(per_threshold)
    lengths = {len(per_threshold[t]["ir"]) for t in ts}
    if len(lengths) != 1:
        raise ValueError(f"per_threshold: the thresholds were evaluated on different pairs ({sorted(lengths)})")
    ir = np.asarray([per_threshold[t]["ir"] for t in ts], dtype=np.float64)  # (T, pairs)
    count = np.asarray([per_threshold[t]["num_corr"] for t in ts], dtype=np.float64)
    inliers = ir * count
    most = inliers.max(axis=0, keepdims=True)
    kept = np.divide(inliers, most, out=np.zeros_like(inliers), where=most > 0)
    f1 = np.divide(2 * ir * kept, ir + kept, out=np.zeros_like(ir), where=(ir + kept) > 0)
    quality = f1.mean(axis=1) if f1.shape[1] else np.zeros(len(ts))
    registered = np.asarray([float(np.sum(per_threshold[t]["rr"])) for t in ts])
    keeps = kept.mean(axis=1) if kept.shape[1] else np.ones(len(ts))
    fed = keeps >= KEEP_FLOOR - 1e-12
    fed[0] = True  # the lowest threshold keeps every inlier (none when the model finds none): it always remains
    margin = max(2, math.ceil(0.1 * ir.shape[1]))
    candidate = fed & (registered >= registered[fed].max() - margin)
    best = max((i for i in range(len(ts)) if candidate[i]), key=lambda i: (round(float(quality[i]), 9), ts[i]))
    rows = [{"threshold": float(t), "registered": float(registered[i]), "inlier_f1": float(quality[i]),
             "inliers_kept": float(keeps[i]),
             "num_corr": float(count[i].mean()) if count.shape[1] else 0.0, "candidate": bool(candidate[i])}
            for i, t in enumerate(ts)]  # fmt: skip
    return float(ts[best]), rows


def _validation_set(cfg: Any) -> Any:
    from ..datasets.resolve import resolve_data
    from ..train.config import data_options_for, data_spec_for

    opts = replace(data_options_for(cfg), eval_split="val")
    return resolve_data(data_spec_for(cfg), opts, seed=cfg.seed, cache_dir=cfg.cache_dir)


#: Data options that do not change the validation pairs (the test subset, the split evaluated).
_NOT_VALIDATION = ("scene_test_subset", "eval_split")


def _validation_identity(spec: str, options: dict[str, Any], seed: int, model_overrides: dict[str, Any]) -> str:
    """What a validation choice depends on beyond the model file: the data, the seed and the model's settings.

    The model's evaluation-time settings (the registration's acceptance radius, ...) change the pairs registered.
    """
    kept = {k: v for k, v in options.items() if k not in _NOT_VALIDATION}
    return json.dumps({"spec": spec, "options": kept, "seed": int(seed), "model": model_overrides}, sort_keys=True,
                      default=str)  # fmt: skip


def previous_choice(load_dir: str | Path | None, label: str, cfg: Any) -> dict[str, Any] | None:
    """The validation choice of arm ``label`` recorded in ``<load_dir>/results.json``, when it still holds.

    It holds for the arm's model loaded from that folder (the caller's check) when the record chose by
    ``validation`` under :data:`RULE` on :data:`THRESHOLD_GRID`, from the same validation data (data spec and
    options but the test subset), seed and model settings (``model_overrides``) as ``cfg``'s.

    Returns:
        The recorded ``threshold`` entry with ``reused_from`` added, or ``None`` (no folder, no record, or another
        grid, data or seed: the caller chooses again).
    """
    from ..train.config import data_options_for, data_spec_for

    path = Path(load_dir) / "results.json" if load_dir else None
    if path is None or not path.is_file():
        return None
    try:
        record = json.loads(path.read_text())
        run = next(r for r in record.get("runs", []) if r.get("label") == label)
        th, data = run.get("threshold") or {}, record["data"]
        grid = [float(row["threshold"]) for row in th.get("validation") or []]
        before = _validation_identity(data["spec"], data["options"], record["seed"],
                                      run["config"].get("model_overrides") or {})  # fmt: skip
    except (OSError, ValueError, KeyError, TypeError, StopIteration, AttributeError):
        return None
    now = _validation_identity(data_spec_for(cfg), data_options_for(cfg).to_dict(), cfg.seed, cfg.model_overrides)
    if th.get("rule") != "validation" or th.get("rule_name") != RULE or grid != list(THRESHOLD_GRID) or before != now:
        return None
    return {**th, "reused_from": str(path)}


def arm_threshold(net: nn.Module, adapter: ModuleType, cfg: Any, kind: str, options: SceneRunOptions,
                  progress: bool = False, previous: dict[str, Any] | None = None) -> dict[str, Any]:  # fmt: skip
    """Set one arm's confidence threshold by ``options.confidence_threshold`` and say what was set.

    Args:
        net: the arm's trained model.
        adapter: its adapter (needs ``set_confidence_threshold`` / ``confidence_threshold_of`` to opt in).
        cfg: the arm's :class:`~.config.TrainConfig` (data spec, seed, cache; ``imatcher_confidence_threshold``).
        kind: the data bundle's kind (only the scene kinds choose).
        options: the run's :class:`SceneRunOptions`.
        progress: tqdm bars of the validation passes.
        previous: a still-valid earlier choice for this model (:func:`previous_choice`), reused by ``validation``.

    Returns:
        ``{"rule", "value", "validation"}``: ``rule`` ``None`` when the adapter or kind does not take a threshold;
        ``validation`` the rule's table (rows of :func:`choose_threshold`) when one was chosen.
    """
    from ..evaluate.scenes import SCENE_IR_THRESHOLD, SceneEvalOptions, scene_evaluate

    setter, getter = hook(adapter, "set_confidence_threshold"), hook(adapter, "confidence_threshold_of")
    if setter is None or getter is None or kind not in SCENE_IR_THRESHOLD:
        return {"rule": None, "value": None, "validation": None}
    fixed = getattr(cfg, "imatcher_confidence_threshold", None) if cfg.matcher == "imatcher" else None
    rule = options.confidence_threshold
    if fixed is not None:
        return {"rule": "--imatcher-confidence-threshold", "value": getter(net), "validation": None}
    if rule != "validation":
        value = UPSTREAM_THRESHOLD if rule == "upstream" else float(rule)
        setter(net, value)
        return {"rule": "upstream" if rule == "upstream" else "fixed", "value": value, "validation": None}
    if previous is not None:
        setter(net, float(previous["value"]))
        return previous
    val = _validation_set(cfg)
    per_threshold = {}
    for t in THRESHOLD_GRID:
        setter(net, t)
        opts = SceneEvalOptions(kind=kind, name=f"{cfg.matcher} @ {t}", topk_counts=(), picture_indices=(),
                                progress=progress, oracle=False)  # fmt: skip
        per_threshold[t] = scene_evaluate(net, adapter, val.test, options=opts)[0]
    value, rows = choose_threshold(per_threshold)
    setter(net, value)
    return {"rule": "validation", "rule_name": RULE, "value": value, "validation": rows,
            "validation_pairs": len(val.test), "at_grid_top": value >= max(THRESHOLD_GRID)}


def threshold_note(runs: list[dict[str, Any]]) -> str:
    """The header's words on each arm's threshold, one value per seed (``""`` when none was set).

    Args:
        runs: ``results.json``'s ``runs`` (``label``, ``threshold``), of one or several seeds.
    """
    arms: dict[str, tuple[list[str], str]] = {}
    for r in runs:
        th = r.get("threshold") or {}
        if th.get("value") is not None:
            top = " at the grid's top" if th.get("at_grid_top") else ""
            rule = f"{th['rule']}, chosen before" if th.get("reused_from") else th["rule"]
            arms.setdefault(r["label"], ([], rule))[0].append(f"{th['value']:g}{top}")
    parts = [f"{label} {'/'.join(values)} ({rule})" for label, (values, rule) in arms.items()]
    return f"fine-matching confidence threshold: {', '.join(parts)}, " if parts else ""
