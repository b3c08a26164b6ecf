"""``imatcher compare``: the A/B runner, Sinkhorn vs iMatcher inside the same model.

Both variants share everything but the matcher: the seed, the backbone's initial weights (built
under the same seed before the matcher is patched in; their fingerprints are checked and
reported), the training data and its order (same datasets object, same seeded per-epoch
permutation), the optimiser recipe and the test pairs. Each variant is trained (or loaded from a
previous run's ``model.pt``; an interrupted run resumes) and evaluated with
:func:`imatcher_core.experiments.evaluate.evaluate`.

Without ``--data`` the built-in synthetic TUD-L-style set is used (generated once into the cache).
``--size quick`` (alias ``--quick``) shrinks clouds, set and epochs to finish in minutes on 2 CPU
cores, ``--size cpu`` is a larger CPU run (<= 15 min per arm on 2 cores, the paper's d), see
:func:`imatcher_core.experiments.config.size_presets` (each adapter's ``SIZES``); without one the paper's
preset is used (for GPUs).
``--ablation`` runs the paper's ablation rows (a)-(e) of the iMatcher next to the Sinkhorn.

Several seeds (``--seeds 0 1 2``): every arm is trained and evaluated once per seed, each seed's
arms from the same backbone weights (checked per seed); ``seed-<s>/`` holds that seed's complete
single-seed outputs (the layout below), so ``--load-dir`` and resuming work per seed (a
single-seed folder also serves as ``--load-dir`` for the seed it was run with). The top-level
``table.md`` gives mean ± std over seeds of every metric and the paired differences (each
iMatcher arm minus Sinkhorn, per test pair) with 95 % intervals from a bootstrap over seeds and
pairs (:func:`~.report.seed_pair_bootstrap`) and the number of seeds favouring each arm;
``results.json`` keeps every seed's record (every per-pair value) and the pooled statistics;
``plots/`` shows the spread over seeds. One seed (``--seed N`` or ``--seeds N``) keeps the
single-seed layout.

Pose estimators (``--estimator``, both arms): ``default`` evaluates the iMatcher with the paper's
mutual top-1 selection + weighted Procrustes (score weights, ours) and the Sinkhorn arm with the
adapter's choice (ours; the paper gives no pose rule for the Sinkhorn arms): RPMNet and LoGDesc their
own estimator, DCP mutual top-1 as for its iMatcher arm; ``mutual_top1`` or ``native``
puts both arms under one estimator for an A/B of the matcher alone. ``table.md`` (its header and
"Pose from" column) and ``results.json`` (``estimators``, each run's ``estimator``) say which ran.

Evaluation selection (``--selection``, ``--budget-ranking``; ours): what the mutual top-1 pairs and
the IR@n ranking use, the final S (``S``, the paper's, default), the iMatcher's tau-free dual softmax
(``dual_softmax``; the Sinkhorn arm keeps its S), or S after one row-then-column normalisation
(``balanced``; both arms, so the A/B stays like for like); see :mod:`.evaluate`. ``results.json``
records them (``selection``, each result's ``settings``).

Per object: when the test pairs carry several object ids (TUD-L ``obj_id``; MVP-RG ``cat_label``),
``table.md`` ends with the A/B split by object (both arms' means and the paired difference with its
interval, per object; :mod:`.breakdown`) and ``results.json`` keeps it (``breakdown``, and every
result's per-pair ``labels``).

Outputs (``--out``, default ``runs/compare-<adapter>-<time>/``): ``table.md``, ``results.json``
(every number, per-pair values and the exact configuration of each variant), ``plots/`` (IR vs.
number of correspondences, cumulative error curves, one registration picture per method) and
``train/<variant>/`` (each training run's logs and checkpoints). Every file is written atomically
(:mod:`.atomic`; a full disk leaves the previous file intact and the error names the file).

One compare writes a folder at a time (:func:`~.folders.folder_lock`; a multi-seed compare holds the
top folder and each ``seed-<s>/`` in turn). A folder holding a finished ``table.md`` / ``results.json``
is not tabulated again unless ``--overwrite`` (or ``--load-dir`` is that same folder: re-tabulating
its trainings); the old tables and plots are then moved to ``previous-<time>/``, and finished
trainings are reused. A single-seed compare never writes into a multi-seed folder.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import torch

from ..plugin.layer import SELECTIONS
from .argtypes import MAX_SEED, float_in, int_at_least, seed_value
from .atomic import atomic_write_json, atomic_write_text
from .breakdown import breakdown_markdown, breakdown_record
from .build import build_patched_model, complete_from_data
from .checkpoint import CheckpointError, load_checkpoint, remove_stale_temporaries
from .config import (
    MODEL_DEFINING,
    TrainConfig,
    config_differences,
    data_options_for,
    data_spec_for,
    load_adapter,
    size_presets,
)
from .datasets import resolve_data
from .evaluate import EvalResult, evaluate
from .folders import OutputExistsError, folder_lock, move_aside
from .loop import train
from .report import (
    PAIRED,
    markdown_table,
    paired_stats,
    paired_table,
    plot_cumulative_errors,
    plot_ir_vs_correspondences,
    plot_registration,
    seed_paired_stats,
    seed_paired_table,
    seed_summary,
    seed_table,
)
from .scene_eval import SCENE_IR_THRESHOLD
from .scene_metrics import budget_section as _budgets
from .thresholds import SceneRunOptions, add_scene_arguments, arm_threshold, scene_run_options, threshold_note
from .train_args import add_data_arguments, add_model_arguments, config_from_args, size_of

__all__ = ["CompareResult", "add_arguments", "compare", "run", "variants"]


@dataclass
class CompareResult:
    """What :func:`compare` wrote: its folder, the markdown table and every variant's evaluation."""

    out_dir: Path
    table: str  # markdown (several seeds: mean ± std over seeds)
    results: list[EvalResult]  # several seeds: every seed's, seed after seed
    record: dict[str, Any]  # what results.json holds
    wall_time_s: float
    per_seed: dict[int, CompareResult] = field(default_factory=dict)  # several seeds: each seed's own result


