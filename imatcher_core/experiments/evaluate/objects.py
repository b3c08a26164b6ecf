"""Run a patched model over test pairs and collect per-pair estimates, errors, inlier ratios, timings.

Protocol (both sides of an A/B comparison get exactly this):

* ``model.eval()``, no ground truth given to the model (``set_ground_truth(net, None)``), no
  gradients; the adapter's evaluation-mode pose, set by its ``estimator`` option or by
  ``evaluate(estimator=...)`` for the run: ``"mutual_top1"`` (mutual top-1 selection, then the
  weighted Procrustes with score weights: the paper's object-centric protocol with our weights, every
  adapter's default for the iMatcher) or ``"native"`` (the baseline's own pose solve, e.g. a soft
  Procrustes). The Sinkhorn arms' defaults are our choice per adapter (the paper gives no pose rule for
  them): each adapter's ``DEFAULT_ESTIMATORS`` and README name them.
  ``settings["estimator"]`` and ``settings["estimator_label"]`` record which one ran.
* Inference time: wall time of ``adapter.estimate`` only (data loading excluded; CUDA
  synchronised), after one untimed warm-up pass, divided by the pairs of the batch (use
  ``batch_size=1`` for true per-pair latency, the default).
* IR: share of the mutual top-1 pairs of the final matching step (the adapter's ``last_match``)
  whose residual under the GT is below ``ir_threshold``. Defaults: 0.1 normalised units on TUD-L
  (2.56 cm: with 256-1024 points drawn independently on scan and model, the nearest model point of
  a scan point is often 1-2 cm away, so a tighter radius would mostly measure sampling) and 0.05
  on MVP-RG (unit-sphere objects).
* IR against the number of correspondences kept (the paper's figure): the ``n`` highest-scoring
  entries of the score matrix (``topk_correspondences``), for ``n`` in 250/500/1000/5000. Kept per
  pair (``per_pair["ir@250"]``, ...). Rule for small matrices (ours): a pair whose matrix has fewer
  than ``n`` entries (real rows x real columns) gets NaN for ``ir@n``; ``ir_vs_k[n]`` (summary
  ``IR@n``) is the mean over the pairs where it is defined (so it is the plain mean when every pair
  has ``n`` entries) and is left out when no pair has; ``settings["topk_pairs"]`` counts those pairs.
* Mutual pairs (``num_mutual``): the number of mutual top-1 pairs of the final matching step, the
  correspondences the IR is measured on.
* Selection (ours, an option; iMatcher only): ``evaluate(selection="dual_softmax")`` makes the
  mutual top-1 pairs (the pose of the ``mutual_top1`` estimator, with their Procrustes weights, the
  IR and ``num_mutual``) come from the tau-free dual softmax ``softmax_row(S_hat) * softmax_col(S_hat)``
  instead of the final ``S = S^M * (...)`` of Eq. (19); ``budget_ranking`` does the
  same for the ranking of the IR@n budgets (default: as ``selection``). ``"S"``, the paper's, is
  the default of both; ``settings["selection"]`` and ``settings["budget_ranking"]`` record them.
  ``selection="balanced"`` (ours, any matcher) uses ``S`` after one row-then-column normalisation
  (:func:`imatcher_core.assignment.log_balanced_assignment`) instead. The ``native`` estimator's
  soft pose is unaffected.
* Pose errors: RRE (deg) and RTE; TUD-L also in DiffusionReg's convention (squared cm) and in
  Euclidean cm (:func:`imatcher_core.metrics.tudl_errors`), MVP-RG also L_RMSE (mean distance over
  the source points, or over the points an adapter's optional ``rmse_points(net)`` names for the
  last forward: e.g. the baseline's keypoints, as its own MVP-RG test does) and RR = share with L_RMSE < 0.1.
* Fallback poses (``per_pair["fallback_pose"]``, summary ``fallback_poses``): pairs whose estimate is
  exactly the identity, what the pose solvers return when they cannot solve (fewer than 3 mutual
  pairs, all-zero weights). Their errors are averaged into RRE/RTE like any other pair; the count
  says how many there were.
* Scene-level kinds (``"3dmatch"``, ``"kitti"``, for adapters whose ``DATA_KINDS`` name them): FMR, IR, IR@n, RR,
  RRE, RTE on the model's dense correspondences and pose, see :mod:`.scenes` (:func:`evaluate` hands over).
* Labels: the integer :data:`PAIR_LABELS` the items carry (TUD-L ``obj_id``, MVP-RG ``cat_label``, ...)
  are kept per pair in ``EvalResult.labels``, for the per-object breakdown (:mod:`.breakdown`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from types import ModuleType
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset

from ...correspondences import topk_correspondences
from ...inference.matches import match_sample
from ...metrics import (
    correspondence_inlier_ratio,
    mvp_recall,
    registration_errors,
    tudl_errors,
    tudl_map,
)
from ...plugin.layer import SELECTIONS, estimator_of, evaluation_estimator, evaluation_selection, matching_layers
from ...pose import mutual_top1_mask
from .scene_estimators import RANSAC_ITERATIONS
from .scenes import SCENE_IR_THRESHOLD, scene_evaluate

__all__ = ["DEFAULT_IR_THRESHOLD", "PAIR_LABELS", "TOPK_COUNTS", "EvalResult", "evaluate", "summarize"]

DEFAULT_IR_THRESHOLD = {"tudl": 0.1, "mvp": 0.05}
TOPK_COUNTS = (250, 500, 1000, 5000)
#: Integer item keys kept per pair in ``EvalResult.labels`` when the dataset's items have them: TUD-L's
#: object / scene / image ids, MVP-RG's category and overlap / rotation levels (for breakdowns).
PAIR_LABELS = ("obj_id", "scene_id", "im_id", "cat_label", "match_level", "rot_level")
#: TUD-L registration recall: rotation error < 5 deg and Euclidean translation error < 2 cm.
TUDL_RR = (5.0, 2.0)


@dataclass
class EvalResult:
    """Per-pair values (lists, one entry per test pair, in dataset order) and their summary."""

    name: str
    kind: str  # "tudl", "mvp", "3dmatch" or "kitti"
    per_pair: dict[str, list[float]]
    summary: dict[str, float]
    ir_vs_k: dict[int, float]  # mean IR of the n best-scoring entries, per n
    samples: list[dict[str, Any]] = field(default_factory=list)  # pairs kept for the pictures (numpy arrays)
    settings: dict[str, Any] = field(default_factory=dict)
    # integer labels per pair, in dataset order, that the items carry (PAIR_LABELS: TUD-L obj_id, ...)
    labels: dict[str, list[int]] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-compatible dict (non-finite numbers as ``None``; samples left out)."""
        return {
            "name": self.name,
            "kind": self.kind,
            "summary": _finite_or_none(self.summary),
            "ir_vs_num_correspondences": {str(k): v for k, v in self.ir_vs_k.items()},
            "per_pair": {k: _finite_or_none(v) for k, v in self.per_pair.items()},
            "settings": self.settings,
            "labels": self.labels,
        }


