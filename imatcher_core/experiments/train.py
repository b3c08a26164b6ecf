"""``imatcher train``: train a patched DCP / RPMNet with the gap loss, resumably, on 1..N processes.

The recipe of the paper's "Training parameters" table: MDGAT's gap loss on the matcher's scores
(optionally plus the baseline's own pose loss), Adam at 1e-4 with an exponential learning-rate
decay (every ``lr_decay_every`` epochs, GeoTransformer style), the epochs and batch size of the
adapter's preset (TUD-L DCP: 20 epochs, batch 16, d=256, k=12; TUD-L RPMNet: 30 epochs, batch 16,
d=96).

Reproducibility: everything is seeded from ``seed``; the backbone is built right after
``torch.manual_seed(seed)`` and the matcher is added after ``torch.manual_seed(seed + 1)``, so two
runs that differ only in their matcher start from bit-identical backbones; the batch order of
epoch ``e`` is a permutation seeded by ``seed + e``. Checkpoints (``<out>/checkpoints/last.pt``,
written atomically every epoch and every ``save_every_steps`` steps) hold the model, optimizer,
scheduler, counters and every RNG state: ``resume=True`` continues a killed run exactly where its
last checkpoint stopped (bit-identical weights on the same machine, CPU).

Adapters come from :mod:`.registry`: ``cfg.adapter`` may name any adapter that follows its trainer
protocol (today ``dcp``, ``rpmnet`` and ``logdesc``); :func:`train` runs the steps :func:`_set_up`,
:func:`_start` (:func:`_resume`), :func:`_epoch` / :func:`_step`, :func:`_checkpoint`, :func:`_end_epoch`.

Outputs in ``out_dir``: ``config.json``, ``metrics.jsonl`` (one JSON object per epoch), the
checkpoints, and ``model.pt`` (final weights + config) once training has finished.
``metrics.jsonl`` is append-only: a resume keeps every valid line and moves damaged lines and the
lines the resumed run supersedes to ``metrics.jsonl.damaged-<time>`` / ``.superseded-<time>``
(:func:`reconcile_log`); a fresh run in the same folder moves the old log to
``metrics.jsonl.previous-<time>``. Options out of range raise ValueError before anything runs; an
unusable checkpoint raises :class:`~.checkpoint.CheckpointError` naming the file.

Multi-process: ``torchrun --nproc_per_node=2 -m imatcher_core.experiments.cli train ...`` (gloo on CPU, NCCL on
CUDA): the model is wrapped in DistributedDataParallel, each rank reads its shard of every
epoch's order and the batch size is per process; rank 0 writes the logs and checkpoints.
"""

from __future__ import annotations

import argparse
import copy
import enum
import importlib
import json
import math
import os
import random
import time
import warnings
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from torch.utils.data import DataLoader, Dataset

from ..geometry import apply_transform
from ..matcher.config import SCORE_SCALES
from ..plugin.layer import DUSTBINS, GT_MATCHES, matching_layers, set_gt_matches
from ..precision import exact_matmul
from . import registry
from .argtypes import float_in, int_at_least
from .checkpoint import ADVICE as CHECKPOINT_ADVICE
from .checkpoint import (
    CheckpointError,
    atomic_torch_save,
    capture_rng_state,
    load_checkpoint,
    remove_stale_temporaries,
    restore_rng_state,
    save_checkpoint,
    state_fingerprint,
)
from .datasets import DataBundle, DataOptions, resolve_data
from .distributed import (
    DistInfo,
    EpochSampler,
    all_gather_objects,
    all_reduce_mean,
    barrier,
    broadcast_module_state,
    cleanup_distributed,
    init_distributed,
)

__all__ = [
    "CPU",
    "QUICK",
    "SIZES",
    "TrainConfig",
    "TrainResult",
    "add_arguments",
    "build_patched_model",
    "collate_pairs",
    "load_adapter",
    "load_init_checkpoint",
    "load_trained_model",
    "pose_loss",
    "run",
    "seed_everything",
    "size_of",
    "train",
]


#: The ``--quick`` preset: small clouds, a small synthetic TUD-L set and few epochs, so that a full
#: Sinkhorn-vs-iMatcher comparison finishes in minutes on 2 CPU cores. Sized for run time (never
#: tuned on the test pairs), except the matcher width: the paper's d (256 for DCP, 96 for RPMNet),
#: since DCP's d = 64 (a run-time choice until 0.2) lost at every IR budget on the validation split
#: (``benchmarks/issue16/effects_dcp.md``); LoGDesc keeps d = 64 for run time (the paper: 256; not
#: measured on a validation split). Per adapter: TrainConfig / DataOptions overrides.
QUICK: dict[str, dict[str, Any]] = {
    "dcp": {
        "train": {"epochs": 6, "batch_size": 8, "model_overrides": {"emb_dims": 64},
                  "matcher_config": {"feature_dim": 256, "k": 12}},
        "data": {"num_src": 192, "synth_train_frames": 60, "synth_test_frames": 15,
                 "synth_image_size": (320, 240), "max_rotation_deg": 45.0},
    },
    "rpmnet": {
        "train": {"epochs": 6, "batch_size": 8, "model_overrides": {"num_neighbors": 32},
                  "matcher_config": {"feature_dim": 96, "k": 12}},
        "data": {"num_src": 128, "num_tgt": 256, "synth_train_frames": 40, "synth_test_frames": 15,
                 "synth_image_size": (320, 240), "max_rotation_deg": 45.0},
    },
    "logdesc": {
        "train": {"epochs": 3, "batch_size": 4,
                  "model_overrides": {"L": 1, "num_keypoints": 64, "patch_points": 32},
                  "matcher_config": {"feature_dim": 64, "k": 12}},
        "data": {"synth_mvp_train": 32, "synth_mvp_test": 16, "synth_mvp_points": 256, "max_rotation_deg": 45.0},
    },
}

#: The ``--size cpu`` preset (the issue's "--preset cpu"), between ``quick`` (minutes) and the
#: adapter's paper preset (GPUs): <= 15 minutes of training per arm on 2 CPU cores. Against quick:
#: more epochs (DCP 10, RPMNet 15; quick 6) and 100 test pairs (not 60); the same training set,
#: backbones and the paper's matcher width (Table "Training parameters": DCP d = 256, RPMNet 96).
#:
#: How it was chosen. DCP's width on the validation split (``--eval-split val``, the issue-16 sweep,
#: ``benchmarks/issue16/effects_dcp.md``): d = 256 against quick's 64 raised every IR budget
#: significantly over 3 seeds (IR@250 +0.060, IR@500 +0.048, IR@1000 +0.036); no other change did.
#: RPMNet at d = 256 also did better on the validation split, 3 seeds, on the procedural objects
#: (``effects_rpmnet.md``) and on the real TUD-L models (``effects_rpmnet_real.md``), but the paper
#: gives RPMNet d = 96, so that stays and d = 256 is an option (``--matcher-d 256``). Epochs are what
#: the budget leaves: with 1 quiet thread (``benchmarks/sizes/time_epoch.py --size cpu``) the
#: iMatcher arm is the slower one, ~95 s per DCP epoch at d = 256 and ~60 s per RPMNet epoch at
#: d = 96, so 10 / 15 epochs are ~16 / ~15 min with 1 thread, less with both cores. Longer training
#: helps both arms on the validation split (the sweep's ``epochs30``, DCP d = 64, 3 seeds) but does not
#: fit this budget.
CPU: dict[str, dict[str, Any]] = {
    "dcp": {
        "train": {"epochs": 10, "batch_size": 8, "model_overrides": {"emb_dims": 64},
                  "matcher_config": {"feature_dim": 256, "k": 12}},
        "data": {"num_src": 192, "synth_train_frames": 60, "synth_test_frames": 25,
                 "synth_image_size": (320, 240), "max_rotation_deg": 45.0},
    },
    "rpmnet": {
        "train": {"epochs": 15, "batch_size": 8, "model_overrides": {"num_neighbors": 32},
                  "matcher_config": {"feature_dim": 96, "k": 12}},
        "data": {"num_src": 128, "num_tgt": 256, "synth_train_frames": 40, "synth_test_frames": 25,
                 "synth_image_size": (320, 240), "max_rotation_deg": 45.0},
    },
}

