"""Resolve a ``--data`` spec into train/test datasets; built-in synthetic sets live in a cache.

Specs:

* ``tudl:PATH`` — a BOP TUD-L folder (``PATH/models``, ``PATH/<split>/...``): training on the
  ``train_split`` (default ``train_real``), testing on ``test_split`` (default ``test``, 200 frames
  per object as DiffusionReg does). Read only.
* ``mvp:PATH`` — MVP-RG: a folder holding ``MVP_Train_RG.h5`` and ``MVP_Test_RG.h5`` (or the path
  of one of them). Read only.
* ``synthetic-tudl`` / ``synthetic-mvp`` — generated once by
  :func:`imatcher_core.data.write_synthetic_tudl` / :func:`~imatcher_core.data.write_synthetic_mvp`
  into ``<cache_dir>/<name>-<hash of the generator parameters>/`` (``cache_dir`` defaults to
  ``$IMATCHER_CACHE``, else ``$XDG_CACHE_HOME/imatcher``, else ``~/.cache/imatcher``). A set is
  written to a temporary folder and renamed into place, so an interrupted generation never leaves
  a half-written set behind and concurrent runs agree. A generating process holds an exclusive
  ``flock`` on ``<temporary folder>/.lock``; a killed one leaves its ``.<name>-*`` folder behind,
  which the next generation into that cache removes (:func:`remove_stale_generations`: folders
  whose lock nobody holds, or, without a lock file, untouched for an hour). Nothing is ever written
  into a user's data folder.
* ``synthetic-3dmatch`` / ``3dmatch:PATH`` / ``synthetic-kitti`` / ``kitti:PATH`` — scene-level pairs in
  GeoTransformer's layouts (the GeoTransformer adapter's data; ``synthetic-3dmatch`` and ``synthetic-kitti``
  are generated into the cache like the other synthetic sets), see :mod:`.scene_data`; ``DataBundle.kind``
  ``"3dmatch"`` / ``"kitti"``. Clouds keep their sizes: batch them one pair at a time.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
import time
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from torch.utils.data import Dataset

from .scene_data import SCENE_KINDS, scene_datasets

__all__ = [
    "DataBundle",
    "DataOptions",
    "LimitedRotation",
    "WithNormals",
    "default_cache_dir",
    "holdout_indices",
    "parse_data_spec",
    "remove_stale_generations",
    "resolve_data",
]

SYNTHETIC_VERSION = 2  # bump when the generators' output changes, to invalidate old caches
KINDS = ("tudl", "mvp", "synthetic-tudl", "synthetic-mvp", "3dmatch", "kitti", "synthetic-3dmatch", "synthetic-kitti")


@dataclass
class DataOptions:
    """How pairs are drawn from a dataset (defaults: the paper's TUD-L protocol)."""

    num_src: int = 512  # TUD-L: observed points drawn with replacement (DiffusionReg)
    num_tgt: int | None = None  # TUD-L: model points; None: 1024 (DiffusionReg), == num_src for DCP (see train)
    mvp_points: int | None = 768  # MVP-RG: farthest-point keypoints per cloud (LoGDesc)
    normals: bool = False  # also return src/tgt normals (RPMNet's PPF features need them)
    train_split: str = "train_real"  # tudl:PATH training split
    test_split: str = "test"  # tudl:PATH test split
    train_frames_per_object: int | None = None  # cap on TUD-L training instances per object
    test_frames_per_object: int | None = 200  # TUD-L test instances per object (DiffusionReg: 200)
    noise_std: float = 0.0  # Gaussian noise on the TUD-L source points (normalised units)
    max_train_pairs: int | None = None  # keep only the first N training pairs (debugging)
    max_test_pairs: int | None = None  # keep only N evenly spaced test pairs
    # synthetic TUD-L generator (write_synthetic_tudl); the test set uses seed + 1
    synth_train_frames: int = 100  # frames per object in the synthetic training set
    synth_test_frames: int = 50  # frames per object in the synthetic test set
    synth_image_size: tuple[int, int] = (640, 480)
    synth_objects: list[int] | None = None  # procedural objects (default: all)
    synth_models_dir: str | None = None  # render these BOP models instead (e.g. the real TUD-L ones)
    # synthetic MVP-RG generator (write_synthetic_mvp)
    synth_mvp_train: int = 256
    synth_mvp_test: int = 64
    synth_mvp_points: int = 2048
    max_rotation_deg: float | None = None  # re-pose each target so the GT rotation is <= this (None: as stored)
    data_seed: int = 0  # seed of the generated sets (independent of the training seed)
    # evaluation split: "test" (the dataset's test split) or "val" (a validation split carved from the
    # training data: the last ``val_fraction`` of each object's training instances, held out of training)
    eval_split: str = "test"
    val_fraction: float = 0.2
    # scene-level data (synthetic-3dmatch, synthetic-kitti, 3dmatch:PATH, kitti:PATH; see .scene_data)
    scene_point_limit: int | None = None  # at most this many points per cloud (GeoTransformer's point_limit)
    scene_test_subset: str = "3DMatch"  # 3dmatch test subset: "3DMatch" or "3DLoMatch"
    # synthetic-3dmatch: train / val / test rooms; synthetic-kitti: train / val / test sequences (<= 6 / 2 / 3)
    synth_scene_rooms: tuple[int, int, int] = (3, 1, 2)
    synth_scene_fragments: int = 8  # synthetic-3dmatch: fragments scanned per room; synthetic-kitti: scans per sequence
    extra: dict[str, Any] = field(default_factory=dict)  # reserved

    def to_dict(self) -> dict[str, Any]:
        """A JSON-compatible dict (``synth_image_size`` as a list)."""
        d = asdict(self)
        d["synth_image_size"] = list(self.synth_image_size)
        d["synth_scene_rooms"] = list(self.synth_scene_rooms)
        return d


@dataclass
class DataBundle:
    """The resolved datasets and what the evaluation needs to know about them."""

    spec: str
    kind: str  # "tudl", "mvp", "3dmatch" or "kitti" (the protocol of the metrics)
    train: Dataset
    test: Dataset
    roots: dict[str, str]  # where the data was read from
    length_unit_mm: float | None  # TUD-L: mm per point unit (256), None for MVP-RG
    eval_split: str = "test"  # what ``test`` holds: "test" or "val" (carved from the training data)


def default_cache_dir() -> Path:
    """``$IMATCHER_CACHE``, else ``$XDG_CACHE_HOME/imatcher`` or ``~/.cache/imatcher``."""
    if os.environ.get("IMATCHER_CACHE"):
        return Path(os.environ["IMATCHER_CACHE"]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base).expanduser() / "imatcher"


def parse_data_spec(spec: str | None) -> tuple[str, str | None]:
    """``"tudl:/x"`` -> ``("tudl", "/x")``; ``None`` -> the built-in synthetic TUD-L set.

    Raises:
        ValueError: unknown kind, or a path given to / missing from the wrong kind.
    """
    if spec is None or spec == "":
        return "synthetic-tudl", None
    kind, sep, path = spec.partition(":")
    if kind not in KINDS:
        raise ValueError(f"unknown data spec {spec!r}; use one of tudl:PATH, mvp:PATH, synthetic-tudl, synthetic-mvp, "
                         "3dmatch:PATH, kitti:PATH, synthetic-3dmatch, synthetic-kitti")
    if kind.startswith("synthetic"):
        if sep:
            raise ValueError(f"{kind} takes no path (got {spec!r}); use --cache-dir to choose where it is written")
        return kind, None
    if not path:
        raise ValueError(f"data spec {spec!r} needs a path: {kind}:PATH")
    return kind, path


def _cache_key(name: str, params: dict[str, Any]) -> str:
    blob = json.dumps({"name": name, "version": SYNTHETIC_VERSION, **params}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


#: A temporary generation folder without a lock file (an older version's) is stale after this long.
STALE_UNLOCKED_S = 3600.0


def _try_lock(path: Path) -> Any:
    """An open file holding an exclusive non-blocking ``flock`` on ``path``, or None when another process holds it."""
    try:
        import fcntl
    except ImportError:  # no flock (Windows): treat as held, never remove
        return None
    fh = path.open("a")
    try:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        fh.close()
        return None
    return fh


def remove_stale_generations(cache_dir: Path, name: str) -> list[Path]:
    """Remove the ``.<name>-*`` temporary folders that killed generations left in ``cache_dir``.

    A folder is stale when nobody holds the ``flock`` on its ``.lock`` (its generator has exited),
    or, without a ``.lock``, when it was not modified for :data:`STALE_UNLOCKED_S` seconds. A
    generation still running in another process keeps its lock and its folder.

    Returns:
        The folders removed.
    """
    removed: list[Path] = []
    if not cache_dir.is_dir():
        return removed
    for folder in cache_dir.glob(f".{name}-*"):
        if not folder.is_dir():
            continue
        lock = folder / ".lock"
        if lock.exists():
            held = _try_lock(lock)
            if held is None:
                continue
            try:
                shutil.rmtree(folder, ignore_errors=True)
            finally:
                held.close()
        elif time.time() - folder.stat().st_mtime > STALE_UNLOCKED_S:
            shutil.rmtree(folder, ignore_errors=True)
        else:
            continue
        removed.append(folder)
    return removed


def _generate_cached(cache_dir: Path, name: str, params: dict[str, Any], writer) -> Path:
    """``cache_dir/name-<key>``; generated (via a temporary folder + rename) when missing.

    Before generating, the stale temporary folders of earlier, killed generations of ``name`` are
    removed (:func:`remove_stale_generations`), with a warning naming them.
    """
    final = cache_dir / f"{name}-{_cache_key(name, params)}"
    if (final / ".complete").exists():
        return final
    cache_dir.mkdir(parents=True, exist_ok=True)
    stale = remove_stale_generations(cache_dir, name)
    if stale:
        warnings.warn(f"removed {len(stale)} folder(s) left by interrupted {name} generations: "
                      f"{', '.join(str(f) for f in stale)}", stacklevel=2)  # fmt: skip
    tmp = Path(tempfile.mkdtemp(prefix=f".{name}-", dir=cache_dir))
    lock = _try_lock(tmp / ".lock")
    try:
        writer(tmp / "data")
        (tmp / "data" / "params.json").write_text(json.dumps(params, indent=1, sort_keys=True))
        (tmp / "data" / ".complete").write_text("ok\n")
        try:
            os.replace(tmp / "data", final)
        except OSError:  # another process won the race (final exists and is not empty)
            if not (final / ".complete").exists():
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        if lock is not None:
            lock.close()
    return final


def _subset(ds: Dataset, n: int | None, spread: bool) -> Dataset:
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


class _Frozen(Dataset):
    """A dataset whose per-epoch randomness stays at epoch 0 (a fixed validation draw)."""

    def __init__(self, base: Dataset) -> None:
        self.base = base

    def __len__(self) -> int:
        return len(self.base)  # type: ignore[arg-type]

    def __getitem__(self, index: int) -> dict[str, Any]:
        return self.base[index]


def _take(ds: Dataset, idx: list[int]) -> Dataset:
    from torch.utils.data import Subset

    sub = Subset(ds, idx)
    if hasattr(ds, "set_epoch"):
        sub.set_epoch = ds.set_epoch  # type: ignore[attr-defined]
    return sub


def _tudl_pairs(root: Path, split: str, train: bool, opts: DataOptions, seed: int, frames: int | None):
    from ..data import TUDLPairs

    return TUDLPairs(
        root,
        split=split,
        num_src=opts.num_src,
        num_tgt=opts.num_tgt if opts.num_tgt is not None else 1024,
        normals=opts.normals,
        noise_std=opts.noise_std if train else 0.0,
        train=train,
        seed=seed,
        frames_per_object=frames,
    )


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

        from ..data import estimate_normals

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
    axis and an angle ``U[0, max_angle_deg]`` (the RPMNet / MVP-RG protocol); the item's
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

        from ..geometry import apply_transform, invert_transform, random_rotation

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


def _mvp_files(path: Path) -> tuple[Path, Path]:
    if path.is_file():
        path = path.parent
    train, test = path / "MVP_Train_RG.h5", path / "MVP_Test_RG.h5"
    missing = [p.name for p in (train, test) if not p.is_file()]
    if missing:
        raise FileNotFoundError(f"MVP-RG folder {path} lacks {', '.join(missing)}")
    return train, test


def synthetic_tudl_roots(opts: DataOptions, cache_dir: str | Path | None = None) -> tuple[Path, Path]:
    """Generate (once) and return the roots of the synthetic TUD-L training and test sets."""
    from ..data import write_synthetic_tudl

    cache = Path(cache_dir).expanduser() if cache_dir else default_cache_dir()
    roots = []
    for split, frames, seed in (
        ("train", opts.synth_train_frames, opts.data_seed),
        ("test", opts.synth_test_frames, opts.data_seed + 1),
    ):
        params = {
            "split": split,
            "frames": int(frames),
            "seed": int(seed),
            "image_size": list(opts.synth_image_size),
            "objects": opts.synth_objects,
            "models_dir": str(Path(opts.synth_models_dir).resolve()) if opts.synth_models_dir else None,
        }

        def writer(out: Path, split=split, frames=frames, seed=seed) -> None:
            write_synthetic_tudl(
                out,
                num_frames_per_object=int(frames),
                objects=opts.synth_objects,
                models_dir=opts.synth_models_dir,
                seed=int(seed),
                image_size=tuple(opts.synth_image_size),
                split=split,
            )

        roots.append(_generate_cached(cache, "synthetic-tudl", params, writer))
    return roots[0], roots[1]


def resolve_data(
    spec: str | None, opts: DataOptions | None = None, *, seed: int = 0, cache_dir: str | Path | None = None
) -> DataBundle:
    """Build the train and test datasets named by ``spec`` (see the module docstring).

    Args:
        spec: ``tudl:PATH``, ``mvp:PATH``, ``synthetic-tudl``, ``synthetic-mvp``, ``3dmatch:PATH``, ``kitti:PATH``,
            ``synthetic-3dmatch``, ``synthetic-kitti`` or ``None`` (synthetic TUD-L).
        opts: sampling options.
        seed: sampling seed of the training set (the test sampling uses a fixed seed so that every
            run evaluates the very same pairs).
        cache_dir: where synthetic sets are generated.
    """
    opts = opts or DataOptions()
    if opts.eval_split not in ("test", "val"):
        raise ValueError(f"eval_split must be 'test' or 'val', got {opts.eval_split!r}")
    kind, path = parse_data_spec(spec)
    cache = Path(cache_dir).expanduser() if cache_dir else default_cache_dir()
    test_seed = 12345  # fixed: identical test pairs for every method and run
    if kind in SCENE_KINDS:
        train, test, roots, bundle_kind = scene_datasets(kind, path, opts, seed, test_seed, cache, _generate_cached)
        train = _subset(train, opts.max_train_pairs, spread=False)
        test = _subset(test, opts.max_test_pairs, spread=True)
        return DataBundle(spec or kind, bundle_kind, train, test, roots, None, opts.eval_split)
    if kind in ("tudl", "synthetic-tudl"):
        if kind == "tudl":
            root = Path(path).expanduser()  # type: ignore[arg-type]
            train_root = test_root = root
            train_split, test_split = opts.train_split, opts.test_split
        else:
            train_root, test_root = synthetic_tudl_roots(opts, cache)
            train_split, test_split = "train", "test"
        train = _tudl_pairs(train_root, train_split, True, opts, seed, opts.train_frames_per_object)
        if opts.eval_split == "val":
            test = _tudl_pairs(train_root, train_split, False, opts, test_seed, opts.train_frames_per_object)
            train_idx, val_idx = holdout_indices([e.obj_id for e in train.entries], opts.val_fraction)
            train, test = _take(train, train_idx), _take(test, val_idx)
            test_root, test_split = train_root, f"{train_split} (validation: last {opts.val_fraction:g} per object)"
        else:
            test_frames = opts.test_frames_per_object if kind == "tudl" else None
            test = _tudl_pairs(test_root, test_split, False, opts, test_seed, test_frames)
        roots = {"train": str(train_root / train_split), "test": str(test_root / test_split)}
        bundle_kind, unit = "tudl", 256.0
    else:
        from ..data import MVPRGPairs

        if kind == "mvp":
            train_file, test_file = _mvp_files(Path(path).expanduser())  # type: ignore[arg-type]
        else:
            from ..data import write_synthetic_mvp

            params = {
                "num_train": opts.synth_mvp_train,
                "num_test": opts.synth_mvp_test,
                "num_points": opts.synth_mvp_points,
                "seed": opts.data_seed,
            }
            root = _generate_cached(
                cache,
                "synthetic-mvp",
                params,
                lambda out: write_synthetic_mvp(
                    out, num_train=opts.synth_mvp_train, num_test=opts.synth_mvp_test,
                    num_points=opts.synth_mvp_points, seed=opts.data_seed,
                ),
            )
            train_file, test_file = _mvp_files(root)
        train = MVPRGPairs(train_file, train=True, num_points=opts.mvp_points, seed=seed)
        if opts.eval_split == "val":  # a fixed draw (epoch 0, test seed) of held-out training pairs
            held = _Frozen(MVPRGPairs(train_file, train=True, num_points=opts.mvp_points, seed=test_seed))
            train_idx, val_idx = holdout_indices(train.category_labels(), opts.val_fraction)
            train, test = _take(train, train_idx), _take(held, val_idx)
            test_file = Path(f"{train_file} (validation: last {opts.val_fraction:g} per category)")
        else:
            test = MVPRGPairs(test_file, train=False, num_points=opts.mvp_points, seed=test_seed)
        if opts.normals:
            train, test = WithNormals(train), WithNormals(test)
        roots = {"train": str(train_file), "test": str(test_file)}
        bundle_kind, unit = "mvp", None
    if opts.max_rotation_deg is not None:
        train = LimitedRotation(train, opts.max_rotation_deg, seed, train=True)
        test = LimitedRotation(test, opts.max_rotation_deg, test_seed, train=False)
    train = _subset(train, opts.max_train_pairs, spread=False)
    test = _subset(test, opts.max_test_pairs, spread=True)
    return DataBundle(spec or "synthetic-tudl", bundle_kind, train, test, roots, unit, opts.eval_split)
