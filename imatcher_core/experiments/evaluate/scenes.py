"""Scene-level evaluation (3DMatch, KITTI): the benchmarks' evaluator on a model's dense correspondences and pose.

Protocol (both arms of an A/B get exactly this):

* ``model.eval()``, no GT given to the model (``set_ground_truth(net, None)``), no gradients, one pair per
  forward; the adapter's ``estimate`` gives the model's own pose (``lgr``) and its ``last_correspondences(net)``
  the dense correspondences ``(ref (C, 3), src (C, 3), scores (C,))`` of each pair (reference = the items' ``tgt``).
* The metrics and their averaging (per pair, per scene, over the registered pairs): :mod:`.scene_metrics`.
* Pose (``scene_estimator``): ``lgr`` (the model's own, default), ``ransac`` or ``svd`` over the correspondences
  (:mod:`.scene_estimators`; RANSAC with ``ransac_iterations`` hypotheses at most, upstream's 50,000 by default).
* Time: wall time of ``adapter.estimate`` per pair after one untimed warm-up pass. When the adapter offers
  ``evaluation_timing`` (its patch's own work beyond the model's: look-ups, input checks), that part is measured
  apart: ``lookup_ms``, left out of ``time_ms``.
* When the adapter offers ``coarse_precision(net, T_gt)`` (a coarse-to-fine model), upstream's PIR of each pair:
  the share of the superpoint correspondences of the forward whose patches overlap under the GT (``pir``,
  summary ``PIR``), computed after the timed forward.
* Ours, when the adapter declares ``SCENE_ORACLE_COARSE`` (a coarse-to-fine model): a second forward
  per pair with the GT superpoint pairs in place of the predicted ones (``estimate(..., coarse_oracle=True)``;
  the fine matcher still gets no GT) gives ``ir_gtc``, ``fmr_gtc``, ``ir@250_gtc`` and ``rre_gtc`` (summary
  ``IR (GT patches)``, ...): the fine matching alone, whatever the coarse stage learned. Not the paper's
  protocol; reported beside it.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Sequence
from dataclasses import dataclass
from types import ModuleType
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from torch.utils.data import DataLoader, Dataset

from ...inference.matches import match_sample
from ...plugin.trainer import hook
from .scene_estimators import RANSAC_ITERATIONS, RANSAC_SETTINGS, SCENE_ESTIMATORS, ransac_pose, svd_pose
from .scene_metrics import (
    FMR_TAU,
    KITTI_RR,
    RR_RMSE,
    SCENE_TOPK,
    correspondence_metrics,
    counted_pairs,
    information_rmse,
    registration_metrics,
    residuals,
    scene_group_index,
    scene_summary,
    top_scoring,
)

__all__ = ["SCENE_IR_THRESHOLD", "SCENE_TOPK", "SceneEvalOptions", "information_rmse", "scene_evaluate",
           "scene_summary"]  # fmt: skip

#: Inlier radius of the IR / FMR per kind (the published evaluator's: 0.1 m on 3DMatch, 1.0 m on KITTI).
SCENE_IR_THRESHOLD = {"3dmatch": 0.1, "kitti": 1.0}
#: What ``settings["estimator_label"]`` says of each estimator (``lgr``: the adapter's label, if any).
ESTIMATOR_LABELS = {"ransac": "RANSAC over the correspondences", "svd": "weighted SVD over the correspondences"}


@dataclass(frozen=True)
class SceneEvalOptions:
    """What :func:`scene_evaluate` does besides the model, the adapter and the data.

    Attributes:
        kind: ``"3dmatch"`` or ``"kitti"``.
        name: label of the method.
        ir_threshold: inlier radius (None: :data:`SCENE_IR_THRESHOLD`).
        topk_counts: the n of FMR@n / IR@n / RR@n.
        picture_indices: dataset indices kept for the registration pictures.
        progress: tqdm bar.
        num_workers: loader workers.
        scene_estimator: ``"lgr"``, ``"ransac"`` or ``"svd"``.
        ransac_iterations: RANSAC's most hypotheses.
        oracle: also run the adapter's GT-patches pass when it declares ``SCENE_ORACLE_COARSE``.
    """

    kind: str = "3dmatch"
    name: str = "model"
    ir_threshold: float | None = None
    topk_counts: Sequence[int] = SCENE_TOPK
    picture_indices: Sequence[int] = (0,)
    progress: bool = True
    num_workers: int = 0
    scene_estimator: str = "lgr"
    ransac_iterations: int = RANSAC_ITERATIONS
    oracle: bool = True

    def check(self) -> None:
        """Raise ``ValueError`` naming the option that is out of range."""
        if self.kind not in SCENE_IR_THRESHOLD:
            raise ValueError(f"scene kind must be one of {sorted(SCENE_IR_THRESHOLD)}, got {self.kind!r}")
        if self.scene_estimator not in SCENE_ESTIMATORS:
            raise ValueError(f"scene_estimator must be one of {list(SCENE_ESTIMATORS)}, got {self.scene_estimator!r}")
        if int(self.ransac_iterations) < 1:
            raise ValueError(f"ransac_iterations must be >= 1, got {self.ransac_iterations!r}")

    @property
    def radius(self) -> float:
        """The inlier radius in use."""
        return float(self.ir_threshold if self.ir_threshold is not None else SCENE_IR_THRESHOLD[self.kind])


@torch.no_grad()
def scene_evaluate(
    net: nn.Module,
    adapter: ModuleType,
    dataset: Dataset,
    *,
    device: torch.device | str | None = None,
    estimator: str | None = None,
    selection: str = "S",
    budget_ranking: str | None = None,
    options: SceneEvalOptions | None = None,
    **fields: Any,
) -> tuple[dict[str, list[float]], dict[str, float], dict[int, float], list[dict[str, Any]], dict[str, Any]]:
    """Evaluate one model on every pair of ``dataset`` (in order) with the scene-level metrics (module docstring).

    Args:
        net: the patched model.
        adapter: its adapter (``set_ground_truth``, ``estimate``, ``last_correspondences``).
        dataset: pairs (``src``, ``tgt``, ``transform``, optional ``info``, ``scene_name``, ``frag_id0/1``),
            one per forward.
        device: default: the model's.
        estimator: only ``None`` / ``"default"`` (the model's matching layers; the pose is ``scene_estimator``'s).
        selection: only ``"S"`` (scene-level correspondences come from the model's fine matching).
        budget_ranking: only ``None`` / ``"S"``.
        options: the :class:`SceneEvalOptions`; or give its fields as keywords (``kind=``, ``name=``, ...).
        **fields: :class:`SceneEvalOptions` fields (unknown keywords are ignored).

    Returns:
        ``(per_pair, summary, ir_vs_k, samples, settings)``: what :func:`~.evaluate.evaluate` makes its
        :class:`~.evaluate.EvalResult` of (kind ``kind``) from.

    Raises:
        ValueError: a bad option, or an estimator / selection other than the model's own.
    """
    known = {k: v for k, v in fields.items() if k in SceneEvalOptions.__dataclass_fields__ and v is not None}
    opts = options or SceneEvalOptions(**known)
    opts.check()
    if estimator not in (None, "default") or selection != "S" or budget_ranking not in (None, "S"):
        raise ValueError("scene-level evaluation uses the model's own correspondences: estimator 'default' (the "
                         "pose: scene_estimator), selection 'S'")  # fmt: skip
    from tqdm.auto import tqdm

    dev = torch.device(device) if device is not None else next(net.parameters()).device
    net.eval()
    adapter.set_ground_truth(net, None)
    loader = DataLoader(dataset, batch_size=1, shuffle=False, num_workers=int(opts.num_workers),
                        collate_fn=_collate_one)
    oracle = opts.oracle and bool(hook(adapter, "SCENE_ORACLE_COARSE"))
    records: list[dict[str, float]] = []
    labels: list[Any] = []
    samples: list[dict[str, Any]] = []
    keep = {int(i) for i in opts.picture_indices}
    for index, batch in enumerate(tqdm(loader, desc=f"eval {opts.name}", disable=not opts.progress, leave=False)):
        if index == 0:
            adapter.estimate(net, batch["src"].to(dev), batch["tgt"].to(dev))  # untimed warm-up
        rec, T_est = _pair_record(net, adapter, batch, index, dev, opts)
        matches = match_sample(adapter, net, 0) if index in keep else {}  # this forward's, before the oracle's
        if oracle:
            rec.update(_oracle_record(net, adapter, batch, dev, opts.radius))
        records.append(rec)
        labels.append(_first(batch, "scene_name", _first(batch, "seq_id", "")))
        if index in keep:
            samples.append({**_sample(batch, index, T_est, rec), **matches})
    per = {k: [r[k] for r in records] for k in (records[0] if records else _EMPTY_KEYS)}
    per["scene"], scenes = scene_group_index(labels)
    summary = scene_summary(opts.kind, per, opts.topk_counts)
    ir_vs_k = {int(n): summary[f"IR@{n}"] for n in opts.topk_counts if f"IR@{n}" in summary}
    return per, summary, ir_vs_k, samples, _settings(adapter, opts, dev, records, scenes, oracle)


_EMPTY_KEYS = ("rre", "rte", "ir", "fmr", "rr", "rmse", "num_corr", "time_ms", "fallback_pose", "counted")


def _first(batch: dict[str, Any], key: str, default: Any = None) -> Any:
    value = batch.get(key)
    return value[0] if isinstance(value, list | tuple) and value else default


def _timed_estimate(net: nn.Module, adapter: ModuleType, src: Tensor, tgt: Tensor, dev: torch.device
                    ) -> tuple[Tensor, float, float]:  # fmt: skip
    """``(pose (1, 4, 4), ms without the adapter's own overhead, that overhead in ms)``."""
    timing = hook(adapter, "evaluation_timing")
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)
    with timing() if timing is not None else contextlib.nullcontext([]) as clock:
        t0 = time.perf_counter()
        T_est = adapter.estimate(net, src, tgt)
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        total = (time.perf_counter() - t0) * 1000.0
    overhead = float(sum(clock))
    return T_est.double(), total - overhead, overhead


def _pose(opts: SceneEvalOptions, T_lgr: Tensor, ref: Tensor, src: Tensor, scores: Tensor, seed: int) -> Tensor:
    """The estimator's pose from these correspondences (``lgr``: the model's, whatever they are)."""
    if opts.scene_estimator == "ransac":
        distance, sample = RANSAC_SETTINGS[opts.kind]
        return ransac_pose(src, ref, distance=distance, sample=sample, iterations=int(opts.ransac_iterations),
                           seed=seed).double()  # fmt: skip
    if opts.scene_estimator == "svd":
        return svd_pose(src.double(), ref.double(), scores.double())
    return T_lgr


def _pair_record(net: nn.Module, adapter: ModuleType, batch: dict[str, Any], index: int, dev: torch.device,
                 opts: SceneEvalOptions) -> tuple[dict[str, float], Tensor]:  # fmt: skip
    """Every per-pair value of one pair, and the pose the estimator gave."""
    src, tgt = batch["src"].to(dev), batch["tgt"].to(dev)
    gt = batch["transform"].to(dev).double()[0]
    T_lgr, ms, overhead = _timed_estimate(net, adapter, src, tgt, dev)
    T_lgr = T_lgr[0]
    ref_c, src_c, scores = adapter.last_correspondences(net)[0]
    res = residuals(ref_c, src_c, gt)
    rec = correspondence_metrics(res, scores, opts.radius, opts.topk_counts)
    precision = hook(adapter, "coarse_precision")
    if precision is not None:  # a coarse-to-fine model: its superpoint matching's PIR, read before any other pass
        rec["pir"] = float(precision(net, gt[None])[0])
    info = batch["info"][0].numpy() if "info" in batch else None
    T_est = _pose(opts, T_lgr, ref_c, src_c, scores, index)
    rec.update(registration_metrics(opts.kind, T_est, gt, src[0], info))
    for n in opts.topk_counts:  # RR@n: the estimator's pose from the n best (the same pose when none is dropped)
        top = top_scoring(scores, n)
        T_n = T_est if top.numel() == scores.numel() else _pose(opts, T_lgr, ref_c[top], src_c[top], scores[top], index)
        rec[f"rr@{n}"] = rec["rr"] if T_n is T_est else registration_metrics(opts.kind, T_n, gt, src[0], info)["rr"]
    eye = torch.eye(4, dtype=T_est.dtype, device=T_est.device)
    rec.update(time_ms=ms, lookup_ms=overhead, fallback_pose=float(bool((T_est == eye).all())),
               counted=float(counted_pairs(opts.kind, _first(batch, "frag_id0"), _first(batch, "frag_id1"))),
               info_rmse=float(info is not None))  # fmt: skip
    return rec, T_est


def _oracle_record(net: nn.Module, adapter: ModuleType, batch: dict[str, Any], dev: torch.device,
                   radius: float) -> dict[str, float]:  # fmt: skip
    """Ours: the fine matching on the GT superpoint pairs (``coarse_oracle=True``; module docstring)."""
    src, tgt = batch["src"].to(dev), batch["tgt"].to(dev)
    gt = batch["transform"].to(dev).double()
    adapter.set_ground_truth(net, gt.to(batch["transform"].dtype))
    try:
        T_o = adapter.estimate(net, src, tgt, coarse_oracle=True).double()
    finally:
        adapter.set_ground_truth(net, None)
    ref_o, src_o, scores_o = adapter.last_correspondences(net)[0]
    m = correspondence_metrics(residuals(ref_o, src_o, gt[0]), scores_o, radius, (250,))
    rre = registration_metrics("kitti", T_o[0], gt[0], src[0])["rre"]
    return {"ir_gtc": m["ir"], "fmr_gtc": m["fmr"], "ir@250_gtc": m["ir@250"], "rre_gtc": rre}


def _sample(batch: dict[str, Any], index: int, T_est: Tensor, rec: dict[str, float]) -> dict[str, Any]:
    return {"index": index, "src": batch["src"][0].numpy().astype(np.float32),
            "tgt": batch["tgt"][0].numpy().astype(np.float32), "T_est": T_est.cpu().numpy(),
            "T_gt": batch["transform"][0].double().numpy(), "rre": rec["rre"], "rte": rec["rte"]}  # fmt: skip


def _settings(adapter: ModuleType, opts: SceneEvalOptions, dev: torch.device, records: list[dict[str, float]],
              scenes: list[str], oracle: bool) -> dict[str, Any]:  # fmt: skip
    est = opts.scene_estimator
    label = (hook(adapter, "SCENE_ESTIMATOR_LABEL") if est == "lgr"
             else ESTIMATOR_LABELS[est])  # fmt: skip
    if est == "ransac":
        distance, sample = RANSAC_SETTINGS[opts.kind]
        label += f" ({int(opts.ransac_iterations)} iterations, {distance:g} m, {sample} points)"
    info_pairs = int(sum(r["info_rmse"] for r in records))
    return {"ir_threshold": opts.radius, "fmr_tau": FMR_TAU, "batch_size": 1, "device": str(dev),
            "topk_counts": [int(n) for n in opts.topk_counts],
            "topk_rule": "the n highest-scoring correspondences (all when fewer)",
            "rr": ({"rmse_m": RR_RMSE, "pairs_with_gt_info": info_pairs,
                    "pairs": "non-consecutive fragments (frag_id1 > frag_id0 + 1)", "mean": "per scene, then scenes"}
                   if opts.kind == "3dmatch" else {"rre_deg": KITTI_RR[0], "rte_m": KITTI_RR[1]}),
            "rre_rte": "means over the registered pairs (RRE_all / RTE_all: every pair)",
            "scenes": scenes, "estimator": None, "scene_estimator": est, "estimator_label": label,
            "ransac_iterations": int(opts.ransac_iterations) if est == "ransac" else None,
            "selection": "S", "budget_ranking": "S", "oracle_coarse": oracle,
            "pir": ("the share of the superpoint correspondences whose patches overlap under the GT"
                    if records and "pir" in records[0] else None)}  # fmt: skip


def _collate_one(items: list[dict[str, Any]]) -> dict[str, Any]:
    """Stack the tensors of the items (one pair per batch here); other values become lists."""
    return {k: torch.stack([it[k] for it in items]) if isinstance(items[0][k], Tensor) else [it[k] for it in items]
            for k in items[0]}
