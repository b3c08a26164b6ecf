"""The model of a training run: built reproducibly, initialised from a backbone checkpoint, loaded when trained.

:func:`build_patched_model` builds the adapter's backbone right after ``torch.manual_seed(seed)`` and
patches in the matcher after ``torch.manual_seed(seed + 1)``, so two runs that differ only in their
matcher start from bit-identical backbones. :func:`load_init_checkpoint` loads published backbone
weights into a patched model (``--init``); :func:`load_trained_model` rebuilds a model saved by
:func:`~.loop.train`.
"""

from __future__ import annotations

import importlib
import random
import warnings
from dataclasses import replace
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from ...plugin.layer import set_gt_matches
from .. import registry
from ..io.checkpoint import CheckpointError, load_checkpoint, state_fingerprint
from .config import TrainConfig, load_adapter, matcher_options

__all__ = ["build_patched_model", "complete_from_data", "load_init_checkpoint", "load_trained_model", "seed_everything"]


def seed_everything(seed: int) -> None:
    """Seed python's ``random``, numpy's global stream and torch."""
    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002 - seed the legacy global stream third-party code uses
    torch.manual_seed(seed)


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


def complete_from_data(cfg: TrainConfig, adapter: ModuleType | None, train_set: Any) -> TrainConfig:
    """``cfg`` with the ``build_model`` options the adapter derives from the training data filled in.

    The optional protocol function ``overrides_from_data(preset, model_overrides, train_set) -> dict`` (e.g.
    the neighbour limits of a KPConv backbone, calibrated on the data as upstream's ``dataset.py`` does) is
    called once, before any model is built for training; what it returns is merged into ``model_overrides``,
    so the run's saved configuration rebuilds the same model.
    """
    adapter = load_adapter(adapter or cfg.adapter)
    hook = getattr(adapter, "overrides_from_data", None)
    if hook is None:
        return cfg
    extra = hook(cfg.preset, dict(cfg.model_overrides), train_set)
    return replace(cfg, model_overrides={**cfg.model_overrides, **extra}) if extra else cfg


def _init_state_dict(obj: Any, path: str) -> dict[str, Tensor]:
    """The state dict a checkpoint file holds: raw, or under ``model`` / ``state_dict`` / ``net``."""
    for key in ("model", "state_dict", "net"):
        if isinstance(obj, dict) and isinstance(obj.get(key), dict):
            obj = obj[key]
            break
    if not isinstance(obj, dict) or not obj or not all(isinstance(v, Tensor) for v in obj.values()):
        raise CheckpointError(f"--init {path}: no state dict of tensors (raw, or under 'model', 'state_dict' or "
                              "'net')")  # fmt: skip
    prefix = "module."  # saved from a DataParallel / DistributedDataParallel (as some published weights are)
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
        CheckpointError: an unreadable file, no state dict, a tensor whose shape does not fit, or no
            tensor of the model's (nothing would be loaded).
    """
    from ...plugin.patching import AdapterWeightsNotLoadedWarning, get_patch, unwrap_parallel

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
    if not any(k in own for k in state):
        shown = ", ".join(list(state)[:3])
        mine = ", ".join(k for k in own if not k.startswith(prefixes))[:200]
        raise CheckpointError(f"--init {path}: none of its {len(state)} tensor(s) is a weight of this model (its keys: "
                              f"{shown}, ...; the model's: {mine}, ...): a checkpoint of another network or adapter")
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


def load_trained_model(path: str | Path, device: str | torch.device = "cpu") -> tuple[nn.Module, TrainConfig]:
    """Rebuild and load a model saved by :func:`~.loop.train` (``model.pt``, or a checkpoint), ``weights_only``.

    Returns:
        ``(model in eval mode, its TrainConfig)``.
    """
    ckpt = load_checkpoint(path, map_location=device)
    cfg = TrainConfig.from_dict(ckpt["config"])
    net, _ = build_patched_model(cfg)
    net.load_state_dict(ckpt["model"])
    return net.to(device).eval(), cfg
