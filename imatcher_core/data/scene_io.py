"""Shared pieces of the scene-level readers (3DMatch, KITTI odometry): safe loading of GeoTransformer's files.

GeoTransformer's metadata are Python pickles (lists of dicts holding numpy arrays and scalars) and its
3DMatch point files are numpy arrays saved with :func:`torch.save`. Neither is loaded unsafely here:

* :func:`load_metadata_pickle` unpickles with an allowlist: builtin containers and numbers, the numpy
  globals that arrays, dtypes and scalars need (``_reconstruct``, ``ndarray``, ``dtype``, ``scalar``,
  under their ``numpy.core`` and ``numpy._core`` names, and the ``numpy.dtypes`` classes) and
  ``_codecs.encode`` (protocol 2 stores bytes through it); any other global is refused with a
  :class:`~imatcher_core.data.errors.DatasetFormatError` naming the file and the global;
* :func:`load_torch_points` calls ``torch.load(..., weights_only=True)`` inside
  :func:`torch.serialization.safe_globals` with the same numpy allowlist (torch >= 2.6 refuses numpy
  arrays in weights-only mode otherwise, which is why upstream needs ``TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD=1``).
  The allowlist is local to the call; nothing is added to torch's global list.

Also: :class:`ScenePairs` (the part of :class:`~imatcher_core.data.KittiPairs` and
:class:`~imatcher_core.data.ThreeDMatchPairs` that does not depend on the format: arguments, point files,
items), :func:`voxel_downsample` (the mean of the points of each occupied voxel, as Open3D's
``voxel_down_sample``, computed in a fixed order so every machine gives the same bytes),
:func:`point_limit_indices` (GeoTransformer's ``point_limit``: a random subset, here seeded) and
:func:`item_rng` (the per-item generator of ``(seed, epoch, index)``).
"""

from __future__ import annotations

import builtins
import codecs
import io
import math
import pickle
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from ..gt_rotation import RotationStats
from .errors import format_error
from .validate import check_points

__all__ = [
    "ScenePairs",
    "check_relative_path",
    "item_rng",
    "load_metadata_pickle",
    "load_torch_points",
    "metadata_int",
    "metadata_items",
    "point_limit_indices",
    "stack_arrays",
    "voxel_downsample",
]


def _numpy_core() -> Any:
    core = getattr(np, "_core", None)
    if core is None:  # numpy < 2
        core = np.core
    return core.multiarray


def _allowed_numpy_globals() -> dict[tuple[str, str], Any]:
    mod = _numpy_core()
    out: dict[tuple[str, str], Any] = {
        ("numpy", "ndarray"): np.ndarray,
        ("numpy", "dtype"): np.dtype,
        ("_codecs", "encode"): codecs.encode,  # protocol 2 pickles store bytes (an array's buffer) through it
    }
    for name in ("numpy.core.multiarray", "numpy._core.multiarray"):
        out[(name, "_reconstruct")] = mod._reconstruct
        out[(name, "scalar")] = mod.scalar
    # numpy >= 1.25 may pickle a dtype through its class (numpy.dtypes.Float64DType, ...)
    dtypes = getattr(np, "dtypes", None)
    if dtypes is not None:
        for name in dir(dtypes):
            obj = getattr(dtypes, name)
            if isinstance(obj, type) and issubclass(obj, np.dtype):
                out[("numpy.dtypes", name)] = obj
    return out


_BUILTINS = frozenset(("list", "dict", "tuple", "set", "frozenset", "int", "float", "str", "bytes", "bool", "complex"))


class _MetadataUnpickler(pickle.Unpickler):
    """An unpickler that resolves only builtin containers and the numpy array / scalar globals."""

    def __init__(self, file: io.BufferedIOBase, allowed: dict[tuple[str, str], Any]) -> None:
        super().__init__(file)
        self._allowed = allowed

    def find_class(self, module: str, name: str) -> Any:
        if module == "builtins" and name in _BUILTINS:
            return getattr(builtins, name)
        obj = self._allowed.get((module, name))
        if obj is None:
            raise pickle.UnpicklingError(f"global '{module}.{name}' is not allowed")
        return obj


