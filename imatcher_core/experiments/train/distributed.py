"""Multi-process training helpers: torchrun initialisation, sharded sampling, rank-0 output.

Launch with ``torchrun --nproc_per_node=N -m imatcher_core.experiments.cli train ...`` (or ``torchrun
--nnodes=... --node_rank=... --rdzv-endpoint=...`` for several nodes). The process group is built
from torchrun's environment (``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``, ``MASTER_ADDR``,
``MASTER_PORT``) with NCCL when the training device is CUDA and gloo otherwise (gloo works on CPU).
Without those variables everything runs as a single process and nothing here needs
``torch.distributed``.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import torch
import torch.distributed as dist
from torch.utils.data import Sampler

__all__ = [
    "DistInfo",
    "EpochSampler",
    "all_gather_objects",
    "all_reduce_mean",
    "barrier",
    "broadcast_module_state",
    "cleanup_distributed",
    "init_distributed",
    "resolve_device",
]


@dataclass(frozen=True)
class DistInfo:
    """Where this process sits in the job."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))
    backend: str | None = None  # None: not distributed

    @property
    def distributed(self) -> bool:
        """More than one process."""
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        """Rank 0, the process that writes logs and checkpoints."""
        return self.rank == 0


def resolve_device(device: str | torch.device | None, local_rank: int = 0) -> torch.device:
    """``"auto"``/``None`` -> the local CUDA device when one is available, else CPU."""
    if device is None or str(device) == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda", local_rank % torch.cuda.device_count())
        return torch.device("cpu")
    dev = torch.device(device)
    if dev.type == "cuda" and dev.index is None:
        dev = torch.device("cuda", local_rank % max(torch.cuda.device_count(), 1))
    return dev


def init_distributed(device: str | torch.device | None = "auto", backend: str | None = None) -> DistInfo:
    """Join the torchrun process group when the environment asks for one.

    Args:
        device: ``"auto"``, ``"cpu"``, ``"cuda"`` or ``"cuda:K"``; with CUDA each process takes the
            device of its ``LOCAL_RANK``.
        backend: force a backend; default NCCL for CUDA devices, gloo otherwise.

    Returns:
        The process's :class:`DistInfo` (world size 1 when not launched by torchrun).
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    dev = resolve_device(device, local_rank)
    if world <= 1:
        return DistInfo(0, 1, 0, dev, None)
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    chosen = backend or ("nccl" if dev.type == "cuda" else "gloo")
    if not dist.is_initialized():
        dist.init_process_group(backend=chosen, init_method="env://", world_size=world, rank=rank)
    return DistInfo(rank, world, local_rank, dev, chosen)


def cleanup_distributed() -> None:
    """Leave the process group (no-op when not distributed)."""
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def barrier() -> None:
    """Wait for every process (nothing to do without a process group)."""
    if dist.is_available() and dist.is_initialized():
        dist.barrier()


def all_gather_objects(obj: Any) -> list[Any]:
    """Every rank's ``obj`` (index = rank); ``[obj]`` when not distributed."""
    if not (dist.is_available() and dist.is_initialized()):
        return [obj]
    out: list[Any] = [None] * dist.get_world_size()
    dist.all_gather_object(out, obj)
    return out


def all_reduce_mean(values: torch.Tensor) -> torch.Tensor:
    """Mean of ``values`` over ranks (returned unchanged when not distributed)."""
    if not (dist.is_available() and dist.is_initialized()):
        return values
    values = values.clone()
    dist.all_reduce(values, op=dist.ReduceOp.SUM)
    return values / dist.get_world_size()


def broadcast_module_state(module: torch.nn.Module, src: int = 0) -> None:
    """Copy rank ``src``'s parameters and buffers to every rank (BatchNorm statistics included)."""
    if not (dist.is_available() and dist.is_initialized()):
        return
    with torch.no_grad():
        for t in [*module.parameters(), *module.buffers()]:
            dist.broadcast(t.data, src)


class EpochSampler(Sampler[int]):
    """A seeded, per-epoch, rank-sharded index sampler that can start mid-epoch.

    The order of epoch ``e`` is a permutation drawn from ``torch.Generator().manual_seed(seed +
    e)`` (identity when ``shuffle`` is False), padded by wrapping (or truncated with
    ``drop_last``) to a multiple of ``num_replicas``; rank ``r`` takes positions ``r, r + R, ...``
    (the rule of :class:`torch.utils.data.DistributedSampler`). ``set_epoch(e, skip)`` skips the
    first ``skip`` indices of this rank's share: a resumed run continues the interrupted epoch
    without loading the batches it already used.
    """

    def __init__(
        self,
        length: int,
        *,
        num_replicas: int = 1,
        rank: int = 0,
        shuffle: bool = True,
        seed: int = 0,
        drop_last: bool = False,
    ) -> None:
        if length <= 0:
            raise ValueError(f"cannot sample from an empty dataset (length {length})")
        if not 0 <= rank < num_replicas:
            raise ValueError(f"rank {rank} out of range for {num_replicas} replicas")
        self.length = int(length)
        self.num_replicas = int(num_replicas)
        self.rank = int(rank)
        self.shuffle = bool(shuffle)
        self.seed = int(seed)
        self.drop_last = bool(drop_last)
        if self.drop_last and self.length >= self.num_replicas:
            self.per_rank = self.length // self.num_replicas
        else:
            self.per_rank = math.ceil(self.length / self.num_replicas)
        self.epoch = 0
        self.skip = 0

    def set_epoch(self, epoch: int, skip: int = 0) -> None:
        """Use the order of ``epoch``, leaving out its first ``skip`` items (a resumed epoch)."""
        self.epoch = int(epoch)
        self.skip = max(0, int(skip))

    def order(self) -> list[int]:
        """This rank's full index list for the current epoch (before ``skip``)."""
        if self.shuffle:
            g = torch.Generator().manual_seed(self.seed + self.epoch)
            idx = torch.randperm(self.length, generator=g).tolist()
        else:
            idx = list(range(self.length))
        total = self.per_rank * self.num_replicas
        if total > len(idx):
            idx = (idx * math.ceil(total / len(idx)))[:total]
        else:
            idx = idx[:total]
        return idx[self.rank : total : self.num_replicas]

    def __iter__(self) -> Iterator[int]:
        return iter(self.order()[self.skip :])

    def __len__(self) -> int:
        return max(0, self.per_rank - self.skip)
