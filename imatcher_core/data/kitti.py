"""KITTI odometry registration pairs in GeoTransformer's layout.

Layout read (GeoTransformer's ``data/Kitti``, made by its ``downsample_pcd.py``)::

    root/metadata/{train,val,test}.pkl
    root/downsampled/<seq:02d>/<frame:06d>.npy

A metadata file is a pickled list of dicts with the keys ``seq_id``, ``frame0``, ``frame1`` (ints, numpy
ints accepted), ``transform`` :math:`(4, 4)` and ``pcd0``, ``pcd1`` (paths relative to ``root``, e.g.
``downsampled/08/000014.npy``). The transform maps ``pcd1`` (GeoTransformer's *source*) onto ``pcd0`` (its
*reference*): ``p0 = R p1 + t``. A point file is an :math:`(N, 3)` float32 ``.npy`` (the velodyne scan
voxel-downsampled at 0.3 m). Upstream's splits are sequences 00-05 (train), 06-07 (val), 08-10 (test).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from ..gt_rotation import RotationStats
from .errors import format_error
from .scene_io import (
    check_relative_path,
    item_rng,
    metadata_int,
    metadata_items,
    point_limit_indices,
    stack_arrays,
    voxel_downsample,
)
from .validate import check_points, check_rigid_transforms

__all__ = ["KITTI_KEYS", "KITTI_SPLITS", "KittiPairs", "load_npy_points"]

KITTI_KEYS = ("seq_id", "frame0", "frame1", "transform", "pcd0", "pcd1")
"""The keys of every metadata item."""

KITTI_SPLITS = {"train": (0, 1, 2, 3, 4, 5), "val": (6, 7), "test": (8, 9, 10)}
"""Upstream's sequences per subset (informative: the metadata files decide)."""


def load_npy_points(path: str | Path) -> np.ndarray:
    """The array of a ``.npy`` point file (never unpickled: object arrays are refused).

    Args:
        path: the file.

    Returns:
        The stored array, unchecked.
    """
    path = Path(path)
    if not path.is_file():
        raise format_error(path, "point file not found")
    try:
        return np.load(path, allow_pickle=False)
    except ValueError as exc:
        raise format_error(path, f"not a plain numeric .npy array ({exc})") from None
    except (OSError, EOFError) as exc:
        raise format_error(path, f"not a readable .npy file ({exc})") from None


@dataclass(frozen=True)
class _Pair:
    seq_id: int
    frame0: int
    frame1: int
    pcd0: Path
    pcd1: Path
    transform: np.ndarray  # (4, 4) float64, pcd1 -> pcd0