#: Named size presets (``--size NAME``; ``--quick`` is ``--size quick``): per adapter, TrainConfig /
#: DataOptions overrides applied before the command line's own options. Without one, the adapter's
#: paper preset is used (for GPUs).
SIZES: dict[str, dict[str, dict[str, Any]]] = {"quick": QUICK, "cpu": CPU}


def load_adapter(name: str | ModuleType) -> ModuleType:
    """The trainable adapter called ``name``, from the registry (a module is returned unchanged).

    Raises:
        ValueError: for a name the registry does not know, or an adapter without the trainer protocol
            (:data:`.registry.TRAINER_PROTOCOL`); the message lists the trainable adapters.
    """
    if isinstance(name, ModuleType):
        return name
    if name not in registry.adapter_names():
        raise ValueError(f"unknown adapter {name!r}; valid adapters: {registry.trainable_adapters()}")
    module = registry.get_adapter(name)
    missing = registry.missing_for_training(module)
    if missing:
        raise ValueError(f"adapter {name!r} cannot be trained (it lacks {', '.join(missing)}); "
                         f"valid adapters: {registry.trainable_adapters()}")  # fmt: skip
    return module


def __getattr__(name: str) -> Any:
    """``ADAPTERS``, deprecated: the trainable adapters' names -> modules, from the registry."""
    if name == "ADAPTERS":
        warnings.warn("imatcher_core.experiments.train.ADAPTERS is deprecated; use "
                      "imatcher_core.experiments.registry.trainable_adapters()", DeprecationWarning, stacklevel=2)
        return {n: registry.get_adapter(n).__name__ for n in registry.trainable_adapters()}
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


@dataclass
class TrainConfig:
    """Everything a training run depends on (``None`` = the adapter preset's value)."""

    adapter: str = "dcp"  # "dcp", "rpmnet" or "logdesc"
    matcher: str = "imatcher"  # "imatcher", "sinkhorn" (or "softmax": DCP's own head)
    preset: str = "tudl"  # the adapter's PRESETS key (paper table row; LoGDesc: "mvp")
    init_checkpoint: str | None = None  # backbone weights loaded (strict=False) before training starts
    data: str | None = None  # tudl:PATH | mvp:PATH | synthetic-tudl | synthetic-mvp (None: synthetic-tudl)
    data_options: DataOptions = field(default_factory=DataOptions)
    epochs: int | None = None  # preset: TUD-L DCP 20, RPMNet 30
    batch_size: int | None = None  # per process; preset: 16
    lr: float | None = None  # preset: 1e-4
    lr_decay: float = 0.95  # exponential decay factor (GeoTransformer's 0.95)
    lr_decay_every: int = 1  # epochs between decays (paper: 1 on 3DMatch, 4 on KITTI)
    weight_decay: float | None = None  # preset: 0
    grad_clip: float | None = None  # max gradient norm, None for no clipping
    gap_threshold: float | None = None  # GT match radius of the gap loss (data units); None: preset, else the
    # data's default (data_stats.default_match_radius: gap_radius_factor x the median GT distance to the nearest
    # target point)
    gap_radius_factor: float = 2.0  # ours (no upstream value): data_stats.RADIUS_FACTOR; 1.0 won on the validation
    # split for DCP and RPMNet (benchmarks/issue16), the published tables used 2.0
    gap_margin: float | None = None  # MDGAT gap; preset: 0.5
    pose_loss_weight: float = 0.0  # add the baseline's own pose loss with this weight
    matcher_config: dict[str, Any] = field(default_factory=dict)  # IMatcherConfig overrides (d, k, ablation switches,
    # score_scale, use_gt_in_training: False warps with the predicted pre-alignment in training, ours; CLI --train-warp)
    gt_matches: str = "nearest"  # GT matches of the gap loss (plugin.layer.GT_MATCHES): "nearest" (MDGAT's, default)
    # or "mutual" (ours: mutual nearest pairs only); both arms (any matcher with a MatchingLayer)
    imatcher_dustbin: str = "unassigned"  # dustbin of the iMatcher's gap loss (plugin.layer.DUSTBINS): "unassigned"
    # (default: log(1 - sum S)), ours "learned" (a learned scalar bin_score) or "none" (no dustbin); iMatcher only
    estimator: str = "default"  # evaluation pose: "default" (per matcher), "mutual_top1" or "native" (adapter.patch)
    ablation: str | None = None  # paper ablation row "a".."e" (iMatcher only)
    model_overrides: dict[str, Any] = field(default_factory=dict)  # build_model overrides (emb_dims, ...)
    seed: int = 0
    device: str = "auto"  # "auto", "cpu", "cuda", "cuda:1", ...
    out_dir: str = "runs/train"
    resume: bool = False  # continue from out_dir/checkpoints/last.pt when present
    save_every_steps: int | None = None  # also checkpoint every N steps inside an epoch
    stop_after_epochs: int | None = None  # stop (as if killed) after this many epochs in total
    stop_after_steps: int | None = None  # stop (as if killed) after this many global steps
    num_workers: int = 0
    progress: bool = True  # tqdm bars (rank 0 only)
    cache_dir: str | None = None  # where synthetic sets are generated
    threads: int | None = None  # torch intra-op threads (None: torch's default); 1 avoids oversubscription

    def to_dict(self) -> dict[str, Any]:
        """A JSON-compatible dict (the ``config`` of ``config.json`` and of checkpoints)."""
        d = asdict(self)
        d["data_options"] = self.data_options.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        """The config :meth:`to_dict` gave (unknown keys are ignored)."""
        d = dict(d)
        opts = dict(d.pop("data_options", {}) or {})
        if "synth_image_size" in opts:
            opts["synth_image_size"] = tuple(opts["synth_image_size"])
        known = {f.name for f in fields(cls)}
        return cls(data_options=DataOptions(**opts), **{k: v for k, v in d.items() if k in known})


@dataclass
class TrainResult:
    """What :func:`train` returns: the model, the configuration and values used, the log and where it all is."""

    model: nn.Module  # the trained (patched) model, on the training device
    config: TrainConfig
    resolved: dict[str, Any]  # the preset values actually used (epochs, batch size, lr, ...)
    history: list[dict[str, Any]]  # the metrics.jsonl records
    out_dir: Path
    finished: bool  # False when stopped by stop_after_*
    backbone_fingerprint: str  # hash of the initial (pre-training) backbone weights
    epochs_run: int = 0  # epochs trained by this call (0: the run had already finished)


# ---------------------------------------------------------------------------------------------- helpers


def seed_everything(seed: int) -> None:
    """Seed python's ``random``, numpy's global stream and torch."""
    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002 - seed the legacy global stream third-party code uses
    torch.manual_seed(seed)


def collate_pairs(items: list[dict[str, Any]]) -> dict[str, Any]:
    """Stack the tensors of dataset items; other values become lists."""
    out: dict[str, Any] = {}
    for key in items[0]:
        vals = [it[key] for it in items]
        out[key] = torch.stack(vals) if isinstance(vals[0], Tensor) else vals
    return out


def _preset(adapter: ModuleType, name: str) -> Any:
    presets = adapter.PRESETS
    if name not in presets:
        raise ValueError(f"unknown preset {name!r} for {adapter.__name__}; valid presets: {sorted(presets)}")
    return presets[name]