def variants(base: TrainConfig, ablation: bool = False) -> list[tuple[str, str, TrainConfig]]:
    """``(label, folder name, config)`` of each side: Sinkhorn first (the baseline)."""
    out = [("Sinkhorn", "sinkhorn", replace(base, matcher="sinkhorn", ablation=None))]
    if ablation:
        for row in "abcde":
            out.append((f"iMatcher ({row})", f"imatcher-{row}", replace(base, matcher="imatcher", ablation=row)))
    else:
        out.append(("iMatcher", "imatcher", replace(base, matcher="imatcher", ablation=None)))
    return out


def _picture_indices(n: int, count: int = 3) -> list[int]:
    return sorted({round(i * (n - 1) / max(count - 1, 1)) for i in range(min(count, n))})


def _load_model(path: Path, cfg: TrainConfig, device: torch.device) -> tuple[torch.nn.Module, str | None]:
    """The model of ``path`` (a ``model.pt`` of a compare's ``train/<variant>/``) for the variant ``cfg``.

    Returns:
        ``(model, the backbone fingerprint written with it)`` (None for a file that has none).

    Raises:
        ValueError: the file was trained for another network than ``cfg`` names (another adapter,
            matcher, width, k, seed, ...): the message names the file and every differing option.
        CheckpointError: the weights do not fit the network ``cfg`` builds.
    """
    ckpt = load_checkpoint(path, map_location=device)
    saved = ckpt.get("config")
    if not isinstance(saved, dict):
        raise ValueError(f"--load-dir: {path} has no training configuration (not written by imatcher train)")
    differs = config_differences(saved, cfg.to_dict(), MODEL_DEFINING)
    if differs:
        raise ValueError(f"--load-dir: {path} is another model than this compare's {cfg.matcher} arm "
                         f"({'; '.join(differs)}); rerun with the options it was trained with, or without --load-dir")
    others = config_differences(saved, cfg.to_dict())
    if others:
        warnings.warn(f"--load-dir: {path} was trained with other settings ({'; '.join(others[:6])}); its "
                      f"numbers are reported under this run's", stacklevel=2)
    net, _ = build_patched_model(cfg)
    try:
        net.load_state_dict(ckpt["model"])
    except (RuntimeError, ValueError) as err:
        first = str(err).strip().splitlines()[0][:300]
        raise CheckpointError(f"--load-dir: the weights of {path} do not fit the {cfg.adapter} model of this "
                              f"compare ({first})") from None
    fingerprint = ckpt.get("backbone_fingerprint")
    return net.to(device), fingerprint if isinstance(fingerprint, str) else None


