"""What a compare writes besides its tables: ``results.json``'s record and ``table.md``'s header and notes.

One builder, :func:`results_record`, makes ``results.json`` for one seed and for several: the fields every
compare has (adapter, model, data, size, seed(s), estimators, selection, backbone fingerprints, tables,
wall time, environment) and the layout's own part (one seed: its runs, results, paired statistics and
breakdown; several: each seed's record and the pooled statistics).
"""

from __future__ import annotations

import platform
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from ..evaluate.breakdown import breakdown_markdown
from ..evaluate.objects import EvalResult
from ..train.config import TrainConfig
from .thresholds import threshold_note

__all__ = [
    "CompareResult",
    "breakdown_section",
    "environment",
    "estimators_record",
    "model_description",
    "results_record",
    "selection_record",
    "table_header",
]


@dataclass
class CompareResult:
    """What :func:`~.command.compare` wrote: its folder, the markdown table and every variant's evaluation."""

    out_dir: Path
    table: str  # markdown (several seeds: mean ± std over seeds)
    results: list[EvalResult]  # several seeds: every seed's, seed after seed
    record: dict[str, Any]  # what results.json holds
    wall_time_s: float
    per_seed: dict[int, CompareResult] = field(default_factory=dict)  # several seeds: each seed's own result


def results_record(
    base: TrainConfig,
    adapter: Any,
    *,
    model: str | None,
    data: dict[str, Any],
    size: str | None,
    ablation: bool,
    seeds: list[int],
    selection: dict[str, Any],
    estimators: dict[str, Any],
    identical_backbone: bool,
    fingerprints: dict[str, Any],
    layout: dict[str, Any],
    table: str,
    paired_markdown: str,
    wall: float,
) -> dict[str, Any]:
    """The record ``results.json`` holds, for one seed (``seed``) or several (``seeds``, ``seed_dirs``).

    Args:
        base: the compare's shared configuration (its adapter, init checkpoint, estimator option).
        adapter: the adapter's module.
        model: what model the arms are (:func:`model_description`; None: not described).
        data: the data record (spec, kind, roots, pair counts, split, options).
        size: the size preset's name (None: the paper's preset).
        ablation: whether the ablation rows ran.
        seeds: the training seeds; one seed writes ``seed``, several ``seeds`` and ``seed_dirs``.
        selection: :func:`selection_record`'s.
        estimators: :func:`estimators_record`'s.
        identical_backbone: whether every arm started from the same backbone weights (per seed).
        fingerprints: the backbone fingerprints (one seed: per arm; several: per seed, then per arm).
        layout: the layout's own fields: one seed ``runs``, ``results``, ``paired``, ``breakdown``;
            several ``per_seed`` and ``pooled``.
        table: the metrics' markdown table.
        paired_markdown: the paired differences' markdown table.
        wall: the compare's wall time in seconds.
    """
    seed_fields: dict[str, Any] = (
        {"seed": seeds[0]} if len(seeds) == 1 else {"seeds": seeds, "seed_dirs": {str(s): f"seed-{s}" for s in seeds}}
    )
    return {
        "adapter": base.adapter,
        "model": model,
        "init_checkpoint": base.init_checkpoint,
        "data": data,
        "size": size,
        "quick": size == "quick",
        "ablation": ablation,
        **seed_fields,
        "estimator_option": base.estimator,
        "selection": selection,
        "estimators": estimators,
        "identical_initial_backbone": identical_backbone,
        "backbone_fingerprints": fingerprints,
        **layout,
        "table_markdown": table,
        "paired_markdown": paired_markdown,
        "wall_time_s": round(wall, 2),
        "environment": environment(),
    }


def selection_record(selection: str, budget_ranking: str | None, results: list[EvalResult]) -> dict[str, Any]:
    """``results.json``'s ``selection``: the options and what each result used."""
    return {"selection_option": selection, "budget_ranking_option": budget_ranking,
            **{r.name: {"selection": r.settings["selection"], "budget_ranking": r.settings["budget_ranking"]}
               for r in results}}  # fmt: skip


def estimators_record(results: list[EvalResult]) -> dict[str, dict[str, Any]]:
    """``results.json``'s ``estimators``: each result's pose estimator and its label."""
    return {r.name: {"estimator": r.settings["estimator"], "label": r.settings["estimator_label"]} for r in results}


def environment() -> dict[str, Any]:
    """The software and machine a compare ran on (torch, Python, machine, threads, CUDA)."""
    return {"torch": torch.__version__, "python": platform.python_version(), "machine": platform.machine(),
            "threads": torch.get_num_threads(), "cuda": torch.cuda.is_available()}  # fmt: skip


def table_header(base: TrainConfig, adapter: Any, data: dict[str, Any], results: list[EvalResult],
                 runs: list[dict[str, Any]], size: str | None, seeds: list[int], wall: float) -> str:  # fmt: skip
    """The line above ``table.md``'s tables: data, size preset, seed(s), epochs, radius, estimators, wall time."""
    split = "validation (carved from the training data)" if data["eval_split"] == "val" else "test"
    seed_text = f"seed {seeds[0]}" if len(seeds) == 1 else f"{len(seeds)} seeds ({', '.join(map(str, seeds))})"
    model = model_description(base, adapter)
    return (
        f"**{base.adapter.upper()}: Sinkhorn vs iMatcher** — "
        f"{f'model: {model}, ' if model else ''}"
        f"{f'initialised from `{base.init_checkpoint}`, ' if base.init_checkpoint else ''}"
        f"data `{data['spec']}` "
        f"({data['train_pairs']} train / {data['test_pairs']} {split} pairs), "
        f"{f'size preset `{size}`' if size else 'paper preset (no --size)'}, {seed_text}, "
        f"epochs {(runs[0]['trained_config'] or runs[0]['config'])['epochs'] or adapter.PRESETS[base.preset].epochs}, "
        f"IR radius {results[0].settings['ir_threshold']}, "
        f"pose estimators ({'--estimator ' + base.estimator}): "
        + "; ".join(f"{r.name}: {r.settings['estimator_label']}" for r in results) + ", "
        f"{_selection_note(results)}{threshold_note(runs)}"
        f"wall time {wall / 60:.1f} min"
        f"{' (evaluation only: trainings reused)' if all(r['source'] != 'trained' for r in runs) else ''}.\n\n"
    )


def model_description(cfg: TrainConfig, adapter: Any) -> str | None:
    """What model the arms are (the adapter's optional ``describe_model(preset, model_overrides)``), or None."""
    describe = getattr(adapter, "describe_model", None)
    return None if describe is None else describe(cfg.preset, dict(cfg.model_overrides))


def _selection_note(results: list[EvalResult]) -> str:
    """``table.md``'s note on a non-default selection / budget ranking ("" when every run used S)."""
    odd = [r for r in results if (r.settings["selection"], r.settings["budget_ranking"]) != ("S", "S")]
    return "".join(f"{r.name}: selection {r.settings['selection']}, IR@n ranking {r.settings['budget_ranking']}, "
                   for r in odd)  # fmt: skip


def breakdown_section(record: dict[str, Any] | None, seeds: int) -> str:
    """``table.md``'s per-object (TUD-L) / per-category (MVP-RG) section of a ``breakdown_record``."""
    if record is None:
        return ""
    pooled = f", pooled over {seeds} seeds" if seeds > 1 else ""
    return (f"\nPer {record['label']} (Sinkhorn → arm, paired difference [95 % CI]{pooled}; `n.s.`: the interval "
            f"spans zero):\n\n" + breakdown_markdown(record))  # fmt: skip
