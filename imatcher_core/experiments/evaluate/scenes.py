"""Scene-level evaluation (3DMatch, KITTI): the field's metrics on a model's dense correspondences and pose.

Protocol (both arms of an A/B get exactly this; GeoTransformer's evaluator's conventions):

* ``model.eval()``, no GT given to the model (``set_ground_truth(net, None)``), no gradients, one pair per
  forward; the adapter's ``estimate`` gives the pose and its ``last_correspondences(net)`` the dense
  correspondences ``(ref (C, 3), src (C, 3), scores (C,))`` of each pair (reference = the items' ``tgt``).
* IR: the share of the correspondences whose residual ``||ref - T_gt src||`` is below the inlier radius
  (0.1 m on 3DMatch, 1.0 m on KITTI; ``ir_threshold``); 0 for a pair without correspondences.
* FMR: the share of pairs with IR >= 5 %.
* IR@n, n in 250/500/1000/2500/5000: the IR of the ``n`` highest-scoring correspondences (all of them when a
  pair has fewer, as upstream's evaluation with a correspondence budget); ``num_corr`` counts them.
* RRE (deg), RTE (m): of every pair (a failed pose counts; medians too).
* RR: 3DMatch: ``RMSE < 0.2 m`` with the benchmark's RMSE from the pair's ``gt.info`` (item ``info``,
  :func:`information_rmse`), or, for a pair without one, GeoTransformer's evaluator's mean distance
  between the source moved by the estimate and by the GT; KITTI: RRE < 5 deg and RTE < 2 m.
* Time: wall time of ``adapter.estimate`` per pair after one untimed warm-up pass.
* Ours, when the adapter declares ``SCENE_ORACLE_COARSE`` (GeoTransformer's mini model): a second forward
  per pair with the GT superpoint pairs in place of the predicted ones (``estimate(..., coarse_oracle=True)``;
  the fine matcher still gets no GT) gives ``ir_gtc``, ``fmr_gtc``, ``ir@250_gtc`` and ``rre_gtc`` (summary
  ``IR (GT patches)``, ...): the fine matching alone, whatever the coarse stage learned. Not the paper's
  protocol; reported beside it.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from types import ModuleType
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from torch.utils.data import DataLoader, Dataset

from ...geometry import apply_transform
from ...metrics import alignment_error, relative_rotation_error, relative_translation_error

__all__ = ["SCENE_IR_THRESHOLD", "SCENE_TOPK", "information_rmse", "scene_evaluate", "scene_summary"]

#: Inlier radius of the IR / FMR per kind (GeoTransformer: 0.1 m on 3DMatch, 1.0 m on KITTI).
SCENE_IR_THRESHOLD = {"3dmatch": 0.1, "kitti": 1.0}
#: Correspondence budgets of IR@n (the paper's KITTI table).
SCENE_TOPK = (250, 500, 1000, 2500, 5000)
FMR_TAU = 0.05
RR_RMSE = 0.2
KITTI_RR = (5.0, 2.0)


def _rotation_to_quaternion(rot: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(w, x, y, z)`` of a rotation matrix, ``w >= 0``."""
    m = rot
    tr = np.trace(m)
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def information_rmse(T_est: np.ndarray, T_gt: np.ndarray, info: np.ndarray) -> float:
    """The 3DMatch benchmark's RMSE of an estimate from the pair's ``gt.info`` information matrix.

    With the error transform ``E = T_gt^{-1} T_est`` and ``xi = (t_E, q_E[1:])`` (translation, then the
    vector part of its unit quaternion), ``RMSE = sqrt(xi^T info xi / info[0, 0])`` (``info[0, 0]`` is the
    number of correspondences the matrix sums over); a pair is registered when it is below 0.2 m.

    Args:
        T_est: :math:`(4, 4)` estimate, source -> reference.
        T_gt: :math:`(4, 4)` ground truth.
        info: :math:`(6, 6)` information matrix (translation first).

    Returns:
        The RMSE in metres (``inf`` for a non-finite estimate or an empty information matrix).
    """
    if not np.isfinite(T_est).all() or info[0, 0] <= 0:
        return math.inf
    err = np.linalg.inv(T_gt) @ T_est
    xi = np.concatenate([err[:3, 3], _rotation_to_quaternion(err[:3, :3])[1:]])
    return math.sqrt(max(float(xi @ info @ xi) / float(info[0, 0]), 0.0))