def _check_load_dir(load_dir: str | Path | None, seeds: list[int]) -> None:
    """A ``--load-dir`` must be a compare folder: ``train/<variant>/model.pt`` (one seed) or ``seed-<s>/``."""
    if load_dir is None:
        return
    root = Path(load_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"--load-dir {root}: no such folder")
    if not (root / "train").is_dir() and not any((root / f"seed-{s}").is_dir() for s in seeds):
        plain = (root / "model.pt").exists()
        hint = " (a train folder: pass its compare folder, the one holding train/)" if plain else ""
        raise ValueError(f"--load-dir {root}: not a compare folder, it has neither train/ nor seed-<s>/ for seeds "
                         f"{seeds}{hint}")


def _check_size(size: str | None, quick: bool) -> str | None:
    if size is not None and size not in size_presets():
        raise ValueError(f"size must be one of {sorted(size_presets())} or None, got {size!r}")
    if quick and size not in (None, "quick"):
        raise ValueError(f"quick=True is size='quick'; it contradicts size={size!r}")
    return "quick" if quick else size


def _check_variants(base: TrainConfig, ablation: bool) -> None:
    """Build every variant's model once, before anything trains: a bad option fails now, not after an arm."""
    for label, _, cfg in variants(base, ablation):
        try:
            net, _ = build_patched_model(cfg)
        except (TypeError, ValueError) as err:
            raise type(err)(f"the {label} arm: {err}") from None
        del net


def _check_seeds(seeds: list[int] | tuple[int, ...] | None, default: int) -> list[int]:
    if seeds is None:
        return [int(default)]
    seeds = list(seeds)
    if not seeds or any(isinstance(s, bool) or not isinstance(s, int) or not 0 <= s <= MAX_SEED for s in seeds):
        raise ValueError(f"seeds must be a non-empty list of integers in [0, {MAX_SEED}], got {seeds!r}")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must not repeat, got {seeds!r}")
    return seeds


def _seed_load_dir(load_dir: str | Path | None, seed: int) -> Path | None:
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


