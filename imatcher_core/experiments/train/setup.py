"""The set-up of a training run: its state (:class:`Run`), the output folder claimed, data, model and optimizer.

:func:`set_up` is the first step of :func:`~.loop.train`: threads, process group, hyper-parameters,
the output folder (rank 0 locks it, :func:`claim_folder`), the data, the default match radius
(:mod:`.radius`), the model and its optimizer.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

import torch
from torch import nn

from ..datasets.options import DataBundle
from ..datasets.resolve import resolve_data
from ..io import rundir
from ..io.folders import FolderInUseError, OutputExistsError, folder_lock
from .build import build_patched_model, complete_from_data, load_init_checkpoint
from .config import TrainConfig, TrainResult, data_options_for, data_spec_for, load_adapter, resolve_hparams
from .distributed import DistInfo, all_gather_objects, init_distributed
from .radius import default_match_radius

__all__ = ["Run", "claim_folder", "set_up"]


@dataclass
class Run:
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
        return rundir.checkpoint_path(self.out)

    @property
    def log_path(self) -> Path:
        """``<out>/metrics.jsonl``."""
        return rundir.log_path(self.out)

    @property
    def model_path(self) -> Path:
        """``<out>/model.pt``, written once training has finished."""
        return rundir.model_path(self.out)

    def result(self, finished: bool, epochs_run: int = 0) -> TrainResult:
        """The :class:`TrainResult` of the run as it stands."""
        return TrainResult(self.net, self.cfg, self.hp, self.history, self.out, finished, self.fingerprint,
                           epochs_run)  # fmt: skip


def claim_folder(cfg: TrainConfig, out: Path, info: DistInfo, folder: contextlib.ExitStack,
                  overwrite: bool) -> None:  # fmt: skip
    """Rank 0 locks ``out`` (held until ``folder`` closes) and checks that a fresh start replaces nothing.

    A collective in a distributed run: every rank raises rank 0's error.

    Raises:
        FolderInUseError: another run writes ``out``.
        OutputExistsError: a fresh run would replace a finished or resumable run (no ``overwrite``).
    """
    error: Exception | None = None
    if info.is_main:
        try:
            folder.enter_context(folder_lock(out, "imatcher train"))
            if not (cfg.resume and rundir.checkpoint_path(out).exists()):
                rundir.check_fresh_start(out, cfg.resume, overwrite)
        except (FolderInUseError, OutputExistsError) as err:
            error = err
    if info.distributed:
        first = all_gather_objects(None if error is None else (type(error).__name__, str(error)))[0]
        if first is not None and error is None:
            cls = FolderInUseError if first[0] == FolderInUseError.__name__ else OutputExistsError
            raise cls(first[1])
    if error is not None:
        raise error


def set_up(cfg: TrainConfig, data: DataBundle | None, adapter: ModuleType | None,
            dist_info: DistInfo | None, folder: contextlib.ExitStack | None = None,
            overwrite: bool = False) -> Run:  # fmt: skip
    """Set-up: threads, process group, hyper-parameters, output folder, data, model and optimizer.

    With ``folder``, rank 0 locks the output folder until ``folder`` closes and checks that a fresh
    run replaces nothing finished (unless ``overwrite``), before the data and the model: see
    :func:`claim_folder`. The data is resolved before the model is built, so that resolving it does
    not consume the RNG streams a resumed run restores afterwards.
    """
    adapter_mod = load_adapter(adapter or cfg.adapter)
    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))
    info = dist_info or init_distributed(cfg.device)
    hp = resolve_hparams(cfg, adapter_mod)
    out = Path(cfg.out_dir)
    if info.is_main:
        out.mkdir(parents=True, exist_ok=True)
    if folder is not None:
        claim_folder(cfg, out, info, folder, overwrite)
    bundle = data or resolve_data(data_spec_for(cfg), data_options_for(cfg), seed=cfg.seed, cache_dir=cfg.cache_dir)
    cfg = complete_from_data(cfg, adapter_mod, bundle.train)
    cfg_dict = cfg.to_dict()
    hp["data"] = bundle.spec  # what cfg.data=None stood for (the preset's set), in config.json's "resolved"
    if hp["gap_threshold"] is None:  # the data's default radius (point density), see .radius
        hp["gap_threshold"] = default_match_radius(bundle.train, factor=cfg.gap_radius_factor)
    net, fingerprint = build_patched_model(cfg, adapter_mod)
    if cfg.init_checkpoint:
        load_init_checkpoint(net, cfg.init_checkpoint, report=info.is_main)
    net.to(info.device)
    params = [p for p in net.parameters() if p.requires_grad]
    optimizer = torch.optim.Adam(params, lr=hp["lr"], weight_decay=hp["weight_decay"])
    scheduler = torch.optim.lr_scheduler.ExponentialLR(optimizer, gamma=hp["lr_decay"])
    return Run(cfg, adapter_mod, info, hp, out, cfg_dict, bundle, net, fingerprint, params, optimizer, scheduler)
