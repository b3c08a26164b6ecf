"""``imatcher compare``: the A/B runner, Sinkhorn vs iMatcher inside the same model.

Both variants share everything but the matcher: the seed, the backbone's initial weights (built
under the same seed before the matcher is patched in; their fingerprints are checked and
reported), the training data and its order (same datasets object, same seeded per-epoch
permutation), the optimiser recipe and the test pairs. Each variant is trained (or loaded from a
previous run's ``model.pt``; an interrupted run resumes) and evaluated with
:func:`imatcher_core.experiments.evaluate.evaluate`.

Without ``--data`` the built-in synthetic TUD-L-style set is used (generated once into the cache).
``--quick`` shrinks clouds, set and epochs to finish in minutes on 2 CPU cores
(:data:`imatcher_core.experiments.train.QUICK`); without it the paper's preset is used (for GPUs).
``--ablation`` runs the paper's ablation rows (a)-(e) of the iMatcher next to the Sinkhorn.

Pose estimators (``--estimator``, both arms): ``default`` evaluates the iMatcher with the paper's
mutual top-1 + weighted Procrustes and the Sinkhorn arm with the baseline's own estimator (RPMNet:
its soft solve; DCP: mutual top-1, as the paper's "DCP (Sink.)"); ``mutual_top1`` or ``native``
puts both arms under one estimator for an A/B of the matcher alone. ``table.md`` (its header and
"Pose from" column) and ``results.json`` (``estimators``, each run's ``estimator``) say which ran.

Evaluation selection (``--selection``, ``--budget-ranking``; ours, the iMatcher arm only): what the
iMatcher's mutual top-1 pairs and its IR@n ranking use, the final S (``S``, the paper's, default) or
the tau-free dual softmax (``dual_softmax``); see :mod:`.evaluate`. The Sinkhorn arm always uses
its S. ``results.json`` records them (``selection``, each result's ``settings``).

Outputs (``--out``, default ``runs/compare-<adapter>-<time>/``): ``table.md``, ``results.json``
(every number, per-pair values and the exact configuration of each variant), ``plots/`` (IR vs.
number of correspondences, cumulative error curves, one registration picture per method) and
``train/<variant>/`` (each training run's logs and checkpoints).
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import torch

from ..plugin.layer import SELECTIONS
from .argtypes import float_in, int_at_least
from .checkpoint import load_checkpoint
from .datasets import resolve_data
from .evaluate import EvalResult, evaluate
from .report import (
    PAIRED,
    markdown_table,
    paired_stats,
    paired_table,
    plot_cumulative_errors,
    plot_ir_vs_correspondences,
    plot_registration,
)
from .train import (
    TrainConfig,
    add_data_arguments,
    add_model_arguments,
    build_patched_model,
    config_from_args,
    data_options_for,
    load_adapter,
    train,
)

__all__ = ["CompareResult", "add_arguments", "compare", "run", "variants"]


@dataclass
class CompareResult:
    """What :func:`compare` wrote: its folder, the markdown table and every variant's evaluation."""

    out_dir: Path
    table: str  # markdown
    results: list[EvalResult]
    record: dict[str, Any]  # what results.json holds
    wall_time_s: float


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


def _load_model(path: Path, cfg: TrainConfig, device: torch.device) -> torch.nn.Module:
    ckpt = load_checkpoint(path, map_location=device)
    net, _ = build_patched_model(cfg)
    net.load_state_dict(ckpt["model"])
    return net.to(device)


