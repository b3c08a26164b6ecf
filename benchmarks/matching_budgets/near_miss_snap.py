"""Can the near misses be moved onto the right point? Local column re-picks of the IR@n entries (run by hand).

``budget_anatomy.py --misses`` found that on the real TUD-L models the iMatcher's top-n entries that
are not inliers are mostly *near misses*: the column is wrong, but within 2 x the inlier radius r of
where the source point lands. A fix would re-pick, for each top entry ``(i, j)`` of S, a column
among ``j``'s ``k`` nearest target points in 3D (``j`` included), keeping S's ranking of the entries.
This script measures, evaluation only, what such re-picks would give, before any is built (ours):

* ``as is``: IR@n of S's entries (the published ranking);
* ``oracle``: an entry counts when *any* of the k columns is an inlier of its row: the ceiling of
  every re-pick at this k;
* ``S``: the column with the highest final S of row i among the k (differs from ``as is`` only for
  entries that are not their row's best);
* ``S_hat`` (iMatcher only): the highest initial score S_hat = h_hat^T h_hat (before the matchability
  and the dual softmax's column normaliser);
* ``pre-alignment`` (iMatcher only): the column nearest to source point i moved by the matcher's own
  repositioning transform (its weighted Procrustes guided by S_hat; at test time no GT enters it);
* ``soft pose``: the column nearest to source point i moved by the soft Procrustes over all of S
  (:func:`imatcher_core.pose.soft_procrustes`, the ``--estimator native`` pose), for either arm;
* ``row-first``: not a re-pick but another ranking of S's entries: every row's best entry first
  (ordered by S), then every row's second best, and so on, so the budget spreads over rows.

It also gives the share of the top-n entries that are their row's best (``row-best share``): the
rest are a row's second, third, ... entry, and in S those lie next to the row's best column.

Read on ``sweep.py``'s runs (their validation pairs); the test split is not read.

    python benchmarks/matching_budgets/near_miss_snap.py "DCP, real models=runs/sweep16real/dcp" sinkhorn default
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import torch


def _budget_anatomy() -> ModuleType:
    """The sibling ``budget_anatomy.py`` (its entry ranking, model loading and sweep reading)."""
    if "budget_anatomy" not in sys.modules:
        spec = importlib.util.spec_from_file_location("budget_anatomy", Path(__file__).with_name("budget_anatomy.py"))
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        sys.modules["budget_anatomy"] = module
        spec.loader.exec_module(module)
    return sys.modules["budget_anatomy"]


BUDGETS = _budget_anatomy().BUDGETS
RULES = ("as is", "oracle", "S", "S_hat", "pre-alignment", "soft pose", "row-first")


def neighbourhoods(tgt_xyz: torch.Tensor, k: int) -> torch.Tensor:
    """``(N, k)`` indices of each target point's ``k`` nearest target points in 3D, itself first."""
    from imatcher_core.precision import exact_cdist

    d = exact_cdist(tgt_xyz, tgt_xyz)
    d.fill_diagonal_(-1.0)  # itself first, also among duplicates
    return d.topk(min(k, tgt_xyz.shape[0]), dim=1, largest=False).indices


def nearest_in(candidates: torch.Tensor, points: torch.Tensor, tgt_xyz: torch.Tensor) -> torch.Tensor:
    """Per entry, the candidate column (``(E, k)``) whose target point is nearest to ``points`` ``(E, 3)``."""
    d = (tgt_xyz[candidates] - points[:, None, :]).norm(dim=-1)  # (E, k)
    return candidates.gather(1, d.argmin(dim=1, keepdim=True))[:, 0]


def best_in(candidates: torch.Tensor, rows: torch.Tensor, scores: torch.Tensor) -> torch.Tensor:
    """Per entry, the candidate column (``(E, k)``) with the highest ``scores[row, column]`` (``(M, N)``)."""
    s = scores[rows[:, None], candidates]
    return candidates.gather(1, s.argmax(dim=1, keepdim=True))[:, 0]


def first_distinct(rows: torch.Tensor, cols: torch.Tensor, n: int) -> torch.Tensor:
    """Indices of the first ``n`` distinct ``(row, col)`` entries, in their ranked order."""
    key = (rows * (int(cols.max()) + 1) + cols).numpy()
    _, first = np.unique(key, return_index=True)
    return torch.from_numpy(np.sort(first)[:n])


