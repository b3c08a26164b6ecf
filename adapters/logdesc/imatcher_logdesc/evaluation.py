"""MVP-RG evaluation of a (patched or not) LoGDesc model: RRE, RTE, L_RMSE and recall.

Pose from matches (``estimator``): ``"mutual_top1"`` (the paper's object-centric protocol, the
default for a model patched with the iMatcher): the mutual top-1 pairs of the soft assignment
(the output's ``scores`` without the dustbin), weighted Procrustes
(:func:`imatcher_core.geometry.weighted_procrustes`) with their scores as weights;
``"native"`` (the default for Sinkhorn and for an unpatched model): LoGDesc's matches (row argmax
against the dustbin) solved with LoGDesc's own rule (:func:`logdesc_vote`, the rule of its
``mvp_test.py``: fewer than 100 matches, an unweighted SVD on the 128 most confident; more, seven
FPS patches of the matches, one SVD each, the hypothesis with the most target keypoints within
0.08 of a moved source keypoint), or with ``solver="procrustes"`` a weighted Procrustes on the
``top_k`` most confident (differentiable: the trainer's pose loss); ``None``: the rule the output's
``"estimator"`` names (``"native"`` when absent). Pass a callable ``estimator=`` to plug in another solver.
Metrics follow MVP-RG and LoGDesc's ``mvp_test.py`` (``imatcher_core.metrics``): RRE geodesic
degrees, RTE Euclidean, L_RMSE = mean distance of the source *keypoints* moved by the estimate vs.
the GT (its ``rmse_loss`` on ``keypoints0``; its final print divides the sum by N - 1, we take the
mean), recall = share with L_RMSE < 0.1 (MVP-RG; ``mvp_test.py`` prints none).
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

__all__ = ["SOLVERS", "estimate_transform", "evaluate_mvp", "logdesc_vote"]

#: How ``"native"`` solves the pose: LoGDesc's rule (``"vote"``) or a weighted Procrustes (``"procrustes"``).
SOLVERS = ("vote", "procrustes")
_SMALL = 100  # mvp_test.py: below this many matches, one SVD
_PATCHES = 7  # mvp_test.py: FPS patches above it
_INLIER_RADIUS = 0.08  # mvp_test.py: hypothesis inlier distance


def _svd(src: Tensor, tgt: Tensor) -> Tensor:
    """Unweighted rigid fit ``(P, 3) -> (P, 3)``: ``(4, 4)``."""
    return weighted_procrustes(src[None], tgt[None])[0]


def logdesc_vote(kpts0: Tensor, kpts1: Tensor, matches0: Tensor, conf0: Tensor, top_k: int = 128,
                 min_matches: int = 3) -> tuple[Tensor, bool]:  # fmt: skip
    """LoGDesc's pose rule (``mvp_test.py``) for one pair; our implementation of it.

    With ``n`` valid matches (``matches0 >= 0``): ``n < min_matches`` gives the identity and
    False (``mvp_test.py`` would reuse the previous pair's pose); ``n < 100``: unweighted SVD on
    the ``top_k`` most confident; else 7 patches of ``n // 7`` matches, each drawn by farthest
    point sampling of the not yet used matched source keypoints
    (:func:`imatcher_core.data.sampling.farthest_point_sampling`, start point from a generator
    seeded with 0 per pair where upstream draws it from numpy's global stream), one SVD each; the
    hypothesis under which most target keypoints have a moved source keypoint within 0.08 wins (the
    first on ties).

    Args:
        kpts0: :math:`(N, 3)` source keypoints.
        kpts1: :math:`(M, 3)` target keypoints.
        matches0: :math:`(N,)` long, -1 = unmatched.
        conf0: :math:`(N,)` confidences.
        top_k: matches kept by the SVD branch.
        min_matches: fewer valid matches give the identity.

    Returns:
        ``(transform (4, 4), valid)``.
    """
    import numpy as np

    from imatcher_core.data.sampling import farthest_point_sampling

    valid = matches0 >= 0
    n = int(valid.sum())
    eye = torch.eye(4, dtype=kpts0.dtype, device=kpts0.device)
    if n < min_matches:
        return eye, False
    m0, m1, conf = kpts0[valid], kpts1[matches0[valid]], conf0[valid]
    if n < _SMALL:
        keep = conf.topk(min(top_k, n)).indices
        return _svd(m0[keep], m1[keep]), True
    rng = np.random.default_rng(0)
    left = np.arange(n)
    size = n // _PATCHES
    best, best_inliers = eye, -1
    for _ in range(_PATCHES):
        pick = left[farthest_point_sampling(m0[left].detach().cpu().numpy(), size, start=None, rng=rng)]
        left = np.setdiff1d(left, pick)
        sel = torch.from_numpy(pick).to(kpts0.device)
        hyp = _svd(m0[sel], m1[sel])
        moved = kpts0 @ hyp[:3, :3].T + hyp[:3, 3]
        inliers = int((torch.cdist(kpts1, moved).min(dim=1).values < _INLIER_RADIUS).sum())
        if inliers > best_inliers:
            best, best_inliers = hyp, inliers
    return best, True


def _rule(output: dict[str, Any], estimator: str | None) -> str:
    """The estimator to apply: ``estimator``, else the one the output names, else ``"native"``."""
    if estimator is None or estimator == "default":
        return str(output.get("estimator", "native"))
    if estimator not in ESTIMATORS:
        raise ValueError(f"unknown estimator {estimator!r}; valid estimators: {list(ESTIMATORS)}")
    return estimator


def estimate_transform(output: dict[str, Tensor], top_k: int = 128, min_matches: int = 3,
                       estimator: str | None = None, solver: str = "vote") -> tuple[Tensor, Tensor]:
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
        solver: how ``"native"`` solves: ``"vote"`` (:func:`logdesc_vote`, LoGDesc's) or
            ``"procrustes"`` (weighted, on the ``top_k`` most confident; differentiable).

    Returns:
        ``(transform (B, 4, 4), valid (B,) bool)``.
    """
    rule = _rule(output, estimator)
    made_with = output.get("estimator", "native")
    if rule != made_with:  # re-extract the matches under the requested rule
        extract = extract_mutual_matches if rule == "mutual_top1" else extract_matches
        output = {**output, **extract(output["scores"])}
    if solver not in SOLVERS:
        raise ValueError(f"unknown solver {solver!r}; valid solvers: {list(SOLVERS)}")
    kpts0, kpts1 = output["keypoints0"][..., :3], output["keypoints1"][..., :3]
    matches, conf = output["matches0"], output["matching_scores0"].to(kpts0.dtype)
    if rule == "native" and solver == "vote":
        pairs = [logdesc_vote(kpts0[b], kpts1[b], matches[b], conf[b], top_k, min_matches)
                 for b in range(kpts0.shape[0])]  # fmt: skip
        return torch.stack([p[0] for p in pairs]), torch.tensor([p[1] for p in pairs], device=kpts0.device)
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
