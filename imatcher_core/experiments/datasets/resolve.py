"""Resolve a ``--data`` spec into train/test datasets; built-in synthetic sets live in a cache.

The options and the spec are :mod:`.options`', the dataset wrappers (subsets, the validation split,
normals, limited rotations) :mod:`.wrappers`'.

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
  which the next generation into that cache removes (:func:`~.folders.remove_stale`: folders
  whose lock nobody holds, or, without a lock file, untouched for an hour). Nothing is ever written
  into a user's data folder.
* ``synthetic-3dmatch`` / ``3dmatch:PATH`` / ``synthetic-kitti`` / ``kitti:PATH`` — scene-level pairs in
  the published scene pipelines' layouts (for adapters with scene ``DATA_KINDS``; ``synthetic-3dmatch`` and
  ``synthetic-kitti`` are generated into the cache like the other synthetic sets), see :mod:`.scenes`;
  ``DataBundle.kind`` ``"3dmatch"`` / ``"kitti"``. Clouds keep their sizes: batch them one pair at a time.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

from torch.utils.data import Dataset

from ..io.folders import remove_stale, try_lock
from .options import DataBundle, DataOptions, parse_data_spec
from .scenes import SCENE_KINDS, scene_datasets
from .wrappers import Frozen, LimitedRotation, WithNormals, holdout_indices, subset, take

__all__ = [
    "TEST_SEED",
    "default_cache_dir",
    "resolve_data",
    "synthetic_tudl_roots",
]

SYNTHETIC_VERSION = 2  # bump when the generators' output changes, to invalidate old caches


def default_cache_dir() -> Path:
    """``$IMATCHER_CACHE``, else ``$XDG_CACHE_HOME/imatcher`` or ``~/.cache/imatcher``."""
    if os.environ.get("IMATCHER_CACHE"):
        return Path(os.environ["IMATCHER_CACHE"]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base).expanduser() / "imatcher"


def _cache_key(name: str, params: dict[str, Any]) -> str:
    blob = json.dumps({"name": name, "version": SYNTHETIC_VERSION, **params}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


def _generate_cached(cache_dir: Path, name: str, params: dict[str, Any], writer) -> Path:
    """``cache_dir/name-<key>``; generated (via a temporary folder + rename) when missing.

    Before generating, the stale temporary folders of earlier, killed generations of ``name`` are
    removed (:func:`~.folders.remove_stale`), with a warning naming them.
    """
    final = cache_dir / f"{name}-{_cache_key(name, params)}"
    if (final / ".complete").exists():
        return final
    cache_dir.mkdir(parents=True, exist_ok=True)
    remove_stale(cache_dir, [name], f"interrupted {name} generations")
    tmp = Path(tempfile.mkdtemp(prefix=f".{name}-", dir=cache_dir))
    lock = try_lock(tmp / ".lock")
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
            os.close(lock)
    return final


def _tudl_pairs(root: Path, split: str, train: bool, opts: DataOptions, seed: int, frames: int | None):
    from ...data import TUDLPairs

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
    from ...data import write_synthetic_tudl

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


#: The seed of the test sampling: identical test pairs for every method and run.
TEST_SEED = 12345


def _tudl_sets(kind: str, path: str | None, opts: DataOptions, seed: int,
               cache: Path) -> tuple[Dataset, Dataset, dict[str, str]]:  # fmt: skip
    """TUD-L (``tudl:PATH`` or the synthetic set): the training set, the test (or validation) set, their roots."""
    if kind == "tudl":
        root = Path(path).expanduser()  # type: ignore[arg-type]
        train_root = test_root = root
        train_split, test_split = opts.train_split, opts.test_split
    else:
        train_root, test_root = synthetic_tudl_roots(opts, cache)
        train_split, test_split = "train", "test"
    train = _tudl_pairs(train_root, train_split, True, opts, seed, opts.train_frames_per_object)
    if opts.eval_split == "val":
        test = _tudl_pairs(train_root, train_split, False, opts, TEST_SEED, opts.train_frames_per_object)
        train_idx, val_idx = holdout_indices([e.obj_id for e in train.entries], opts.val_fraction)
        train, test = take(train, train_idx), take(test, val_idx)
        test_root, test_split = train_root, f"{train_split} (validation: last {opts.val_fraction:g} per object)"
    else:
        test_frames = opts.test_frames_per_object if kind == "tudl" else None
        test = _tudl_pairs(test_root, test_split, False, opts, TEST_SEED, test_frames)
    return train, test, {"train": str(train_root / train_split), "test": str(test_root / test_split)}


def _mvp_roots(kind: str, path: str | None, opts: DataOptions, cache: Path) -> tuple[Path, Path]:
    """The MVP-RG training and test files: ``mvp:PATH``'s, or the synthetic set's (generated once)."""
    if kind == "mvp":
        return _mvp_files(Path(path).expanduser())  # type: ignore[arg-type]
    from ...data import write_synthetic_mvp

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
    return _mvp_files(root)


def _mvp_sets(kind: str, path: str | None, opts: DataOptions, seed: int,
              cache: Path) -> tuple[Dataset, Dataset, dict[str, str]]:  # fmt: skip
    """MVP-RG (``mvp:PATH`` or the synthetic set): the training set, the test (or validation) set, their files."""
    from ...data import MVPRGPairs

    train_file, test_file = _mvp_roots(kind, path, opts, cache)
    train = MVPRGPairs(train_file, train=True, num_points=opts.mvp_points, seed=seed)
    if opts.eval_split == "val":  # a fixed draw (epoch 0, test seed) of held-out training pairs
        held = Frozen(MVPRGPairs(train_file, train=True, num_points=opts.mvp_points, seed=TEST_SEED))
        train_idx, val_idx = holdout_indices(train.category_labels(), opts.val_fraction)
        train, test = take(train, train_idx), take(held, val_idx)
        test_file = Path(f"{train_file} (validation: last {opts.val_fraction:g} per category)")
    else:
        test = MVPRGPairs(test_file, train=False, num_points=opts.mvp_points, seed=TEST_SEED)
    if opts.normals:
        train, test = WithNormals(train), WithNormals(test)
    return train, test, {"train": str(train_file), "test": str(test_file)}


def resolve_data(
    spec: str | None, opts: DataOptions | None = None, *, seed: int = 0, cache_dir: str | Path | None = None
) -> DataBundle:
    """Build the train and test datasets named by ``spec`` (see the module docstring).

    Args:
        spec: ``tudl:PATH``, ``mvp:PATH``, ``synthetic-tudl``, ``synthetic-mvp``, ``3dmatch:PATH``, ``kitti:PATH``,
            ``synthetic-3dmatch``, ``synthetic-kitti`` or ``None`` (synthetic TUD-L).
        opts: sampling options.
        seed: sampling seed of the training set (the test sampling uses a fixed seed, :data:`TEST_SEED`, so
            that every run evaluates the very same pairs).
        cache_dir: where synthetic sets are generated.
    """
    opts = opts or DataOptions()
    if opts.eval_split not in ("test", "val"):
        raise ValueError(f"eval_split must be 'test' or 'val', got {opts.eval_split!r}")
    kind, path = parse_data_spec(spec)
    cache = Path(cache_dir).expanduser() if cache_dir else default_cache_dir()
    unit: float | None = None
    if kind in SCENE_KINDS:
        train, test, roots, bundle_kind = scene_datasets(kind, path, opts, seed, TEST_SEED, cache, _generate_cached)
    elif kind in ("tudl", "synthetic-tudl"):
        (train, test, roots), bundle_kind, unit = _tudl_sets(kind, path, opts, seed, cache), "tudl", 256.0
    else:
        (train, test, roots), bundle_kind = _mvp_sets(kind, path, opts, seed, cache), "mvp"
    if opts.max_rotation_deg is not None and kind not in SCENE_KINDS:
        train = LimitedRotation(train, opts.max_rotation_deg, seed, train=True)
        test = LimitedRotation(test, opts.max_rotation_deg, TEST_SEED, train=False)
    train = subset(train, opts.max_train_pairs, spread=False)
    test = subset(test, opts.max_test_pairs, spread=True)
    return DataBundle(spec or kind, bundle_kind, train, test, roots, unit, opts.eval_split)