def compare(
    base: TrainConfig,
    *,
    seeds: list[int] | tuple[int, ...] | None = None,
    ablation: bool = False,
    out_dir: str | Path | None = None,
    load_dir: str | Path | None = None,
    eval_batch_size: int = 1,
    ir_threshold: float | None = None,
    quick: bool = False,
    size: str | None = None,
    plots: bool = True,
    selection: str = "S",
    budget_ranking: str | None = None,
    overwrite: bool = False,
    scene: SceneRunOptions | None = None,
) -> CompareResult:
    """Train (or load) and evaluate every variant of :func:`variants`; write table, JSON and plots.

    Args:
        base: the shared training configuration (its ``matcher``/``ablation``/``out_dir`` are
            replaced per variant, its ``seed`` per seed).
        seeds: training seeds; several: one complete A/B per seed in ``<out>/seed-<s>/`` and the
            pooled statistics at the top (see the module docstring). ``None``: ``base.seed``.
            One seed writes the single-seed layout.
        ablation: run the ablation rows (a)-(e) instead of the full iMatcher only.
        out_dir: output folder (default ``runs/compare-<adapter>-<time>``); re-running with the
            same folder resumes unfinished trainings and reuses finished ones.
        load_dir: a previous compare folder whose ``train/<variant>/model.pt`` are loaded instead
            of training (several seeds: ``<load_dir>/seed-<s>/train/<variant>/model.pt``).
        eval_batch_size: pairs per forward pass at test time (1: true per-pair latency).
        ir_threshold: inlier radius of the IR (default per dataset, see :mod:`.evaluate`).
        quick: the same as ``size="quick"`` (kept for compatibility).
        size: name of the size preset (:func:`~.config.size_presets`) the caller has applied to ``base``;
            only recorded (``None``: the adapter's paper preset).
        plots: draw ``plots/`` (False: tables and JSON only, e.g. in tests; the figures cost seconds each).
        selection: ``evaluate(selection=...)`` of the iMatcher variants (``"S"``, or ours
            ``"dual_softmax"`` or ``"balanced"``); the Sinkhorn variant is evaluated with ``"S"``
            unless it is ``"balanced"``.
        budget_ranking: ``evaluate(budget_ranking=...)`` of the iMatcher variants (None: as ``selection``),
            of every variant when ``"balanced"``.
        overwrite: tabulate afresh in a folder holding a finished ``table.md`` / ``results.json``: they
            and ``plots/`` are moved to ``<out>/previous-<time>/`` (finished trainings are reused). Not
            needed when ``load_dir`` is ``out_dir`` itself (re-tabulating its trainings).
        scene: the scene kinds' thresholds and pose estimator (:mod:`.thresholds`; default: its defaults).

    Raises:
        FolderInUseError: another run writes the output folder.
        OutputExistsError: the folder holds finished tables (without ``overwrite``), or a single-seed
            compare was pointed at a multi-seed folder.
    """
    size = _check_size(size, quick)
    seeds = _check_seeds(seeds, base.seed)
    _check_load_dir(load_dir, seeds)
    _check_variants(base, ablation)
    out = Path(out_dir or f"runs/compare-{base.adapter}-{time.strftime('%Y%m%d-%H%M%S')}")
    if len(seeds) == 1:  # a multi-seed load_dir serves its seed-<s>/ here too
        if load_dir is not None and (Path(load_dir) / f"seed-{seeds[0]}").is_dir():
            load_dir = Path(load_dir) / f"seed-{seeds[0]}"
        with folder_lock(out, "imatcher compare"):
            _check_out(out, overwrite=overwrite, load_dir=load_dir, seeds=seeds)
            return _compare_seed(replace(base, seed=seeds[0]), ablation=ablation, out_dir=out, load_dir=load_dir,
                                 eval_batch_size=eval_batch_size, ir_threshold=ir_threshold, size=size,
                                 plots=plots, selection=selection, budget_ranking=budget_ranking,
                                 overwrite=overwrite, scene=scene)  # fmt: skip
    t0 = time.time()
    with folder_lock(out, "imatcher compare"):
        seed_loads = {s: _seed_load_dir(load_dir, s) for s in seeds}  # before the tables are moved aside
        _check_out(out, overwrite=overwrite, load_dir=load_dir, seeds=seeds)
        (out / "plots").mkdir(parents=True, exist_ok=True)
        per_seed: dict[int, CompareResult] = {}
        for s in seeds:
            print(f"[compare] seed {s} ({seeds.index(s) + 1} of {len(seeds)})", flush=True)
            with folder_lock(out / f"seed-{s}", "imatcher compare"):  # this run's own: its tables are re-made
                _check_out(out / f"seed-{s}", overwrite=True, load_dir=seed_loads[s], seeds=[s])
                per_seed[s] = _compare_seed(replace(base, seed=s), ablation=ablation, out_dir=out / f"seed-{s}",
                                            load_dir=seed_loads[s], eval_batch_size=eval_batch_size,
                                            ir_threshold=ir_threshold, size=size, plots=plots, selection=selection,
                                            budget_ranking=budget_ranking, overwrite=overwrite,
                                            scene=scene)  # fmt: skip
        return _pool_seeds(base, per_seed, out, ablation, size, time.time() - t0, plots)