def _check_ranges(cfg: TrainConfig, hp: dict[str, Any]) -> None:
    """Raise ValueError naming the first option out of range (the CLI's parser checks the same ranges)."""
    positive = {"epochs": hp["epochs"], "batch_size": hp["batch_size"], "lr_decay_every": hp["lr_decay_every"],
                "save_every_steps": cfg.save_every_steps, "stop_after_epochs": cfg.stop_after_epochs,
                "stop_after_steps": cfg.stop_after_steps, "threads": cfg.threads}  # fmt: skip
    for name, value in positive.items():
        if value is not None and (isinstance(value, bool) or int(value) != value or value < 1):
            raise ValueError(f"{name} must be a positive integer, got {value!r}")
    if int(cfg.num_workers) != cfg.num_workers or cfg.num_workers < 0:
        raise ValueError(f"num_workers must be an integer >= 0, got {cfg.num_workers!r}")
    checks = [("lr", hp["lr"], 0.0, False),
              ("gap_margin", hp["gap_margin"], 0.0, True), ("weight_decay", hp["weight_decay"], 0.0, True),
              ("pose_loss_weight", float(cfg.pose_loss_weight), 0.0, True)]  # fmt: skip
    if hp["gap_threshold"] is not None:  # None: chosen from the data's point density
        checks.append(("gap_threshold", hp["gap_threshold"], 0.0, False))
    checks.append(("gap_radius_factor", float(cfg.gap_radius_factor), 0.0, False))
    if cfg.grad_clip is not None:
        checks.append(("grad_clip", float(cfg.grad_clip), 0.0, False))
    for name, value, low, closed in checks:
        if not math.isfinite(value) or value < low or (value == low and not closed):
            raise ValueError(f"{name} must be a finite number {'>=' if closed else '>'} {low:g}, got {value!r}")
    if not (0.0 < hp["lr_decay"] <= 1.0):
        raise ValueError(f"lr_decay must be in (0, 1], got {hp['lr_decay']!r}")
    if cfg.imatcher_dustbin not in DUSTBINS:
        raise ValueError(f"imatcher_dustbin must be one of {list(DUSTBINS)}, got {cfg.imatcher_dustbin!r}")
    if cfg.gt_matches not in GT_MATCHES:
        raise ValueError(f"gt_matches must be one of {list(GT_MATCHES)}, got {cfg.gt_matches!r}")


def _optional_float(value: Any) -> float | None:
    return None if value is None else float(value)


def resolve_hparams(cfg: TrainConfig, adapter: ModuleType) -> dict[str, Any]:
    """The preset values with the config's overrides applied.

    Raises:
        ValueError: an option out of range (epochs, batch size, lr_decay_every, save_every_steps,
            stop_after_*, threads < 1; lr, gap_threshold, grad_clip <= 0; lr_decay outside (0, 1]; ...).
    """
    p = _preset(adapter, cfg.preset)
    hp = {
        "epochs": int(cfg.epochs if cfg.epochs is not None else p.epochs),
        "batch_size": int(cfg.batch_size if cfg.batch_size is not None else p.batch_size),
        "lr": float(cfg.lr if cfg.lr is not None else p.lr),
        "weight_decay": float(cfg.weight_decay if cfg.weight_decay is not None else getattr(p, "weight_decay", 0.0)),
        "gap_threshold": _optional_float(cfg.gap_threshold if cfg.gap_threshold is not None
                                         else getattr(p, "match_threshold", None)),  # None: from the data
        "gap_margin": float(cfg.gap_margin if cfg.gap_margin is not None else getattr(p, "gap_margin", 0.5)),
        "lr_decay": float(cfg.lr_decay),
        "lr_decay_every": int(cfg.lr_decay_every),
    }
    _check_ranges(cfg, hp)
    return hp


def data_options_for(cfg: TrainConfig) -> DataOptions:
    """The config's data options completed for the adapter.

    An adapter's optional ``DATA_OPTIONS`` dict overrides the options it needs (LoGDesc:
    ``mvp_points=None``, the full clouds, since it samples its keypoints itself).
    RPMNet: normals on (its PPF features need them). DCP: an unset ``num_tgt`` equals ``num_src``,
    because learning3d's ``DCP.forward`` subtracts the two clouds' feature maps (its ``r`` output)
    and so needs clouds of one size (DiffusionReg's own DCP takes 512 scan / 1024 model points).
    """
    opts = cfg.data_options
    forced = getattr(load_adapter(cfg.adapter), "DATA_OPTIONS", {})  # e.g. LoGDesc: full clouds
    if forced:
        opts = replace(opts, **forced)
    if cfg.adapter == "rpmnet" and not opts.normals:
        opts = replace(opts, normals=True)
    if opts.num_tgt is None:
        opts = replace(opts, num_tgt=opts.num_src if cfg.adapter == "dcp" else 1024)
    return opts


def matcher_options(cfg: TrainConfig) -> dict[str, Any]:
    """The keyword arguments given to ``adapter.patch`` (ablation switches included).

    ``cfg.imatcher_dustbin`` becomes ``dustbin=`` when it is not the default (iMatcher only).
    """
    opts = dict(cfg.matcher_config)
    if cfg.ablation is not None:
        if cfg.matcher != "imatcher":
            raise ValueError("ablation rows apply to the iMatcher only (matcher='imatcher')")
        from ..matcher import ABLATIONS

        if cfg.ablation not in ABLATIONS:
            raise ValueError(f"unknown ablation row {cfg.ablation!r}; valid rows: {sorted(ABLATIONS)}")
        opts.update(ABLATIONS[cfg.ablation])
    if cfg.matcher != "imatcher":
        return {}  # the Sinkhorn / softmax matchers take no iMatcher options
    if cfg.imatcher_dustbin not in DUSTBINS:
        raise ValueError(f"imatcher_dustbin must be one of {list(DUSTBINS)}, got {cfg.imatcher_dustbin!r}")
    if cfg.imatcher_dustbin != DUSTBINS[0]:
        opts["dustbin"] = cfg.imatcher_dustbin
    return opts


def _warm_imports(adapter: ModuleType) -> None:
    """Import the adapter's warm-up modules (:func:`.registry.warm_imports`) before seeding.

    Some imports build default modules and consume the RNG (learning3d's does), which would
    otherwise make the first model built in a process differ from later ones.
    """
    for module in registry.warm_imports(adapter):
        try:
            importlib.import_module(module)
        except ImportError:  # an optional dependency that is not installed
            pass


def build_patched_model(cfg: TrainConfig, adapter: ModuleType | None = None) -> tuple[nn.Module, str]:
    """Build the backbone under ``seed``, then patch in the matcher under ``seed + 1``.

    Returns:
        ``(model, fingerprint of the backbone's initial weights)``; the model is on the CPU.
    """
    adapter = load_adapter(adapter or cfg.adapter)
    _warm_imports(adapter)
    seed_everything(cfg.seed)
    net = adapter.build_model(cfg.preset, **cfg.model_overrides)
    fingerprint = state_fingerprint(net.state_dict())
    torch.manual_seed(cfg.seed + 1)
    estimator = {} if cfg.estimator == "default" else {"estimator": cfg.estimator}
    adapter.patch(net, cfg.matcher, preset=cfg.preset, **estimator, **matcher_options(cfg))
    set_gt_matches(net, cfg.gt_matches)  # "nearest" (the layers' default) needs no MatchingLayer
    return net, fingerprint


def _init_state_dict(obj: Any, path: str) -> dict[str, Tensor]:
    """The state dict a checkpoint file holds: raw, or under ``model`` / ``state_dict`` / ``net``."""
    for key in ("model", "state_dict", "net"):
        if isinstance(obj, dict) and isinstance(obj.get(key), dict):
            obj = obj[key]
            break
    if not isinstance(obj, dict) or not obj or not all(isinstance(v, Tensor) for v in obj.values()):
        raise CheckpointError(f"--init {path}: no state dict of tensors (raw, or under 'model', 'state_dict' or "
                              "'net')")  # fmt: skip
    prefix = "module."  # saved from a DataParallel / DistributedDataParallel (LoGDesc's published weights)
    if all(k.startswith(prefix) for k in obj):
        obj = {k[len(prefix):]: v for k, v in obj.items()}
    return obj


