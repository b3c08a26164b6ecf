"""Where the IR@n budget entries of each arm fall: rows and columns covered, "hub" columns (run by hand).

Re-runs the trained arms of multi-seed ``imatcher compare`` folders on their test pairs (evaluation
only, the same pairs and models) and, for the ``n`` highest entries of the final S of each pair (the
IR@n ranking), reports:

* ``IR@n``: the share within the inlier radius (as ``compare``);
* distinct rows and columns the entries cover;
* the largest number of entries in one column (the biggest "hub": a target many sources point at);
* the share of entries in crowded columns and the IR of those entries against the others. A column
  is crowded (ours) when it holds at least ``max(3, ceil(3 n / N))`` of the ``n`` entries: three
  times the mean entries per column.

Numbers are means over pairs, then over seeds. Only the test pairs of the folders are read, the
same ones their tables already report (no choice is made on them).

    python benchmarks/matching_budgets/budget_anatomy.py "DCP, real models=runs/real16/dcp" \\
        "RPMNet, real models=runs/real16/rpmnet" --out benchmarks/matching_budgets/budget_anatomy.md
    python benchmarks/matching_budgets/budget_anatomy.py --sweep "DCP, validation=runs/sweep16/dcp" \\
        sinkhorn default gt_mutual

``--sweep`` reads ``sweep.py``'s runs instead (their validation pairs), one row per change.

``--misses`` prints, instead, what the top-n entries that are not inliers are, per test object (the
items' ``obj_id``), as shares of the n entries (ours; they add up to 1 with IR@n):

* ``unmatchable row``: the entry's source point has no target within the inlier radius at all (GT
  pose), so no column of that row could be an inlier (outside the overlap, or a sparse part of the
  target): a matchability error;
* ``near miss``: the row is matchable, the column is wrong but lies within 2 x the radius of where
  the source point lands: a localisation error;
* ``far miss``: the row is matchable and the column is further away: a wrong match.

It also gives IR@n at twice the radius and the share of all source rows that are matchable (the base
rate of the first share).

    python benchmarks/matching_budgets/budget_anatomy.py --misses "DCP, real models=runs/real16/dcp"
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch

BUDGETS = (250, 1000)


def crowded_threshold(n: int, num_cols: int) -> int:
    """Entries that make a column crowded among ``n`` entries of a matrix with ``num_cols`` columns."""
    return max(3, math.ceil(3 * n / num_cols))


def top_entries(log_scores: torch.Tensor, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Rows and columns of the ``n`` highest entries of one ``(M, N)`` matrix (the IR@n ranking)."""
    cols = log_scores.shape[1]
    idx = log_scores.flatten().topk(min(n, log_scores.numel())).indices
    return idx // cols, idx % cols


def anatomy(log_scores: torch.Tensor, inlier: torch.Tensor, n: int) -> dict[str, float]:
    """The statistics of the top-``n`` entries of one ``(M, N)`` score matrix; ``inlier`` is ``(M, N)`` bool."""
    cols = log_scores.shape[1]
    rows, columns = top_entries(log_scores, n)
    ok = inlier[rows, columns].double()
    per_col = torch.bincount(columns, minlength=cols)
    crowded = per_col[columns] >= crowded_threshold(n, cols)
    nan = float("nan")
    return {
        "ir": float(ok.mean()),
        "rows": float(len(torch.unique(rows))),
        "cols": float(len(torch.unique(columns))),
        "max_per_col": float(per_col.max()),
        "crowded_share": float(crowded.double().mean()),
        "ir_crowded": float(ok[crowded].mean()) if bool(crowded.any()) else nan,
        "ir_other": float(ok[~crowded].mean()) if bool((~crowded).any()) else nan,
    }


def _model_path(run: dict[str, Any]) -> Path:
    source = str(run["source"])
    return Path(source) if source.endswith("model.pt") else Path(run["config"]["out_dir"]) / "model.pt"


def _resolve(cfg: Any) -> Any:
    from imatcher_core.experiments.datasets.resolve import resolve_data
    from imatcher_core.experiments.train.config import data_options_for

    return resolve_data(cfg.data, data_options_for(cfg), seed=cfg.seed, cache_dir=cfg.cache_dir)


