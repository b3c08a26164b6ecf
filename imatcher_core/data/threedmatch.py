"""3DMatch / 3DLoMatch registration pairs in GeoTransformer's layout, and the benchmark's ``gt.log`` / ``gt.info``.

Layout read (GeoTransformer's ``data/3DMatch``)::

    root/metadata/{train,val,3DMatch,3DLoMatch}.pkl
    root/metadata/benchmarks/{3DMatch,3DLoMatch}/<scene>/{gt.log,gt.info}   (also accepted: root/benchmarks/...)
    root/data/{train,test}/<scene>/cloud_bin_<i>.pth

A metadata file is a pickled list of dicts with the keys ``scene_name`` (str), ``frag_id0``, ``frag_id1``
(int), ``overlap`` (float), ``pcd0``, ``pcd1`` (paths relative to ``root/data``, e.g.
``test/7-scenes-redkitchen/cloud_bin_0.pth``), ``rotation`` :math:`(3, 3)` and ``translation``
:math:`(3,)`. The transform maps fragment ``frag_id1`` (``pcd1``, GeoTransformer's *source*) onto
fragment ``frag_id0`` (``pcd0``, its *reference*): ``p0 = R p1 + t``, the same matrix as the benchmark's
``gt.log`` entry ``frag_id0 frag_id1``. A point file is an :math:`(N, 3)` float32 numpy array saved
with :func:`torch.save`.

``gt.log`` holds, per pair, a header line ``i j n_fragments`` and the 4 rows of the 4x4 transform of
fragment ``j`` into fragment ``i``; ``gt.info`` the same header and the 6 rows of the 6x6 information
matrix (translation first, then rotation) used by the benchmark's registration recall.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..gt_rotation import RotationStats
from .errors import format_error
from .scene_io import ScenePairs, load_torch_points, metadata_int, metadata_items, stack_arrays
from .validate import check_rigid_transforms, check_rotations

__all__ = [
    "BENCHMARKS",
    "GT_PAIR_TOLERANCE",
    "THREEDMATCH_KEYS",
    "BenchmarkPair",
    "ThreeDMatchPairs",
    "read_gt_info",
    "read_gt_log",
    "write_gt_info",
    "write_gt_log",
]

BENCHMARKS = ("3DMatch", "3DLoMatch")
"""The test subsets that have benchmark files (``gt.log`` / ``gt.info``)."""

THREEDMATCH_KEYS = ("scene_name", "frag_id0", "frag_id1", "overlap", "pcd0", "pcd1", "rotation", "translation")
"""The keys of every metadata item."""

_INT = re.compile(r"[+-]?[0-9]+")

GT_PAIR_TOLERANCE = 5e-3
"""Largest accepted entry-wise difference between a metadata transform and its ``gt.log`` entry.