class KittiPairs(Dataset):
    r"""LiDAR scan pairs of KITTI odometry as GeoTransformer prepares them.

    Validation (a :class:`DatasetFormatError` naming the file, the item and the key): when the dataset is
    built, every metadata item (the keys of :data:`KITTI_KEYS`; integer ``seq_id`` / frames >= 0; relative
    point paths without ``..`` whose files exist; a finite rigid :math:`(4, 4)` ``transform``: rotation
    block a rotation, rounded ones projected with one warning for the file, reflections refused, last row
    ``0 0 0 1``). A point file is checked when an item reads it (an :math:`(N, 3)` finite numeric array).

    Sampling is deterministic: ``point_limit`` keeps a random subset of each scan drawn from
    ``(seed, index)``, or ``(seed, epoch, index)`` with ``train=True`` (epoch from :meth:`set_epoch`).

    Args:
        root: the dataset folder (holding ``metadata/`` and ``downsampled/``).
        subset: ``"train"``, ``"val"`` or ``"test"`` (any ``metadata/<subset>.pkl``).
        point_limit: keep at most this many points per scan (None: all).
        voxel_size: when given, voxel-downsample each scan first (the prepared data are at 0.3 m).
        train: training mode (per-epoch sampling).
        seed: base seed.

    Items are dicts: ``src`` :math:`(N, 3)` (frame ``frame1``), ``tgt`` :math:`(M, 3)` (frame ``frame0``),
    ``transform`` :math:`(4, 4)` (float32 CPU tensors; ``apply_transform(transform, src)`` overlays
    ``tgt``), ``seq_id``, ``frame0``, ``frame1`` and ``index`` (int).
    """

    def __init__(
        self,
        root: str | Path,
        subset: str = "train",
        *,
        point_limit: int | None = None,
        voxel_size: float | None = None,
        train: bool = False,
        seed: int = 0,
    ) -> None:
        self.root = Path(root)
        if not subset or "/" in subset or "\\" in subset or subset.startswith("."):
            raise ValueError(f"subset must be a metadata file name such as 'train' or 'test', got {subset!r}")
        if point_limit is not None and int(point_limit) <= 0:
            raise ValueError(f"point_limit must be positive or None, got {point_limit}")
        if voxel_size is not None and not (math.isfinite(voxel_size) and voxel_size > 0):
            raise ValueError(f"voxel_size must be a finite number > 0 or None, got {voxel_size}")
        self.subset = subset
        self.point_limit = None if point_limit is None else int(point_limit)
        self.voxel_size = None if voxel_size is None else float(voxel_size)
        self.train = bool(train)
        self.seed = int(seed)
        self.epoch = 0
        #: the GT rotations read and those projected to the nearest rotation (rounded annotations)
        self.rotation_stats = RotationStats()
        self.metadata_path = self.root / "metadata" / f"{subset}.pkl"
        self.pairs = self._index()

    def _index(self) -> list[_Pair]:
        path = self.metadata_path
        items = metadata_items(path, KITTI_KEYS)

        def field(i: int, key: str) -> str:
            return f"item {i}: {key}"

        mats = stack_arrays([it["transform"] for it in items], path, lambda i: field(i, "transform"), (4, 4))
        mats, repair = check_rigid_transforms(mats, path, lambda i: field(i, "transform"))
        self.rotation_stats.add(repair)
        seen: set[Path] = set()
        pairs = []
        for i, it in enumerate(items):
            seq, f0, f1 = (metadata_int(it[k], path, field(i, k)) for k in ("seq_id", "frame0", "frame1"))
            files = []
            for key in ("pcd0", "pcd1"):
                file = check_relative_path(it[key], self.root, path, field(i, key))
                if file not in seen:
                    if not file.is_file():
                        raise format_error(file, f"point file not found (named by {path}, {field(i, key)})")
                    seen.add(file)
                files.append(file)
            t = mats[i].copy()
            t[3] = (0.0, 0.0, 0.0, 1.0)
            pairs.append(_Pair(seq, f0, f1, files[0], files[1], t))
        return pairs

    def set_epoch(self, epoch: int) -> None:
        """Select the sampling of ``epoch`` (no effect when ``train=False``)."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.pairs)

    def pair_info(self, index: int) -> dict[str, Any]:
        """The metadata of item ``index`` without reading its points.

        Returns:
            ``seq_id``, ``frame0``, ``frame1``, ``pcd0``, ``pcd1`` (paths) and ``transform`` (:math:`(4, 4)`
            float64 numpy, ``pcd1`` into ``pcd0``).
        """
        p = self.pairs[index]
        return {
            "seq_id": p.seq_id,
            "frame0": p.frame0,
            "frame1": p.frame1,
            "pcd0": p.pcd0,
            "pcd1": p.pcd1,
            "transform": p.transform.copy(),
        }

    def points(self, file: Path) -> np.ndarray:
        """The validated points of one scan file, :math:`(N, 3)` float64 (voxelised when ``voxel_size``)."""
        pts = check_points(load_npy_points(file), file, "points")
        if self.voxel_size is not None:
            pts = voxel_downsample(pts, self.voxel_size)
        return pts

    def __getitem__(self, index: int) -> dict[str, Any]:
        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} items")
        p = self.pairs[index]
        rng = item_rng(self.seed, self.epoch, index, self.train)
        clouds = []
        for file in (p.pcd1, p.pcd0):
            pts = self.points(file)
            keep = point_limit_indices(len(pts), self.point_limit, rng)
            clouds.append(pts if keep is None else pts[keep])
        return {
            "src": torch.from_numpy(clouds[0].astype(np.float32)),
            "tgt": torch.from_numpy(clouds[1].astype(np.float32)),
            "transform": torch.from_numpy(p.transform.astype(np.float32)),
            "seq_id": p.seq_id,
            "frame0": p.frame0,
            "frame1": p.frame1,
            "index": index,
        }

    def __repr__(self) -> str:
        return (
            f"KittiPairs(root={str(self.root)!r}, subset={self.subset!r}, items={len(self)}, "
            f"point_limit={self.point_limit})"
        )