def load_init_checkpoint(net: nn.Module, path: str | Path, report: bool = True) -> dict[str, list[str]]:
    """Load backbone weights (e.g. a published checkpoint) into a patched model, ``strict=False``.

    The checkpoint may be a raw state dict or hold one under ``model`` / ``state_dict`` / ``net``;
    a ``module.`` prefix on every key (a parallel wrapper's) is removed. The matcher's weights are
    expected to be missing (a backbone checkpoint has none); one message (a warning, when
    ``report``) says how many tensors were loaded, which matcher weights were missing and anything
    else missing or unexpected.

    Returns:
        ``{"loaded", "missing_matcher", "missing", "unexpected"}``: key lists.

    Raises:
        CheckpointError: an unreadable file, no state dict, or a tensor whose shape does not fit.
    """
    from ..plugin.patching import AdapterWeightsNotLoadedWarning, get_patch, unwrap_parallel

    path = str(path)
    try:
        raw = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:
        raise CheckpointError(f"--init {path}: cannot read it ({' '.join(str(err).split())[:200]})") from err
    state = _init_state_dict(raw, path)
    root = unwrap_parallel(net)
    record = get_patch(root)
    own = root.state_dict()
    prefixes = tuple(record.root_prefixes) if record is not None and record.root_prefixes else ("imatcher.",)
    wrong = [f"{k} {tuple(v.shape)} vs {tuple(own[k].shape)}" for k, v in state.items()
             if k in own and tuple(v.shape) != tuple(own[k].shape)]  # fmt: skip
    if wrong:
        raise CheckpointError(f"--init {path}: {len(wrong)} tensor(s) of another shape, e.g. {wrong[:3]}")
    with warnings.catch_warnings():  # the patch's own "adapter weights not loaded" warning: reported below, once
        warnings.simplefilter("ignore", AdapterWeightsNotLoadedWarning)
        result = root.load_state_dict(state, strict=False)
    matcher_keys = [k for k in result.missing_keys if k.startswith(prefixes)]
    other_missing = [k for k in result.missing_keys if k not in set(matcher_keys)]
    out = {"loaded": [k for k in state if k in own], "missing_matcher": matcher_keys, "missing": other_missing,
           "unexpected": list(result.unexpected_keys)}  # fmt: skip
    if report:
        msg = (f"--init {path}: loaded {len(out['loaded'])} tensor(s); {len(matcher_keys)} iMatcher weight(s) missing "
               f"(expected: a backbone checkpoint has none, they keep their initialisation)")  # fmt: skip
        if other_missing:
            msg += f"; {len(other_missing)} other weight(s) missing: {other_missing[:10]}"
        if out["unexpected"]:
            msg += f"; {len(out['unexpected'])} unexpected key(s) ignored: {out['unexpected'][:10]}"
        warnings.warn(msg, stacklevel=2)
    return out


def _estimate(adapter: ModuleType, net: nn.Module, batch: dict[str, Any], device: torch.device) -> Tensor:
    src = batch["src"].to(device)
    tgt = batch["tgt"].to(device)
    kwargs = {}
    if "src_normals" in batch:
        kwargs = {"src_normals": batch["src_normals"].to(device), "tgt_normals": batch["tgt_normals"].to(device)}
    return adapter.estimate(net, src, tgt, **kwargs)


def pose_loss(adapter_name: str, T_est: Tensor, T_gt: Tensor, src: Tensor) -> Tensor:
    """The baseline's own pose loss.

    * DCP: ``MSE(R_estᵀ R_gt, I) + MSE(t_est, t_gt)`` (WangYueFt/dcp).
    * RPMNet: mean L1 distance between the source moved by the estimate and by the GT
      (yewzijian/RPMNet, without its Sinkhorn-specific inlier term).
    """
    if adapter_name == "dcp":
        eye = torch.eye(3, dtype=T_est.dtype, device=T_est.device).expand(T_est.shape[0], 3, 3)
        rot = exact_matmul(T_est[:, :3, :3].transpose(1, 2), T_gt[:, :3, :3])
        return nn.functional.mse_loss(rot, eye) + nn.functional.mse_loss(T_est[:, :3, 3], T_gt[:, :3, 3])
    return (apply_transform(T_est, src) - apply_transform(T_gt, src)).abs().mean()


class _TrainStep(nn.Module):
    """One forward of the training objective, as a module so that DDP can wrap it."""

    def __init__(self, net: nn.Module, adapter: ModuleType, adapter_name: str, threshold: float, margin: float,
                 pose_weight: float) -> None:  # fmt: skip
        super().__init__()
        self.net = net
        self._adapter = adapter
        self._name = adapter_name
        self.threshold, self.margin, self.pose_weight = threshold, margin, pose_weight

    def forward(self, batch: dict[str, Any]) -> tuple[Tensor, Tensor, Tensor]:
        device = next(self.net.parameters()).device
        gt = batch["transform"].to(device)
        self._adapter.set_ground_truth(self.net, gt)
        T_est = _estimate(self._adapter, self.net, batch, device)
        gap = self._adapter.gap_loss(self.net, gt, self.threshold, margin=self.margin)
        if self.pose_weight > 0:
            pose = pose_loss(self._name, T_est, gt, batch["src"].to(device))
        else:
            pose = gap.new_zeros(())
        return gap + self.pose_weight * pose, gap.detach(), pose.detach()


def _grads_finite(params: list[nn.Parameter]) -> bool:
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return True
    return bool(torch.stack([torch.isfinite(g).all() for g in grads]).all())


def _log_record(line: str) -> dict[str, Any] | None:
    """The ``metrics.jsonl`` record of one line, or None for a damaged line (not JSON, no valid ``epoch``)."""
    try:
        rec = json.loads(line)
    except json.JSONDecodeError:  # a line cut by a kill, or edited by hand
        return None
    if not isinstance(rec, dict):
        return None
    epoch = rec.get("epoch")
    if not isinstance(epoch, int) or isinstance(epoch, bool) or epoch < 1:
        return None
    return rec