def misses(log_scores: torch.Tensor, dist: torch.Tensor, threshold: float, n: int) -> dict[str, float]:
    """What the top-``n`` entries of one ``(M, N)`` score matrix are; ``dist`` is ``(M, N)``, GT-aligned.

    ``dist[i, j]`` is the distance from source point i moved by the GT pose to target point j. The
    shares ``ir``, ``unmatchable``, ``near`` and ``far`` partition the entries (see the module's doc).
    """
    rows, columns = top_entries(log_scores, n)
    d = dist[rows, columns]
    matchable = dist.min(dim=1).values < threshold  # (M,): some target lies within the radius
    ok = d < threshold
    wrong = ~ok & matchable[rows]
    near = wrong & (d < 2 * threshold)
    return {
        "ir": float(ok.double().mean()),
        "unmatchable": float((~matchable[rows]).double().mean()),
        "near": float(near.double().mean()),
        "far": float((wrong & ~near).double().mean()),
        "ir_2x": float((d < 2 * threshold).double().mean()),
        "matchable_rows": float(matchable.double().mean()),
    }


def arm_pairs(model: Path, bundle: Any) -> Iterator[tuple[torch.Tensor, torch.Tensor, int]]:
    """Per test pair of ``bundle``: one arm's final log S ``(M, N)``, the GT-aligned distances ``(M, N)``, obj_id."""
    for record, dist, obj in arm_records(model, bundle):
        yield record.log_scores[0], dist, obj


def arm_records(model: Path, bundle: Any) -> Iterator[tuple[Any, torch.Tensor, int]]:
    """Per test pair of ``bundle``: one arm's main :class:`~imatcher_core.plugin.MatchRecord` (batch of 1),
    the distances ``(M, N)`` from its source points moved by the GT to its target points, and obj_id."""
    from imatcher_core.experiments.train.batches import collate_pairs, estimate_pose
    from imatcher_core.experiments.train.build import load_trained_model
    from imatcher_core.experiments.train.config import load_adapter
    from imatcher_core.geometry import apply_transform
    from imatcher_core.precision import exact_cdist

    cpu = torch.device("cpu")
    net, cfg = load_trained_model(model, cpu)
    adapter = load_adapter(cfg.adapter)
    adapter.set_ground_truth(net, None)
    with torch.no_grad():
        for i in range(len(bundle.test)):
            batch = collate_pairs([bundle.test[i]])
            estimate_pose(adapter, net, batch, cpu)
            record = adapter.last_match(net)
            gt = record.ground_truth(batch["transform"]).to(record.src_xyz.dtype)
            dist = exact_cdist(apply_transform(gt, record.src_xyz), record.tgt_xyz)[0]
            obj = int(batch["obj_id"][0]) if "obj_id" in batch else 0
            yield record, dist, obj


def _means(stats: list[dict[str, float]]) -> dict[str, float]:
    """Key-wise means of a list of statistics (over pairs, or over seeds); NaN entries are left out."""
    return {k: float(np.nanmean([s[k] for s in stats])) for k in stats[0]}


def arm_anatomy(model: Path, bundle: Any, threshold: float) -> dict[int, dict[str, float]]:
    """Per budget, the pair-mean statistics of one trained arm (its ``model.pt``) on ``bundle.test``."""
    stats: dict[int, list[dict[str, float]]] = {n: [] for n in BUDGETS}
    for log_scores, dist, _ in arm_pairs(model, bundle):
        for n in BUDGETS:
            stats[n].append(anatomy(log_scores, dist < threshold, n))
    return {n: _means(v) for n, v in stats.items()}


def arm_misses(model: Path, bundle: Any, threshold: float) -> dict[int, dict[int, list[dict[str, float]]]]:
    """Per test object and budget, the per-pair :func:`misses` of one trained arm on ``bundle.test`` (in order)."""
    stats: dict[int, dict[int, list[dict[str, float]]]] = {}
    for log_scores, dist, obj in arm_pairs(model, bundle):
        per_obj = stats.setdefault(obj, {n: [] for n in BUDGETS})
        for n in BUDGETS:
            per_obj[n].append(misses(log_scores, dist, threshold, n))
    return dict(sorted(stats.items()))


ArmStats = Callable[[Path, Any, float], dict[int, Any]]