def _finite_or_none(x: Any) -> Any:
    """JSON-safe: non-finite floats become None (a failed estimate has infinite errors)."""
    if isinstance(x, dict):
        return {k: _finite_or_none(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_finite_or_none(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _collate(items: list[dict[str, Any]]) -> dict[str, Any]:
    from ..train.batches import collate_pairs

    return collate_pairs(items)


def summarize(kind: str, per_pair: dict[str, list[float]], ir_vs_k: dict[int, float]) -> dict[str, float]:
    """The table's numbers from the per-pair values."""
    t = {k: torch.tensor(v, dtype=torch.float64) for k, v in per_pair.items()}

    def mean(key: str) -> float:
        return float(t[key].mean()) if len(t[key]) else float("nan")

    def median(key: str) -> float:
        return float(t[key].median()) if len(t[key]) else float("nan")

    out: dict[str, float] = {
        "num_pairs": float(len(t["rre"])),
        "IR": mean("ir"),
        "num_mutual": mean("num_mutual"),
        "RRE": mean("rre"),
        "RRE_median": median("rre"),
        "time_ms": mean("time_ms"),
    }
    if "fallback_pose" in t:
        out["fallback_poses"] = float(t["fallback_pose"].sum())
    if kind == "tudl":
        out["RTE_cm"] = mean("tudl_trans_cm")
        out["RTE_cm_median"] = median("tudl_trans_cm")
        out["RTE"] = mean("rte")
        dr = tudl_map(t["tudl_rot_deg"], t["tudl_trans_cm2"])
        eu = tudl_map(t["tudl_rot_deg"], t["tudl_trans_cm"])
        out.update({f"DR/{k}": v for k, v in dr.items()})
        out.update({f"EU/{k}": v for k, v in eu.items() if k.startswith("mAP_t")})
        ok = (t["tudl_rot_deg"] < TUDL_RR[0]) & (t["tudl_trans_cm"] < TUDL_RR[1])
        out["RR"] = float(ok.double().mean()) if len(ok) else float("nan")
    else:
        out["RTE"] = mean("rte")
        out["L_RMSE"] = mean("l_rmse")
        out["RR"] = mvp_recall(t["l_rmse"]) if len(t["l_rmse"]) else float("nan")
    for n, v in ir_vs_k.items():
        out[f"IR@{n}"] = v
    return out


@torch.no_grad()
def evaluate(
    net: nn.Module,
    adapter: ModuleType,
    dataset: Dataset,
    *,
    kind: str = "tudl",
    name: str = "model",
    device: torch.device | str | None = None,
    batch_size: int = 1,
    ir_threshold: float | None = None,
    length_unit_mm: float = 256.0,
    topk_counts: Sequence[int] = TOPK_COUNTS,
    picture_indices: Sequence[int] = (0,),
    progress: bool = True,
    num_workers: int = 0,
    estimator: str | None = None,
    selection: str = "S",
    budget_ranking: str | None = None,
    scene_estimator: str = "lgr",
    ransac_iterations: int = RANSAC_ITERATIONS,
) -> EvalResult:
    """Evaluate one patched model on every pair of ``dataset`` (in order).

    Args:
        net: the patched model (put in eval mode here).
        adapter: its adapter module (``estimate``, ``last_match``, ``inlier_ratio``, ``set_ground_truth``).
        dataset: test pairs (dicts with ``src``, ``tgt``, ``transform``, optional normals).
        kind: ``"tudl"`` or ``"mvp"`` (which errors and recall).
        name: label of the method.
        device: default: the model's device.
        batch_size: pairs per forward pass.
        ir_threshold: inlier radius (default :data:`DEFAULT_IR_THRESHOLD`).
        length_unit_mm: TUD-L mm per point unit.
        topk_counts: numbers of correspondences for the IR curve.
        picture_indices: dataset indices whose points and estimates are kept for pictures.
        progress: tqdm bar.
        num_workers: data-loader worker processes.
        estimator: ``"mutual_top1"`` or ``"native"`` for this evaluation (the model's matching
            layers are switched back afterwards); ``None``/``"default"``: the patch's own.
        selection: what the mutual top-1 pairs are selected on (:data:`~imatcher_core.plugin.layer.SELECTIONS`):
            ``"S"`` (the paper's final S, default) or ``"dual_softmax"`` (ours, iMatcher only: the
            tau-free ``softmax_row(S_hat) * softmax_col(S_hat)``, which then also weights the
            Procrustes of the ``mutual_top1`` pose) or ``"balanced"`` (ours, any matcher: ``S``
            normalised over rows, then columns). Applies to the pose, ``ir`` and ``num_mutual``.
        budget_ranking: what ranks the entries of the IR@n budgets (``topk_correspondences``):
            one of the same three; ``None`` (default): as ``selection``.
        scene_estimator: scene kinds: the pose, ``"lgr"`` (the model's own), ``"ransac"`` or ``"svd"``.
        ransac_iterations: scene kinds: RANSAC's most hypotheses (upstream's 50,000).

    Returns:
        An :class:`EvalResult`.

    Raises:
        ValueError: a bad ``kind``, ``selection`` or ``budget_ranking``, ``"dual_softmax"`` for a
            model whose matching layers are not the iMatcher's, or anything but ``"S"`` for a model
            without matching layers.
    """
    if kind in SCENE_IR_THRESHOLD:  # 3DMatch / KITTI: scene-level metrics (.scenes)
        scene = scene_evaluate(net, adapter, dataset, kind=kind, name=name, device=device, ir_threshold=ir_threshold,
                               picture_indices=picture_indices, progress=progress, num_workers=num_workers,
                               estimator=estimator, selection=selection, budget_ranking=budget_ranking,
                               scene_estimator=scene_estimator, ransac_iterations=ransac_iterations)  # fmt: skip
        return EvalResult(name, kind, *scene, {})
    if kind not in DEFAULT_IR_THRESHOLD:
        raise ValueError(f"kind must be 'tudl', 'mvp', '3dmatch' or 'kitti', got {kind!r}")
    ranking = selection if budget_ranking is None else budget_ranking
    if ranking not in SELECTIONS:
        raise ValueError(f"unknown budget_ranking {ranking!r}; valid: {list(SELECTIONS)}")
    if ranking == "dual_softmax" and any(layer.matcher != "imatcher" for layer in matching_layers(net)):
        raise ValueError(f"budget_ranking={ranking!r} needs the iMatcher's S_hat; this model runs another matcher")
    thr = float(ir_threshold if ir_threshold is not None else DEFAULT_IR_THRESHOLD[kind])
    dev = torch.device(device) if device is not None else next(net.parameters()).device
    net.eval()
    adapter.set_ground_truth(net, None)
    with evaluation_estimator(net, estimator), evaluation_selection(net, selection):
        used = estimator_of(net)
        result = _evaluate(net, adapter, dataset, kind, name, dev, batch_size, thr, length_unit_mm, topk_counts,
                           picture_indices, progress, num_workers, ranking)  # fmt: skip
    labels = getattr(adapter, "ESTIMATOR_LABELS", {})
    result.settings["estimator"] = used
    result.settings["estimator_label"] = labels.get(used, used) if used is not None else None
    result.settings["selection"] = selection
    result.settings["budget_ranking"] = ranking
    return result


def _entries(scores: torch.Tensor, src_mask: torch.Tensor | None, tgt_mask: torch.Tensor | None) -> torch.Tensor:
    """:math:`(B,)` int64 on the CPU: real rows x real columns of each score matrix :math:`(B, M, N)`."""
    b, m, n = scores.shape
    rows = src_mask.sum(dim=1).cpu() if src_mask is not None else torch.full((b,), m)
    cols = tgt_mask.sum(dim=1).cpu() if tgt_mask is not None else torch.full((b,), n)
    return rows.long() * cols.long()


def _pose_errors(per: dict[str, list[float]], kind: str, T_est: torch.Tensor, gt: torch.Tensor,
                 rmse_src: torch.Tensor, length_unit_mm: float) -> None:  # fmt: skip
    """Append the batch's pose errors to ``per``: RRE, RTE, fallback poses, TUD-L's errors or MVP-RG's L_RMSE."""
    err = registration_errors(T_est, gt, rmse_src if kind == "mvp" else None)
    per["rre"] += err["rre"].tolist()
    per["rte"] += err["rte"].tolist()
    eye = torch.eye(4, dtype=T_est.dtype, device=T_est.device)
    per["fallback_pose"] += (T_est == eye).flatten(1).all(dim=1).double().tolist()
    if kind == "tudl":
        args = (T_est[:, :3, :3], T_est[:, :3, 3], gt[:, :3, :3], gt[:, :3, 3])
        rot, sq = tudl_errors(*args, length_unit_mm=length_unit_mm, convention="diffusionreg")
        _, eu = tudl_errors(*args, length_unit_mm=length_unit_mm, convention="euclidean")
        per["tudl_rot_deg"] += rot.tolist()
        per["tudl_trans_cm"] += eu.tolist()
        per["tudl_trans_cm2"] += sq.tolist()
    else:
        per["l_rmse"] += err["l_rmse"].tolist()


def _match_stats(per: dict[str, list[float]], ir_k: dict[int, list[float]], adapter: ModuleType, net: nn.Module,
                 gt: torch.Tensor, thr: float, ranking: str) -> None:  # fmt: skip
    """Append the batch's match statistics: the IR, the mutual top-1 pairs and the IR@n of each budget n."""
    record = adapter.last_match(net)
    b = len(gt)
    per["ir"] += adapter.inlier_ratio(net, gt, thr).double().tolist()
    keep_mutual = mutual_top1_mask(record.selection_scores, record.src_mask, record.tgt_mask)
    per["num_mutual"] += keep_mutual.sum(dim=(1, 2)).tolist()
    step_gt = record.ground_truth(gt).to(record.src_xyz.dtype)
    entries = _entries(record.log_scores, record.src_mask, record.tgt_mask)
    ranked = record.ranking_log_scores(ranking)
    for n in ir_k:
        ir = torch.full((b,), float("nan"), dtype=torch.float64)
        if bool((entries >= n).any()):
            corr = topk_correspondences(ranked, n, src_mask=record.src_mask, tgt_mask=record.tgt_mask)
            got = correspondence_inlier_ratio(corr, record.src_xyz, record.tgt_xyz, step_gt, thr)
            ir = torch.where(entries >= n, got.double().cpu(), ir)
        ir_k[n] += ir.tolist()


def _keep_samples(samples: list[dict[str, Any]], keep: set[int], seen: int, batch: dict[str, Any],
                  T_est: torch.Tensor, gt: torch.Tensor, per: dict[str, list[float]],
                  adapter: ModuleType, net: nn.Module) -> None:  # fmt: skip
    """Keep the points and estimates of the batch's pairs whose dataset index is in ``keep`` (for pictures)."""
    for j in range(len(gt)):
        if seen + j in keep:
            samples.append({
                "index": seen + j,
                "src": batch["src"][j].numpy().astype(np.float32),
                "tgt": batch["tgt"][j].numpy().astype(np.float32),
                "T_est": T_est[j].double().cpu().numpy(),
                "T_gt": gt[j].double().cpu().numpy(),
                "rre": per["rre"][seen + j],
                "rte": per["rte"][seen + j],
                **match_sample(adapter, net, j),  # the kept correspondences, for plots/matches_<arm>.png
            })  # fmt: skip


def _evaluate(net: nn.Module, adapter: ModuleType, dataset: Dataset, kind: str, name: str, dev: torch.device,
              batch_size: int, thr: float, length_unit_mm: float, topk_counts: Sequence[int],
              picture_indices: Sequence[int], progress: bool, num_workers: int,
              ranking: str = "S") -> EvalResult:  # fmt: skip
    """The loop of :func:`evaluate` (its arguments resolved; ``ranking``: its ``budget_ranking``)."""
    from tqdm.auto import tqdm

    from ..train.batches import estimate_pose

    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=num_workers, collate_fn=_collate)
    keep = set(int(i) for i in picture_indices)
    per: dict[str, list[float]] = {k: [] for k in ("rre", "rte", "ir", "num_mutual", "time_ms", "fallback_pose")}
    kind_keys = ("tudl_rot_deg", "tudl_trans_cm", "tudl_trans_cm2") if kind == "tudl" else ("l_rmse",)
    per.update({k: [] for k in kind_keys})
    ir_k: dict[int, list[float]] = {int(n): [] for n in topk_counts}
    labels: dict[str, list[int]] | None = None  # the PAIR_LABELS of the first batch, then of every batch
    samples: list[dict[str, Any]] = []
    seen = 0
    for batch in tqdm(loader, desc=f"eval {name}", disable=not progress, leave=False, dynamic_ncols=True):
        gt = batch["transform"].to(dev)
        src = batch["src"].to(dev)
        b = len(src)
        if labels is None:
            labels = {k: [] for k in PAIR_LABELS if k in batch}
        for key, values in labels.items():
            values += [int(v) for v in batch[key]]
        if not seen:  # one untimed pass: lazy initialisation, allocator warm-up
            estimate_pose(adapter, net, batch, dev)
        _sync(dev)
        t0 = time.perf_counter()
        T_est = estimate_pose(adapter, net, batch, dev)
        _sync(dev)
        per["time_ms"] += [(time.perf_counter() - t0) * 1000.0 / b] * b
        T_est = T_est.to(gt.dtype)
        # L_RMSE over the source points, or over the points the adapter names (``rmse_points``)
        rmse_src = adapter.rmse_points(net).to(gt) if kind == "mvp" and hasattr(adapter, "rmse_points") else src
        _pose_errors(per, kind, T_est, gt, rmse_src, length_unit_mm)
        _match_stats(per, ir_k, adapter, net, gt, thr, ranking)
        _keep_samples(samples, keep, seen, batch, T_est, gt, per, adapter, net)
        seen += b
    for n, v in ir_k.items():
        per[f"ir@{n}"] = v
    defined = {n: int(np.isfinite(v).sum()) for n, v in ir_k.items()}
    ir_vs_k = {n: float(np.nanmean(v)) for n, v in ir_k.items() if defined[n]}
    summary = summarize(kind, per, ir_vs_k)
    settings = {"ir_threshold": thr, "batch_size": batch_size, "device": str(dev), "topk_counts": list(ir_vs_k),
                "topk_pairs": {str(n): c for n, c in defined.items()},
                "length_unit_mm": length_unit_mm if kind == "tudl" else None,
                "tudl_rr": {"rot_deg": TUDL_RR[0], "trans_cm": TUDL_RR[1]} if kind == "tudl" else None,
                "mvp_rr_l_rmse": 0.1 if kind == "mvp" else None}  # fmt: skip
    return EvalResult(name, kind, per, summary, ir_vs_k, samples, settings, labels or {})