The real files were made separately: in GeoTransformer's ``3DMatch.pkl`` / ``3DLoMatch.pkl`` the rotations
differ from ``gt.log`` by up to 6e-4 and the translations by up to 1.1e-3 m; a transform stored in the
wrong direction differs by far more.
"""


@dataclass(frozen=True)
class BenchmarkPair:
    """One entry of a ``gt.log`` (``matrix``: :math:`(4, 4)` transform) or ``gt.info`` (:math:`(6, 6)`).

    Attributes:
        frag_id0: the fragment the matrix maps into (GeoTransformer's reference).
        frag_id1: the fragment it maps (the source).
        num_fragments: the third header number, the scene's fragment count.
        matrix: float64 :math:`(4, 4)` transform (``gt.log``) or :math:`(6, 6)` information matrix (``gt.info``).
        line: 1-based line number of the header in the file.
    """

    frag_id0: int
    frag_id1: int
    num_fragments: int
    matrix: np.ndarray
    line: int


def _read_blocks(path: Path, rows: int, cols: int) -> list[BenchmarkPair]:
    """Parse ``header + rows x cols`` blocks (blank lines ignored), every failure naming the line."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise format_error(path, "file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise format_error(path, f"cannot read ({exc})") from None
    lines = [(n, ln.split()) for n, ln in enumerate(text.splitlines(), start=1) if ln.strip()]
    if not lines:
        raise format_error(path, "no pairs (empty file)")
    block = rows + 1
    out: list[BenchmarkPair] = []
    for start in range(0, len(lines), block):
        head_no, head = lines[start]
        if len(head) != 3 or not all(_is_int(x) for x in head):
            got = " ".join(head)
            what = f"expected a header 'i j n_fragments' (3 integers), got {got!r:.80}"
            raise format_error(path, what, f"line {head_no}")
        id0, id1, n = (int(x) for x in head)
        if n <= 0 or not (0 <= id0 < n and 0 <= id1 < n):
            raise format_error(path, f"fragment ids {id0}, {id1} must be in [0, n_fragments={n})", f"line {head_no}")
        body = lines[start + 1 : start + block]
        if len(body) < rows:
            what = f"truncated: pair {id0} {id1} has {len(body)} of {rows} matrix rows"
            raise format_error(path, what, f"line {head_no}")
        mat = np.empty((rows, cols), dtype=np.float64)
        for r, (row_no, row) in enumerate(body):
            if len(row) != cols:
                raise format_error(path, f"expected {cols} numbers, got {len(row)}", f"line {row_no}")
            try:
                mat[r] = [float(x) for x in row]
            except ValueError:
                got = " ".join(row)
                raise format_error(path, f"expected {cols} numbers, got {got!r:.80}", f"line {row_no}") from None
            if not np.isfinite(mat[r]).all():
                raise format_error(path, "non-finite entries (NaN or inf)", f"line {row_no}")
        out.append(BenchmarkPair(id0, id1, n, mat, head_no))
    counts = {p.num_fragments for p in out}
    if len(counts) > 1:
        raise format_error(path, f"headers disagree on the number of fragments: {sorted(counts)}")
    return out


def _is_int(text: str) -> bool:
    return _INT.fullmatch(text) is not None


def read_gt_log(path: str | Path, stats: RotationStats | None = None) -> list[BenchmarkPair]:
    """A 3DMatch ``gt.log``: per pair ``i j n`` and the 4x4 transform of fragment ``j`` into fragment ``i``.

    Every transform must be rigid (:func:`~imatcher_core.data.validate.check_rigid_transforms`: rotation
    block a rotation, the rounding of the file projected with one warning, last row ``0 0 0 1``). The real
    benchmark's rotations are rounded (``max |R^T R - I|`` up to 5e-4), so each of its files warns once.

    Args:
        path: the file.
        stats: when given, the rotations read and projected are counted into it.

    Returns:
        The pairs in file order, ``matrix`` :math:`(4, 4)` float64.

    Raises:
        DatasetFormatError: naming the file and the line of the first malformed entry.
    """
    path = Path(path)
    pairs = _read_blocks(path, 4, 4)
    mats, repair = check_rigid_transforms(
        np.stack([p.matrix for p in pairs]), path, lambda i: f"pair {pairs[i].frag_id0} {pairs[i].frag_id1}, "
        f"line {pairs[i].line}"
    )
    if stats is not None:
        stats.add(repair)
    return [BenchmarkPair(p.frag_id0, p.frag_id1, p.num_fragments, mats[i], p.line) for i, p in enumerate(pairs)]


def read_gt_info(path: str | Path) -> list[BenchmarkPair]:
    """A 3DMatch ``gt.info``: per pair ``i j n`` and the symmetric 6x6 information matrix (``[0, 0] > 0``).

    Args:
        path: the file.

    Returns:
        The pairs in file order, ``matrix`` :math:`(6, 6)` float64.

    Raises:
        DatasetFormatError: naming the file and the line of the first malformed entry.
    """
    path = Path(path)
    pairs = _read_blocks(path, 6, 6)
    for p in pairs:
        m = p.matrix
        scale = float(np.abs(m).max())
        if not m[0, 0] > 0:
            raise format_error(path, f"information matrix must have [0, 0] > 0, got {m[0, 0]:g}", f"line {p.line}")
        if float(np.abs(m - m.T).max()) > 1e-6 * scale:
            raise format_error(path, "information matrix is not symmetric", f"line {p.line}")
    return pairs


def _format_row(values: np.ndarray) -> str:
    return "\t ".join(f"{float(v): .8e}" for v in values) + "\t\n"


def _write_blocks(path: Path, pairs: list[tuple[int, int, int, np.ndarray]]) -> None:
    lines = []
    for id0, id1, n, mat in pairs:
        lines.append(f"{int(id0)}\t {int(id1)}\t {int(n)}\t\n")
        lines += [_format_row(row) for row in np.asarray(mat, dtype=np.float64)]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(lines), encoding="utf-8")