def seed_anatomy(seed_folder: Path, arm_stats: ArmStats = arm_anatomy) -> dict[str, dict[int, Any]]:
    """Per arm, ``arm_stats`` (:func:`arm_anatomy` or :func:`arm_misses`) of one seed's compare folder."""
    from imatcher_core.experiments.train.config import TrainConfig

    rec = json.loads((seed_folder / "results.json").read_text())
    threshold = rec["results"][0]["settings"]["ir_threshold"]
    bundle = _resolve(TrainConfig.from_dict(rec["runs"][0]["config"]))
    if bundle.roots["test"] != rec["data"]["roots"]["test"]:
        raise SystemExit(f"{seed_folder}: the test set resolved to {bundle.roots['test']}, not the folder's")
    return {run["label"]: arm_stats(_model_path(run), bundle, threshold) for run in rec["runs"]}


def sweep_anatomy(root: Path, changes: list[str], arm_stats: ArmStats = arm_anatomy) -> list[dict[str, Any]]:
    """Per seed (those every change has), per change: ``sweep.py``'s runs on their validation pairs."""
    from imatcher_core.experiments.train.config import TrainConfig

    seeds = sorted(set.intersection(*({p.parent.name for p in (root / c).glob("seed-*/model.pt")} for c in changes)))
    if not seeds:
        raise SystemExit(f"{root}: no seed has a model.pt for every one of {changes}")
    out = []
    for seed in seeds:
        records = {c: json.loads((root / c / seed / "eval.json").read_text()) for c in changes}
        bundle = _resolve(TrainConfig.from_dict(records[changes[0]]["config"]))
        out.append({c: arm_stats(root / c / seed / "model.pt", bundle, r["settings"]["ir_threshold"])
                    for c, r in records.items()})  # fmt: skip
    return out


def _rows(label: str, per_seed: list[dict[str, dict[int, dict[str, float]]]]) -> list[str]:
    rows = []
    for arm in per_seed[0]:
        for n in BUDGETS:
            mean = _means([s[arm][n] for s in per_seed])
            rows.append(f"| {label} | {arm} | {n} | {len(per_seed)} | {mean['ir']:.3f} | {mean['rows']:.1f} | "
                        f"{mean['cols']:.1f} | {mean['max_per_col']:.1f} | {100 * mean['crowded_share']:.0f} % | "
                        f"{mean['ir_crowded']:.3f} | {mean['ir_other']:.3f} |")  # fmt: skip
    return rows


MISS_KEYS = ("ir", "unmatchable", "near", "far", "ir_2x")


def _miss_rows(label: str, per_seed: list[dict[str, dict[int, dict[int, list[dict[str, float]]]]]]) -> list[str]:
    rows = []
    for obj in per_seed[0][next(iter(per_seed[0]))]:
        for n in BUDGETS:
            for arm in per_seed[0]:
                m = _means([_means(s[arm][obj][n]) for s in per_seed])
                rows.append(f"| {label} | {obj} | {n} | {arm} | {len(per_seed)} | {m['ir']:.3f} | "
                            f"{m['unmatchable']:.3f} | {m['near']:.3f} | {m['far']:.3f} | {m['ir_2x']:.3f} | "
                            f"{m['matchable_rows']:.3f} |")  # fmt: skip
    return rows


def ci_cell(diffs: list[np.ndarray]) -> str:
    """``mean [lo, hi]`` of per-seed paired differences (the seeds x pairs bootstrap), `` n.s.`` when it spans 0."""
    from imatcher_core.experiments.results.stats import seed_pair_bootstrap, verdict

    r = seed_pair_bootstrap(diffs)
    ns = " n.s." if verdict(r["lo"], r["hi"], None) == "not significant" else ""
    return f"{r['mean']:+.3f} [{r['lo']:+.3f}, {r['hi']:+.3f}]{ns}"


def _miss_diff_rows(label: str, per_seed: list[dict[str, dict[int, dict[int, list[dict[str, float]]]]]]) -> list[str]:
    """Each arm − the first arm (compare: iMatcher − Sinkhorn) per object and budget, on the same pairs."""
    arms = list(per_seed[0])
    base, rows = arms[0], []
    for obj in per_seed[0][base]:
        for n in BUDGETS:
            for arm in arms[1:]:
                cells = [f"{label}, obj_id {obj}", str(n), f"{arm} − {base}",
                         str(sum(len(s[arm][obj][n]) for s in per_seed))]  # fmt: skip
                for key in MISS_KEYS:
                    cells.append(ci_cell([np.array([a[key] - b[key] for a, b in
                                                    zip(s[arm][obj][n], s[base][obj][n], strict=True)])
                                          for s in per_seed]))  # fmt: skip
                rows.append("| " + " | ".join(cells) + " |")
    return rows