def load_metadata_pickle(path: str | Path) -> Any:
    """Unpickle a GeoTransformer metadata file with an allowlist (numpy arrays and scalars, builtins).

    Args:
        path: the ``.pkl`` file.

    Returns:
        The unpickled object (for GeoTransformer's files, a list of dicts).

    Raises:
        DatasetFormatError: the file is missing, truncated, not a pickle, or refers to any other global.
    """
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            return _MetadataUnpickler(fh, _allowed_numpy_globals()).load()
    except FileNotFoundError:
        raise format_error(path, "file not found") from None
    except pickle.UnpicklingError as exc:
        raise format_error(path, f"not a readable metadata pickle ({exc})") from None
    except (EOFError, OSError, ValueError, TypeError, AttributeError, IndexError, KeyError, ImportError) as exc:
        raise format_error(path, f"not a readable metadata pickle ({type(exc).__name__}: {exc})") from None


def _torch_safe_globals() -> list[Any]:
    mod = _numpy_core()
    out: list[Any] = [np.ndarray, np.dtype, mod._reconstruct, mod.scalar, bytes]  # bytes: an empty array's buffer
    # files written with numpy < 2 name the functions under numpy.core
    out += [(mod._reconstruct, "numpy.core.multiarray._reconstruct"), (mod.scalar, "numpy.core.multiarray.scalar")]
    dtypes = getattr(np, "dtypes", None)
    if dtypes is not None:
        out += [obj for obj in vars(dtypes).values() if isinstance(obj, type) and issubclass(obj, np.dtype)]
    return out


def load_torch_points(path: str | Path, *, unsafe_load: bool = False) -> np.ndarray:
    """The array of a point file saved with :func:`torch.save` (a numpy array or a tensor).

    Loaded with ``weights_only=True`` and a local allowlist of the numpy globals an array needs; with
    ``unsafe_load=True`` (only for files you trust) with ``weights_only=False``.

    Args:
        path: the ``.pth`` file.
        unsafe_load: load with full unpickling (arbitrary code can run: trusted files only).

    Returns:
        The stored array, unchecked (the caller validates shape and values).

    Raises:
        DatasetFormatError: the file is missing or unreadable, refers to a global outside the allowlist, or
            holds something other than an array or a tensor.
    """
    path = Path(path)
    if not path.is_file():
        raise format_error(path, "point file not found")
    try:
        if unsafe_load:
            obj = torch.load(path, map_location="cpu", weights_only=False)
        else:
            with torch.serialization.safe_globals(_torch_safe_globals()):
                obj = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        first = str(exc).strip().splitlines()
        hint = next((ln.strip() for ln in first if "Unsupported global" in ln), first[-1] if first else "")
        raise format_error(
            path, f"refused by weights-only loading ({hint}); if the file is trusted, pass unsafe_load=True"
        ) from None
    except (RuntimeError, OSError, EOFError, ValueError, AttributeError) as exc:
        raise format_error(path, f"not a readable torch file ({type(exc).__name__}: {str(exc)[:200]})") from None
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu().numpy()
    if isinstance(obj, np.ndarray):
        return obj
    raise format_error(path, f"expected a saved array or tensor of points, got {type(obj).__name__}")


def check_relative_path(value: Any, root: Path, path: Path, field: str) -> Path:
    """A metadata path (``pcd0``/``pcd1``): a relative string that stays inside ``root``.

    Args:
        value: the value stored in the metadata.
        root: the folder it is relative to.
        path: the metadata file, for the message.
        field: item and key, for the message.

    Returns:
        ``root / value``.
    """
    if not isinstance(value, str) or not value:
        raise format_error(path, f"expected a relative file path, got {value!r:.60}", field)
    rel = Path(value)
    if rel.is_absolute() or ".." in rel.parts:
        raise format_error(path, f"point file path must be relative to {root} without '..', got {value!r}", field)
    return root / rel


