"""One seed's A/B: every arm trained (or loaded) and evaluated on the same data, then its tables and record.

:func:`compare_seed` runs the steps in order: the data and the completed configuration
(:func:`_prepare`), per arm its model (:func:`_arm_model`: trained, reused, or loaded from ``--load-dir``
by :func:`load_model`) and its evaluation (:func:`_evaluate_arm`), the check that every arm started
from the same backbone weights, and the outputs (:func:`_write_outputs`: ``table.md``, ``plots/``,
``results.json`` from :func:`~.record.results_record`).
"""

from __future__ import annotations

import json
import time
import warnings
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import torch

from ...inference.pictures import plot_match_samples
from ...plugin.trainer import hook
from ..datasets.options import DataBundle
from ..datasets.resolve import resolve_data
from ..evaluate.breakdown import breakdown_record
from ..evaluate.objects import EvalResult, evaluate
from ..evaluate.scene_metrics import budget_section
from ..evaluate.scenes import SCENE_IR_THRESHOLD
from ..io.atomic import atomic_write_json, atomic_write_text
from ..io.checkpoint import CheckpointError, load_checkpoint
from ..results.plots import plot_cumulative_errors, plot_ir_vs_correspondences, plot_registration
from ..results.stats import PAIRED, paired_stats
from ..results.tables import markdown_table, paired_table
from ..train.build import build_patched_model, complete_from_data
from ..train.config import (
    MODEL_DEFINING,
    TrainConfig,
    config_differences,
    data_options_for,
    data_spec_for,
    load_adapter,
)
from ..train.loop import train
from .record import (
    CompareResult,
    breakdown_section,
    estimators_record,
    model_description,
    results_record,
    selection_record,
    table_header,
)
from .thresholds import SceneRunOptions, arm_threshold, previous_choice

__all__ = ["compare_seed", "load_model", "variants"]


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


def _network_config(config: dict[str, Any], evaluation_only: set[str]) -> dict[str, Any]:
    """``config`` without the ``model_overrides`` only the evaluation reads (the adapter's ``EVALUATION_OVERRIDES``)."""
    overrides = config.get("model_overrides")
    if not isinstance(overrides, dict):
        return config
    return {**config, "model_overrides": {k: v for k, v in overrides.items() if k not in evaluation_only}}


def load_model(path: Path, cfg: TrainConfig, device: torch.device) -> tuple[torch.nn.Module, str | None]:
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
    evaluation_only = set(hook(load_adapter(cfg.adapter), "EVALUATION_OVERRIDES"))
    differs = config_differences(_network_config(saved, evaluation_only),
                                 _network_config(cfg.to_dict(), evaluation_only), MODEL_DEFINING)  # fmt: skip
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


@dataclass
class _Arm:
    """One arm's model and where it came from."""

    net: torch.nn.Module
    fingerprint: str
    history: list[dict[str, Any]]
    source: str  # "trained", "reused <model.pt>" or the loaded file
    trained_config: dict[str, Any] | None  # the configuration it was trained with (None: unknown)
    train_s: float


def _prepare(base: TrainConfig, out_dir: str | Path | None, plots: bool) -> tuple[TrainConfig, Any, DataBundle, Path]:
    """Threads, the adapter, the output folder, the data and the configuration completed from it."""
    if base.threads:
        torch.set_num_threads(int(base.threads))
    adapter = load_adapter(base.adapter)
    out = Path(out_dir or f"runs/compare-{base.adapter}-{time.strftime('%Y%m%d-%H%M%S')}")
    if plots:
        (out / "plots").mkdir(parents=True, exist_ok=True)
    bundle = resolve_data(data_spec_for(base), data_options_for(base), seed=base.seed, cache_dir=base.cache_dir)
    base = complete_from_data(base, adapter, bundle.train)
    print(f"[compare] {base.adapter}: data {bundle.spec} ({len(bundle.train)} train / {len(bundle.test)} test pairs)"
          f" -> {out}", flush=True)  # fmt: skip
    return base, adapter, bundle, out