def _set_aside(path: Path, kind: str, lines: list[str]) -> Path:
    """Write ``lines`` (verbatim) to a new ``<path>.<kind>-<time>`` next to ``path``; returns it."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    target = path.with_name(f"{path.name}.{kind}-{stamp}")
    n = 1
    while target.exists():
        target = path.with_name(f"{path.name}.{kind}-{stamp}-{n}")
        n += 1
    target.write_text("".join(line + "\n" for line in lines))
    return target


def _numbers(lines: list[tuple[int, str]]) -> str:
    return ", ".join(str(n) for n, _ in lines)


def reconcile_log(path: Path, epochs_done: int) -> list[dict[str, Any]]:
    """Resume: the records of ``metrics.jsonl`` up to the checkpoint's epoch; nothing is ever deleted.

    Every valid line of an epoch ``<= epochs_done`` stays in the log (one per epoch, in epoch order;
    of two lines of one epoch the later one stays). Lines are set aside, verbatim, in files next to
    the log, with a warning naming their line numbers and the file:

    * a damaged line (not JSON, or no positive integer ``epoch``) -> ``metrics.jsonl.damaged-<time>``;
    * a line of an epoch after the checkpoint (written between the checkpoint and a kill: the resumed
      run trains that epoch again and writes its record anew), or the earlier of two lines of one
      epoch -> ``metrics.jsonl.superseded-<time>``.

    So readers of ``metrics.jsonl`` see at most one record per epoch. The aside files are written
    before the log is replaced (atomically), so a crash in between duplicates lines, never loses them.

    Returns:
        The records kept, in epoch order.
    """
    if not path.exists():
        return []
    text = path.read_text(errors="replace")
    damaged: list[tuple[int, str]] = []
    superseded: list[tuple[int, str]] = []
    by_epoch: dict[int, tuple[int, str, dict[str, Any]]] = {}
    for number, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line:
            continue
        rec = _log_record(line)
        if rec is None:
            damaged.append((number, line))
        elif rec["epoch"] > epochs_done:
            superseded.append((number, line))
        else:
            if rec["epoch"] in by_epoch:
                superseded.append(by_epoch[rec["epoch"]][:2])
            by_epoch[rec["epoch"]] = (number, line, rec)
    kept = [by_epoch[e] for e in sorted(by_epoch)]
    changed = bool(damaged or superseded) or [n for n, _, _ in kept] != sorted(n for n, _, _ in kept)
    if not changed and (not text or text.endswith("\n")):
        return [rec for _, _, rec in kept]
    notes = []
    if damaged:
        aside = _set_aside(path, "damaged", [line for _, line in damaged])
        notes.append(f"damaged line(s) {_numbers(damaged)} set aside in {aside}")
    if superseded:
        aside = _set_aside(path, "superseded", [line for _, line in sorted(superseded)])
        notes.append(f"line(s) {_numbers(sorted(superseded))} superseded by the resumed run (epochs after the "
                     f"checkpoint's {epochs_done}, or a second line of one epoch) set aside in {aside}")  # fmt: skip
    absent = [e for e in range(1, epochs_done + 1) if e not in by_epoch]
    if absent:
        notes.append(f"epoch(s) {', '.join(map(str, absent))} have no valid record in the log")
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text("".join(line + "\n" for _, line, _ in kept))
    os.replace(tmp, path)
    if notes:
        warnings.warn(f"{path}: " + "; ".join(notes), stacklevel=2)
    return [rec for _, _, rec in kept]


def _comparable(cfg: dict[str, Any]) -> dict[str, Any]:
    """The config entries that must match for a resume to continue the same run."""
    ignore = {"resume", "out_dir", "stop_after_epochs", "stop_after_steps", "progress", "num_workers",
              "cache_dir", "device", "save_every_steps", "threads", "estimator"}  # fmt: skip
    cfg = {"imatcher_dustbin": DUSTBINS[0], "gap_radius_factor": 2.0, "gt_matches": GT_MATCHES[0],
           **cfg}  # from before the options: their defaults
    return {k: v for k, v in cfg.items() if k not in ignore}


def make_loader(
    ds: Dataset, batch_size: int, sampler: EpochSampler | None, num_workers: int, seed: int = 0
) -> DataLoader:
    return DataLoader(
        ds,
        generator=torch.Generator().manual_seed(seed),
        batch_size=batch_size,
        sampler=sampler,
        shuffle=False,
        num_workers=num_workers,
        collate_fn=collate_pairs,
        drop_last=False,
    )


# ---------------------------------------------------------------------------------------------- train


@dataclass
class _Run:
    """The state of one training run, shared by its steps (set-up, resume, epoch, step, checkpoint).

    The counters (``start_*``, ``global_step``), ``epoch_sums`` and ``history`` change as the run goes.
    """

    cfg: TrainConfig
    adapter: ModuleType
    info: DistInfo
    hp: dict[str, Any]
    out: Path
    cfg_dict: dict[str, Any]
    bundle: DataBundle
    net: nn.Module
    fingerprint: str
    params: list[nn.Parameter]
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LRScheduler
    start_epoch: int = 0
    start_step: int = 0
    global_step: int = 0
    epoch_sums: dict[str, float] = field(default_factory=dict)
    history: list[dict[str, Any]] = field(default_factory=list)
    resumed: bool = False

    @property
    def device(self) -> torch.device:
        """The training device of this process."""
        return self.info.device

    @property
    def ckpt_path(self) -> Path:
        """``<out>/checkpoints/last.pt``."""
        return self.out / "checkpoints" / "last.pt"

    @property
    def log_path(self) -> Path:
        """``<out>/metrics.jsonl``."""
        return self.out / "metrics.jsonl"

    @property
    def model_path(self) -> Path:
        """``<out>/model.pt``, written once training has finished."""
        return self.out / "model.pt"

    def result(self, finished: bool, epochs_run: int = 0) -> TrainResult:
        """The :class:`TrainResult` of the run as it stands."""
        return TrainResult(self.net, self.cfg, self.hp, self.history, self.out, finished, self.fingerprint,
                           epochs_run)  # fmt: skip


def _set_up(cfg: TrainConfig, data: DataBundle | None, adapter: ModuleType | None,
            dist_info: DistInfo | None) -> _Run:  # fmt: skip
    """Set-up: threads, process group, hyper-parameters, output folder, data, model and optimizer.

    The data is resolved before the model is built, so that resolving it does not consume the RNG
    streams a resumed run restores afterwards.
    """
    adapter_mod = load_adapter(adapter or cfg.adapter)
    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))
    info = dist_info or init_distributed(cfg.device)
    hp = resolve_hparams(cfg, adapter_mod)
    out = Path(cfg.out_dir)
    if info.is_main:
        out.mkdir(parents=True, exist_ok=True)
    cfg_dict = cfg.to_dict()
    bundle = data or resolve_data(cfg.data, data_options_for(cfg), seed=cfg.seed, cache_dir=cfg.cache_dir)
    if hp["gap_threshold"] is None:  # the data's default radius (point density), see .data_stats
        from .data_stats import default_match_radius

        hp["gap_threshold"] = default_match_radius(bundle.train, factor=cfg.gap_radius_factor)
    net, fingerprint = build_patched_model(cfg, adapter_mod)
    if cfg.init_checkpoint:
        load_init_checkpoint(net, cfg.init_checkpoint, report=info.is_main)
    net.to(info.device)
    params = [p for p in net.parameters() if p.requires_grad]
    optimizer = torch.optim.Adam(params, lr=hp["lr"], weight_decay=hp["weight_decay"])
    scheduler = torch.optim.lr_scheduler.ExponentialLR(optimizer, gamma=hp["lr_decay"])
    return _Run(cfg, adapter_mod, info, hp, out, cfg_dict, bundle, net, fingerprint, params, optimizer, scheduler)


def _resume(run: _Run) -> None:
    """Resume: restore model, optimizer, scheduler, counters and RNG states from ``last.pt``.

    The RNG states are the checkpointing rank's own when the world size is unchanged; with another
    world size each rank continues with a fresh, still deterministic stream. The log is reconciled by
    :func:`reconcile_log`: lines of epochs after the checkpoint (a kill between the two writes) and
    damaged lines are set aside in files next to it, never deleted.

    Raises:
        ValueError: when the checkpoint belongs to a run with another configuration.
        CheckpointError: (a ValueError) an unreadable checkpoint, one without an entry a resume needs,
            weights of another model, or an epoch beyond the configured epochs; the message names the
            file and says what to do.
    """
    cfg, info = run.cfg, run.info
    path = run.ckpt_path
    ckpt = load_checkpoint(path, map_location=run.device)
    missing = [k for k in ("model", "optimizer", "scheduler", "epoch", "step_in_epoch", "global_step", "rng")
               if k not in ckpt]  # fmt: skip
    if missing:
        raise CheckpointError(f"checkpoint {path} has no {', '.join(map(repr, missing))} entry (edited by hand, or "
                              f"not written by imatcher train): {CHECKPOINT_ADVICE}")  # fmt: skip
    if _comparable(json.loads(json.dumps(ckpt.get("config", {})))) != _comparable(json.loads(json.dumps(run.cfg_dict))):
        raise ValueError(
            f"{run.ckpt_path} belongs to a run with another configuration; use a new out_dir or the same options"
        )
    counters = [ckpt["epoch"], ckpt["step_in_epoch"], ckpt["global_step"]]
    if not all(isinstance(c, int) and not isinstance(c, bool) and c >= 0 for c in counters):
        raise CheckpointError(f"checkpoint {path} has invalid counters (epoch, step_in_epoch, global_step) = "
                              f"{tuple(counters)}: {CHECKPOINT_ADVICE}")  # fmt: skip
    epochs = run.hp["epochs"]
    if counters[0] > epochs or (counters[0] == epochs and counters[1] > 0):
        raise CheckpointError(f"checkpoint {path} is at epoch {counters[0]} (step {counters[1]}) but the run is "
                              f"configured for {epochs} epoch(s): {CHECKPOINT_ADVICE}")  # fmt: skip
    own, theirs = set(run.net.state_dict()), set(ckpt["model"])
    if own != theirs:
        lacking, extra_keys = sorted(own - theirs), sorted(theirs - own)
        raise CheckpointError(
            f"checkpoint {path} holds the weights of another model ({len(lacking)} key(s) missing, e.g. "
            f"{lacking[:3]}; {len(extra_keys)} unexpected, e.g. {extra_keys[:3]}): {CHECKPOINT_ADVICE}"
        )
    try:
        run.net.load_state_dict(ckpt["model"])
        run.optimizer.load_state_dict(ckpt["optimizer"])
        run.scheduler.load_state_dict(ckpt["scheduler"])
    except (RuntimeError, ValueError, KeyError, TypeError) as err:
        reason = " ".join(str(err).split())[:300]
        raise CheckpointError(f"checkpoint {path} does not fit this model and optimizer ({reason}): "
                              f"{CHECKPOINT_ADVICE}") from err  # fmt: skip
    run.start_epoch, run.start_step, run.global_step = counters
    extra = ckpt.get("extra", {})
    run.epoch_sums = dict(extra.get("epoch_sums", {}))
    run.fingerprint = extra.get("backbone_fingerprint", run.fingerprint)
    per_rank = ckpt.get("rng_per_rank")
    if per_rank is not None and len(per_rank) == info.world_size:
        restore_rng_state(per_rank[info.rank])
    elif info.world_size == 1:
        restore_rng_state(ckpt["rng"])
    else:  # another world size: continue with a fresh, still deterministic, per-rank stream
        seed_everything(cfg.seed * 1000 + run.start_epoch * 10 + info.rank)
    run.resumed = True
    if info.is_main:
        run.history = reconcile_log(run.log_path, run.start_epoch)


def _start_fresh(run: _Run) -> None:
    """A new run: set an old ``metrics.jsonl`` aside (``metrics.jsonl.previous-<time>``), write ``config.json``.

    Rank 0 only. The old log is moved, not deleted, with a warning naming where it went.
    """
    if run.info.is_main:
        if run.log_path.exists():
            stamp = time.strftime("%Y%m%d-%H%M%S")
            aside = run.log_path.with_name(f"{run.log_path.name}.previous-{stamp}")
            n = 1
            while aside.exists():
                aside = run.log_path.with_name(f"{run.log_path.name}.previous-{stamp}-{n}")
                n += 1
            os.replace(run.log_path, aside)
            warnings.warn(f"{run.log_path} of an earlier run in {run.out} was moved to {aside} (a new run starts "
                          "there; use --resume to continue the earlier one)", stacklevel=2)  # fmt: skip
        (run.out / "config.json").write_text(json.dumps(
            {"config": run.cfg_dict, "resolved": run.hp, "backbone_fingerprint": run.fingerprint}, indent=1))


def _start(run: _Run) -> None:
    """Resume from ``last.pt`` when asked and present, else start fresh; then seed each rank of a new run.

    A new multi-process run seeds each rank differently (dropout etc. differ) but reproducibly.
    First (rank 0) the temporary files that killed checkpoint / model writes left in the output
    folder are removed.
    """
    if run.info.is_main:
        removed = [f for target in (run.ckpt_path, run.model_path) for f in remove_stale_temporaries(target)]
        if removed:
            warnings.warn(f"removed {len(removed)} temporary file(s) left by interrupted checkpoint writes: "
                          f"{', '.join(str(f) for f in removed)}", stacklevel=2)  # fmt: skip
    if run.cfg.resume and run.ckpt_path.exists():
        _resume(run)
    else:
        _start_fresh(run)
    if not run.resumed and run.info.world_size > 1:
        torch.manual_seed(run.cfg.seed * 1000 + 7 + run.info.rank)


def _step_module(run: _Run) -> nn.Module:
    """The training objective as a module, wrapped in DistributedDataParallel on several processes."""
    step_module: nn.Module = _TrainStep(run.net, run.adapter, run.cfg.adapter, run.hp["gap_threshold"],
                                        run.hp["gap_margin"], run.cfg.pose_loss_weight)  # fmt: skip
    if run.info.distributed:
        from torch.nn.parallel import DistributedDataParallel as DDP

        broadcast_module_state(run.net)
        step_module = DDP(
            step_module,
            device_ids=[run.device.index] if run.device.type == "cuda" else None,
            find_unused_parameters=True,
        )
    return step_module


def _checkpoint(run: _Run, epoch_done: int, step_in_epoch: int, sums: dict[str, float]) -> None:
    """Checkpoint: write ``last.pt`` atomically (rank 0) with every rank's RNG state.

    A collective: every rank must call it. ``epoch_done`` epochs and ``step_in_epoch`` steps of the
    next one are done; ``sums`` are that epoch's running sums.
    """
    states = all_gather_objects(capture_rng_state())
    if run.info.is_main:
        save_checkpoint(
            run.ckpt_path, model=run.net, optimizer=run.optimizer, scheduler=run.scheduler, epoch=epoch_done,
            step_in_epoch=step_in_epoch, global_step=run.global_step, config=run.cfg_dict, rng=states[0],
            rng_per_rank=states if run.info.world_size > 1 else None,
            extra={"epoch_sums": dict(sums), "backbone_fingerprint": run.fingerprint},
        )  # fmt: skip
    barrier()


def _step(run: _Run, step_module: nn.Module, batch: dict[str, Any]) -> Tensor:
    """Step: one optimizer step on ``batch``, skipped (on every rank) when the loss or a gradient is not finite.

    Adds the batch to ``run.epoch_sums`` and counts the step in ``run.global_step``.

    Returns:
        The ``(loss, gap loss, pose loss)`` of the batch, averaged over the ranks (float64).
    """
    run.optimizer.zero_grad(set_to_none=True)
    loss, gap, pose = step_module(batch)
    loss.backward()
    ok = _grads_finite(run.params) and bool(torch.isfinite(loss.detach()))
    if run.info.distributed:  # every rank must take the same decision
        ok = bool(all_reduce_mean(torch.tensor([float(ok)], device=run.device)).item() == 1.0)
    if ok:
        if run.cfg.grad_clip:
            torch.nn.utils.clip_grad_norm_(run.params, run.cfg.grad_clip)
        run.optimizer.step()
    stats = all_reduce_mean(torch.stack([loss.detach(), gap, pose]).double())
    _accumulate(run.epoch_sums, stats, ok, len(batch["src"]))
    run.global_step += 1
    return stats


def _accumulate(sums: dict[str, float], stats: Tensor, ok: bool, n: int) -> None:
    """Add one step of ``n`` pairs to an epoch's running sums (non-finite losses are left out)."""
    for key, val in zip(("loss", "gap_loss", "pose_loss"), stats.tolist()):
        if math.isfinite(val):
            sums[key] = sums.get(key, 0.0) + val * n
    sums["pairs"] = sums.get("pairs", 0.0) + n
    sums["finite_pairs"] = sums.get("finite_pairs", 0.0) + (n if ok else 0)
    sums["skipped_steps"] = sums.get("skipped_steps", 0.0) + (0 if ok else 1)


