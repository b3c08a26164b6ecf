"""Scene-level metrics as the published 3DMatch / KITTI evaluator computes them (its ``eval.py``), per-pair values in.

Per pair (:func:`correspondence_metrics`, :func:`registration_metrics`):

* IR: the share of the correspondences whose residual ``||ref - T_gt src||`` is below the inlier radius (0.1 m on
  3DMatch, 1.0 m on KITTI); 0 for a pair without correspondences. FMR: IR >= 5 %.
* FMR@n, IR@n, RR@n (n in 250/500/1000/2500/5000): the same with only the ``n`` highest-scoring correspondences
  (all when fewer), as upstream's ``--num_corr n``; RR@n with the pose the estimator gives from them (the model's
  own pose, ``lgr``, does not change with n: upstream's ``lgr`` reads the pose the model saved).
* PIR (a coarse-to-fine model's adapter, ``coarse_precision``): the share of its superpoint correspondences whose
  patches overlap under the GT, as upstream's coarse evaluation.
* RR: 3DMatch ``RMSE < 0.2 m`` with the benchmark's RMSE from the pair's ``gt.info`` (or, without one, the mean
  distance between the source moved by the estimate and by the GT); KITTI ``RRE < 5 deg and RTE < 2 m``.

Over pairs (:func:`scene_summary`), as upstream:

* 3DMatch / 3DLoMatch: RR counts only the non-consecutive fragment pairs (``frag_id1 > frag_id0 + 1``;
  ``counted``); PIR, FMR, IR, RR, RRE, RTE are means per scene, then the mean over the scenes; RRE / RTE (and their
  medians) over the *registered* counted pairs only. KITTI: means over all pairs, RRE / RTE over the registered.
* Extra columns (ours): ``RR_pairs`` (RR per counted pair, not per scene), ``RRE_all`` / ``RTE_all`` (every pair,
  failures included), ``FMR_pairs`` / ``IR_pairs``; in the summary only, ``RR_all`` (every pair, consecutive
  fragments included) and the counts ``rr_pairs_counted`` / ``registered_pairs``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from torch import Tensor

from ...geometry import apply_transform
from ...metrics import alignment_error, relative_rotation_error, relative_translation_error

__all__ = ["FMR_TAU", "KITTI_RR", "RR_RMSE", "SCENE_TOPK", "correspondence_metrics", "counted_pairs",
           "information_rmse", "registration_metrics", "scene_group_index", "scene_summary"]  # fmt: skip

#: Correspondence budgets of FMR@n / IR@n / RR@n (the paper's tables).
SCENE_TOPK = (250, 500, 1000, 2500, 5000)
FMR_TAU = 0.05
RR_RMSE = 0.2
KITTI_RR = (5.0, 2.0)


def residuals(ref: Tensor, src: Tensor, gt: Tensor) -> Tensor:
    """``||ref - T_gt src||`` of :math:`(C, 3)` correspondences under a :math:`(4, 4)` GT, float64 :math:`(C,)`."""
    return (ref.double() - apply_transform(gt.double(), src.double())).norm(dim=-1)


def top_scoring(scores: Tensor, n: int) -> Tensor:
    """Indices of the ``n`` highest scores (all when fewer), best first."""
    return scores.double().argsort(descending=True)[:n]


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


def correspondence_metrics(res: Tensor, scores: Tensor, threshold: float, budgets: Sequence[int]) -> dict[str, float]:
    """IR, FMR, the count and IR@n / FMR@n of one pair.

    Args:
        res: :math:`(C,)` residuals under the GT.
        scores: :math:`(C,)` the correspondences' scores.
        threshold: inlier radius.
        budgets: the n of IR@n.

    Returns:
        ``{"ir", "fmr", "num_corr", "ir@n", "fmr@n", ...}``.
    """

    def ir_of(r: Tensor) -> float:
        return float((r < threshold).double().mean()) if r.numel() else 0.0

    ir = ir_of(res)
    out = {"ir": ir, "fmr": float(ir >= FMR_TAU), "num_corr": float(res.numel())}
    for n in budgets:
        ir_n = ir_of(res[top_scoring(scores, n)])
        out[f"ir@{n}"], out[f"fmr@{n}"] = ir_n, float(ir_n >= FMR_TAU)
    return out


def registration_metrics(kind: str, T_est: Tensor, gt: Tensor, src: Tensor, info: Any = None) -> dict[str, float]:
    """RRE, RTE, RMSE and RR of one estimate.

    Args:
        kind: ``"3dmatch"`` or ``"kitti"``.
        T_est: :math:`(4, 4)` estimate, source -> reference.
        gt: :math:`(4, 4)` ground truth.
        src: :math:`(N, 3)` the source cloud (the mean-distance RMSE).
        info: :math:`(6, 6)` ``gt.info`` matrix of a 3DMatch pair, or None.

    Returns:
        ``{"rre" (deg), "rte", "rmse", "rr"}``.
    """
    T_est, gt = T_est.double()[None], gt.double()[None]
    rre = float(relative_rotation_error(T_est[:, :3, :3], gt[:, :3, :3])[0])
    rte = float(relative_translation_error(T_est[:, :3, 3], gt[:, :3, 3])[0])
    if kind == "3dmatch" and info is not None:
        rmse = information_rmse(T_est[0].cpu().numpy(), gt[0].cpu().numpy(), np.asarray(info))
    else:
        rmse = float(alignment_error(src.double()[None], T_est, gt)[0])
    rr = rmse < RR_RMSE if kind == "3dmatch" else (rre < KITTI_RR[0] and rte < KITTI_RR[1])
    return {"rre": rre, "rte": rte, "rmse": rmse, "rr": float(rr)}


def counted_pairs(kind: str, frag_id0: Any, frag_id1: Any) -> bool:
    """Whether a pair counts for RR: 3DMatch's non-consecutive fragments (``frag_id1 > frag_id0 + 1``); all else."""
    if kind != "3dmatch" or frag_id0 is None or frag_id1 is None:
        return True
    return int(frag_id1) > int(frag_id0) + 1


