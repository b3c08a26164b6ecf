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

    python benchmarks/issue16/budget_anatomy.py "DCP, real models=runs/real16/dcp" \\
        "RPMNet, real models=runs/real16/rpmnet" --out benchmarks/issue16/budget_anatomy.md
    python benchmarks/issue16/budget_anatomy.py --sweep "DCP, validation=runs/sweep16/dcp" sinkhorn default gt_mutual

``--sweep`` reads ``sweep.py``'s runs instead (their validation pairs), one row per change.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import torch

BUDGETS = (250, 1000)


def crowded_threshold(n: int, num_cols: int) -> int:
    """Entries that make a column crowded among ``n`` entries of a matrix with ``num_cols`` columns."""
    return max(3, math.ceil(3 * n / num_cols))


def anatomy(log_scores: torch.Tensor, inlier: torch.Tensor, n: int) -> dict[str, float]:
    """The statistics of the top-``n`` entries of one ``(M, N)`` score matrix; ``inlier`` is ``(M, N)`` bool."""
    m, cols = log_scores.shape
    idx = log_scores.flatten().topk(min(n, m * cols)).indices
    rows, columns = idx // cols, idx % cols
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
    from imatcher_core.experiments.datasets import resolve_data
    from imatcher_core.experiments.train import data_options_for

    return resolve_data(cfg.data, data_options_for(cfg), seed=cfg.seed, cache_dir=cfg.cache_dir)


def arm_anatomy(model: Path, bundle: Any, threshold: float) -> dict[int, dict[str, float]]:
    """Per budget, the pair-mean statistics of one trained arm (its ``model.pt``) on ``bundle.test``."""
    from imatcher_core.experiments.train import _estimate, collate_pairs, load_adapter, load_trained_model
    from imatcher_core.geometry import apply_transform
    from imatcher_core.precision import exact_cdist

    cpu = torch.device("cpu")
    net, cfg = load_trained_model(model, cpu)
    adapter = load_adapter(cfg.adapter)
    adapter.set_ground_truth(net, None)
    stats: dict[int, list[dict[str, float]]] = {n: [] for n in BUDGETS}
    with torch.no_grad():
        for i in range(len(bundle.test)):
            batch = collate_pairs([bundle.test[i]])
            _estimate(adapter, net, batch, cpu)
            record = adapter.last_match(net)
            gt = record.ground_truth(batch["transform"]).to(record.src_xyz.dtype)
            inlier = exact_cdist(apply_transform(gt, record.src_xyz), record.tgt_xyz)[0] < threshold
            for n in BUDGETS:
                stats[n].append(anatomy(record.log_scores[0], inlier, n))
    return {n: {k: float(np.nanmean([s[k] for s in v])) for k in v[0]} for n, v in stats.items()}


def seed_anatomy(seed_folder: Path) -> dict[str, dict[int, dict[str, float]]]:
    """Per arm and budget, the pair-mean statistics of one seed's compare folder."""
    from imatcher_core.experiments.train import TrainConfig

    rec = json.loads((seed_folder / "results.json").read_text())
    threshold = rec["results"][0]["settings"]["ir_threshold"]
    bundle = _resolve(TrainConfig.from_dict(rec["runs"][0]["config"]))
    if bundle.roots["test"] != rec["data"]["roots"]["test"]:
        raise SystemExit(f"{seed_folder}: the test set resolved to {bundle.roots['test']}, not the folder's")
    return {run["label"]: arm_anatomy(_model_path(run), bundle, threshold) for run in rec["runs"]}


def sweep_anatomy(root: Path, changes: list[str]) -> list[dict[str, dict[int, dict[str, float]]]]:
    """Per seed (those every change has), per change and budget: ``sweep.py``'s runs on their validation pairs."""
    from imatcher_core.experiments.train import TrainConfig

    seeds = sorted(set.intersection(*({p.parent.name for p in (root / c).glob("seed-*/model.pt")} for c in changes)))
    if not seeds:
        raise SystemExit(f"{root}: no seed has a model.pt for every one of {changes}")
    out = []
    for seed in seeds:
        records = {c: json.loads((root / c / seed / "eval.json").read_text()) for c in changes}
        bundle = _resolve(TrainConfig.from_dict(records[changes[0]]["config"]))
        out.append({c: arm_anatomy(root / c / seed / "model.pt", bundle, r["settings"]["ir_threshold"])
                    for c, r in records.items()})  # fmt: skip
    return out


def _rows(label: str, per_seed: list[dict[str, dict[int, dict[str, float]]]]) -> list[str]:
    rows = []
    for arm in per_seed[0]:
        for n in BUDGETS:
            mean = {k: float(np.nanmean([s[arm][n][k] for s in per_seed])) for k in per_seed[0][arm][n]}
            rows.append(f"| {label} | {arm} | {n} | {len(per_seed)} | {mean['ir']:.3f} | {mean['rows']:.1f} | "
                        f"{mean['cols']:.1f} | {mean['max_per_col']:.1f} | {100 * mean['crowded_share']:.0f} % | "
                        f"{mean['ir_crowded']:.3f} | {mean['ir_other']:.3f} |")  # fmt: skip
    return rows


def folder_rows(label: str, folder: Path) -> list[str]:
    """Markdown rows (arm x budget) of a multi-seed compare folder: the means over its seeds."""
    seeds = sorted(folder.glob("seed-*/results.json"))
    if not seeds:
        raise SystemExit(f"{folder} holds no seed-<s>/results.json")
    return _rows(label, [seed_anatomy(p.parent) for p in seeds])


def main(argv: list[str] | None = None) -> None:
    """Print (and optionally write) the table for ``LABEL=FOLDER`` arguments."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="*", metavar="LABEL=FOLDER")
    ap.add_argument("--sweep", nargs="+", default=None, metavar="LABEL=ROOT CHANGE",
                    help="a sweep.py adapter folder (runs/sweep16/dcp) and the changes to read from it")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    lines = ["| run | arm | n | seeds | IR@n | rows covered | columns covered | max entries in one column "
             "| entries in crowded columns | IR, crowded | IR, other |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]  # fmt: skip
    for spec in args.runs:
        label, _, folder = spec.rpartition("=")
        lines += folder_rows(label, Path(folder))
    if args.sweep:
        label, _, root = args.sweep[0].rpartition("=")  # the label may hold "="
        lines += _rows(label, sweep_anatomy(Path(root), args.sweep[1:]))
    lines += ["", "Top-n entries of the final S per pair (the IR@n ranking); means over pairs, then seeds. Crowded "
              "column (ours): at least max(3, ceil(3 n / N)) of the n entries."]  # fmt: skip
    text = "\n".join(lines) + "\n"
    if args.out:
        Path(args.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