def compare(
    base: TrainConfig,
    *,
    ablation: bool = False,
    out_dir: str | Path | None = None,
    load_dir: str | Path | None = None,
    eval_batch_size: int = 1,
    ir_threshold: float | None = None,
    quick: bool = False,
    selection: str = "S",
    budget_ranking: str | None = None,
) -> CompareResult:
    """Train (or load) and evaluate every variant of :func:`variants`; write table, JSON and plots.

    Args:
        base: the shared training configuration (its ``matcher``/``ablation``/``out_dir`` are
            replaced per variant).
        ablation: run the ablation rows (a)-(e) instead of the full iMatcher only.
        out_dir: output folder (default ``runs/compare-<adapter>-<time>``); re-running with the
            same folder resumes unfinished trainings and reuses finished ones.
        load_dir: a previous compare folder whose ``train/<variant>/model.pt`` are loaded instead
            of training.
        eval_batch_size: pairs per forward pass at test time (1: true per-pair latency).
        ir_threshold: inlier radius of the IR (default per dataset, see :mod:`.evaluate`).
        quick: only recorded (the caller has applied the quick preset to ``base``).
        selection: ``evaluate(selection=...)`` of the iMatcher variants (``"S"`` or ours
            ``"dual_softmax"``); the Sinkhorn variant is evaluated with ``"S"``.
        budget_ranking: ``evaluate(budget_ranking=...)`` of the iMatcher variants (None: as ``selection``).
    """
    t0 = time.time()
    if base.threads:
        torch.set_num_threads(int(base.threads))
    adapter = load_adapter(base.adapter)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    out = Path(out_dir or f"runs/compare-{base.adapter}-{stamp}")
    (out / "plots").mkdir(parents=True, exist_ok=True)
    bundle = resolve_data(base.data, data_options_for(base), seed=base.seed, cache_dir=base.cache_dir)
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
        if loaded is not None and loaded.exists():
            from .distributed import resolve_device

            device = resolve_device(cfg.device)
            net = _load_model(loaded, cfg, device)
            _, fingerprint = build_patched_model(cfg)
            history: list[dict[str, Any]] = []
            source = str(loaded)
        else:
            res = train(cfg, data=bundle)
            net, fingerprint, history = res.model, res.backbone_fingerprint, res.history
            source = "trained" if res.epochs_run else f"reused {out / 'train' / slug / 'model.pt'}"
        train_s = time.time() - t_train
        fingerprints[label] = fingerprint
        print(f"[compare] {label}: {source} in {train_s:.0f}s; evaluating", flush=True)
        own = {"selection": selection, "budget_ranking": budget_ranking} if cfg.matcher == "imatcher" else {}
        ev = evaluate(net, adapter, bundle.test, kind=bundle.kind, name=label, batch_size=eval_batch_size,
                      ir_threshold=ir_threshold, length_unit_mm=bundle.length_unit_mm or 256.0,
                      picture_indices=pictures, progress=base.progress, estimator=cfg.estimator, **own)  # fmt: skip
        results.append(ev)
        runs.append({"label": label, "config": cfg.to_dict(), "source": source, "train_time_s": round(train_s, 2),
                     "estimator": ev.settings["estimator"], "estimator_label": ev.settings["estimator_label"],
                     "selection": ev.settings["selection"], "budget_ranking": ev.settings["budget_ranking"],
                     "train_history": history, "backbone_fingerprint": fingerprint,
                     "trainable_parameters": sum(p.numel() for p in net.parameters() if p.requires_grad)})  # fmt: skip
        del net
    if len(set(fingerprints.values())) != 1:
        raise RuntimeError(f"the variants did not start from the same backbone weights: {fingerprints}")

    table = markdown_table(results, baseline="Sinkhorn")
    wall = time.time() - t0
    header = (
        f"**{base.adapter.upper()}: Sinkhorn vs iMatcher** — data `{bundle.spec}` "
        f"({len(bundle.train)} train / {len(bundle.test)} "
        f"{'validation (carved from the training data)' if bundle.eval_split == 'val' else 'test'} pairs), "
        f"{'quick' if quick else 'full'} preset, seed {base.seed}, "
        f"epochs {runs[0]['config']['epochs'] or adapter.PRESETS[base.preset].epochs}, "
        f"IR radius {results[0].settings['ir_threshold']}, "
        f"pose estimators ({'--estimator ' + base.estimator}): "
        + "; ".join(f"{r.name}: {r.settings['estimator_label']}" for r in results) + ", "
        f"{_selection_note(results)}"
        f"wall time {wall / 60:.1f} min"
        f"{' (evaluation only: trainings reused)' if all(r['source'] != 'trained' for r in runs) else ''}.\n\n"
    )
    paired = paired_table(results, baseline="Sinkhorn")
    (out / "table.md").write_text(header + table + "\nPer-pair differences on the same test pairs:\n\n" + paired)
    plot_ir_vs_correspondences(results, out / "plots" / "ir_vs_correspondences.png")
    plot_cumulative_errors(results, out / "plots" / "cumulative_errors.png")
    for r, (_, slug, _) in zip(results, variants(base, ablation)):
        plot_registration(r, out / "plots" / f"registration_{slug}.png")
    record = {
        "adapter": base.adapter,
        "data": {"spec": bundle.spec, "kind": bundle.kind, "roots": bundle.roots, "train_pairs": len(bundle.train),
                 "test_pairs": len(bundle.test), "eval_split": bundle.eval_split,
                 "options": data_options_for(base).to_dict()},
        "quick": quick,
        "ablation": ablation,
        "seed": base.seed,
        "estimator_option": base.estimator,
        "selection": {"selection_option": selection, "budget_ranking_option": budget_ranking,
                      **{r.name: {"selection": r.settings["selection"], "budget_ranking": r.settings["budget_ranking"]}
                         for r in results}},
        "estimators": {r.name: {"estimator": r.settings["estimator"], "label": r.settings["estimator_label"]}
                       for r in results},
        "identical_initial_backbone": True,
        "backbone_fingerprints": fingerprints,
        "runs": runs,
        "results": [r.to_dict() for r in results],
        "table_markdown": table,
        "paired": {r.name: {key: paired_stats(results[0], r, key, higher) for key, _, higher in PAIRED[bundle.kind]}
                   for r in results[1:]},
        "paired_markdown": paired,
        "wall_time_s": round(wall, 2),
        "environment": {"torch": torch.__version__, "python": platform.python_version(),
                        "machine": platform.machine(), "threads": torch.get_num_threads(),
                        "cuda": torch.cuda.is_available()},
    }
    (out / "results.json").write_text(json.dumps(record, indent=1))
    return CompareResult(out, table, results, record, wall)