def scene_summary(kind: str, per_pair: dict[str, list[float]], ir_vs_k: dict[int, float]) -> dict[str, float]:
    """The table's numbers from the per-pair values."""
    t = {k: np.asarray(v, dtype=np.float64) for k, v in per_pair.items()}

    def mean(key: str) -> float:
        return float(t[key].mean()) if len(t[key]) else float("nan")

    def median(key: str) -> float:
        return float(np.median(t[key])) if len(t[key]) else float("nan")

    out = {"num_pairs": float(len(t["rre"])), "FMR": mean("fmr"), "IR": mean("ir"), "num_corr": mean("num_corr"),
           "RR": mean("rr"), "RRE": mean("rre"), "RRE_median": median("rre"), "RTE": mean("rte"),
           "RTE_median": median("rte"), "time_ms": mean("time_ms"),
           "fallback_poses": float(t["fallback_pose"].sum())}  # fmt: skip
    if kind == "3dmatch":
        out["RMSE_median"] = median("rmse")
    if "ir_gtc" in t:
        out.update({"IR_gtc": mean("ir_gtc"), "FMR_gtc": mean("fmr_gtc"), "IR@250_gtc": mean("ir@250_gtc"),
                    "RRE_gtc": mean("rre_gtc")})  # fmt: skip
    for n, v in ir_vs_k.items():
        out[f"IR@{n}"] = v
    return out


def _residuals(ref: Tensor, src: Tensor, gt: Tensor) -> Tensor:
    return (ref.double() - apply_transform(gt.double(), src.double())).norm(dim=-1)


