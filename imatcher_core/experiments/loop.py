"""The training loop of ``imatcher train``: set-up, resume, epochs, steps, checkpoints, on 1..N processes.

The recipe of the paper's "Training parameters" table: MDGAT's gap loss on the matcher's scores
(optionally plus the baseline's own pose loss, :func:`pose_loss`), Adam at 1e-4 with an exponential
learning-rate decay (every ``lr_decay_every`` epochs, GeoTransformer style), the epochs and batch size
of the adapter's preset (:mod:`.config`).

:func:`train` runs the steps :func:`_set_up`, :func:`_start` (:func:`_resume` or :func:`_start_fresh`),
then per epoch :func:`_epoch` (its :func:`_step` calls, :func:`_checkpoint` inside the epoch when asked)
and :func:`_end_epoch` (log record and checkpoint), and ``model.pt`` once every epoch is done; the files
are those of :mod:`.rundir`.

Reproducibility: everything is seeded from ``seed`` (the model as :func:`~.build.build_patched_model`
says); the batch order of epoch ``e`` is a permutation seeded by ``seed + e``. Checkpoints (written
atomically every epoch and every ``save_every_steps`` steps) hold the model, optimizer, scheduler,
counters and every RNG state: ``resume=True`` continues a killed run exactly where its last checkpoint
stopped (bit-identical weights on the same machine, CPU).

Multi-process (torchrun; gloo on CPU, NCCL on CUDA): the model is wrapped in DistributedDataParallel,
each rank reads its shard of every epoch's order and the batch size is per process; rank 0 writes the
logs and checkpoints.

The output folder: rank 0 holds its lock for the whole run (:func:`~.folders.folder_lock`: a second run
there refuses at once), and a fresh run refuses to replace a finished or resumable one unless
``overwrite`` (:func:`~.rundir.check_fresh_start`), both before the data and the model are built.
"""

from __future__ import annotations

import contextlib
import enum
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

import torch
from torch import Tensor, nn
from torch.utils.data import DataLoader, Dataset

from ..geometry import apply_transform
from ..plugin.layer import matching_layers
from ..precision import exact_matmul
from . import rundir
from .build import build_patched_model, complete_from_data, load_init_checkpoint, seed_everything
from .checkpoint import ADVICE as CHECKPOINT_ADVICE
from .checkpoint import (
    CheckpointError,
    capture_rng_state,
    load_checkpoint,
    restore_rng_state,
    save_checkpoint,
)
from .config import (
    TrainConfig,
    TrainResult,
    config_differences,
    data_options_for,
    data_spec_for,
    load_adapter,
    resolve_hparams,
)
from .datasets import DataBundle, resolve_data
from .distributed import (
    DistInfo,
    EpochSampler,
    all_gather_objects,
    all_reduce_mean,
    barrier,
    broadcast_module_state,
    init_distributed,
)
from .folders import FolderInUseError, OutputExistsError, folder_lock

__all__ = ["collate_pairs", "make_loader", "pose_loss", "train"]


def collate_pairs(items: list[dict[str, Any]]) -> dict[str, Any]:
    """Stack the tensors of dataset items; other values become lists."""
    out: dict[str, Any] = {}
    for key in items[0]:
        vals = [it[key] for it in items]
        out[key] = torch.stack(vals) if isinstance(vals[0], Tensor) else vals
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


def make_loader(
    ds: Dataset, batch_size: int, sampler: EpochSampler | None, num_workers: int, seed: int = 0
) -> DataLoader:
    """A loader of ``ds`` in ``sampler``'s order, batches of ``batch_size`` collated by :func:`collate_pairs`.

    Its own generator seeded by ``seed``, so that loading does not consume the global RNG.
    """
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