def _selection_note(results: list[EvalResult]) -> str:
    """``table.md``'s note on a non-default selection / budget ranking ("" when every run used S)."""
    odd = [r for r in results if (r.settings["selection"], r.settings["budget_ranking"]) != ("S", "S")]
    return "".join(f"{r.name}: selection {r.settings['selection']}, IR@n ranking {r.settings['budget_ranking']}, "
                   for r in odd)  # fmt: skip


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``imatcher compare`` (those of ``train`` but the matcher's)."""
    p.add_argument("--ablation", action="store_true", help="run the paper's ablation rows (a)-(e) of the iMatcher")
    p.add_argument("--out", default=None, help="output folder (default runs/compare-<adapter>-<time>)")
    p.add_argument("--load-dir", default=None, help="a previous compare folder to load trained variants from")
    p.add_argument("--eval-batch-size", type=int_at_least(1), default=1)
    p.add_argument("--ir-threshold", type=float_in(0.0), default=None,
                   help="inlier radius (default 0.1 TUD-L, 0.05 MVP)")
    p.add_argument("--selection", choices=SELECTIONS, default="S",
                   help="iMatcher arm: mutual top-1 pairs (pose, IR) on the final S (the paper, default) or on the "
                   "tau-free dual softmax softmax_row(S_hat) * softmax_col(S_hat) (ours)")
    p.add_argument("--budget-ranking", choices=SELECTIONS, default=None,
                   help="iMatcher arm: what ranks the IR@n budgets, S or dual_softmax (default: as --selection)")
    add_model_arguments(p)
    add_data_arguments(p)


def run(args: argparse.Namespace) -> int:
    """Run ``imatcher compare`` with parsed arguments; returns the exit status."""
    base = config_from_args(args, matcher="imatcher", ablation=None)
    result = compare(
        base, ablation=args.ablation, out_dir=args.out, load_dir=args.load_dir,
        eval_batch_size=args.eval_batch_size, ir_threshold=args.ir_threshold, quick=args.quick,
        selection=args.selection, budget_ranking=args.budget_ranking,
    )  # fmt: skip
    print()
    print((result.out_dir / "table.md").read_text())
    print(f"outputs: {result.out_dir} (table.md, results.json, plots/); wall time {result.wall_time_s / 60:.1f} min")
    return 0
