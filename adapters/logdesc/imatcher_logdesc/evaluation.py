"""MVP-RG evaluation of a (patched or not) LoGDesc model: RRE, RTE, L_RMSE and recall.

Pose from matches (``estimator``): ``"mutual_top1"`` (the paper's object-centric protocol, the
default for a model patched with the iMatcher): the mutual top-1 pairs of the soft assignment
(the output's ``scores`` without the dustbin), weighted Procrustes
(:func:`imatcher_core.geometry.weighted_procrustes`) with their scores as weights;
``"native"`` (the default for Sinkhorn and for an unpatched model): LoGDesc's matches (row argmax
against the dustbin), weighted Procrustes on the ``top_k`` most confident valid matches
``keypoints0[i] -> keypoints1[matches0[i]]`` with weights ``matching_scores0``; ``None``: the rule
the output's ``"estimator"`` names (``"native"`` when absent). (LoGDesc's ``mvp_test.py`` uses an
unweighted SVD on the 128 most confident matches when it has fewer than 100 matches, and an
FPS-patch hypothesis vote otherwise; pass a callable ``estimator=`` to plug in another solver.)
Metrics follow MVP-RG (``imatcher_core.metrics``): RRE geodesic degrees, RTE Euclidean, L_RMSE =
mean distance of the source points moved by the estimate vs. the GT, recall = share with L_RMSE < 0.1.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

import torch
from torch import Tensor, nn

from imatcher_core.geometry import weighted_procrustes
from imatcher_core.metrics import mvp_recall, mvp_rmse, relative_rotation_error, relative_translation_error
from imatcher_core.plugin.layer import ESTIMATORS

from .adapter import extract_matches, extract_mutual_matches

__all__ = ["estimate_transform", "evaluate_mvp"]


def _rule(output: dict[str, Any], estimator: str | None) -> str:
    """The estimator to apply: ``estimator``, else the one the output names, else ``"native"``."""
    if estimator is None or estimator == "default":
        return str(output.get("estimator", "native"))
    if estimator not in ESTIMATORS:
        raise ValueError(f"unknown estimator {estimator!r}; valid estimators: {list(ESTIMATORS)}")
    return estimator


def estimate_transform(output: dict[str, Tensor], top_k: int = 128, min_matches: int = 3,
                       estimator: str | None = None) -> tuple[Tensor, Tensor]:
    """Source -> target transforms from a LoGDesc output dict.

    Args:
        output: ``keypoints0 (B, N, 3)``, ``keypoints1 (B, M, 3)``, ``matches0 (B, N)``,
            ``matching_scores0 (B, N)``; ``scores (B, N+1, M+1)`` (log, with dustbin) when the
            matches must be re-extracted under another rule; optional ``estimator`` (the rule
            ``matches0`` was made with).
        top_k: matches kept per item (by confidence), ``"native"`` only.
        min_matches: fewer valid matches give the identity and ``valid = False``.
        estimator: ``"mutual_top1"``, ``"native"`` (see the module docstring), or ``None`` /
            ``"default"``: the output's ``"estimator"`` (``"native"`` when absent).

    Returns:
        ``(transform (B, 4, 4), valid (B,) bool)``.
    """
    rule = _rule(output, estimator)
    made_with = output.get("estimator", "native")
    if rule != made_with:  # re-extract the matches under the requested rule
        extract = extract_mutual_matches if rule == "mutual_top1" else extract_matches
        output = {**output, **extract(output["scores"])}
    kpts0, kpts1 = output["keypoints0"][..., :3], output["keypoints1"][..., :3]
    matches, conf = output["matches0"], output["matching_scores0"].to(kpts0.dtype)
    valid = matches >= 0
    weights = torch.where(valid, conf, torch.zeros_like(conf))
    kk = min(top_k, weights.shape[1]) if rule == "native" else weights.shape[1]
    keep = torch.zeros_like(valid)
    keep.scatter_(1, weights.topk(kk, dim=1).indices, True)
    weights = weights * (keep & valid).to(weights.dtype)
    partners = torch.gather(kpts1, 1, matches.clamp_min(0)[..., None].expand(-1, -1, 3))
    transform, ok = weighted_procrustes(kpts0, partners, weights, return_valid=True)
    ok = ok & ((keep & valid).sum(1) >= min_matches)
    eye = torch.eye(4, dtype=transform.dtype, device=transform.device).expand_as(transform)
    return torch.where(ok[:, None, None], transform, eye), ok


@torch.no_grad()
def evaluate_mvp(
    model: nn.Module,
    loader: Iterable[dict[str, Any]],
    *,
    device: torch.device | str | None = None,
    estimator: Callable[[dict[str, Tensor]], Tensor] | str | None = None,
    rmse_points: str = "keypoints0",
    recall_threshold: float = 0.1,
) -> dict[str, Any]:
    """Evaluate on MVP-RG batches (LoGDesc's loader dicts with ``pc0``, ``pc1``, ..., ``T_gt``).

    The model runs in ``eval()`` (its training flag is restored afterwards).

    Args:
        model: a LoGDesc_reg (patched or not), already in float64 as LoGDesc expects.
        loader: batches; tensors are moved to ``device``.
        device: where the batches go (default: the model's device).
        estimator: ``"mutual_top1"`` / ``"native"`` (:func:`estimate_transform`'s rules), or an
            ``output -> (B, 4, 4)`` callable; default: the rule each output names (mutual top-1 for
            a model patched with the iMatcher, LoGDesc's for Sinkhorn or an unpatched model).
        rmse_points: output key of the points the L_RMSE averages over (LoGDesc's script uses the
            keypoints ``keypoints0``).
        recall_threshold: recall counts L_RMSE below this.

    Returns:
        ``{"RRE", "RTE", "L_RMSE", "recall"}`` (means / share over all pairs), per-pair tensors
        ``"rre", "rte", "rmse", "transforms"``, and ``"estimator"``: the rule used
        (``"mutual_top1"``, ``"native"``, or ``"custom"`` for a callable).
    """
    was_training = model.training
    param = next(model.parameters())
    device = torch.device(device) if device is not None else param.device
    model.eval()
    rre, rte, rmse, transforms = [], [], [], []
    rules: set[str] = set()
    try:
        for batch in loader:
            batch = {k: (v.to(device) if isinstance(v, Tensor) else v) for k, v in batch.items()}
            output = model(batch)
            if callable(estimator):
                est, rule = estimator(output), "custom"
            else:
                rule = _rule(output, estimator)
                est = estimate_transform(output, estimator=rule)[0]
            rules.add(rule)
            gt = batch["T_gt"].to(est)
            rre.append(relative_rotation_error(est[:, :3, :3], gt[:, :3, :3]))
            rte.append(relative_translation_error(est[:, :3, 3], gt[:, :3, 3]))
            rmse.append(mvp_rmse(output[rmse_points][..., :3].to(est), est, gt))
            transforms.append(est)
    finally:
        model.train(was_training)
    if not rre:
        raise ValueError("the loader yielded no batch")
    rre_t, rte_t, rmse_t = torch.cat(rre), torch.cat(rte), torch.cat(rmse)
    return {
        "RRE": float(rre_t.mean()),
        "RTE": float(rte_t.mean()),
        "L_RMSE": float(rmse_t.mean()),
        "recall": mvp_recall(rmse_t, recall_threshold),
        "rre": rre_t,
        "rte": rte_t,
        "rmse": rmse_t,
        "transforms": torch.cat(transforms),
        "estimator": "/".join(sorted(rules)),
    }