def _group_mean(values: np.ndarray, groups: np.ndarray, keep: np.ndarray, reduce: Any = np.mean) -> float:
    """``reduce`` per group over the kept entries, then the mean over the groups that have any (NaN: none)."""
    per = [reduce(values[keep & (groups == g)]) for g in np.unique(groups) if (keep & (groups == g)).any()]
    return float(np.mean(per)) if per else float("nan")


def scene_summary(kind: str, per_pair: dict[str, list[float]], budgets: Sequence[int] = SCENE_TOPK) -> dict[str, float]:
    """The table's numbers from the per-pair values (module docstring).

    Args:
        kind: ``"3dmatch"`` or ``"kitti"``.
        per_pair: lists of equal length; ``scene`` (a group index), ``counted`` (0/1), ``ir``, ``fmr``, ``rr``,
            ``rre``, ``rte``, ``rmse``, ``num_corr``, ``time_ms``, ``fallback_pose`` and the ``@n`` keys; the
            ``pir`` and the ``_gtc`` keys when present.
        budgets: the n of the ``@n`` keys.

    Returns:
        The summary (``FMR``, ``IR``, ``RR``, ``RRE``, ``RTE``, ... see the module docstring).
    """
    t = {k: np.asarray(v, dtype=np.float64) for k, v in per_pair.items()}
    n = len(t["rre"])
    groups = t["scene"] if kind == "3dmatch" else np.zeros(n)
    every = np.ones(n, dtype=bool)
    counted = t["counted"].astype(bool)
    registered = counted & (t["rr"] > 0)

    def scene_mean(key: str, keep: np.ndarray = every, reduce: Any = np.mean) -> float:
        return _group_mean(t[key], groups, keep, reduce) if n else float("nan")

    def mean(key: str, keep: np.ndarray = every) -> float:
        return float(t[key][keep].mean()) if keep.any() else float("nan")

    out = {"num_pairs": float(n), "rr_pairs_counted": float(counted.sum()), "registered_pairs": float(registered.sum()),
           "FMR": scene_mean("fmr"), "IR": scene_mean("ir"), "FMR_pairs": mean("fmr"), "IR_pairs": mean("ir"),
           "RR": scene_mean("rr", counted), "RR_pairs": mean("rr", counted),
           "RR_all": mean("rr"),
           "RRE": scene_mean("rre", registered), "RTE": scene_mean("rte", registered),
           "RRE_median": scene_mean("rre", registered, np.median),
           "RTE_median": scene_mean("rte", registered, np.median),
           "RRE_all": mean("rre"), "RTE_all": mean("rte"), "num_corr": mean("num_corr"), "time_ms": mean("time_ms"),
           "fallback_poses": float(t["fallback_pose"].sum())}  # fmt: skip
    if "lookup_ms" in t:
        out["lookup_ms"] = mean("lookup_ms")
    if kind == "3dmatch":
        out["RMSE_median"] = float(np.median(t["rmse"])) if n else float("nan")
    for b in budgets:
        if f"ir@{b}" in t:
            out.update({f"IR@{b}": scene_mean(f"ir@{b}"), f"FMR@{b}": scene_mean(f"fmr@{b}"),
                        f"RR@{b}": scene_mean(f"rr@{b}", counted)})  # fmt: skip
    if "pir" in t:  # upstream's coarse precision, averaged as IR
        out.update({"PIR": scene_mean("pir"), "PIR_pairs": mean("pir")})
    if "ir_gtc" in t:
        out.update({"IR_gtc": mean("ir_gtc"), "FMR_gtc": mean("fmr_gtc"), "IR@250_gtc": mean("ir@250_gtc"),
                    "RRE_gtc": mean("rre_gtc")})  # fmt: skip
    return out