def write_gt_log(path: str | Path, pairs: list[tuple[int, int, int, np.ndarray]]) -> None:
    """Write a ``gt.log`` in the benchmark's format (8 significant digits, tab separated).

    Args:
        path: the file (its folder is created).
        pairs: ``(frag_id0, frag_id1, num_fragments, transform)`` with ``transform`` :math:`(4, 4)`
            mapping fragment ``frag_id1`` into fragment ``frag_id0``.
    """
    _write_blocks(Path(path), pairs)


def write_gt_info(path: str | Path, pairs: list[tuple[int, int, int, np.ndarray]]) -> None:
    """Write a ``gt.info`` in the benchmark's format.

    Args:
        path: the file (its folder is created).
        pairs: ``(frag_id0, frag_id1, num_fragments, information)`` with ``information`` :math:`(6, 6)`.
    """
    _write_blocks(Path(path), pairs)


def _overlap_field(value: Any, path: Path, field: str) -> float:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise format_error(path, f"expected a number, got {value!r:.60}", field)
    out = float(value)
    if not (math.isfinite(out) and 0.0 <= out <= 1.0):
        raise format_error(path, f"expected an overlap in [0, 1], got {out}", field)
    return out


@dataclass(frozen=True)
class _Pair:
    scene_name: str
    frag_id0: int
    frag_id1: int
    overlap: float
    pcd0: Path
    pcd1: Path
    transform: np.ndarray  # (4, 4) float64, pcd1 -> pcd0