def _claim_folder(cfg: TrainConfig, out: Path, info: DistInfo, folder: contextlib.ExitStack,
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


def _set_up(cfg: TrainConfig, data: DataBundle | None, adapter: ModuleType | None,
            dist_info: DistInfo | None, folder: contextlib.ExitStack | None = None,
            overwrite: bool = False) -> _Run:  # fmt: skip
    """Set-up: threads, process group, hyper-parameters, output folder, data, model and optimizer.

    With ``folder``, rank 0 locks the output folder until ``folder`` closes and checks that a fresh
    run replaces nothing finished (unless ``overwrite``), before the data and the model: see
    :func:`_claim_folder`. The data is resolved before the model is built, so that resolving it does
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
        _claim_folder(cfg, out, info, folder, overwrite)
    bundle = data or resolve_data(data_spec_for(cfg), data_options_for(cfg), seed=cfg.seed, cache_dir=cfg.cache_dir)
    cfg = complete_from_data(cfg, adapter_mod, bundle.train)
    cfg_dict = cfg.to_dict()
    hp["data"] = bundle.spec  # what cfg.data=None stood for (the preset's set), in config.json's "resolved"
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
    :func:`.rundir.reconcile_log`: lines of epochs after the checkpoint (a kill between the two writes) and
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
    differs = config_differences(ckpt.get("config", {}), run.cfg_dict)
    if differs:
        shown = "; ".join(differs[:6]) + (f"; ... ({len(differs)} in all)" if len(differs) > 6 else "")
        raise ValueError(f"{run.ckpt_path} belongs to a run with another configuration ({shown}); resume with the "
                         "same options, or use a new out_dir")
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
        run.history = rundir.reconcile_log(run.log_path, run.start_epoch)


def _start_fresh(run: _Run) -> None:
    """A new run: set an old ``metrics.jsonl`` aside (``metrics.jsonl.previous-<time>``), write ``config.json``.

    Rank 0 only. The old log is moved, not deleted, with a warning naming where it went.
    """
    if run.info.is_main:
        rundir.set_aside_previous_log(run.out)
        rundir.write_run_config(run.out, run.cfg_dict, run.hp, run.fingerprint)


def _start(run: _Run) -> None:
    """Resume from ``last.pt`` when asked and present, else start fresh; then seed each rank of a new run.

    A new multi-process run seeds each rank differently (dropout etc. differ) but reproducibly.
    First (rank 0) the temporary files that killed checkpoint / model writes left in the output
    folder are removed.
    """
    if run.info.is_main:
        rundir.remove_stale_files(run.out)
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
        rundir.append_record(run.log_path, record)
    _checkpoint(run, epoch + 1, 0, {})


def _finish_resumed(run: _Run) -> TrainResult:
    """A resumed run whose epochs were all done: write ``model.pt`` if a kill prevented it, train nothing."""
    if run.info.is_main and not run.model_path.exists():
        rundir.save_final(run.model_path, run.net, run.cfg_dict, run.hp, run.fingerprint)
    return run.result(True)


def train(
    cfg: TrainConfig,
    *,
    data: DataBundle | None = None,
    adapter: ModuleType | None = None,
    dist_info: DistInfo | None = None,
    overwrite: bool = False,
) -> TrainResult:
    """Train one model (see the module docstring). Usable from Python; ``imatcher train`` calls it.

    The steps: :func:`_set_up`, :func:`_start` (:func:`_resume` or :func:`_start_fresh`), then per
    epoch :func:`_epoch` (its :func:`_step` calls, :func:`_checkpoint` inside the epoch when asked)
    and :func:`_end_epoch` (log record and checkpoint), and ``model.pt`` once every epoch is done.
    Rank 0 holds the output folder's lock throughout (released on return and on any exception).

    Args:
        cfg: the run's configuration.
        data: already resolved datasets (default: ``resolve_data(cfg.data, ...)``).
        adapter: the adapter module (default: from ``cfg.adapter``).
        dist_info: the process group position (default: from the torchrun environment).
        overwrite: a fresh run (no ``last.pt`` to resume) in a folder holding an earlier run's
            ``model.pt`` or ``checkpoints/last.pt`` moves them to ``<out>/previous-<time>/`` (without it:
            :class:`~.folders.OutputExistsError`). ``imatcher train --overwrite``.

    Returns:
        A :class:`TrainResult`; when the run had already finished (``model.pt`` present and
        ``resume``), the trained model is loaded and returned without training.

    Raises:
        FolderInUseError: another run writes the output folder.
        OutputExistsError: a fresh run would replace an earlier run's files (without ``overwrite``).
    """
    with contextlib.ExitStack() as folder:
        run = _set_up(cfg, data, adapter, dist_info, folder, overwrite)
        _start(run)
        epochs = run.hp["epochs"]
        if run.resumed and run.start_epoch >= epochs:
            return _finish_resumed(run)
        sampler = EpochSampler(len(run.bundle.train), num_replicas=run.info.world_size, rank=run.info.rank,
                               shuffle=True, seed=cfg.seed)  # fmt: skip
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
            rundir.save_final(run.model_path, run.net, run.cfg_dict, run.hp, run.fingerprint,
                              train_time_s=time.time() - t_start)  # fmt: skip
        barrier()
        return run.result(finished, epochs_run)
