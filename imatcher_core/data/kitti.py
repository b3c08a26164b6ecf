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

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .errors import format_error
from .scene_io import ScenePairs, metadata_int, metadata_items, stack_arrays
from .validate import check_rigid_transforms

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


class KittiPairs(ScenePairs):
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
            files = self._point_files(it, i, self.root, seen)
            t = mats[i].copy()
            t[3] = (0.0, 0.0, 0.0, 1.0)
            pairs.append(_Pair(seq, f0, f1, files[0], files[1], t))
        return pairs

    def _load_points(self, file: Path) -> np.ndarray:
        return load_npy_points(file)

    def _labels(self, pair: _Pair) -> dict[str, Any]:
        return {"seq_id": pair.seq_id, "frame0": pair.frame0, "frame1": pair.frame1}
