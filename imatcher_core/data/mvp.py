"""MVP-RG registration pairs (``MVP_Train_RG.h5`` / ``MVP_Test_RG.h5``).

Train items draw their poses per item as the MVP-RG benchmark does: ``transform =
random_pose(max_angle, max_trans / 2)``, ``pose1 = random_pose(pi, max_trans)``, ``pose2 =
transform @ pose1``; the source is moved by ``pose1``, the target by ``pose2`` and the ground
truth is ``transform`` (src -> tgt). The draw is seeded by ``(seed, epoch, index)``. Test items
use the stored ``rotated_src``, ``rotated_tgt`` and ``transforms``.

The h5 file is opened lazily, once per process, so the dataset is safe with DataLoader workers.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch
from torch.utils.data import Dataset

from ..geometry import apply_transform, random_transform
from ..gt_rotation import RotationStats
from .errors import format_error
from .sampling import farthest_point_sampling
from .validate import check_labels, check_numeric_dtype, check_points, check_rigid_transforms

__all__ = ["MVPRGPairs"]

_LABEL_KEYS = ("cat_label", "cat_labels")

#: A point farther from its cloud's median than this many 90th percentiles of the distances is damage.
MAX_SPREAD = 50.0
#: The two clouds of a pair (one object, moved rigidly) differ in size (90th percentile) by at most this.
MAX_SIZE_RATIO = 20.0


def _size(pts: np.ndarray) -> tuple[float, np.ndarray]:
    """The 90th percentile of the distances to the coordinate-wise median, and those distances :math:`(P,)`."""
    dist = np.linalg.norm(pts - np.median(pts, axis=0), axis=1)
    return float(np.percentile(dist, 90)), dist


def _check_float(dtype: np.dtype, path: Path, key: str) -> None:
    """Points and transforms are real numbers: a floating dtype, as the format has them (float32)."""
    if np.dtype(dtype).kind != "f":
        raise format_error(path, f"expected a floating-point dataset (the format's float32), got dtype {dtype}", key)


class MVPRGPairs(Dataset):
    """Partial-to-partial pairs from an MVP-RG h5 file.

    Args:
        path_to_h5: ``MVP_Train_RG.h5`` (``train=True``: keys ``src``, ``tgt``, ``cat_label`` or
            ``cat_labels``, optional ``complete``, ``match_level``) or ``MVP_Test_RG.h5``
            (``train=False``: ``rotated_src``, ``rotated_tgt``, ``transforms``, optional
            ``rot_level``, ``match_level``, ``pose_src``, ``pose_tgt``, labels).
        train: which of the two layouts (and whether poses are drawn per item).
        num_points: farthest-point keypoints per cloud (start point seeded per item), or
            ``None`` for all points.
        max_angle: rotation bound of the drawn src->tgt transform, degrees (train only).
        max_trans: translation bound of the drawn poses (train only).
        seed: base seed.

    Items are dicts: ``src`` :math:`(P, 3)`, ``tgt`` :math:`(P, 3)`, ``transform``
    :math:`(4, 4)` (float32 tensors, ``apply_transform(transform, src)`` overlays ``tgt``), int
    ``cat_label`` (-1 when absent), ``match_level`` (-1 when absent) and, for test files,
    ``rot_level`` (-1 when absent).

    Validation (every failure is a :class:`DatasetFormatError` naming the file, the key and, where
    there is one, the h5 row):

    * when the dataset is built (cheap): the keys, shapes and numeric dtypes of the point datasets;
      every row of the labels (``cat_label``, ``match_level``, ``rot_level``: finite non-negative
      integers) and of ``transforms`` (finite and rigid: rotation block with det > 0 and
      ``max |R^T R - I|`` within 2e-2, rounded ones replaced by the nearest rotation with one warning for
      the file, :mod:`imatcher_core.gt_rotation`; last row ``0 0 0 1``). These small arrays are kept in memory;
    * when an item is read: the points of that row (finite), so opening a large file stays fast.

    Damaged files (flipped bytes on a disk or in a copy): a dataset written with HDF5's ``fletcher32``
    checksum is verified by HDF5 on every read, and a mismatch is a :class:`DatasetFormatError` saying
    the file is damaged (the published files carry no checksum). What was read is checked against
    what the format promises: point and transform datasets of a floating dtype (the published files
    are float32); each cloud compact, no point farther from its coordinate-wise median than
    :data:`MAX_SPREAD` times the 90th percentile of those distances (a scan of one object spans a few
    times that percentile; flipped bytes give coordinates of tens to millions); and the two clouds of
    a pair (one object, moved rigidly) of like size, their 90th percentiles within a factor
    :data:`MAX_SIZE_RATIO`. Valid files, the published ones included, pass these bounds by far.
    """

    def __init__(
        self,
        path_to_h5: str | Path,
        train: bool,
        num_points: int | None = 768,
        max_angle: float = 180.0,
        max_trans: float = 0.5,
        seed: int = 0,
    ) -> None:
        self.path = Path(path_to_h5)
        self.train = bool(train)
        self.num_points = None if num_points is None else int(num_points)
        self.max_angle = float(max_angle)
        self.max_trans = float(max_trans)
        self.seed = int(seed)
        self.epoch = 0
        self._h5: h5py.File | None = None
        self._pid: int | None = None
        if self.num_points is not None and self.num_points <= 0:
            raise ValueError(f"num_points must be positive or None, got {num_points}")
        if not 0 <= self.max_angle <= 180:
            raise ValueError(f"max_angle must be in [0, 180] degrees, got {max_angle}")
        if not (math.isfinite(self.max_trans) and self.max_trans >= 0):
            raise ValueError(f"max_trans must be a finite number >= 0, got {max_trans}")
        self._scalars: dict[str, np.ndarray] = {}
        self._transforms: np.ndarray | None = None
        #: the GT rotations read and those projected to the nearest rotation (rounded annotations)
        self.rotation_stats = RotationStats()
        self._src_key, self._tgt_key = ("src", "tgt") if self.train else ("rotated_src", "rotated_tgt")
        with self._open() as fh:
            self._length, self._points, self._label_key = self._validate(fh)
        if self.num_points is not None and self.num_points > self._points:
            raise ValueError(
                f"num_points={self.num_points} exceeds the {self._points} points per cloud in {self.path}"
            )

    # --- file access ----------------------------------------------------------------------

    def _open(self) -> h5py.File:
        if not self.path.is_file():
            raise format_error(self.path, "file not found")
        try:
            return h5py.File(self.path, "r")
        except OSError as exc:
            raise format_error(self.path, f"not a readable HDF5 file ({exc})") from None

    def _file(self) -> h5py.File:
        if self._h5 is None or self._pid != os.getpid():
            self._h5 = self._open()
            self._pid = os.getpid()
        return self._h5

    def close(self) -> None:
        """Close this process's file handle (it is reopened on the next access)."""
        if self._h5 is not None and self._pid == os.getpid():
            self._h5.close()
        self._h5 = None

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_h5"], state["_pid"] = None, None
        return state

    def _dataset(self, fh: h5py.File, key: str) -> h5py.Dataset:
        if key not in fh:
            raise format_error(self.path, f"missing key '{key}' (found: {sorted(fh.keys())})", key)
        ds = fh[key]
        if not isinstance(ds, h5py.Dataset):
            raise format_error(self.path, "expected a dataset, found a group", key)
        return ds

    def _validate(self, fh: h5py.File) -> tuple[int, int, str | None]:
        src = self._dataset(fh, self._src_key)
        tgt = self._dataset(fh, self._tgt_key)
        for key, ds in ((self._src_key, src), (self._tgt_key, tgt)):
            if ds.ndim != 3 or ds.shape[2] != 3 or ds.shape[1] == 0:
                raise format_error(self.path, f"expected shape (N, P, 3), got {ds.shape}", key)
        if src.shape[0] != tgt.shape[0]:
            raise format_error(self.path, f"{src.shape[0]} sources but {tgt.shape[0]} targets", self._tgt_key)
        if src.shape[1] != tgt.shape[1]:
            raise format_error(
                self.path, f"{src.shape[1]} source points but {tgt.shape[1]} target points", self._tgt_key
            )
        n = src.shape[0]
        if n == 0:
            raise format_error(self.path, "no pairs (N = 0)", self._src_key)
        label_key = next((k for k in _LABEL_KEYS if k in fh), None)
        if self.train and label_key is None:
            raise format_error(self.path, "missing key 'cat_label' (or 'cat_labels')", "cat_label")
        for key, ds in ((self._src_key, src), (self._tgt_key, tgt)):
            check_numeric_dtype(ds.dtype, self.path, key)
            _check_float(ds.dtype, self.path, key)
        optional = ["match_level"] + ([] if self.train else ["rot_level"])
        for key in [label_key, *optional]:
            if key is None or key not in fh:
                continue
            ds = self._dataset(fh, key)
            if ds.ndim == 0 or ds.shape[0] != n or int(np.prod(ds.shape[1:])) != 1:
                raise format_error(self.path, f"expected shape ({n},) or ({n}, 1), got {ds.shape}", key)
            check_numeric_dtype(ds.dtype, self.path, key)
            self._scalars[key] = check_labels(
                self._whole(ds, key).reshape(n), self.path, lambda i, key=key: f"{key}, row {i}"
            )
        if not self.train:
            tr = self._dataset(fh, "transforms")
            if tr.ndim != 3 or tuple(tr.shape[1:]) not in ((4, 4), (3, 4)) or tr.shape[0] != n:
                raise format_error(self.path, f"expected shape ({n}, 4, 4), got {tr.shape}", "transforms")
            check_numeric_dtype(tr.dtype, self.path, "transforms")
            _check_float(tr.dtype, self.path, "transforms")
            t = self._whole(tr, "transforms").astype(np.float64)
            t, repair = check_rigid_transforms(t, self.path, lambda i: f"transforms, row {i}")
            self.rotation_stats.add(repair)
            self._transforms = t
        return n, int(src.shape[1]), label_key

    def _read(self, key: str, index: int) -> np.ndarray:
        return self._whole(self._dataset(self._file(), key), key, index)

    def _whole(self, ds: h5py.Dataset, key: str, index: int | None = None) -> np.ndarray:
        """``ds[index]`` (``ds[()]`` for None); a failed read, a checksum mismatch included, names file and key."""
        where = key if index is None else f"{key}, row {index}"
        try:
            return np.asarray(ds[() if index is None else index])
        except (OSError, ValueError, KeyError) as exc:
            if ds.fletcher32:
                raise format_error(self.path, f"damaged: the data does not match its HDF5 (fletcher32) checksum "
                                   f"({' '.join(str(exc).split())[:120]}); use an intact copy of the file",
                                   where) from None  # fmt: skip
            raise format_error(self.path, f"cannot read {'it' if index is None else f'item {index}'} ({exc})",
                               where) from None  # fmt: skip

    def _scalar(self, key: str | None, index: int) -> int:
        values = None if key is None else self._scalars.get(key)
        return -1 if values is None else int(values[index])

    def _cloud(self, key: str, index: int) -> tuple[np.ndarray, float]:
        """The points of row ``index`` of ``key`` :math:`(P, 3)`, checked (see the class docstring), and their size."""
        where = f"{key}, row {index}"
        pts = check_points(self._read(key, index), self.path, where)
        size, dist = _size(pts)
        far = int(np.argmax(dist))
        if dist[far] > MAX_SPREAD * size:
            raise format_error(self.path, f"point {far} {pts[far].tolist()} lies {dist[far] / max(size, 1e-300):.3g} "
                               f"times the cloud's size (90th percentile of the distances to its median, {size:.3g}) "
                               f"from it (at most {MAX_SPREAD:g}): damaged data (flipped bytes?); use an intact copy "
                               "of the file", where)  # fmt: skip
        return pts, size

    def _pair(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """Source and target points of pair ``index``; clouds of unlike sizes are damage."""
        src, s_size = self._cloud(self._src_key, index)
        tgt, t_size = self._cloud(self._tgt_key, index)
        lo, hi = sorted((s_size, t_size))
        if hi > MAX_SIZE_RATIO * lo:
            raise format_error(self.path, f"the {self._src_key} and {self._tgt_key} clouds of one object differ in "
                               f"size by {hi / max(lo, 1e-300):.3g} times (90th percentiles of the distances to their "
                               f"medians: {s_size:.3g}, {t_size:.3g}; at most {MAX_SIZE_RATIO:g}): damaged data "
                               "(flipped bytes?); use an intact copy of the file", f"row {index}")  # fmt: skip
        return src, tgt

    # --- items ----------------------------------------------------------------------------

    def set_epoch(self, epoch: int) -> None:
        """Select the pose draw of ``epoch`` (training files only)."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return self._length

    def category_labels(self) -> list[int]:
        """The ``cat_label`` of every item, in order (``-1`` each when the file has none)."""
        values = None if self._label_key is None else self._scalars.get(self._label_key)
        return [-1] * self._length if values is None else [int(v) for v in values]

    def _seeds(self, index: int) -> tuple[np.random.Generator, torch.Generator]:
        key = [self.seed, self.epoch, index] if self.train else [self.seed, index]
        seq = np.random.SeedSequence(key)
        torch_seed = int(seq.generate_state(2, dtype=np.uint64)[1] >> np.uint64(1))
        return np.random.default_rng(seq), torch.Generator().manual_seed(torch_seed)

    def _keypoints(self, pts: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        if self.num_points is None or self.num_points >= len(pts):
            return pts
        return pts[farthest_point_sampling(pts, self.num_points, start=None, rng=rng)]

    def __getitem__(self, index: int) -> dict[str, Any]:
        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} items")
        rng, gen = self._seeds(index)
        src, tgt = self._pair(index)
        src = torch.from_numpy(self._keypoints(src, rng))
        tgt = torch.from_numpy(self._keypoints(tgt, rng))
        if self.train:
            transform = random_transform(
                1,
                max_angle=math.radians(self.max_angle),
                max_translation=self.max_trans / 2,
                dtype=torch.float64,
                generator=gen,
            )[0]
            pose1 = random_transform(
                1, max_angle=math.pi, max_translation=self.max_trans, dtype=torch.float64, generator=gen
            )[0]
            pose2 = transform @ pose1
            src, tgt = apply_transform(pose1, src), apply_transform(pose2, tgt)
        else:
            assert self._transforms is not None
            t = self._transforms[index]
            transform = torch.eye(4, dtype=torch.float64)
            transform[: t.shape[0]] = torch.from_numpy(t)
        item: dict[str, Any] = {
            "src": src.float(),
            "tgt": tgt.float(),
            "transform": transform.float(),
            "cat_label": self._scalar(self._label_key, index),
            "match_level": self._scalar("match_level", index),
        }
        if not self.train:
            item["rot_level"] = self._scalar("rot_level", index)
        return item

    def __repr__(self) -> str:
        return (
            f"MVPRGPairs(path={str(self.path)!r}, train={self.train}, items={len(self)}, "
            f"num_points={self.num_points})"
        )