def _epoch_loader(run: _Run, sampler: EpochSampler, epoch: int, skip: int) -> DataLoader:
    """The loader of ``epoch``, past its first ``skip`` batches (a resumed epoch).

    A fresh loader per epoch with its own seeded generator: the global RNG is not consumed.
    """
    sampler.set_epoch(epoch, skip=skip * run.hp["batch_size"])
    if hasattr(run.bundle.train, "set_epoch"):
        run.bundle.train.set_epoch(epoch)
    return make_loader(run.bundle.train, run.hp["batch_size"], sampler, run.cfg.num_workers, seed=run.cfg.seed + epoch)


class _EpochEnd(enum.Enum):
    """How :func:`_epoch` ended."""

    COMPLETE = "complete"  # every batch done
    STOPPED = "stopped"  # stop_after_steps reached on the epoch's last batch: the epoch is complete
    INTERRUPTED = "interrupted"  # stop_after_steps reached inside the epoch (checkpointed there)


def _epoch(run: _Run, step_module: nn.Module, sampler: EpochSampler, epoch: int,
           batches_per_epoch: int) -> _EpochEnd:  # fmt: skip
    """Epoch: the steps of ``epoch`` (from ``run.start_step`` when it is the resumed one).

    Checkpoints every ``save_every_steps`` steps inside the epoch, and where ``stop_after_steps``
    stops the run inside the epoch.

    Returns:
        How the epoch ended (see :class:`_EpochEnd`).
    """
    from tqdm.auto import tqdm

    cfg = run.cfg
    skip = run.start_step if epoch == run.start_epoch else 0
    if skip == 0:
        run.epoch_sums = {}
    loader = _epoch_loader(run, sampler, epoch, skip)
    run.net.train()
    bar = tqdm(loader, total=len(loader), initial=0, desc=f"{cfg.matcher} epoch {epoch + 1}/{run.hp['epochs']}",
               disable=not (cfg.progress and run.info.is_main), leave=False, dynamic_ncols=True)  # fmt: skip
    step_in_epoch = skip
    stopped = False
    for batch in bar:
        stats = _step(run, step_module, batch)
        step_in_epoch += 1
        bar.set_postfix(loss=f"{stats[0].item():.4f}", lr=f"{run.optimizer.param_groups[0]['lr']:.2e}")
        if cfg.save_every_steps and run.global_step % cfg.save_every_steps == 0 and step_in_epoch < batches_per_epoch:
            _checkpoint(run, epoch, step_in_epoch, run.epoch_sums)
        if cfg.stop_after_steps is not None and run.global_step >= cfg.stop_after_steps:
            stopped = True
            break
    bar.close()
    if not stopped:
        return _EpochEnd.COMPLETE
    if step_in_epoch < batches_per_epoch:
        _checkpoint(run, epoch, step_in_epoch, run.epoch_sums)
        return _EpochEnd.INTERRUPTED
    return _EpochEnd.STOPPED