def voxel_downsample(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """The mean of the points in each occupied voxel of an axis-aligned grid (Open3D's ``voxel_down_sample``).

    The voxels are ``floor(p / voxel_size)`` (grid anchored at the origin) and come out in lexicographic
    order of their integer coordinates; the means are sequential sums (``np.bincount``), so the result is the
    same on every machine.

    Args:
        points: :math:`(N, 3)` points.
        voxel_size: edge length, > 0.

    Returns:
        :math:`(V, 3)` float64 voxel means, ``V <= N``.
    """
    pts = np.asarray(points, dtype=np.float64)
    if not voxel_size > 0:
        raise ValueError(f"voxel_size must be > 0, got {voxel_size}")
    if len(pts) == 0:
        return pts.reshape(0, 3)
    keys = np.floor(pts / voxel_size).astype(np.int64)
    keys -= keys.min(axis=0)
    span = keys.max(axis=0) + 1
    flat = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]  # lexicographic order of (x, y, z)
    _, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    out = np.empty((len(counts), 3), dtype=np.float64)
    for d in range(3):
        out[:, d] = np.bincount(inverse, weights=pts[:, d], minlength=len(counts)) / counts
    return out


def point_limit_indices(num: int, limit: int | None, rng: np.random.Generator) -> np.ndarray | None:
    """GeoTransformer's ``point_limit``: ``limit`` distinct random indices when ``num > limit``, else None.

    Args:
        num: points available.
        limit: the cap (None: no cap).
        rng: the item's generator.

    Returns:
        :math:`(limit,)` int64 indices in random order, or None (keep all points).
    """
    if limit is None or num <= limit:
        return None
    return rng.permutation(num)[:limit].astype(np.int64)


def item_rng(seed: int, epoch: int, index: int, train: bool) -> np.random.Generator:
    """The generator of one item: seeded by ``(seed, epoch, index)`` in training, ``(seed, index)`` otherwise."""
    key = [seed, epoch, index] if train else [seed, index]
    return np.random.default_rng(np.random.SeedSequence(key))


def stack_arrays(
    values: list[Any], path: Path, field_of: Callable[[int], str], shape: tuple[int, ...]
) -> np.ndarray:
    """Stack metadata arrays of one ``shape`` into a float64 array, naming the first malformed one.

    Args:
        values: the stored values (numpy arrays, nested lists or tensors).
        path: the metadata file, for the message.
        field_of: ``field_of(i)`` names item ``i`` and its key.
        shape: the required shape of each value.

    Returns:
        :math:`(M, *shape)` float64 array (finite).
    """
    out = np.empty((len(values), *shape), dtype=np.float64)
    for i, value in enumerate(values):
        try:
            arr = np.asarray(value)
        except (ValueError, TypeError):
            raise format_error(path, f"expected a {shape} numeric array, got {value!r:.60}", field_of(i)) from None
        if arr.dtype.kind not in "fiu" or arr.shape != shape:
            raise format_error(
                path, f"expected a numeric array of shape {shape}, got {arr.dtype} {arr.shape}", field_of(i)
            )
        out[i] = arr
    finite = np.isfinite(out.reshape(len(out), -1)).all(axis=1)
    if not finite.all():
        i = int(np.argmin(finite))
        raise format_error(path, "non-finite entries (NaN or inf)", field_of(i))
    return out