@torch.no_grad()
def scene_evaluate(
    net: nn.Module,
    adapter: ModuleType,
    dataset: Dataset,
    *,
    kind: str = "3dmatch",
    name: str = "model",
    device: torch.device | str | None = None,
    ir_threshold: float | None = None,
    topk_counts: Sequence[int] = SCENE_TOPK,
    picture_indices: Sequence[int] = (0,),
    progress: bool = True,
    num_workers: int = 0,
    estimator: str | None = None,
    selection: str = "S",
    budget_ranking: str | None = None,
    **_: Any,
) -> tuple[dict[str, list[float]], dict[str, float], dict[int, float], list[dict[str, Any]], dict[str, Any]]:
    """Evaluate one model on every pair of ``dataset`` (in order) with the scene-level metrics (module docstring).

    Args:
        net: the patched model.
        adapter: its adapter (``set_ground_truth``, ``estimate``, ``last_correspondences``).
        dataset: pairs (``src``, ``tgt``, ``transform``, optional ``info``), one per forward.
        kind: ``"3dmatch"`` or ``"kitti"``.
        name: label of the method.
        device: default: the model's.
        ir_threshold: inlier radius (default :data:`SCENE_IR_THRESHOLD`).
        topk_counts: the IR@n budgets.
        picture_indices: dataset indices kept for the registration pictures.
        progress: tqdm bar.
        num_workers: loader workers.
        estimator: only ``None`` / ``"default"`` (the model's own pose).
        selection: only ``"S"`` (scene-level correspondences come from the model's fine matching).
        budget_ranking: only ``None`` / ``"S"``.

    Returns:
        ``(per_pair, summary, ir_vs_k, samples, settings)``: what :func:`~.evaluate.evaluate` makes its
        :class:`~.evaluate.EvalResult` of (kind ``kind``) from.

    Raises:
        ValueError: an unknown kind, or an estimator / selection other than the model's own.
    """
    if kind not in SCENE_IR_THRESHOLD:
        raise ValueError(f"scene kind must be one of {sorted(SCENE_IR_THRESHOLD)}, got {kind!r}")
    if estimator not in (None, "default") or selection != "S" or budget_ranking not in (None, "S"):
        raise ValueError("scene-level evaluation uses the model's own pose and correspondences: estimator "
                         "'default', selection 'S'")  # fmt: skip
    from tqdm.auto import tqdm

    thr = float(ir_threshold if ir_threshold is not None else SCENE_IR_THRESHOLD[kind])
    dev = torch.device(device) if device is not None else next(net.parameters()).device
    net.eval()
    adapter.set_ground_truth(net, None)
    loader = DataLoader(dataset, batch_size=1, shuffle=False, num_workers=num_workers, collate_fn=_collate_one)
    keys = ("rre", "rte", "ir", "fmr", "rr", "rmse", "num_corr", "time_ms", "fallback_pose")
    per: dict[str, list[float]] = {k: [] for k in keys}
    ir_k: dict[int, list[float]] = {int(n): [] for n in topk_counts}
    keep = {int(i) for i in picture_indices}
    samples: list[dict[str, Any]] = []
    info_pairs = 0
    oracle = bool(getattr(adapter, "SCENE_ORACLE_COARSE", False))
    if oracle:
        per.update({k: [] for k in ("ir_gtc", "fmr_gtc", "ir@250_gtc", "rre_gtc")})
    warmed = False
    for index, batch in enumerate(tqdm(loader, desc=f"eval {name}", disable=not progress, leave=False)):
        src, tgt = batch["src"].to(dev), batch["tgt"].to(dev)
        gt = batch["transform"].to(dev).double()
        if not warmed:
            adapter.estimate(net, src, tgt)
            warmed = True
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        t0 = time.perf_counter()
        T_est = adapter.estimate(net, src, tgt).double()
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        per["time_ms"].append((time.perf_counter() - t0) * 1000.0)
        ref_c, src_c, scores = adapter.last_correspondences(net)[0]
        res = _residuals(ref_c, src_c, gt[0])
        ir = float((res < thr).double().mean()) if res.numel() else 0.0
        per["ir"].append(ir)
        per["fmr"].append(float(ir >= FMR_TAU))
        per["num_corr"].append(float(res.numel()))
        order = scores.double().argsort(descending=True)
        for n in ir_k:
            top = res[order[:n]]
            ir_k[n].append(float((top < thr).double().mean()) if top.numel() else 0.0)
        rre = float(relative_rotation_error(T_est[:, :3, :3], gt[:, :3, :3])[0])
        rte = float(relative_translation_error(T_est[:, :3, 3], gt[:, :3, 3])[0])
        per["rre"].append(rre)
        per["rte"].append(rte)
        per["fallback_pose"].append(float(bool((T_est[0] == torch.eye(4, dtype=T_est.dtype, device=dev)).all())))
        if kind == "3dmatch":
            if "info" in batch:
                rmse = information_rmse(T_est[0].cpu().numpy(), gt[0].cpu().numpy(), batch["info"][0].numpy())
                info_pairs += 1
            else:
                rmse = float(alignment_error(src.double(), T_est, gt)[0])
            per["rmse"].append(rmse)
            per["rr"].append(float(rmse < RR_RMSE))
        else:
            per["rmse"].append(float(alignment_error(src.double(), T_est, gt)[0]))
            per["rr"].append(float(rre < KITTI_RR[0] and rte < KITTI_RR[1]))
        if oracle:
            adapter.set_ground_truth(net, gt.to(batch["transform"].dtype))
            T_o = adapter.estimate(net, src, tgt, coarse_oracle=True).double()
            adapter.set_ground_truth(net, None)
            ref_o, src_o, scores_o = adapter.last_correspondences(net)[0]
            res_o = _residuals(ref_o, src_o, gt[0])
            ir_o = float((res_o < thr).double().mean()) if res_o.numel() else 0.0
            top_o = res_o[scores_o.double().argsort(descending=True)[:250]]
            per["ir_gtc"].append(ir_o)
            per["fmr_gtc"].append(float(ir_o >= FMR_TAU))
            per["ir@250_gtc"].append(float((top_o < thr).double().mean()) if top_o.numel() else 0.0)
            per["rre_gtc"].append(float(relative_rotation_error(T_o[:, :3, :3], gt[:, :3, :3])[0]))
        if index in keep:
            samples.append({"index": index, "src": batch["src"][0].numpy().astype(np.float32),
                            "tgt": batch["tgt"][0].numpy().astype(np.float32),
                            "T_est": T_est[0].cpu().numpy(), "T_gt": gt[0].cpu().numpy(), "rre": rre, "rte": rte})
    for n, v in ir_k.items():
        per[f"ir@{n}"] = v
    ir_vs_k = {n: float(np.mean(v)) for n, v in ir_k.items() if v}
    summary = scene_summary(kind, per, ir_vs_k)
    settings = {"ir_threshold": thr, "fmr_tau": FMR_TAU, "batch_size": 1, "device": str(dev),
                "topk_counts": list(ir_vs_k), "topk_rule": "the n highest-scoring correspondences (all when fewer)",
                "rr": ({"rmse_m": RR_RMSE, "pairs_with_gt_info": info_pairs} if kind == "3dmatch"
                       else {"rre_deg": KITTI_RR[0], "rte_m": KITTI_RR[1]}),
                "estimator": None, "estimator_label": getattr(adapter, "SCENE_ESTIMATOR_LABEL", "the model's own"),
                "selection": "S", "budget_ranking": "S", "oracle_coarse": oracle}  # fmt: skip
    return per, summary, ir_vs_k, samples, settings


def _collate_one(items: list[dict[str, Any]]) -> dict[str, Any]:
    """Stack the tensors of the items (one pair per batch here); other values become lists."""
    return {k: torch.stack([it[k] for it in items]) if isinstance(items[0][k], Tensor) else [it[k] for it in items]
            for k in items[0]}