def _arm_model(cfg: TrainConfig, label: str, slug: str, bundle: DataBundle, out: Path,
               load_dir: str | Path | None, overwrite: bool) -> _Arm:  # fmt: skip
    """The arm's model: loaded from ``load_dir`` when it has it, else trained (or reused from ``out``)."""
    loaded = Path(load_dir) / "train" / slug / "model.pt" if load_dir else None
    t_train = time.time()
    if loaded is not None and not loaded.exists():  # one rule: what --load-dir lacks is trained, with a notice
        lacks = (f"no {loaded.relative_to(load_dir)} for the {label} arm" if Path(load_dir).is_dir()  # type: ignore[arg-type]
                 else f"seed {cfg.seed} is not in it ({load_dir} does not exist)")  # fmt: skip
        warnings.warn(f"--load-dir {load_dir}: {lacks}, so the {label} arm of seed {cfg.seed} is trained "
                      f"(into {cfg.out_dir})", stacklevel=2)  # fmt: skip
        loaded = None
    if loaded is None:
        res = train(cfg, data=bundle, overwrite=overwrite)
        source = "trained" if res.epochs_run else f"reused {out / 'train' / slug / 'model.pt'}"
        return _Arm(res.model, res.backbone_fingerprint, res.history, source, cfg.to_dict(), time.time() - t_train)
    from ..train.distributed import resolve_device

    net, fingerprint = load_model(loaded, cfg, resolve_device(cfg.device))
    if fingerprint is None:  # written before fingerprints were kept: that of the network it was built as
        _, fingerprint = build_patched_model(cfg)
    saved = loaded.parent / "config.json"  # the configuration it was trained with
    trained_config = json.loads(saved.read_text()).get("config") if saved.exists() else None
    return _Arm(net, fingerprint, [], str(loaded), trained_config, time.time() - t_train)


def _evaluate_arm(arm: _Arm, cfg: TrainConfig, label: str, adapter: Any, bundle: DataBundle, *,
                  pictures: list[int], eval_batch_size: int, ir_threshold: float | None, selection: str,
                  budget_ranking: str | None, scene: SceneRunOptions) -> EvalResult:  # fmt: skip
    """The arm evaluated on the test pairs; the iMatcher's selection options (``balanced`` for every arm)."""
    own = {"selection": selection, "budget_ranking": budget_ranking}
    if cfg.matcher != "imatcher":  # dual_softmax needs the iMatcher's S_hat; balanced applies to every arm
        own = {k: v for k, v in own.items() if v == "balanced"}
    return evaluate(arm.net, adapter, bundle.test, kind=bundle.kind, name=label, batch_size=eval_batch_size,
                    ir_threshold=ir_threshold, length_unit_mm=bundle.length_unit_mm or 256.0,
                    picture_indices=pictures, progress=cfg.progress, estimator=cfg.estimator, **own,
                    **(scene.eval_kwargs() if bundle.kind in SCENE_IR_THRESHOLD else {}))  # fmt: skip


def _run_entry(label: str, cfg: TrainConfig, arm: _Arm, ev: EvalResult) -> dict[str, Any]:
    """``results.json``'s record of one arm's run (``runs``)."""
    return {"label": label, "config": cfg.to_dict(), "source": arm.source, "train_time_s": round(arm.train_s, 2),
            "estimator": ev.settings["estimator"], "estimator_label": ev.settings["estimator_label"],
            "selection": ev.settings["selection"], "budget_ranking": ev.settings["budget_ranking"],
            "trained_config": arm.trained_config,
            "train_history": arm.history, "backbone_fingerprint": arm.fingerprint,
            "trainable_parameters": sum(p.numel() for p in arm.net.parameters() if p.requires_grad)}  # fmt: skip


