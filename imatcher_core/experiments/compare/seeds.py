"""Several seeds: where each seed loads from, and the pooled ``table.md``, ``results.json`` and ``plots/``.

Each seed's A/B is :func:`~.arms.compare_seed`'s, in ``<out>/seed-<s>/``; :func:`pool_seeds` gives the
mean ± std over seeds and the paired differences pooled over seeds and pairs (:mod:`..results.stats`).
"""

from __future__ import annotations

import json
from pathlib import Path

from ..evaluate.breakdown import breakdown_record
from ..io.atomic import atomic_write_json, atomic_write_text
from ..results.plots import plot_cumulative_errors, plot_ir_vs_correspondences
from ..results.stats import PAIRED, seed_paired_stats, seed_summary
from ..results.tables import seed_paired_table, seed_table
from ..train.config import TrainConfig, load_adapter
from .record import CompareResult, breakdown_section, results_record, table_header

__all__ = ["pool_seeds", "seed_load_dir"]


def seed_load_dir(load_dir: str | Path | None, seed: int) -> Path | None:
    """Where seed ``seed`` loads from.

    ``<load_dir>/seed-<seed>``, or ``load_dir`` itself when it is a single-seed compare folder run with that seed.
    """
    if load_dir is None:
        return None
    root = Path(load_dir)
    if not (root / f"seed-{seed}").is_dir() and (root / "train").is_dir() and (root / "results.json").exists():
        try:
            if json.loads((root / "results.json").read_text()).get("seed") == seed:
                return root
        except (OSError, ValueError):
            pass
    return root / f"seed-{seed}"


def pool_seeds(base: TrainConfig, per_seed: dict[int, CompareResult], out: Path, ablation: bool,
               size: str | None, wall: float, plots: bool) -> CompareResult:  # fmt: skip
    """The multi-seed ``table.md``, ``results.json`` and ``plots/`` from each seed's result."""
    seeds = list(per_seed)
    groups = [per_seed[s].results for s in seeds]
    first = per_seed[seeds[0]]
    runs = [run for s in seeds for run in per_seed[s].record["runs"]]
    kind = first.results[0].kind
    table = seed_table(groups, baseline="Sinkhorn")
    paired = seed_paired_table(groups, baseline="Sinkhorn")
    breakdown = breakdown_record(groups, baseline="Sinkhorn")
    adapter = load_adapter(base.adapter)
    header = table_header(base, adapter, first.record["data"], first.results, runs, size, seeds, wall)
    atomic_write_text(
        out / "table.md",
        header + f"Mean ± std over {len(seeds)} seeds (each seed's tables: `seed-<s>/table.md`):\n\n" + table
        + f"\nPaired differences on the same test pairs, pooled over seeds and pairs ({len(seeds)} seeds):\n\n"
        + paired + breakdown_section(breakdown, len(seeds))
    )  # fmt: skip
    if plots:
        plot_ir_vs_correspondences(groups, out / "plots" / "ir_vs_correspondences.png")
        plot_cumulative_errors(groups, out / "plots" / "cumulative_errors.png")
    names = [r.name for r in first.results]
    layout = {
        "per_seed": {str(s): per_seed[s].record for s in seeds},
        "pooled": {
            "summary": seed_summary(groups),
            "paired": {name: {key: seed_paired_stats([g[0] for g in groups], [g[i] for g in groups], key, higher)
                              for key, _, higher in PAIRED[kind] if key in first.results[0].per_pair}
                       for i, name in enumerate(names) if i > 0},
            "bootstrap": "two-level: seeds with replacement, then pairs within each drawn seed; 2000 replicates",
            "breakdown": breakdown,
        },
    }  # fmt: skip
    record = results_record(
        base, adapter, model=first.record.get("model"), data=first.record["data"], size=size, ablation=ablation,
        seeds=seeds,
        selection=first.record["selection"], estimators=first.record["estimators"],
        identical_backbone=all(per_seed[s].record["identical_initial_backbone"] for s in seeds),
        fingerprints={str(s): per_seed[s].record["backbone_fingerprints"] for s in seeds},
        layout=layout, table=table, paired_markdown=paired, wall=wall,
    )  # fmt: skip
    atomic_write_json(out / "results.json", record)
    results = [r for g in groups for r in g]
    return CompareResult(out, table, results, record, wall, per_seed=dict(per_seed))
