"""Pool one-seed ``imatcher compare`` folders into the multi-seed tables, without evaluating anything again.

``imatcher compare --seeds 0 1 --load-dir DIR`` evaluates every seed's models again; when each seed was
evaluated on its own (trainings run in separate processes or on separate machines), this reads their
``results.json`` and prints the tables ``compare --seeds`` writes: mean ± std over seeds and the paired
differences pooled over seeds and pairs (the same two-level bootstrap, :mod:`imatcher_core.experiments.results`).

    python benchmarks/pool_compares.py runs/a/eval-0 runs/a/eval-1 > pooled.md

Every folder must be a one-seed compare of the same arms on the same test pairs (checked: names, kind and
number of pairs).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from imatcher_core.experiments.evaluate.objects import EvalResult
from imatcher_core.experiments.results.tables import seed_paired_table, seed_table


def _nan(values: list) -> list[float]:
    return [float("nan") if v is None else float(v) for v in values]


def load_results(folder: Path) -> tuple[dict, list[EvalResult]]:
    """``(record, its EvalResults)`` of one compare folder's ``results.json``."""
    record = json.loads((folder / "results.json").read_text())
    results = [EvalResult(name=r["name"], kind=r["kind"], per_pair={k: _nan(v) for k, v in r["per_pair"].items()},
                          summary={k: float("nan") if v is None else v for k, v in r["summary"].items()},
                          ir_vs_k={int(k): v for k, v in r.get("ir_vs_num_correspondences", {}).items()},
                          settings=r.get("settings", {}))
               for r in record["results"]]  # fmt: skip
    return record, results


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("folders", type=Path, nargs="+")
    args = p.parse_args()
    loaded = [load_results(f) for f in args.folders]
    first = loaded[0][1]
    for folder, (_, results) in zip(args.folders, loaded):
        same = [(r.name, r.kind, len(r.per_pair["ir"])) for r in results] == [
            (r.name, r.kind, len(r.per_pair["ir"])) for r in first]
        if not same:
            raise SystemExit(f"{folder}: other arms or test pairs than {args.folders[0]}")
    groups = [results for _, results in loaded]
    seeds = [record.get("seed") for record, _ in loaded]
    print(f"Seeds {seeds} ({', '.join(str(f) for f in args.folders)}); mean ± std over seeds:\n")
    print(seed_table(groups, baseline="Sinkhorn"))
    print(f"\nPaired differences on the same test pairs, pooled over seeds and pairs ({len(groups)} seeds):\n")
    print(seed_paired_table(groups, baseline="Sinkhorn"))


if __name__ == "__main__":
    main()