#: The finished outputs of a compare folder, moved aside together when it is tabulated again.
RESULT_FILES = ["table.md", "results.json", "plots"]


def _is_multi_seed(out: Path) -> bool:
    """Whether ``out`` is (or is becoming) the folder of a multi-seed compare."""
    if any(out.glob("seed-*/results.json")) or any(out.glob("seed-*/train")):
        return True
    try:
        return "seeds" in json.loads((out / "results.json").read_text())
    except (OSError, ValueError, TypeError):
        return False


def _check_out(out: Path, *, overwrite: bool, load_dir: str | Path | None, seeds: list[int]) -> None:
    """Before a compare writes ``out``: refuse to replace finished tables, or move them aside.

    Raises:
        OutputExistsError: ``out`` holds a finished ``table.md`` / ``results.json`` and neither
            ``overwrite`` nor ``load_dir`` is ``out``; or one seed is asked into a multi-seed folder.
    """
    if len(seeds) == 1 and _is_multi_seed(out):
        raise OutputExistsError(
            f"{out} is the folder of a compare of several seeds (seed-<s>/ and the pooled table.md / results.json); "
            f"a single-seed compare there would replace its pooled tables: use --out {out / f'seed-{seeds[0]}'} "
            "(that seed's own folder) or a new --out")  # fmt: skip
    for name in RESULT_FILES[:2]:  # left by a compare killed while writing them
        remove_stale_temporaries(out / name)
    found = [name for name in RESULT_FILES[:2] if (out / name).exists()]
    if not found:
        return
    same = load_dir is not None and Path(load_dir).resolve() == out.resolve()
    if not (overwrite or same):
        raise OutputExistsError(
            f"{out} holds the finished results of an earlier compare ({', '.join(found)}): use --overwrite to "
            f"tabulate afresh (they and plots/ are moved to {out}/previous-<time>/; finished trainings are reused), "
            f"--load-dir {out} to re-tabulate its trainings, or a new --out")  # fmt: skip
    move_aside(out, RESULT_FILES, "an earlier compare")