ANATOMY_HEADER = [
    "| run | arm | n | seeds | IR@n | rows covered | columns covered | max entries in one column "
    "| entries in crowded columns | IR, crowded | IR, other |",
    "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
]  # fmt: skip
MISS_DIFF_HEADER = [
    "| run, object | n | arms | pairs (all seeds) | IR@n | unmatchable row | near miss | far miss | IR@n at 2 r |",
    "|---|---:|---|---:|---|---|---|---|---|",
]  # fmt: skip
MISSES_HEADER = [
    "| run | obj_id | n | arm | seeds | IR@n | unmatchable row | near miss (< 2 r) | far miss | IR@n at 2 r "
    "| matchable source rows |",
    "|---|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|",
]  # fmt: skip


def table_rows(label: str, per_seed: Callable[[ArmStats], list[dict[str, Any]]],
               misses_table: bool = False) -> tuple[list[str], list[str]]:  # fmt: skip
    """Markdown rows of one run (``per_seed(arm_stats)``: one dict of arms per seed): the seed means
    (arm x budget, or object x budget x arm), and with ``misses_table`` the paired differences of
    :func:`_miss_diff_rows` (else none)."""
    if misses_table:
        stats = per_seed(arm_misses)
        return _miss_rows(label, stats), _miss_diff_rows(label, stats)
    return _rows(label, per_seed(arm_anatomy)), []


def folder_rows(label: str, folder: Path, misses_table: bool = False) -> tuple[list[str], list[str]]:
    """:func:`table_rows` of a multi-seed compare folder (its ``seed-<s>/`` folders)."""
    seeds = sorted(folder.glob("seed-*/results.json"))
    if not seeds:
        raise SystemExit(f"{folder} holds no seed-<s>/results.json")
    return table_rows(label, lambda arm_stats: [seed_anatomy(p.parent, arm_stats) for p in seeds], misses_table)


def main(argv: list[str] | None = None) -> None:
    """Print (and optionally write) the table for ``LABEL=FOLDER`` arguments."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="*", metavar="LABEL=FOLDER")
    ap.add_argument("--sweep", nargs="+", default=None, metavar="LABEL=ROOT CHANGE",
                    help="a sweep.py adapter folder (runs/sweep16/dcp) and the changes to read from it")
    ap.add_argument("--misses", action="store_true", help="what the non-inlier entries are, per object")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    lines = list(MISSES_HEADER if args.misses else ANATOMY_HEADER)
    diff_lines: list[str] = []
    for spec in args.runs:
        label, _, folder = spec.rpartition("=")
        rows, diffs = folder_rows(label, Path(folder), args.misses)
        lines += rows
        diff_lines += diffs
    if args.sweep:
        label, _, root = args.sweep[0].rpartition("=")  # the label may hold "="
        rows, diffs = table_rows(label, lambda arm_stats: sweep_anatomy(Path(root), args.sweep[1:], arm_stats),
                                 args.misses)  # fmt: skip
        lines += rows
        diff_lines += diffs
    if args.misses:
        lines += ["", "Shares of the top-n entries of the final S per pair (the IR@n ranking), means over an object's "
                  "pairs, then seeds; r: the inlier radius. IR@n + unmatchable + near + far = 1.", "",
                  *MISS_DIFF_HEADER, *diff_lines, "",
                  "Paired differences on the same pairs (compare: iMatcher − Sinkhorn; --sweep: each change − the "
                  "first), mean [95 % CI] of the seeds x pairs bootstrap; n.s.: the interval spans zero."]  # fmt: skip
    else:
        lines += ["", "Top-n entries of the final S per pair (the IR@n ranking); means over pairs, then seeds. "
                  "Crowded column (ours): at least max(3, ceil(3 n / N)) of the n entries."]  # fmt: skip
    text = "\n".join(lines) + "\n"
    if args.out:
        Path(args.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
