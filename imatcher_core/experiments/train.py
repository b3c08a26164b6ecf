"""``imatcher train``: train a patched DCP / RPMNet / LoGDesc with the gap loss, resumably, on 1..N processes.

The runner by job, each module readable alone:

* :mod:`.config`: what a run is (:class:`TrainConfig`, :class:`TrainResult`), the adapters' size presets
  (:func:`~.config.size_presets`; each adapter declares its paper ``PRESETS`` and its ``SIZES`` itself) and
  the values a run resolves from them (:func:`resolve_hparams`, with the range checks);
* :mod:`.build`: the model, built reproducibly (:func:`build_patched_model`), initialised from a backbone
  checkpoint (:func:`load_init_checkpoint`) or loaded once trained (:func:`load_trained_model`);
* :mod:`.loop`: the training loop (:func:`train`);
* :mod:`.rundir`: the run folder (``config.json``, ``metrics.jsonl`` and its reconciliation on resume,
  :func:`reconcile_log`, ``checkpoints/last.pt``, ``model.pt``);
* :mod:`.train_args`: the command line (:func:`add_arguments`, :func:`config_from_args`, :func:`run`).

This module is the command's entry point and keeps every name it had before the split importable
(``from imatcher_core.experiments.train import TrainConfig, train, QUICK, ...``).

Outputs in ``out_dir``: ``config.json``, ``metrics.jsonl`` (one JSON object per epoch), the checkpoints,
and ``model.pt`` (final weights + config) once training has finished. Options out of range raise
ValueError before anything runs; an unusable checkpoint (a corrupted one included: checkpoints carry a
SHA-256 digest) raises :class:`~.checkpoint.CheckpointError` naming the file. One run writes a folder at
a time (a second one refuses, :class:`~.folders.FolderInUseError`), and a fresh run into a folder holding
an earlier run's ``model.pt`` / ``last.pt`` refuses unless ``--overwrite`` (they are then moved to
``previous-<time>/``; :class:`~.folders.OutputExistsError`).

Multi-process: ``torchrun --nproc_per_node=2 -m imatcher_core.experiments.cli train ...`` (gloo on CPU, NCCL on
CUDA): the model is wrapped in DistributedDataParallel, each rank reads its shard of every
epoch's order and the batch size is per process; rank 0 writes the logs and checkpoints.
"""

from __future__ import annotations

import warnings
from typing import Any

from . import registry
from .build import build_patched_model, load_init_checkpoint, load_trained_model, seed_everything
from .config import (
    TrainConfig,
    TrainResult,
    data_options_for,
    load_adapter,
    matcher_options,
    resolve_hparams,
    size_presets,
)
from .config import check_ranges as _check_ranges  # noqa: F401 (the tests' name from before the split)
from .config import comparable as _comparable  # noqa: F401
from .loop import _estimate as _estimate
from .loop import _set_up as _set_up
from .loop import _TrainStep as _TrainStep
from .loop import collate_pairs, make_loader, pose_loss, train
from .rundir import reconcile_log
from .train_args import add_arguments, add_data_arguments, add_model_arguments, config_from_args, run, size_of

__all__ = [
    "CPU",  # noqa: F822 (module __getattr__: gathered from the adapters)
    "QUICK",  # noqa: F822
    "SIZES",  # noqa: F822
    "TrainConfig",
    "TrainResult",
    "add_arguments",
    "add_data_arguments",
    "add_model_arguments",
    "build_patched_model",
    "collate_pairs",
    "config_from_args",
    "data_options_for",
    "load_adapter",
    "load_init_checkpoint",
    "load_trained_model",
    "make_loader",
    "matcher_options",
    "pose_loss",
    "reconcile_log",
    "resolve_hparams",
    "run",
    "seed_everything",
    "size_of",
    "size_presets",
    "train",
]


def __getattr__(name: str) -> Any:
    """The size preset tables, gathered from the adapters, and ``ADAPTERS`` (deprecated).

    * ``SIZES``: size preset name -> adapter name -> TrainConfig / DataOptions overrides
      (:func:`~.config.size_presets`); ``QUICK`` is ``SIZES["quick"]``, ``CPU`` is ``SIZES["cpu"]``.
    * ``ADAPTERS``, deprecated: the trainable adapters' names -> modules, from the registry.
    """
    if name == "SIZES":
        return size_presets()
    if name in ("QUICK", "CPU"):
        return size_presets()[name.lower()]
    if name == "ADAPTERS":
        warnings.warn("imatcher_core.experiments.train.ADAPTERS is deprecated; use "
                      "imatcher_core.experiments.registry.trainable_adapters()", DeprecationWarning, stacklevel=2)
        return {n: registry.get_adapter(n).__name__ for n in registry.trainable_adapters()}
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