def _header(base: TrainConfig, adapter: Any, data: dict[str, Any], results: list[EvalResult],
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


def _selection_record(selection: str, budget_ranking: str | None, results: list[EvalResult]) -> dict[str, Any]:
    """``results.json``'s ``selection``: the options and what each result used."""
    return {"selection_option": selection, "budget_ranking_option": budget_ranking,
            **{r.name: {"selection": r.settings["selection"], "budget_ranking": r.settings["budget_ranking"]}
               for r in results}}  # fmt: skip


def _breakdown_section(record: dict[str, Any] | None, seeds: int) -> str:
    """``table.md``'s per-object (TUD-L) / per-category (MVP-RG) section of a :func:`~.breakdown.breakdown_record`."""
    if record is None:
        return ""
    pooled = f", pooled over {seeds} seeds" if seeds > 1 else ""
    return (f"\nPer {record['label']} (Sinkhorn → arm, paired difference [95 % CI]{pooled}; `n.s.`: the interval "
            f"spans zero):\n\n" + breakdown_markdown(record))  # fmt: skip


def _environment() -> dict[str, Any]:
    return {"torch": torch.__version__, "python": platform.python_version(), "machine": platform.machine(),
            "threads": torch.get_num_threads(), "cuda": torch.cuda.is_available()}  # fmt: skip


def _pool_seeds(base: TrainConfig, per_seed: dict[int, CompareResult], out: Path, ablation: bool,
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
    header = _header(base, load_adapter(base.adapter), first.record["data"], first.results, runs, size, seeds, wall)
    atomic_write_text(
        out / "table.md",
        header + f"Mean ± std over {len(seeds)} seeds (each seed's tables: `seed-<s>/table.md`):\n\n" + table
        + f"\nPaired differences on the same test pairs, pooled over seeds and pairs ({len(seeds)} seeds):\n\n"
        + paired + _breakdown_section(breakdown, len(seeds))
    )  # fmt: skip
    if plots:
        plot_ir_vs_correspondences(groups, out / "plots" / "ir_vs_correspondences.png")
        plot_cumulative_errors(groups, out / "plots" / "cumulative_errors.png")
    names = [r.name for r in first.results]
    record = {
        "adapter": base.adapter,
        "model": first.record.get("model"),
        "init_checkpoint": base.init_checkpoint,
        "data": first.record["data"],
        "size": size,
        "quick": size == "quick",
        "ablation": ablation,
        "seeds": seeds,
        "seed_dirs": {str(s): f"seed-{s}" for s in seeds},
        "estimator_option": base.estimator,
        "selection": first.record["selection"],
        "estimators": first.record["estimators"],
        "identical_initial_backbone": all(per_seed[s].record["identical_initial_backbone"] for s in seeds),
        "backbone_fingerprints": {str(s): per_seed[s].record["backbone_fingerprints"] for s in seeds},
        "per_seed": {str(s): per_seed[s].record for s in seeds},
        "pooled": {
            "summary": seed_summary(groups),
            "paired": {name: {key: seed_paired_stats([g[0] for g in groups], [g[i] for g in groups], key, higher)
                              for key, _, higher in PAIRED[kind] if key in first.results[0].per_pair}
                       for i, name in enumerate(names) if i > 0},
            "bootstrap": "two-level: seeds with replacement, then pairs within each drawn seed; 2000 replicates",
            "breakdown": breakdown,
        },
        "table_markdown": table,
        "paired_markdown": paired,
        "wall_time_s": round(wall, 2),
        "environment": _environment(),
    }  # fmt: skip
    atomic_write_json(out / "results.json", record)
    results = [r for g in groups for r in g]
    return CompareResult(out, table, results, record, wall, per_seed=dict(per_seed))


def _compare_seed(
    base: TrainConfig,
    *,
    ablation: bool,
    out_dir: str | Path | None,
    load_dir: str | Path | None,
    eval_batch_size: int,
    ir_threshold: float | None,
    size: str | None,
    plots: bool = True,
    selection: str = "S",
    budget_ranking: str | None = None,
    overwrite: bool = False,
    scene: SceneRunOptions | None = None,
) -> CompareResult:
    """One seed's A/B (``base.seed``): the single-seed layout in ``out_dir`` (locked and checked by the caller)."""
    t0 = time.time()
    if base.threads:
        torch.set_num_threads(int(base.threads))
    adapter = load_adapter(base.adapter)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    out = Path(out_dir or f"runs/compare-{base.adapter}-{stamp}")
    (out / "plots").mkdir(parents=True, exist_ok=True)
    bundle = resolve_data(data_spec_for(base), data_options_for(base), seed=base.seed, cache_dir=base.cache_dir)
    base = complete_from_data(base, adapter, bundle.train)
    print(f"[compare] {base.adapter}: data {bundle.spec} ({len(bundle.train)} train / {len(bundle.test)} test pairs)"
          f" -> {out}", flush=True)  # fmt: skip

    results: list[EvalResult] = []
    runs: list[dict[str, Any]] = []
    fingerprints: dict[str, str] = {}
    pictures = _picture_indices(len(bundle.test))  # type: ignore[arg-type]
    for label, slug, cfg in variants(base, ablation):
        cfg = replace(cfg, out_dir=str(out / "train" / slug), resume=True,
                      stop_after_epochs=None, stop_after_steps=None)  # fmt: skip
        loaded = Path(load_dir) / "train" / slug / "model.pt" if load_dir else None
        t_train = time.time()
        if loaded is not None and not loaded.exists():
            if Path(load_dir).is_dir():  # type: ignore[arg-type]
                raise FileNotFoundError(f"--load-dir {load_dir}: no {loaded.relative_to(load_dir)} for the {label} "
                                        "arm (train it first, or run without --load-dir)")
            print(f"[compare] {label}: seed {base.seed} is not in --load-dir ({load_dir} does not exist): trained",
                  flush=True)  # fmt: skip
            loaded = None
        if loaded is not None:
            from .distributed import resolve_device

            device = resolve_device(cfg.device)
            net, fingerprint = _load_model(loaded, cfg, device)
            if fingerprint is None:  # written before fingerprints were kept: that of the network it was built as
                _, fingerprint = build_patched_model(cfg)
            history: list[dict[str, Any]] = []
            source = str(loaded)
            saved = loaded.parent / "config.json"  # the configuration it was trained with
            trained_config = json.loads(saved.read_text()).get("config") if saved.exists() else None
        else:
            res = train(cfg, data=bundle, overwrite=overwrite)
            net, fingerprint, history = res.model, res.backbone_fingerprint, res.history
            source = "trained" if res.epochs_run else f"reused {out / 'train' / slug / 'model.pt'}"
            trained_config = cfg.to_dict()
        train_s = time.time() - t_train
        fingerprints[label] = fingerprint
        print(f"[compare] {label}: {source} in {train_s:.0f}s; evaluating", flush=True)
        own = {"selection": selection, "budget_ranking": budget_ranking}
        if cfg.matcher != "imatcher":  # dual_softmax needs the iMatcher's S_hat; balanced applies to every arm
            own = {k: v for k, v in own.items() if v == "balanced"}
        scene = scene or SceneRunOptions()
        threshold = arm_threshold(net, adapter, cfg, bundle.kind, scene)  # each arm's, by one rule
        ev = evaluate(net, adapter, bundle.test, kind=bundle.kind, name=label, batch_size=eval_batch_size,
                      ir_threshold=ir_threshold, length_unit_mm=bundle.length_unit_mm or 256.0,
                      picture_indices=pictures, progress=base.progress, estimator=cfg.estimator, **own,
                      **(scene.eval_kwargs() if bundle.kind in SCENE_IR_THRESHOLD else {}))  # fmt: skip
        results.append(ev)
        runs.append({"label": label, "config": cfg.to_dict(), "source": source, "train_time_s": round(train_s, 2),
                     "estimator": ev.settings["estimator"], "estimator_label": ev.settings["estimator_label"],
                     "selection": ev.settings["selection"], "budget_ranking": ev.settings["budget_ranking"],
                     "trained_config": trained_config, "threshold": threshold,
                     "train_history": history, "backbone_fingerprint": fingerprint,
                     "trainable_parameters": sum(p.numel() for p in net.parameters() if p.requires_grad)})  # fmt: skip
        del net
    if len(set(fingerprints.values())) != 1:
        raise RuntimeError(f"the variants did not start from the same backbone weights: {fingerprints}")

    table = markdown_table(results, baseline="Sinkhorn")
    wall = time.time() - t0
    data = {"spec": bundle.spec, "kind": bundle.kind, "roots": bundle.roots, "train_pairs": len(bundle.train),
            "test_pairs": len(bundle.test), "eval_split": bundle.eval_split,
            "options": data_options_for(base).to_dict()}  # fmt: skip
    header = _header(base, adapter, data, results, runs, size, [base.seed], wall)
    paired = paired_table(results, baseline="Sinkhorn")
    breakdown = breakdown_record([results], baseline="Sinkhorn")
    atomic_write_text(out / "table.md", header + table + "\nPer-pair differences on the same test pairs:\n\n" + paired
                      + _breakdown_section(breakdown, 1) + _budgets(results))  # fmt: skip
    if plots:
        plot_ir_vs_correspondences(results, out / "plots" / "ir_vs_correspondences.png")
        plot_cumulative_errors(results, out / "plots" / "cumulative_errors.png")
        for r, (_, slug, _) in zip(results, variants(base, ablation)):
            plot_registration(r, out / "plots" / f"registration_{slug}.png")
    record = {
        "adapter": base.adapter,
        "model": model_description(base, adapter),
        "init_checkpoint": base.init_checkpoint,
        "data": data,
        "size": size,
        "quick": size == "quick",
        "ablation": ablation,
        "seed": base.seed,
        "estimator_option": base.estimator,
        "selection": _selection_record(selection, budget_ranking, results),
        "estimators": {r.name: {"estimator": r.settings["estimator"], "label": r.settings["estimator_label"]}
                       for r in results},
        "identical_initial_backbone": True,
        "backbone_fingerprints": fingerprints,
        "runs": runs,
        "results": [r.to_dict() for r in results],
        "table_markdown": table,
        "paired": {r.name: {key: paired_stats(results[0], r, key, higher) for key, _, higher in PAIRED[bundle.kind]
                            if key in r.per_pair} for r in results[1:]},
        "paired_markdown": paired,
        "breakdown": breakdown,
        "wall_time_s": round(wall, 2),
        "environment": _environment(),
    }
    atomic_write_json(out / "results.json", record)
    return CompareResult(out, table, results, record, wall)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``imatcher compare`` (those of ``train`` but the matcher's)."""
    p.add_argument("--ablation", action="store_true", help="run the paper's ablation rows (a)-(e) of the iMatcher")
    p.add_argument("--seeds", type=seed_value, nargs="+", default=None, metavar="SEED",
                   help="several training seeds: one A/B per seed in <out>/seed-<s>/, mean ± std and paired CIs over "
                   "seeds and pairs at the top (overrides --seed; one seed keeps the single-seed layout)")
    p.add_argument("--out", default=None, help="output folder (default runs/compare-<adapter>-<time>)")
    p.add_argument("--overwrite", action="store_true",
                   help="tabulate afresh in an --out holding a finished table.md / results.json: they and plots/ are "
                   "moved to <out>/previous-<time>/ (finished trainings are reused); without it such a compare refuses")
    p.add_argument("--load-dir", default=None, help="a previous compare folder to load trained variants from "
                   "(several seeds: its seed-<s>/ per seed, also with one --seeds value); an arm it lacks is trained")
    p.add_argument("--eval-batch-size", type=int_at_least(1), default=1)
    p.add_argument("--no-plots", action="store_true", help="write table.md and results.json only (no plots/)")
    p.add_argument("--ir-threshold", type=float_in(0.0), default=None,
                   help="inlier radius (default 0.1 TUD-L, 0.05 MVP)")
    p.add_argument("--selection", choices=SELECTIONS, default="S",
                   help="mutual top-1 pairs (pose, IR) on the final S (the paper, default), on the iMatcher's "
                   "tau-free dual softmax (ours), or on S normalised over rows then cols (balanced, ours, both arms)")
    p.add_argument("--budget-ranking", choices=SELECTIONS, default=None,
                   help="what ranks the IR@n budgets (default: as --selection)")
    add_scene_arguments(p)
    add_model_arguments(p)
    add_data_arguments(p)


def run(args: argparse.Namespace) -> int:
    """Run ``imatcher compare`` with parsed arguments; returns the exit status."""
    base = config_from_args(args, matcher="imatcher", ablation=None)
    result = compare(
        base, seeds=args.seeds, ablation=args.ablation, out_dir=args.out, load_dir=args.load_dir,
        eval_batch_size=args.eval_batch_size, ir_threshold=args.ir_threshold, size=size_of(args),
        plots=not args.no_plots, selection=args.selection, budget_ranking=args.budget_ranking,
        overwrite=args.overwrite, scene=scene_run_options(args),
    )  # fmt: skip
    print()
    print((result.out_dir / "table.md").read_text())
    parts = ["table.md", "results.json"] + (["plots/"] if not args.no_plots else [])
    parts += ["seed-<s>/"] if result.per_seed else []
    print(f"outputs: {result.out_dir} ({', '.join(parts)}); wall time {result.wall_time_s / 60:.1f} min")
    return 0