def repicks(log_scores: torch.Tensor, dist: torch.Tensor, threshold: float, n: int, tgt_xyz: torch.Tensor,
            neighbours: torch.Tensor, moved: dict[str, torch.Tensor],
            scores: dict[str, torch.Tensor]) -> dict[str, float]:  # fmt: skip
    """IR@n of one pair's top-``n`` entries of S under each re-pick rule.

    A re-pick can send two entries of one row to the same column; the budget then holds the first
    ``n`` *distinct* entries of S's ranking after the re-pick (ranked entries read until ``n`` are
    distinct), so every rule is scored on ``n`` correspondences, like ``as is``.

    Args:
        log_scores: ``(M, N)`` the final log S (its ranking picks the entries).
        dist: ``(M, N)`` distances from each source point moved by the GT pose to each target point.
        threshold: the inlier radius r.
        n: the budget.
        tgt_xyz: ``(N, 3)``, in the frame ``moved`` uses.
        neighbours: ``(N, k)`` each target point's k nearest target points, itself first (:func:`neighbourhoods`).
        moved: rule name -> ``(M, 3)`` the source points moved by that rule's transform.
        scores: rule name -> ``(M, N)`` the scores that rule maximises.
    """
    ranked_rows, ranked_cols = _budget_anatomy().top_entries(log_scores, 4 * n)  # the IR@n ranking, and more
    cand = neighbours[ranked_cols]  # (E, k)
    inlier = dist < threshold
    top = slice(0, n)

    def ir_of(cols: torch.Tensor) -> float:
        keep = first_distinct(ranked_rows, cols, n)
        return float(inlier[ranked_rows[keep], cols[keep]].double().mean())

    rows, c = ranked_rows[top], cand[top]
    out = {"as is": float(inlier[rows, ranked_cols[top]].double().mean()),
           "oracle": float(inlier[rows[:, None], c].any(dim=1).double().mean())}  # fmt: skip
    for name, s in scores.items():
        out[name] = ir_of(best_in(cand, ranked_rows, s))
    for name, pts in moved.items():
        out[name] = ir_of(nearest_in(cand, pts[ranked_rows], tgt_xyz))
    best = log_scores.argmax(dim=1)  # (M,)
    out["row-best share"] = float((ranked_cols[top] == best[rows]).double().mean())
    out["row-first"] = float(inlier[row_first_entries(log_scores, n)].double().mean())
    return out