def compare_seed(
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
    """One seed's A/B (``base.seed``): the single-seed layout in ``out_dir`` (locked and checked by the caller).

    The arguments are :func:`~.command.compare`'s (``size``: the size preset's name, only recorded; ``scene``:
    the scene kinds' confidence threshold, chosen per arm by one rule, and pose estimator).

    Raises:
        RuntimeError: the arms did not start from the same backbone weights.
    """
    t0 = time.time()
    scene = scene or SceneRunOptions()
    base, adapter, bundle, out = _prepare(base, out_dir, plots)
    results: list[EvalResult] = []
    runs: list[dict[str, Any]] = []
    fingerprints: dict[str, str] = {}
    pictures = _picture_indices(len(bundle.test))  # type: ignore[arg-type]
    for label, slug, cfg in variants(base, ablation):
        cfg = replace(cfg, out_dir=str(out / "train" / slug), resume=True,
                      stop_after_epochs=None, stop_after_steps=None)  # fmt: skip
        arm = _arm_model(cfg, label, slug, bundle, out, load_dir, overwrite)
        fingerprints[label] = arm.fingerprint
        print(f"[compare] {label}: {arm.source} in {arm.train_s:.0f}s; evaluating", flush=True)
        loaded = load_dir is not None and arm.source == str(Path(load_dir) / "train" / slug / "model.pt")
        previous = previous_choice(load_dir, label, cfg) if loaded else None
        threshold = arm_threshold(arm.net, adapter, cfg, bundle.kind, scene, previous=previous)  # one rule
        ev = _evaluate_arm(arm, cfg, label, adapter, bundle, pictures=pictures, eval_batch_size=eval_batch_size,
                           ir_threshold=ir_threshold, selection=selection, budget_ranking=budget_ranking,
                           scene=scene)  # fmt: skip
        results.append(ev)
        runs.append({**_run_entry(label, cfg, arm, ev), "threshold": threshold})
        del arm
    if len(set(fingerprints.values())) != 1:
        raise RuntimeError(f"the variants did not start from the same backbone weights: {fingerprints}")
    record_args = {"size": size, "ablation": ablation, "fingerprints": fingerprints,
                   "selection": selection_record(selection, budget_ranking, results)}  # fmt: skip
    return _write_outputs(base, adapter, bundle, out, results, runs, record_args, plots, time.time() - t0)


def _write_outputs(base: TrainConfig, adapter: Any, bundle: DataBundle, out: Path, results: list[EvalResult],
                   runs: list[dict[str, Any]], record_args: dict[str, Any], plots: bool,
                   wall: float) -> CompareResult:  # fmt: skip
    """One seed's ``table.md``, ``plots/`` and ``results.json``."""
    table = markdown_table(results, baseline="Sinkhorn")
    data = {"spec": bundle.spec, "kind": bundle.kind, "roots": bundle.roots, "train_pairs": len(bundle.train),
            "test_pairs": len(bundle.test), "eval_split": bundle.eval_split,
            "options": data_options_for(base).to_dict()}  # fmt: skip
    header = table_header(base, adapter, data, results, runs, record_args["size"], [base.seed], wall)
    paired = paired_table(results, baseline="Sinkhorn")
    breakdown = breakdown_record([results], baseline="Sinkhorn")
    atomic_write_text(out / "table.md", header + table + "\nPer-pair differences on the same test pairs:\n\n" + paired
                      + breakdown_section(breakdown, 1) + budget_section(results))  # fmt: skip
    if plots:
        plot_ir_vs_correspondences(results, out / "plots" / "ir_vs_correspondences.png")
        plot_cumulative_errors(results, out / "plots" / "cumulative_errors.png")
        for r, (_, slug, _) in zip(results, variants(base, record_args["ablation"])):
            plot_registration(r, out / "plots" / f"registration_{slug}.png")
            plot_match_samples(r, out / "plots" / f"matches_{slug}.png", r.settings["ir_threshold"])
    layout = {
        "runs": runs,
        "results": [r.to_dict() for r in results],
        "paired": {r.name: {key: paired_stats(results[0], r, key, higher) for key, _, higher in PAIRED[bundle.kind]
                            if key in r.per_pair} for r in results[1:]},
        "breakdown": breakdown,
    }  # fmt: skip
    record = results_record(base, adapter, model=model_description(base, adapter), data=data, seeds=[base.seed],
                            estimators=estimators_record(results), identical_backbone=True, layout=layout,
                            table=table, paired_markdown=paired, wall=wall, **record_args)  # fmt: skip
    atomic_write_json(out / "results.json", record)
    return CompareResult(out, table, results, record, wall)
