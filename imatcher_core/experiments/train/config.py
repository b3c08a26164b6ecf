"""What a training run is: :class:`TrainConfig`, the size presets the adapters declare, and the resolved values.

The presets are the adapters' own knowledge: each trainable adapter (see :mod:`.registry`) declares its
paper presets in ``PRESETS`` (a row of the paper's "Training parameters" table: epochs, batch size,
learning rate, d, k) and, optionally, its size presets in ``SIZES`` (``{"quick": {"train": {...},
"data": {...}}, "cpu": {...}}``: TrainConfig / DataOptions overrides for a CPU run). This module only
gathers them (:func:`size_presets`; ``QUICK``, ``CPU`` and ``SIZES`` are the same tables keyed by adapter
name), completes a config with the preset's values (:func:`resolve_hparams`, with its range checks) and
derives what the trainer hands on (:func:`data_options_for`, :func:`matcher_options`).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from types import ModuleType
from typing import Any

from torch import nn

from ...plugin.layer import DUSTBINS, GT_MATCHES
from ...plugin.trainer import hook, missing_trainer_attributes
from .. import registry
from ..datasets.options import DataOptions

__all__ = [
    "MODEL_DEFINING",
    "TrainConfig",
    "TrainResult",
    "comparable",
    "config_differences",
    "data_options_for",
    "data_spec_for",
    "load_adapter",
    "matcher_options",
    "resolve_hparams",
    "size_presets",
]


@dataclass
class TrainConfig:
    """Everything a training run depends on (``None`` = the adapter preset's value)."""

    adapter: str = field(default_factory=registry.default_adapter)  # a registry name (default: the first known)
    matcher: str = "imatcher"  # "imatcher", "sinkhorn" (or "softmax": a baseline's own head, where it has one)
    preset: str = "tudl"  # the adapter's PRESETS key (paper table row)
    init_checkpoint: str | None = None  # backbone weights loaded (strict=False) before training starts
    data: str | None = None  # tudl:PATH | mvp:PATH | synthetic-tudl | synthetic-mvp | 3dmatch:PATH | kitti:PATH |
    # synthetic-3dmatch | synthetic-kitti (None: the preset's built-in set, AdapterPreset.data)
    data_options: DataOptions = field(default_factory=DataOptions)
    epochs: int | None = None  # preset (paper table row)
    batch_size: int | None = None  # per process; preset: 16
    lr: float | None = None  # preset: 1e-4
    lr_decay: float = 0.95  # exponential decay factor (0.95: the scene-level baseline's upstream recipe)
    lr_decay_every: int = 1  # epochs between decays (paper: 1 on 3DMatch, 4 on KITTI)
    weight_decay: float | None = None  # preset: 0
    grad_clip: float | None = None  # max gradient norm, None for no clipping
    gap_threshold: float | None = None  # GT match radius of the gap loss (data units); None: preset, else the
    # data's default (train.radius.default_match_radius: gap_radius_factor x the median GT distance to the nearest
    # target point)
    gap_radius_factor: float = 2.0  # ours (no upstream value): data_stats.RADIUS_FACTOR; 1.0 won on the validation
    # split for both object-level baselines (benchmarks/matching_budgets), the published tables used 2.0
    gap_margin: float | None = None  # MDGAT gap; preset: 0.5
    pose_loss_weight: float = 0.0  # add the baseline's own pose loss with this weight
    matcher_config: dict[str, Any] = field(default_factory=dict)  # IMatcherConfig overrides (d, k, ablation switches,
    # score_scale, use_gt_in_training: False warps with the predicted pre-alignment in training, ours; CLI --train-warp)
    gt_matches: str = "nearest"  # GT matches of the gap loss (plugin.layer.GT_MATCHES): "nearest" (MDGAT's, default)
    # or "mutual" (ours: mutual nearest pairs only); both arms (any matcher with a MatchingLayer)
    imatcher_dustbin: str = "unassigned"  # dustbin of the iMatcher's gap loss (plugin.layer.DUSTBINS): "unassigned"
    # (default: log(1 - sum S)), ours "learned" (a learned scalar bin_score) or "none" (no dustbin); iMatcher only
    estimator: str = "default"  # evaluation pose: "default" (per matcher), "mutual_top1" or "native" (adapter.patch)
    imatcher_confidence_threshold: float | None = None  # ours: a dense matching's threshold on the iMatcher's
    # scores (the patch option confidence_threshold, for adapters that take it; None: the model's own); iMatcher
    # only, evaluation (not the loss)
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
        for key in ("synth_image_size", "synth_scene_rooms"):
            if key in opts:
                opts[key] = tuple(opts[key])
        known = {f.name for f in fields(cls)}
        return cls(data_options=DataOptions(**opts), **{k: v for k, v in d.items() if k in known})


@dataclass
class TrainResult:
    """What :func:`~.loop.train` returns: the model, the configuration and values used, the log and where it all is."""

    model: nn.Module  # the trained (patched) model, on the training device
    config: TrainConfig
    resolved: dict[str, Any]  # the preset values actually used (epochs, batch size, lr, ...)
    history: list[dict[str, Any]]  # the metrics.jsonl records
    out_dir: Path
    finished: bool  # False when stopped by stop_after_*
    backbone_fingerprint: str  # hash of the initial (pre-training) backbone weights
    epochs_run: int = 0  # epochs trained by this call (0: the run had already finished)


# ---------------------------------------------------------------------------------------------- adapters, presets


def load_adapter(name: str | ModuleType) -> ModuleType:
    """The trainable adapter called ``name``, from the registry (a module is returned unchanged).

    Raises:
        ValueError: for a name the registry does not know, or an adapter without the trainer protocol
            (:mod:`imatcher_core.plugin.trainer`; every missing attribute named); the message lists the
            trainable adapters.
    """
    if isinstance(name, ModuleType):
        return name
    if name not in registry.adapter_names():
        raise ValueError(f"unknown adapter {name!r}; valid adapters: {registry.trainable_adapters()}")
    module = registry.get_adapter(name)
    missing = missing_trainer_attributes(module)
    if missing:
        raise ValueError(f"adapter {name!r} cannot be trained (it lacks {', '.join(missing)}); "
                         f"valid adapters: {registry.trainable_adapters()}")  # fmt: skip
    return module


#: The last :func:`size_presets` table and the registry sources it was gathered from.
_SIZES_CACHE: tuple[tuple[tuple[str, str], ...], dict[str, dict[str, dict[str, Any]]]] | None = None


def size_presets() -> dict[str, dict[str, dict[str, Any]]]:
    """Size preset name -> adapter name -> ``{"train": TrainConfig overrides, "data": DataOptions overrides}``.

    Gathered from the ``SIZES`` of every trainable adapter (e.g. ``quick`` and ``cpu``); the values are the
    adapters' own dicts. The same table (the same objects) is
    returned while the registry's adapters stay the same.
    """
    global _SIZES_CACHE
    key = tuple((name, repr(source)) for name, source in sorted(registry.adapter_sources().items(),
                                                                 key=lambda item: item[0]))  # fmt: skip
    if _SIZES_CACHE is not None and _SIZES_CACHE[0] == key:
        return _SIZES_CACHE[1]
    table: dict[str, dict[str, dict[str, Any]]] = {}
    for name in _bundled_first(registry.trainable_adapters()):
        for size, settings in getattr(registry.get_adapter(name), "SIZES", {}).items():
            table.setdefault(size, {})[name] = settings
    _SIZES_CACHE = (key, table)
    return table


def _bundled_first(names: list[str]) -> list[str]:
    """``names`` with the bundled adapters first, in :data:`.registry.BUNDLED` order."""
    bundled = [n for n in registry.BUNDLED if n in names]
    return bundled + [n for n in names if n not in bundled]


def _preset(adapter: ModuleType, name: str) -> Any:
    presets = adapter.PRESETS
    if name not in presets:
        raise ValueError(f"unknown preset {name!r} for {adapter.__name__}; valid presets: {sorted(presets)}")
    return presets[name]


# ---------------------------------------------------------------------------------------------- resolved values


def check_ranges(cfg: TrainConfig, hp: dict[str, Any]) -> None:
    """Raise ValueError naming the first option out of range (the CLI's parser checks the same ranges)."""
    positive = {"epochs": hp["epochs"], "batch_size": hp["batch_size"], "lr_decay_every": hp["lr_decay_every"],
                "save_every_steps": cfg.save_every_steps, "stop_after_epochs": cfg.stop_after_epochs,
                "stop_after_steps": cfg.stop_after_steps, "threads": cfg.threads}  # fmt: skip
    for name, value in positive.items():
        if value is not None and (isinstance(value, bool) or int(value) != value or value < 1):
            raise ValueError(f"{name} must be a positive integer, got {value!r}")
    if isinstance(cfg.seed, bool) or not isinstance(cfg.seed, int) or not 0 <= cfg.seed <= 2**32 - 1:
        raise ValueError(f"seed must be an integer in [0, 2**32 - 1], got {cfg.seed!r}")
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
    check_ranges(cfg, hp)
    return hp


def data_spec_for(cfg: TrainConfig) -> str:
    """``cfg.data``, or when it is None the built-in set of the adapter preset's benchmark (``AdapterPreset.data``).

    An MVP-RG preset trains on ``synthetic-mvp`` then, not on TUD-L-style data with MVP-RG's radius; a 3DMatch
    preset on ``synthetic-3dmatch``.
    """
    if cfg.data is not None:
        return cfg.data
    presets = getattr(load_adapter(cfg.adapter), "PRESETS", {})
    preset = presets.get(cfg.preset) or next(iter(presets.values()), None)
    return str(getattr(preset, "data", "synthetic-tudl"))


def data_options_for(cfg: TrainConfig) -> DataOptions:
    """The config's data options completed for the adapter.

    The adapter's optional hooks (:mod:`imatcher_core.plugin.trainer`): ``DATA_OPTIONS`` overrides the options
    it needs (e.g. ``mvp_points=None``: the full clouds, for a baseline that samples its keypoints itself);
    ``NEEDS_NORMALS`` turns normals on; ``SAME_SIZE_CLOUDS`` makes an unset ``num_tgt`` equal ``num_src``
    (else 1024).
    """
    adapter = load_adapter(cfg.adapter)
    opts = cfg.data_options
    forced = hook(adapter, "DATA_OPTIONS")
    if forced:
        opts = replace(opts, **forced)
    if hook(adapter, "NEEDS_NORMALS") and not opts.normals:
        opts = replace(opts, normals=True)
    if opts.num_tgt is None:
        opts = replace(opts, num_tgt=opts.num_src if hook(adapter, "SAME_SIZE_CLOUDS") else 1024)
    return opts


def matcher_options(cfg: TrainConfig) -> dict[str, Any]:
    """The keyword arguments given to ``adapter.patch`` (ablation switches included).

    ``cfg.imatcher_dustbin`` becomes ``dustbin=`` when it is not the default (iMatcher only).
    """
    opts = dict(cfg.matcher_config)
    if cfg.ablation is not None:
        if cfg.matcher != "imatcher":
            raise ValueError("ablation rows apply to the iMatcher only (matcher='imatcher')")
        from ...matcher import ABLATIONS

        if cfg.ablation not in ABLATIONS:
            raise ValueError(f"unknown ablation row {cfg.ablation!r}; valid rows: {sorted(ABLATIONS)}")
        opts.update(ABLATIONS[cfg.ablation])
    if cfg.matcher != "imatcher":
        return {}  # the Sinkhorn / softmax matchers take no iMatcher options
    if cfg.imatcher_dustbin not in DUSTBINS:
        raise ValueError(f"imatcher_dustbin must be one of {list(DUSTBINS)}, got {cfg.imatcher_dustbin!r}")
    if cfg.imatcher_dustbin != DUSTBINS[0]:
        opts["dustbin"] = cfg.imatcher_dustbin
    if cfg.imatcher_confidence_threshold is not None:  # a patch option of adapters with a dense matching
        opts["confidence_threshold"] = cfg.imatcher_confidence_threshold
    return opts


def comparable(cfg: dict[str, Any]) -> dict[str, Any]:
    """The config entries (of :meth:`TrainConfig.to_dict`) that must match for a resume to continue the same run."""
    ignore = {"resume", "out_dir", "stop_after_epochs", "stop_after_steps", "progress", "num_workers",
              "cache_dir", "device", "save_every_steps", "threads", "estimator",
              "imatcher_confidence_threshold"}  # fmt: skip
    cfg = {"imatcher_dustbin": DUSTBINS[0], "gap_radius_factor": 2.0, "gt_matches": GT_MATCHES[0],
           **cfg}  # from before the options: their defaults
    return {k: v for k, v in cfg.items() if k not in ignore}


#: The config entries that decide which network a ``model.pt`` is: a model loaded for a run must match them.
MODEL_DEFINING = ("adapter", "matcher", "preset", "ablation", "matcher_config", "model_overrides", "imatcher_dustbin",
                  "seed", "init_checkpoint")


def _flat(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict) and v:
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def config_differences(old: dict[str, Any], new: dict[str, Any], keys: tuple[str, ...] | None = None) -> list[str]:
    """``"key: old -> new"`` for every entry of two :meth:`TrainConfig.to_dict` dicts that differs.

    Args:
        old: e.g. the configuration a checkpoint was written with.
        new: the configuration asked for now.
        keys: compare these top-level entries only (None: those of :func:`comparable`). Nested dicts
            (``data_options``, ``matcher_config``) are compared entry by entry, named ``outer.inner``.

    Returns:
        The differing entries, sorted, with their values as ``repr``s (``<absent>`` when missing).
    """
    a, b = comparable(json.loads(json.dumps(old))), comparable(json.loads(json.dumps(new)))
    if keys is not None:
        a, b = {k: a.get(k) for k in keys}, {k: b.get(k) for k in keys}
    fa, fb = _flat(a), _flat(b)
    missing = "<absent>"
    return [f"{k}: {fa.get(k, missing)!r} -> {fb.get(k, missing)!r}" for k in sorted(set(fa) | set(fb))
            if fa.get(k, missing) != fb.get(k, missing)]
