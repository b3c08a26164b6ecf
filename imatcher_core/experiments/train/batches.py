"""Batches of registration pairs: collated, loaded in a sampler's order, and the adapter's pose estimate of one."""

from __future__ import annotations

from types import ModuleType
from typing import Any

import torch
from torch import Tensor, nn
from torch.utils.data import DataLoader, Dataset

from .distributed import EpochSampler

__all__ = ["collate_pairs", "estimate_pose", "make_loader"]


def collate_pairs(items: list[dict[str, Any]]) -> dict[str, Any]:
    """Stack the tensors of dataset items; other values become lists."""
    out: dict[str, Any] = {}
    for key in items[0]:
        vals = [it[key] for it in items]
        out[key] = torch.stack(vals) if isinstance(vals[0], Tensor) else vals
    return out


def estimate_pose(adapter: ModuleType, net: nn.Module, batch: dict[str, Any], device: torch.device) -> Tensor:
    """The adapter's pose estimate ``(B, 4, 4)`` for a collated batch, its clouds (and normals) moved to ``device``."""
    src = batch["src"].to(device)
    tgt = batch["tgt"].to(device)
    kwargs = {}
    if "src_normals" in batch:
        kwargs = {"src_normals": batch["src_normals"].to(device), "tgt_normals": batch["tgt_normals"].to(device)}
    return adapter.estimate(net, src, tgt, **kwargs)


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
