"""The runner's scene-level data specs: ``synthetic-3dmatch``, ``synthetic-kitti``, ``3dmatch:PATH``, ``kitti:PATH``.

* ``synthetic-3dmatch``: procedural indoor fragments (:func:`imatcher_core.data.write_synthetic_3dmatch`) in
  the exact 3DMatch layout, generated once into the cache (``DataOptions.synth_scene_rooms``: train / val /
  test rooms, ``synth_scene_fragments`` per room, ``data_seed``).
* ``synthetic-kitti``: procedural streets scanned by a LiDAR (:func:`imatcher_core.data.write_synthetic_kitti`)
  in the exact KITTI odometry layout, generated once into the cache (here ``DataOptions.synth_scene_rooms`` are
  the train / val / test sequences, at most 6 / 2 / 3, and ``synth_scene_fragments`` the scans per sequence);
  read as ``kitti:PATH`` is.
* ``3dmatch:PATH``: the scene pipeline's ``data/3DMatch`` folder (:class:`~imatcher_core.data.ThreeDMatchPairs`):
  training on ``train``, testing on ``DataOptions.scene_test_subset`` (``3DMatch`` or ``3DLoMatch``), the
  validation split (``eval_split="val"``) on ``val``.
* ``kitti:PATH``: the scene pipeline's ``data/Kitti`` folder (:class:`~imatcher_core.data.KittiPairs`):
  ``train``, ``test`` and ``val``.

Clouds keep their own sizes (``DataOptions.scene_point_limit`` caps them, as the pipeline's ``point_limit``),
so items are batched one pair at a time (the paper's batch size, 1). Test items of the 3DMatch benchmarks
carry ``info``, the pair's :math:`(6, 6)` ``gt.info`` information matrix, when the benchmark files have it
(the registration recall's RMSE, :func:`imatcher_core.experiments.evaluate.scenes.information_rmse`).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

__all__ = ["SCENE_KINDS", "WithInformation", "scene_datasets"]

#: The data-spec kinds read here, and the ``DataBundle.kind`` (protocol of the metrics) of each.
SCENE_KINDS = {"synthetic-3dmatch": "3dmatch", "synthetic-kitti": "kitti", "3dmatch": "3dmatch", "kitti": "kitti"}


class WithInformation(Dataset):
    """Adds ``info`` (the pair's ``gt.info`` matrix, :math:`(6, 6)` float64) to the items of a 3DMatch benchmark.

    Pairs the benchmark has no information matrix for get none (the evaluation then uses the mean-distance
    RMSE of the published evaluator).
    """

    def __init__(self, base: Any) -> None:
        self.base = base
        self.info: dict[tuple[str, int, int], np.ndarray] = {}
        for scene, (_, infos) in getattr(base, "benchmark", {}).items():
            for pair in infos:
                self.info[(scene, int(pair.frag_id0), int(pair.frag_id1))] = pair.matrix

    def __len__(self) -> int:
        return len(self.base)

    def set_epoch(self, epoch: int) -> None:
        """Pass the epoch on to the wrapped dataset."""
        self.base.set_epoch(epoch)

    def __getitem__(self, index: int) -> dict[str, Any]:
        item = dict(self.base[index])
        info = self.info.get((item.get("scene_name"), item.get("frag_id0"), item.get("frag_id1")))
        if info is not None:
            item["info"] = torch.from_numpy(np.asarray(info, dtype=np.float64))
        return item


def _synthetic_root(kind: str, opts: Any, cache: Path, generate: Callable[..., Path]) -> Path:
    """The folder of a built-in scene set (``synthetic-3dmatch`` or ``synthetic-kitti``), generated when missing."""
    from ...data import write_synthetic_3dmatch, write_synthetic_kitti

    counts = [int(r) for r in opts.synth_scene_rooms]
    frames, seed = int(opts.synth_scene_fragments), int(opts.data_seed)
    if kind == "synthetic-kitti":
        params = {"sequences": counts, "frames": frames, "seed": seed}
        return generate(cache, kind, params, lambda out: write_synthetic_kitti(
            out, num_train_sequences=counts[0], num_val_sequences=counts[1], num_test_sequences=counts[2],
            frames_per_sequence=frames, seed=seed))
    params = {"rooms": counts, "fragments": frames, "seed": seed}
    return generate(cache, kind, params, lambda out: write_synthetic_3dmatch(
        out, num_train_rooms=counts[0], num_val_rooms=counts[1], num_test_rooms=counts[2],
        fragments_per_room=frames, seed=seed))


def scene_datasets(kind: str, path: str | None, opts: Any, seed: int, test_seed: int, cache: Path,
                   generate: Callable[..., Path]) -> tuple[Dataset, Dataset, dict[str, str], str]:  # fmt: skip
    """The training and test datasets of a scene spec.

    Args:
        kind: a key of :data:`SCENE_KINDS`.
        path: the dataset folder (``3dmatch`` / ``kitti``; None for the synthetic kinds).
        opts: the :class:`~.datasets.DataOptions`.
        seed: the training sampling seed.
        test_seed: the fixed test sampling seed.
        cache: where ``synthetic-3dmatch`` / ``synthetic-kitti`` are generated.
        generate: ``generate(cache, name, params, writer) -> folder``, the cache's generator
            (:func:`.datasets._generate_cached`: temporary folder, rename, locks).

    Returns:
        ``(train, test, roots, bundle kind)``.
    """
    from ...data import KittiPairs, ThreeDMatchPairs

    limit = opts.scene_point_limit
    if kind.startswith("synthetic"):
        root = _synthetic_root(kind, opts, cache, generate)
    else:
        root = Path(path).expanduser()  # type: ignore[arg-type]
    if SCENE_KINDS[kind] == "kitti":
        test_subset = "val" if opts.eval_split == "val" else "test"
        train = KittiPairs(root, "train", point_limit=limit, train=True, seed=seed)
        test: Dataset = KittiPairs(root, test_subset, point_limit=limit, seed=test_seed)
    else:
        test_subset = "val" if opts.eval_split == "val" else opts.scene_test_subset
        train = ThreeDMatchPairs(root, "train", point_limit=limit, train=True, seed=seed)
        test = WithInformation(ThreeDMatchPairs(root, test_subset, point_limit=limit, seed=test_seed))
    roots = {"train": str(root / "metadata" / "train.pkl"), "test": str(root / "metadata" / f"{test_subset}.pkl")}
    return train, test, roots, SCENE_KINDS[kind]