def _end_epoch(run: _Run, epoch: int, t_epoch: float) -> None:
    """After an epoch's steps: learning-rate decay, BatchNorm sync, the ``metrics.jsonl`` record, a checkpoint."""
    lr_used = run.optimizer.param_groups[0]["lr"]
    if (epoch + 1) % run.hp["lr_decay_every"] == 0:
        run.scheduler.step()
    if run.info.distributed:  # BatchNorm statistics: rank 0's for everybody
        broadcast_module_state(run.net)
    sums = run.epoch_sums
    pairs = max(sums.get("finite_pairs", 0.0), 1.0)
    record = {
        "epoch": epoch + 1,
        "global_step": run.global_step,
        "loss": sums.get("loss", float("nan")) / pairs,
        "gap_loss": sums.get("gap_loss", float("nan")) / pairs,
        "pose_loss": sums.get("pose_loss", float("nan")) / pairs,
        "lr": lr_used,
        "pairs": int(sums.get("pairs", 0)),
        "skipped_steps": int(sums.get("skipped_steps", 0)),
        "epoch_time_s": round(time.time() - t_epoch, 3),
        "world_size": run.info.world_size,
        "matcher": run.cfg.matcher,
    }
    bins = [float(layer.bin_score.detach()) for layer in matching_layers(run.net) if layer.bin_score is not None]
    if bins:  # imatcher_dustbin="learned": the learned dustbin score after the epoch
        record["bin_score"] = bins[0]
    if run.info.is_main:
        run.history.append(record)
        with run.log_path.open("a") as fh:
            fh.write(json.dumps(record) + "\n")
    _checkpoint(run, epoch + 1, 0, {})


def _finish_resumed(run: _Run) -> TrainResult:
    """A resumed run whose epochs were all done: write ``model.pt`` if a kill prevented it, train nothing."""
    if run.info.is_main and not run.model_path.exists():
        _save_final(run.model_path, run.net, run.cfg_dict, run.hp, run.fingerprint)
    return run.result(True)


def train(
    cfg: TrainConfig,
    *,
    data: DataBundle | None = None,
    adapter: ModuleType | None = None,
    dist_info: DistInfo | None = None,
) -> TrainResult:
    """Train one model (see the module docstring). Usable from Python; the CLI calls it.

    The steps: :func:`_set_up`, :func:`_start` (:func:`_resume` or :func:`_start_fresh`), then per
    epoch :func:`_epoch` (its :func:`_step` calls, :func:`_checkpoint` inside the epoch when asked)
    and :func:`_end_epoch` (log record and checkpoint), and ``model.pt`` once every epoch is done.

    Args:
        cfg: the run's configuration.
        data: already resolved datasets (default: ``resolve_data(cfg.data, ...)``).
        adapter: the adapter module (default: from ``cfg.adapter``).
        dist_info: the process group position (default: from the torchrun environment).

    Returns:
        A :class:`TrainResult`; when the run had already finished (``model.pt`` present and
        ``resume``), the trained model is loaded and returned without training.
    """
    run = _set_up(cfg, data, adapter, dist_info)
    _start(run)
    epochs = run.hp["epochs"]
    if run.resumed and run.start_epoch >= epochs:
        return _finish_resumed(run)
    sampler = EpochSampler(len(run.bundle.train), num_replicas=run.info.world_size, rank=run.info.rank, shuffle=True,
                           seed=cfg.seed)  # fmt: skip
    batches_per_epoch = math.ceil(sampler.per_rank / run.hp["batch_size"])
    step_module = _step_module(run)
    finished = True
    epochs_run = 0
    t_start = time.time()
    for epoch in range(run.start_epoch, epochs):
        t_epoch = time.time()
        end = _epoch(run, step_module, sampler, epoch, batches_per_epoch)
        if end is _EpochEnd.INTERRUPTED:
            finished = False
            break
        _end_epoch(run, epoch, t_epoch)
        epochs_run += 1
        if end is _EpochEnd.STOPPED or (cfg.stop_after_epochs is not None and epoch + 1 >= cfg.stop_after_epochs):
            finished = epoch + 1 >= epochs
            break
    if finished and run.info.is_main:
        _save_final(run.model_path, run.net, run.cfg_dict, run.hp, run.fingerprint,
                    train_time_s=time.time() - t_start)  # fmt: skip
    barrier()
    return run.result(finished, epochs_run)


def _save_final(path: Path, net: nn.Module, cfg: dict[str, Any], hp: dict[str, Any], fingerprint: str,
                train_time_s: float | None = None) -> None:  # fmt: skip
    atomic_torch_save(
        {"model": net.state_dict(), "config": cfg, "resolved": hp, "backbone_fingerprint": fingerprint,
         "train_time_s": train_time_s},
        path,
    )


def load_trained_model(path: str | Path, device: str | torch.device = "cpu") -> tuple[nn.Module, TrainConfig]:
    """Rebuild and load a model saved by :func:`train` (``model.pt``, or a checkpoint), ``weights_only``.

    Returns:
        ``(model in eval mode, its TrainConfig)``.
    """
    ckpt = load_checkpoint(path, map_location=device)
    cfg = TrainConfig.from_dict(ckpt["config"])
    net, _ = build_patched_model(cfg)
    net.load_state_dict(ckpt["model"])
    return net.to(device).eval(), cfg


# ---------------------------------------------------------------------------------------------- CLI

_POS = int_at_least(1)  # a positive count


def add_data_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("data")
    g.add_argument("--data", default=None,
                   help="tudl:PATH | mvp:PATH | synthetic-tudl | synthetic-mvp (default: synthetic-tudl)")
    g.add_argument("--cache-dir", default=None, help="where synthetic sets are generated (default ~/.cache/imatcher)")
    g.add_argument("--num-src", type=_POS, default=None, help="source points per pair (TUD-L default 512)")
    g.add_argument("--num-tgt", type=_POS, default=None, help="target points per pair (TUD-L default 1024)")
    g.add_argument("--mvp-points", type=_POS, default=None, help="MVP-RG keypoints per cloud (default 768)")
    g.add_argument("--train-split", default=None, help="tudl:PATH training split (default train_real)")
    g.add_argument("--test-split", default=None, help="tudl:PATH test split (default test)")
    g.add_argument("--max-train-pairs", type=_POS, default=None)
    g.add_argument("--max-test-pairs", type=_POS, default=None)
    g.add_argument("--synthetic-frames", type=_POS, nargs=2, default=None, metavar=("TRAIN", "TEST"),
                   help="frames per object of the synthetic TUD-L train/test sets")
    g.add_argument("--eval-split", choices=("test", "val"), default=None,
                   help="evaluate on the test split (default) or on a validation split carved from the training "
                   "data (held out of training; use it to choose settings)")
    g.add_argument("--val-fraction", type=float_in(0.0, 1.0, high_open=True), default=None,
                   help="share of each object's training instances held out by --eval-split val (default 0.2)")
    g.add_argument("--synthetic-models", default=None,
                   help="render these BOP model PLYs in the synthetic TUD-L set (e.g. the real TUD-L models)")