def metadata_int(value: Any, path: Path, field: str) -> int:
    """A non-negative integer metadata value (a Python or numpy integer, not a bool)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise format_error(path, f"expected an integer, got {value!r:.60}", field)
    if value < 0:
        raise format_error(path, f"must be >= 0, got {value}", field)
    return int(value)


def metadata_items(path: Path, keys: tuple[str, ...]) -> list[dict[str, Any]]:
    """Load a metadata pickle and check it is a non-empty list of dicts holding ``keys``.

    Args:
        path: the ``.pkl`` file.
        keys: the required keys of every item.

    Returns:
        The items.
    """
    items = load_metadata_pickle(path)
    if not isinstance(items, list):
        raise format_error(path, f"expected a list of pair dicts, got {type(items).__name__}")
    if not items:
        raise format_error(path, "no pairs (empty list)")
    for i, it in enumerate(items):
        if not isinstance(it, dict):
            raise format_error(path, f"expected a dict, got {type(it).__name__}", f"item {i}")
        missing = [k for k in keys if k not in it]
        if missing:
            raise format_error(path, f"missing key '{missing[0]}' (found: {sorted(map(str, it))})", f"item {i}")
    return items


class ScenePairs(Dataset):
    """The format-independent part of the scene-level pair datasets (KITTI odometry, 3DMatch).

    The base of :class:`~imatcher_core.data.KittiPairs` and :class:`~imatcher_core.data.ThreeDMatchPairs`.
    A subclass provides the hooks :meth:`_index` (the pairs of the metadata file, called last in ``__init__``:
    records with ``pcd0``, ``pcd1`` and ``transform`` :math:`(4, 4)` float64, ``pcd1`` into ``pcd0``),
    :meth:`_load_points` (read one point file), :meth:`_labels` (the extra keys of an item, in order) and
    optionally :meth:`_repr_extra`.
    Items are dicts: ``src`` :math:`(N, 3)` (``pcd1``), ``tgt`` :math:`(M, 3)` (``pcd0``), ``transform``
    :math:`(4, 4)` (float32 CPU tensors), the labels and ``index`` (int).

    Args:
        root: the dataset folder (holding ``metadata/``).
        subset: the name of a ``metadata/<subset>.pkl``.
        point_limit: keep at most this many points per cloud (None: all), a random subset drawn from
            ``(seed, index)``, or ``(seed, epoch, index)`` with ``train=True``.
        voxel_size: when given, voxel-downsample each cloud first.
        train: training mode (per-epoch sampling, epoch from :meth:`set_epoch`).
        seed: base seed.
    """

    #: a subset named in the message of a bad ``subset`` (besides ``'train'``)
    _subset_example = "test"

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
            raise ValueError(
                f"subset must be a metadata file name such as 'train' or {self._subset_example!r}, got {subset!r}"
            )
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

    # --- hooks ------------------------------------------------------------------------------

    def _index(self) -> list[Any]:
        """The validated pairs of :attr:`metadata_path` (each with ``pcd0``, ``pcd1``, ``transform``)."""
        raise NotImplementedError

    def _load_points(self, file: Path) -> np.ndarray:
        """The stored array of one point file, unchecked (the format's reader)."""
        raise NotImplementedError

    def _labels(self, pair: Any) -> dict[str, Any]:
        """The format's keys of an item and of :meth:`pair_info` (before the paths), in order."""
        raise NotImplementedError

    def _repr_extra(self) -> str:
        """Text appended inside the repr (``", key=value"`` or empty)."""
        return ""

    # --- shared -----------------------------------------------------------------------------

    def _point_files(self, item: dict[str, Any], i: int, base: Path, seen: set[Path]) -> list[Path]:
        """The checked ``pcd0``, ``pcd1`` files of metadata item ``i`` (relative to ``base``; each new one exists).

        Args:
            item: the metadata item.
            i: its index, for the message.
            base: the folder its paths are relative to.
            seen: the files checked already (updated).

        Returns:
            ``[pcd0, pcd1]``.
        """
        path = self.metadata_path
        files = []
        for key in ("pcd0", "pcd1"):
            field = f"item {i}: {key}"
            file = check_relative_path(item[key], base, path, field)
            if file not in seen:
                if not file.is_file():
                    raise format_error(file, f"point file not found (named by {path}, {field})")
                seen.add(file)
            files.append(file)
        return files

    def set_epoch(self, epoch: int) -> None:
        """Select the sampling of ``epoch`` (no effect when ``train=False``)."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.pairs)

    def pair_info(self, index: int) -> dict[str, Any]:
        """The metadata of item ``index`` without reading its points.

        Returns:
            The format's labels (those of an item), ``pcd0``, ``pcd1`` (paths) and ``transform``
            (:math:`(4, 4)` float64 numpy, ``pcd1`` into ``pcd0``).
        """
        p = self.pairs[index]
        return {**self._labels(p), "pcd0": p.pcd0, "pcd1": p.pcd1, "transform": p.transform.copy()}

    def points(self, file: Path) -> np.ndarray:
        """The validated points of one point file, :math:`(N, 3)` float64 (voxelised when ``voxel_size``)."""
        pts = check_points(self._load_points(file), file, "points")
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
            **self._labels(p),
            "index": index,
        }

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(root={str(self.root)!r}, subset={self.subset!r}, items={len(self)}, "
            f"point_limit={self.point_limit}{self._repr_extra()})"
        )
