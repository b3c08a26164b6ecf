"""A/B harness: the same batches through the unpatched and the patched model, always in eval mode.

GeoTransformer uses the *ground-truth* superpoint correspondences in training mode
(``coarse_target``), so any comparison must run in ``model.eval()``: :func:`ab_evaluate` switches
the model to eval for the comparison and restores its training flag and patch state afterwards.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterable
from typing import Any

import torch
from torch import Tensor, nn

from imatcher_core.geometry import apply_transform
from imatcher_core.metrics import relative_rotation_error, relative_translation_error
from imatcher_core.plugin import unwrap_parallel

from .adapter import ADAPTER, patched

__all__ = ["ab_evaluate", "registration_summary"]

Evaluator = Callable[[dict[str, Any], dict[str, Any]], dict[str, Any]]


def registration_summary(inlier_radius: float = 0.1) -> Evaluator:
    """An evaluator giving RRE (deg), RTE, IR and the number of correspondences.

    Args:
        inlier_radius: IR is the share of dense correspondences within it under the GT pose
            (0.1 m on 3DMatch, 1.0 m on KITTI).

    Returns:
        ``evaluate(output_dict, data_dict) -> {"RRE", "RTE", "IR", "num_corr"}``.
    """

    def evaluate(output_dict: dict[str, Any], data_dict: dict[str, Any]) -> dict[str, float]:
        gt = data_dict["transform"].to(output_dict["estimated_transform"])
        est = output_dict["estimated_transform"]
        ref, src = output_dict["ref_corr_points"], output_dict["src_corr_points"]
        residual = (ref - apply_transform(gt, src)).norm(dim=-1)
        return {
            "RRE": float(relative_rotation_error(est[:3, :3], gt[:3, :3])),
            "RTE": float(relative_translation_error(est[:3, 3], gt[:3, 3])),
            "IR": float((residual < inlier_radius).float().mean()) if residual.numel() else 0.0,
            "num_corr": int(residual.numel()),
        }

    return evaluate


def ab_evaluate(
    model: nn.Module,
    batches: Iterable[dict[str, Any]],
    evaluator: Evaluator | None = None,
    *,
    matcher: str = "imatcher",
    **patch_options: Any,
) -> dict[str, list[dict[str, Any]]]:
    """Run every batch through the baseline (unpatched) and the patched model in ``eval()``.

    If ``model`` is already patched by this adapter, its iMatcher (e.g. trained weights) is used for
    the patched arm and ``patch_options`` are ignored; otherwise a patch with ``matcher`` and
    ``patch_options`` is applied for the patched arm only.

    Args:
        model: a GeoTransformer model (on the device of the batches).
        batches: data dicts as the model's collate function produces them (iterated once).
        evaluator: ``(output_dict, data_dict) -> dict`` (e.g. GeoTransformer's ``Evaluator``);
            default :func:`registration_summary`.
        matcher: the patched arm's matcher when the model is not patched yet.
        **patch_options: options of :func:`~imatcher_geotransformer.patch`.

    Returns:
        ``{"baseline": [...], "patched": [...]}``, one evaluator result per batch.
    """
    evaluator = evaluator or registration_summary()
    root = unwrap_parallel(model)
    was_training = root.training
    already = ADAPTER.is_patched(root)
    results: dict[str, list[dict[str, Any]]] = {"baseline": [], "patched": []}
    model.eval()
    try:
        with torch.no_grad():
            for data_dict in batches:
                with ADAPTER.without_patch(model):
                    results["baseline"].append(_detach(evaluator(model(data_dict), data_dict)))
                arm = contextlib.nullcontext(model) if already else patched(model, matcher, **patch_options)
                with arm:
                    results["patched"].append(_detach(evaluator(model(data_dict), data_dict)))
    finally:
        model.train(was_training)
    return results


def _detach(result: dict[str, Any]) -> dict[str, Any]:
    return {k: (v.detach() if isinstance(v, Tensor) else v) for k, v in result.items()}