class ThreeDMatchPairs(ScenePairs):
    r"""Fragment pairs of 3DMatch / 3DLoMatch (or a set written by :func:`~imatcher_core.data.write_synthetic_3dmatch`).

    Validation (a :class:`DatasetFormatError` naming the file, the item and the key): when the dataset is
    built, every metadata item (the keys of :data:`THREEDMATCH_KEYS`; integer fragment ids >= 0; an overlap in
    [0, 1]; relative point paths without ``..`` whose files exist; a finite :math:`(3, 3)` rotation, rounded
    ones projected with one warning for the file and reflections refused; a finite :math:`(3,)`
    translation) and, for the benchmark subsets when their folder exists, every scene's ``gt.log`` /
    ``gt.info`` (:func:`read_gt_log`, :func:`read_gt_info`; the same pairs in the same order, each metadata
    pair present with a transform within :data:`GT_PAIR_TOLERANCE`). A point file is checked when an item
    reads it (an :math:`(N, 3)` finite numeric array).

    Sampling is deterministic: ``point_limit`` keeps a random subset of each cloud (GeoTransformer's rule)
    drawn from ``(seed, index)``, or ``(seed, epoch, index)`` with ``train=True`` (epoch from
    :meth:`set_epoch`).

    Args:
        root: the dataset folder (holding ``metadata/`` and ``data/``).
        subset: ``"train"``, ``"val"``, ``"3DMatch"`` or ``"3DLoMatch"`` (any ``metadata/<subset>.pkl``).
        point_limit: keep at most this many points per cloud (None: all).
        voxel_size: when given, voxel-downsample each cloud first (the real data are already at 2.5 cm).
        overlap_threshold: keep only pairs whose overlap is greater (as upstream's ``overlap_threshold``).
        train: training mode (per-epoch sampling).
        seed: base seed.
        unsafe_load: load point files with full unpickling (trusted files only; see
            :func:`~imatcher_core.data.scene_io.load_torch_points`).

    Items are dicts: ``src`` :math:`(N, 3)` (fragment ``frag_id1``), ``tgt`` :math:`(M, 3)` (fragment
    ``frag_id0``), ``transform`` :math:`(4, 4)` (float32 CPU tensors; ``apply_transform(transform, src)``
    overlays ``tgt`` on the overlap), ``scene_name`` (str), ``frag_id0``, ``frag_id1`` (int), ``overlap``
    (float) and ``index`` (int). Clouds differ in size between items: batch them with a list collate.
    """

    _subset_example = "3DMatch"

    def __init__(
        self,
        root: str | Path,
        subset: str = "train",
        *,
        point_limit: int | None = None,
        voxel_size: float | None = None,
        overlap_threshold: float | None = None,
        train: bool = False,
        seed: int = 0,
        unsafe_load: bool = False,
    ) -> None:
        # read by _index, which the base's __init__ calls (rotation_stats then also counts the gt.log rotations)
        self.unsafe_load = bool(unsafe_load)
        self.overlap_threshold = overlap_threshold
        self.data_root = Path(root) / "data"
        super().__init__(root, subset, point_limit=point_limit, voxel_size=voxel_size, train=train, seed=seed)
        #: per scene, the ``gt.log`` and ``gt.info`` pairs (benchmark subsets whose folder exists)
        self.benchmark: dict[str, tuple[list[BenchmarkPair], list[BenchmarkPair]]] = {}
        self.benchmark_dir = self._benchmark_dir()
        if self.benchmark_dir is not None:
            self._check_benchmark(self.benchmark_dir)

    # --- index ------------------------------------------------------------------------------

    def _index(self) -> list[_Pair]:
        overlap_threshold, path = self.overlap_threshold, self.metadata_path
        items = metadata_items(path, THREEDMATCH_KEYS)

        def field(i: int, key: str) -> str:
            return f"item {i}: {key}"

        rots = stack_arrays([it["rotation"] for it in items], path, lambda i: field(i, "rotation"), (3, 3))
        trans = stack_arrays([it["translation"] for it in items], path, lambda i: field(i, "translation"), (3,))
        rots, repair = check_rotations(rots, path, lambda i: field(i, "rotation"))
        self.rotation_stats.add(repair)
        seen: set[Path] = set()
        pairs = []
        for i, it in enumerate(items):
            scene = it["scene_name"]
            if not isinstance(scene, str) or not scene:
                raise format_error(path, f"expected a scene name, got {scene!r:.60}", field(i, "scene_name"))
            id0 = metadata_int(it["frag_id0"], path, field(i, "frag_id0"))
            id1 = metadata_int(it["frag_id1"], path, field(i, "frag_id1"))
            overlap = _overlap_field(it["overlap"], path, field(i, "overlap"))
            files = self._point_files(it, i, self.data_root, seen)
            t = np.eye(4)
            t[:3, :3], t[:3, 3] = rots[i], trans[i]
            if overlap_threshold is None or overlap > overlap_threshold:
                pairs.append(_Pair(scene, id0, id1, overlap, files[0], files[1], t))
        if not pairs:
            raise format_error(path, f"no pair with overlap > {overlap_threshold}")
        return pairs

    def _benchmark_dir(self) -> Path | None:
        if self.subset not in BENCHMARKS:
            return None
        for base in (self.root / "metadata" / "benchmarks", self.root / "benchmarks"):
            if (base / self.subset).is_dir():
                return base / self.subset
        return None

    def _check_benchmark(self, folder: Path) -> None:
        by_scene: dict[str, list[tuple[int, _Pair]]] = {}
        for i, p in enumerate(self.pairs):
            by_scene.setdefault(p.scene_name, []).append((i, p))
        for scene, lst in by_scene.items():
            log_path, info_path = folder / scene / "gt.log", folder / scene / "gt.info"
            log, info = read_gt_log(log_path, self.rotation_stats), read_gt_info(info_path)
            if [(p.frag_id0, p.frag_id1) for p in log] != [(p.frag_id0, p.frag_id1) for p in info]:
                raise format_error(info_path, f"pairs differ from those of {log_path} (same pairs, same order)")
            index = {(p.frag_id0, p.frag_id1): p for p in log}
            for i, pair in lst:
                entry = index.get((pair.frag_id0, pair.frag_id1))
                where = f"item {i}: {pair.scene_name} {pair.frag_id0} {pair.frag_id1}"
                if entry is None:
                    raise format_error(log_path, f"no entry for the metadata pair of {self.metadata_path}", where)
                diff = float(np.abs(entry.matrix[:3] - pair.transform[:3]).max())
                if diff > GT_PAIR_TOLERANCE:
                    raise format_error(
                        log_path,
                        f"transform differs from the one in {self.metadata_path} by {diff:.3g} "
                        f"(> {GT_PAIR_TOLERANCE:g}); is rotation/translation the transform of pcd1 into pcd0?",
                        f"{where}, line {entry.line}",
                    )
            self.benchmark[scene] = (log, info)

    # --- hooks of ScenePairs ---------------------------------------------------------------

    def _load_points(self, file: Path) -> np.ndarray:
        return load_torch_points(file, unsafe_load=self.unsafe_load)

    def _labels(self, pair: _Pair) -> dict[str, Any]:
        return {"scene_name": pair.scene_name, "frag_id0": pair.frag_id0, "frag_id1": pair.frag_id1,
                "overlap": pair.overlap}  # fmt: skip

    def _repr_extra(self) -> str:
        return f", benchmark={'yes' if self.benchmark else 'no'}"
