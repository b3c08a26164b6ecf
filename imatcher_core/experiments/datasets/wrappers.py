"""Dataset wrappers a run's data goes through: subsets, the validation split, PCA normals, limited rotations."""

from __future__ import annotations

from typing import Any

from torch.utils.data import Dataset

__all__ = ["Frozen", "LimitedRotation", "WithNormals", "holdout_indices", "subset", "take"]



def subset(ds: Dataset, n: int | None, spread: bool) -> Dataset:
    """The first ``n`` items of ``ds`` (``spread``: ``n`` evenly spaced ones); ``ds`` when ``n`` is None or too big."""
    from torch.utils.data import Subset

    total = len(ds)  # type: ignore[arg-type]
    if n is None or n >= total:
        return ds
    if spread:  # evenly spaced, so every object/category stays represented
        idx = sorted({round(i * (total - 1) / max(n - 1, 1)) for i in range(n)})
    else:
        idx = list(range(n))
    sub = Subset(ds, idx)
    if hasattr(ds, "set_epoch"):
        sub.set_epoch = ds.set_epoch  # type: ignore[attr-defined]
    return sub


def holdout_indices(groups: list[int], fraction: float) -> tuple[list[int], list[int]]:
    """Split item indices into ``(train, validation)``: the last ``fraction`` of each group's items.

    Items of a group (a TUD-L object, an MVP-RG category) are in recording order, so a tail block
    keeps consecutive video frames on one side (a random split would put near-duplicates of the
    validation frames into training). Every group with at least two items keeps one for training
    and gives at least one to validation.

    Raises:
        ValueError: ``fraction`` outside (0, 1), or nothing left to validate on.
    """
    if not 0.0 < fraction < 1.0:
        raise ValueError(f"val_fraction must be in (0, 1), got {fraction}")
    by_group: dict[int, list[int]] = {}
    for i, g in enumerate(groups):
        by_group.setdefault(int(g), []).append(i)
    train_idx: list[int] = []
    val_idx: list[int] = []
    for members in by_group.values():
        n = len(members)
        n_val = 0 if n < 2 else min(n - 1, max(1, round(fraction * n)))
        train_idx += members[: n - n_val]
        val_idx += members[n - n_val :]
    if not val_idx:
        raise ValueError("the training data is too small to carve a validation split from (no group has 2 items)")
    return sorted(train_idx), sorted(val_idx)


class Frozen(Dataset):
    """A dataset whose per-epoch randomness stays at epoch 0 (a fixed validation draw)."""

    def __init__(self, base: Dataset) -> None:
        self.base = base

    def __len__(self) -> int:
        return len(self.base)  # type: ignore[arg-type]

    def __getitem__(self, index: int) -> dict[str, Any]:
        return self.base[index]


def take(ds: Dataset, idx: list[int]) -> Dataset:
    """The items ``idx`` of ``ds``, keeping its ``set_epoch``."""
    from torch.utils.data import Subset

    sub = Subset(ds, idx)
    if hasattr(ds, "set_epoch"):
        sub.set_epoch = ds.set_epoch  # type: ignore[attr-defined]
    return sub


class WithNormals(Dataset):
    """Adds PCA normals (``src_normals``, ``tgt_normals``) to a dataset without them (MVP-RG).

    Normals come from the ``k`` nearest neighbours and are flipped to point away from the cloud's
    centroid, a rule that commutes with rigid motions (so both clouds of a pair agree).
    """

    def __init__(self, base: Dataset, k: int = 30) -> None:
        self.base, self.k = base, int(k)

    def __len__(self) -> int:
        return len(self.base)  # type: ignore[arg-type]

    def set_epoch(self, epoch: int) -> None:
        """Pass the epoch on to the wrapped dataset."""
        if hasattr(self.base, "set_epoch"):
            self.base.set_epoch(epoch)

    def __getitem__(self, index: int) -> dict[str, Any]:
        import numpy as np
        import torch

        from ...data import estimate_normals

        item = dict(self.base[index])
        for key in ("src", "tgt"):
            pts = item[key].numpy().astype(np.float64)
            nrm = estimate_normals(pts, k=self.k)
            outward = np.einsum("ij,ij->i", nrm, pts - pts.mean(axis=0)) < 0
            nrm[outward] *= -1
            item[f"{key}_normals"] = torch.from_numpy(nrm.astype(np.float32))
        return item


class LimitedRotation(Dataset):
    """Re-poses each pair's target so that its ground-truth rotation is at most ``max_angle_deg``.

    The target (and its normals) is moved by the rigid map ``A = T' T^{-1}`` where ``T`` is the
    stored GT and ``T' = [R' | t]`` keeps its translation and draws ``R'`` with a uniformly random
    axis and an angle ``U[0, max_angle_deg]`` (the ModelNet40 / MVP-RG object-registration protocol); the item's
    ``transform`` becomes ``T'``. Draws are seeded by ``(seed, epoch, index)`` in training and
    ``(seed, index)`` otherwise. The points themselves and the partiality are unchanged.
    """

    def __init__(self, base: Dataset, max_angle_deg: float, seed: int, train: bool) -> None:
        self.base, self.max_angle = base, float(max_angle_deg)
        self.seed, self.train, self.epoch = int(seed), bool(train), 0

    def __len__(self) -> int:
        return len(self.base)  # type: ignore[arg-type]

    def set_epoch(self, epoch: int) -> None:
        """Draw this epoch's per-item randomness from ``epoch`` (and pass it on to the wrapped dataset)."""
        self.epoch = int(epoch)
        if hasattr(self.base, "set_epoch"):
            self.base.set_epoch(epoch)

    def __getitem__(self, index: int) -> dict[str, Any]:
        import math

        import torch

        from ...geometry import apply_transform, invert_transform, random_rotation

        item = dict(self.base[index])
        key = (self.seed * 1_000_003 + self.epoch) * 1_000_003 + index if self.train else self.seed * 1_000_003 + index
        gen = torch.Generator().manual_seed(int(key) % (2**63))
        T = item["transform"].double()
        T_new = T.clone()
        T_new[:3, :3] = random_rotation(1, max_angle=math.radians(self.max_angle), dtype=torch.float64,
                                        generator=gen)[0]  # fmt: skip
        A = T_new @ invert_transform(T)
        dtype = item["tgt"].dtype
        item["tgt"] = apply_transform(A, item["tgt"].double()).to(dtype)
        if "tgt_normals" in item:
            item["tgt_normals"] = (item["tgt_normals"].double() @ A[:3, :3].T).to(dtype)
        item["transform"] = T_new.to(item["transform"].dtype)
        return item