def add_model_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("model and optimisation")
    g.add_argument("--adapter", choices=registry.trainable_adapters(), default="dcp")
    g.add_argument("--preset", default=None, help="adapter preset (paper table row; default: the adapter's first, "
                   "tudl for DCP / RPMNet, mvp for LoGDesc)")
    g.add_argument("--init", default=None, metavar="CHECKPOINT",
                   help="load these backbone weights (strict=False: the matcher's are expected to be missing)")
    g.add_argument("--size", choices=sorted(SIZES), default=None,
                   help="size preset (see SIZES): quick (a CPU run in minutes) or cpu (<= 15 min per arm on 2 cores, "
                   "the paper's d, more epochs); the issue's '--preset cpu' is '--size cpu' "
                   "(--preset is the paper table row)")
    g.add_argument("--quick", action="store_true", help="the same as --size quick")
    g.add_argument("--epochs", type=_POS, default=None)
    g.add_argument("--batch-size", type=_POS, default=None, help="per process")
    g.add_argument("--lr", type=float_in(0.0), default=None)
    g.add_argument("--lr-decay", type=float_in(0.0, 1.0), default=0.95, help="in (0, 1]")
    g.add_argument("--lr-decay-every", type=_POS, default=1)
    g.add_argument("--grad-clip", type=float_in(0.0), default=None)
    g.add_argument("--gap-threshold", type=float_in(0.0), default=None,
                   help="GT match radius of the gap loss (default: from the data's point density, "
                   "see imatcher data-stats)")
    g.add_argument("--gap-radius-factor", type=float_in(0.0), default=None,
                   help="without --gap-threshold: the radius in units of the median GT nearest-target distance "
                   "(default 2, ours; 1 won on the validation split, benchmarks/issue16)")
    g.add_argument("--gap-margin", type=float_in(0.0, low_open=False), default=None)
    g.add_argument("--pose-loss-weight", type=float_in(0.0, low_open=False), default=0.0,
                   help="add the baseline's own pose loss")
    g.add_argument("--estimator", choices=("default", "mutual_top1", "native"), default="default",
                   help="evaluation pose of both arms: default (mutual top-1 + weighted Procrustes for the iMatcher, "
                   "the baseline's own for Sinkhorn), mutual_top1 or native (the baseline's own)")
    g.add_argument("--imatcher-dustbin", choices=DUSTBINS, default="unassigned",
                   help="dustbin of the iMatcher's gap loss in training: unassigned (default: the leftover mass "
                   "log(1 - sum S)), learned (ours: a learned scalar bin score) or none (ours: no dustbin, matched "
                   "points only as anchors)")
    g.add_argument("--gt-matches", choices=GT_MATCHES, default="nearest",
                   help="GT matches of the gap loss in training, both arms: nearest (MDGAT's, default: each point's "
                   "nearest GT neighbour within the radius) or mutual (ours: mutual nearest pairs only)")
    g.add_argument("--train-warp", choices=("gt", "predicted"), default=None,
                   help="iMatcher repositioning warp in training: gt (the paper, default) or predicted (ours: the "
                   "guided-Procrustes estimate, as in evaluation)")
    g.add_argument("--matcher-d", type=_POS, default=None, help="iMatcher feature_dim d")
    g.add_argument("--matcher-k", type=_POS, default=None, help="iMatcher graph neighbours k")
    g.add_argument("--emb-dims", type=_POS, default=None, help="backbone width (DCP)")
    g.add_argument("--seed", type=int_at_least(0), default=0)
    g.add_argument("--score-scale", choices=SCORE_SCALES, default=None,
                   help="iMatcher S_hat scaling: none (the paper, default) or sqrt_d (ours: / sqrt(d))")
    g.add_argument("--device", default="auto")
    g.add_argument("--num-workers", type=int_at_least(0), default=0)
    g.add_argument("--threads", type=_POS, default=None,
                   help="torch CPU threads (default: torch's); use 1 on a shared/oversubscribed machine")
    g.add_argument("--no-progress", action="store_true")


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``imatcher train``."""
    p.add_argument("--matcher", choices=("imatcher", "sinkhorn", "softmax"), default="imatcher")
    p.add_argument("--ablation", choices=("a", "b", "c", "d", "e"), default=None, help="paper ablation row")
    p.add_argument("--out", default=None, help="output folder (default runs/train-<adapter>-<matcher>-<time>)")
    p.add_argument("--resume", action="store_true", help="continue from <out>/checkpoints/last.pt")
    p.add_argument("--save-every", type=_POS, default=None, help="also checkpoint every N steps")
    p.add_argument("--stop-after-epochs", type=_POS, default=None, help="stop after N epochs (resume later)")
    add_model_arguments(p)
    add_data_arguments(p)


def size_of(args: argparse.Namespace) -> str | None:
    """The size preset the parsed arguments ask for (``--size``, or ``--quick`` = ``--size quick``), or None.

    Raises:
        ValueError: ``--quick`` together with another ``--size``.
    """
    size, quick = getattr(args, "size", None), bool(getattr(args, "quick", False))
    if quick and size not in (None, "quick"):
        raise ValueError(f"--quick is --size quick; it contradicts --size {size}")
    if size is not None and size not in SIZES:
        raise ValueError(f"unknown size preset {size!r}; valid sizes: {sorted(SIZES)}")
    return "quick" if quick else size


def config_from_args(
    args: argparse.Namespace, matcher: str | None = None, ablation: str | None = "args"
) -> TrainConfig:
    """A TrainConfig from parsed ``train``/``compare`` arguments (the size preset, :func:`size_of`, applied first)."""
    size = size_of(args)
    if size and args.adapter not in SIZES[size]:
        raise ValueError(f"size preset {size!r} has no settings for adapter {args.adapter!r}; "
                         f"it has {sorted(SIZES[size])}")  # fmt: skip
    quick = SIZES[size][args.adapter] if size else {"train": {}, "data": {}}
    opts = DataOptions(**quick["data"])
    for attr, key in (("num_src", "num_src"), ("num_tgt", "num_tgt"), ("mvp_points", "mvp_points"),
                      ("train_split", "train_split"), ("test_split", "test_split"),
                      ("max_train_pairs", "max_train_pairs"), ("max_test_pairs", "max_test_pairs"),
                      ("eval_split", "eval_split"), ("val_fraction", "val_fraction")):  # fmt: skip
        val = getattr(args, attr, None)
        if val is not None:
            setattr(opts, key, val)
    if getattr(args, "synthetic_frames", None):
        opts.synth_train_frames, opts.synth_test_frames = args.synthetic_frames
    if getattr(args, "synthetic_models", None):
        opts.synth_models_dir = args.synthetic_models
    if args.adapter == "rpmnet":
        opts.normals = True
    t = copy.deepcopy(quick["train"])
    mcfg = dict(t.pop("matcher_config", {}))
    mover = dict(t.pop("model_overrides", {}))
    if args.matcher_d is not None:
        mcfg["feature_dim"] = args.matcher_d
    if args.matcher_k is not None:
        mcfg["k"] = args.matcher_k
    if getattr(args, "score_scale", None) is not None:
        mcfg["score_scale"] = args.score_scale
    if getattr(args, "train_warp", None) is not None:
        mcfg["use_gt_in_training"] = args.train_warp == "gt"
    if getattr(args, "emb_dims", None) is not None:
        mover["emb_dims"] = args.emb_dims
    for key in ("epochs", "batch_size", "lr", "gap_threshold", "gap_margin", "grad_clip"):
        val = getattr(args, key, None)
        if val is not None:
            t[key] = val
    return TrainConfig(
        adapter=args.adapter,
        matcher=matcher or args.matcher,
        preset=args.preset or next(iter(load_adapter(args.adapter).PRESETS)),
        init_checkpoint=getattr(args, "init", None),
        data=args.data,
        data_options=opts,
        lr_decay=args.lr_decay,
        lr_decay_every=args.lr_decay_every,
        pose_loss_weight=args.pose_loss_weight,
        matcher_config=mcfg,
        estimator=getattr(args, "estimator", "default"),
        imatcher_dustbin=getattr(args, "imatcher_dustbin", "unassigned"),
        gt_matches=getattr(args, "gt_matches", "nearest"),
        **({"gap_radius_factor": args.gap_radius_factor} if getattr(args, "gap_radius_factor", None) else {}),
        model_overrides=mover,
        ablation=getattr(args, "ablation", None) if ablation == "args" else ablation,
        seed=args.seed,
        device=args.device,
        num_workers=args.num_workers,
        progress=not args.no_progress,
        cache_dir=args.cache_dir,
        threads=args.threads,
        **t,
    )


def run(args: argparse.Namespace) -> int:
    """Run ``imatcher train`` with parsed arguments; returns the exit status."""
    cfg = config_from_args(args)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    cfg.out_dir = args.out or f"runs/train-{cfg.adapter}-{cfg.matcher}-{stamp}"
    cfg.resume = bool(args.resume)
    cfg.save_every_steps = args.save_every
    cfg.stop_after_epochs = args.stop_after_epochs
    try:
        result = train(cfg)
        if result.history and int(os.environ.get("RANK", "0")) == 0:
            last = result.history[-1]
            print(f"done: {len(result.history)} epoch(s) logged, last loss {last['loss']:.4f}; "
                  f"outputs in {result.out_dir}")
    finally:
        cleanup_distributed()
    return 0