def scene_group_index(labels: list[Any]) -> tuple[list[float], list[str]]:
    """Group indices (order of first appearance) of the pairs' scene labels, and the labels."""
    names: dict[str, int] = {}
    index = [float(names.setdefault(str(x), len(names))) for x in labels]
    return index, list(names)


#: ``table.md``'s columns for the scene kinds: ``(summary key, header, higher is better, format)``.
SCENE_COLUMNS: list[tuple[str, str, bool | None, str]] = [
    ("PIR", "PIR ↑", True, "{:.3f}"),
    ("FMR", "FMR ↑", True, "{:.3f}"),
    ("IR", "IR ↑", True, "{:.3f}"),
    ("IR@250", "IR@250 ↑", True, "{:.3f}"),
    ("RR", "RR ↑", True, "{:.3f}"),
    ("RRE", "RRE (°) ↓", False, "{:.2f}"),
    ("RTE", "RTE (m) ↓", False, "{:.3f}"),
    ("RRE_median", "RRE median (°) ↓", False, "{:.2f}"),
    ("RR_pairs", "RR per pair ↑", True, "{:.3f}"),
    ("RRE_all", "RRE all pairs (°) ↓", False, "{:.2f}"),
    ("RTE_all", "RTE all pairs (m) ↓", False, "{:.3f}"),
    ("num_corr", "correspondences", None, "{:.0f}"),
    ("fallback_poses", "fallback poses", None, "{:.0f}"),
    ("time_ms", "Time/pair (ms) ↓", False, "{:.1f}"),
    ("lookup_ms", "patch look-ups (ms)", None, "{:.1f}"),
    # ours, when the adapter evaluates the fine matching on the GT superpoint pairs as well (scene_eval)
    ("IR_gtc", "IR, GT patches ↑", True, "{:.3f}"),
    ("IR@250_gtc", "IR@250, GT patches ↑", True, "{:.3f}"),
    ("FMR_gtc", "FMR, GT patches ↑", True, "{:.3f}"),
    ("RRE_gtc", "RRE, GT patches (°) ↓", False, "{:.2f}"),
]


def budget_table(results: Sequence[Any], budgets: Sequence[int] = SCENE_TOPK) -> str:
    """FMR@n, IR@n and RR@n per method (the paper's correspondence-budget table), markdown.

    Args:
        results: :class:`~.evaluate.EvalResult` of a scene kind.
        budgets: the n.

    Returns:
        The table ("–" where a result lacks a budget), or "" when none has any.
    """
    shown = [n for n in budgets if any(f"IR@{n}" in r.summary for r in results)]
    if not shown:
        return ""
    cols = [(f"{m}@{n}", f"{m}@{n}") for m in ("FMR", "IR", "RR") for n in shown]
    lines = ["| Method | " + " | ".join(c[1] for c in cols) + " |", "|---|" + "---:|" * len(cols)]
    for r in results:
        cells = [f"{r.summary[k]:.3f}" if np.isfinite(r.summary.get(k, np.nan)) else "–" for k, _ in cols]
        lines.append(f"| {r.name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def budget_section(results: Sequence[Any]) -> str:
    """``table.md``'s correspondence-budget section (:func:`budget_table`; "" for results without budgets)."""
    table = budget_table(results) if results and results[0].kind in ("3dmatch", "kitti") else ""
    return ("\nCorrespondence budgets (the n highest-scoring correspondences; RR@n with the pose the estimator gives "
            "from them, the model's own pose unchanged):\n\n" + table) if table else ""