def row_first_entries(log_scores: torch.Tensor, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Rows and columns of the first ``n`` entries of one ``(M, N)`` matrix ranked row-first: each row's
    best entry (ordered by score), then each row's second best, and so on."""
    m, cols = log_scores.shape
    order = log_scores.argsort(dim=1, descending=True)  # (M, N): the columns of each row, best first
    depth = -(-n // m)  # how many entries per row the budget can need
    vals = log_scores.gather(1, order[:, :depth])  # (M, depth)
    key = torch.arange(depth).repeat(m, 1).double() * 1e30 - vals.double().clamp(-1e25, 1e25)
    pick = key.T.flatten().argsort()[:n]  # rank within the row first, then the score
    rows = pick % m
    return rows, order[rows, pick // m]


def arm_repicks(model: Path, bundle: Any, threshold: float, k: int) -> dict[int, list[dict[str, float]]]:
    """Per budget, the per-pair :func:`repicks` of one trained arm on ``bundle.test`` (validation pairs)."""
    from imatcher_core.geometry import apply_transform
    from imatcher_core.pose import soft_procrustes

    stats: dict[int, list[dict[str, float]]] = {n: [] for n in BUDGETS}
    for record, dist, _ in _budget_anatomy().arm_records(model, bundle):
        log_s, src, tgt = record.log_scores[0], record.src_xyz[0], record.tgt_xyz[0]
        pose, _ = soft_procrustes(log_s.exp()[None], src[None], tgt[None])  # (1, 4, 4); identity if degenerate
        moved = {"soft pose": apply_transform(pose, src[None])[0]}
        scores = {"S": log_s}
        if record.result is not None:  # the iMatcher's own signals
            scores["S_hat"] = record.result.initial_scores[0]
            moved["pre-alignment"] = apply_transform(record.result.pre_alignment, src[None])[0]
        neighbours = neighbourhoods(tgt, k)  # once per pair, for every budget
        for n in BUDGETS:
            stats[n].append(repicks(log_s, dist, threshold, n, tgt, neighbours, moved, scores))
    return stats


def sweep_repicks(root: Path, changes: list[str], k: int) -> list[dict[str, dict[int, list[dict[str, float]]]]]:
    """Per seed that every change has, per change, :func:`arm_repicks` on the sweep's validation pairs."""
    def stats(model: Path, bundle: Any, threshold: float) -> dict[int, Any]:
        return arm_repicks(model, bundle, threshold, k)

    return _budget_anatomy().sweep_anatomy(root, changes, stats)


def rows(label: str, per_seed: list[dict[str, dict[int, list[dict[str, float]]]]], k: int) -> list[str]:
    """Markdown rows: per change and budget, the seeds' mean IR@n under each rule ('–' where it does not apply),
    and the gain of the best non-oracle rule over ``as is`` with the seeds x pairs bootstrap."""
    ci_cell = _budget_anatomy().ci_cell
    out = []
    for change in per_seed[0]:
        for n in BUDGETS:
            cells = []
            for rule in (*RULES, "row-best share"):
                vals = [np.mean([p[rule] for p in s[change][n]]) for s in per_seed if rule in s[change][n][0]]
                cells.append(f"{np.mean(vals):.3f}" if vals else "–")
            gains = []
            for rule in RULES[2:-1]:
                if rule in per_seed[0][change][n][0]:
                    diffs = [np.array([p[rule] - p["as is"] for p in s[change][n]]) for s in per_seed]
                    gains.append((float(np.mean([d.mean() for d in diffs])), f"{rule}: {ci_cell(diffs)}"))
            best = max(gains)[1] if gains else "–"
            out.append(f"| {label} | {change} | {n} | {k} | {len(per_seed)} | " + " | ".join(cells) + f" | {best} |")
    return out


def arm_diff_rows(label: str, per_seed: list[dict[str, dict[int, list[dict[str, float]]]]]) -> list[str]:
    """Markdown rows: each arm − the first arm (e.g. iMatcher − Sinkhorn) under the same rule, on the same
    pairs, for the rules both arms have; mean [95 % CI] of the seeds x pairs bootstrap."""
    ci_cell = _budget_anatomy().ci_cell
    arms = list(per_seed[0])
    out = []
    for arm in arms[1:]:
        for n in BUDGETS:
            cells = []
            for rule in RULES:
                if rule not in per_seed[0][arm][n][0] or rule not in per_seed[0][arms[0]][n][0]:
                    cells.append("–")
                    continue
                pairs = [zip(s[arm][n], s[arms[0]][n], strict=True) for s in per_seed]
                cells.append(ci_cell([np.array([a[rule] - b[rule] for a, b in p]) for p in pairs]))
            out.append(f"| {label} | {arm} − {arms[0]} | {n} | " + " | ".join(cells) + " |")
    return out


DIFF_HEADER = [
    "| run | arms | n | " + " | ".join(f"IR@n, {r}" for r in RULES) + " |",
    "|---|---|---:|" + "---|" * len(RULES),
]
HEADER = [
    "| run | arm | n | k | seeds | " + " | ".join(f"IR@n, {r}" for r in RULES) + " | row-best share "
    "| best re-pick − as is |",
    "|---|---|---:|---:|---:|" + "---:|" * (len(RULES) + 1) + "---|",
]


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sweep", metavar="LABEL=ROOT", help="a sweep.py adapter folder, e.g. runs/sweep16real/dcp")
    ap.add_argument("changes", nargs="+", help="the sweep's runs to read (sinkhorn, default, ...)")
    ap.add_argument("--k", type=int, nargs="+", default=[4, 8], help="neighbourhood sizes (j included)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    label, _, root = args.sweep.rpartition("=")
    lines, diff_lines = list(HEADER), []
    for k in args.k:
        per_seed = sweep_repicks(Path(root), args.changes, k)
        lines += rows(label, per_seed, k)
        diff_lines += arm_diff_rows(f"{label}, k = {k}", per_seed)
    lines += ["", "IR@n of the top-n entries of the final S (validation pairs, means over pairs then seeds) when each "
              "entry's column is re-picked among its k nearest target points (itself included); oracle: any of the k "
              "is an inlier. Best re-pick: the non-oracle rule with the largest mean gain, mean [95 % CI] of the seeds "
              "x pairs bootstrap; n.s.: the interval spans zero.", "",
              "Between arms, the same rule on the same pairs (each arm − the first; mean [95 % CI], seeds x pairs "
              "bootstrap):", "", *DIFF_HEADER, *diff_lines]  # fmt: skip
    text = "\n".join(lines) + "\n"
    if args.out:
        Path(args.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
