"""KittiPairs on tiny hand-made fixtures in GeoTransformer's KITTI odometry layout."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from imatcher_core.data.errors import DatasetFormatError
from imatcher_core.data.kitti import KittiPairs


def make_kitti(root: Path, subset: str = "test") -> list[dict]:
    """Sequence 08: frame 14 is a scan, frames 0 and 7 are parts of it seen from other poses."""
    rng = np.random.default_rng(0)
    scan = rng.uniform(-20, 20, size=(400, 3))
    (root / "downsampled" / "08").mkdir(parents=True)
    np.save(root / "downsampled" / "08" / "000014.npy", scan.astype(np.float32))
    items = []
    for frame, seed in ((0, 1), (7, 2)):
        r = np.random.default_rng(seed)
        t = np.eye(4)
        t[:3, :3] = Rotation.from_rotvec([0.0, 0.0, r.normal() * 0.2]).as_matrix()
        t[:3, 3] = r.normal(size=3) * 3.0
        part = scan[r.permutation(400)[:250]]
        np.save(root / "downsampled" / "08" / f"{frame:06d}.npy", ((part - t[:3, 3]) @ t[:3, :3]).astype(np.float32))
        items.append({
            "seq_id": 8,
            "frame0": np.int64(14),
            "frame1": frame,
            "transform": t,
            "pcd0": "downsampled/08/000014.npy",
            "pcd1": f"downsampled/08/{frame:06d}.npy",
        })  # fmt: skip
    (root / "metadata").mkdir()
    _rewrite(root, subset, items)
    return items


def _rewrite(root: Path, subset: str, items: object) -> None:
    with open(root / "metadata" / f"{subset}.pkl", "wb") as fh:
        pickle.dump(items, fh)


def test_reads_pairs_and_gt_aligns(tmp_path):
    make_kitti(tmp_path)
    ds = KittiPairs(tmp_path, "test")
    assert len(ds) == 2
    for k in range(2):
        item = ds[k]
        assert item["src"].shape == (250, 3) and item["tgt"].shape == (400, 3)
        assert item["src"].dtype == torch.float32 and item["transform"].dtype == torch.float32
        assert (item["seq_id"], item["frame0"], item["frame1"]) == (8, 14, (0, 7)[k])
        assert type(item["frame0"]) is int
        t = item["transform"].double().numpy()
        moved = item["src"].double().numpy() @ t[:3, :3].T + t[:3, 3]
        dist, _ = cKDTree(item["tgt"].double().numpy()).query(moved)
        assert dist.max() < 1e-4  # float32 storage of 20 m coordinates
    assert ds.pair_info(1)["pcd1"].name == "000007.npy"


def test_point_limit_and_voxel(tmp_path):
    make_kitti(tmp_path, "train")
    a = KittiPairs(tmp_path, "train", point_limit=100, seed=1, train=True)
    b = KittiPairs(tmp_path, "train", point_limit=100, seed=1, train=True)
    assert a[0]["tgt"].shape == (100, 3) and torch.equal(a[0]["tgt"], b[0]["tgt"])
    b.set_epoch(2)
    assert not torch.equal(a[0]["tgt"], b[0]["tgt"])
    assert len(KittiPairs(tmp_path, "train", voxel_size=10.0)[0]["tgt"]) < 400


@pytest.mark.parametrize(
    ("mutate", "pattern"),
    [
        (lambda it: it[0].pop("transform"), r"test\.pkl \[item 0\]: missing key 'transform'"),
        (lambda it: it[1]["transform"].__setitem__((2, 2), -1.0), r"test\.pkl \[item 1: transform\]: .*det"),
        (lambda it: it[0]["transform"].__setitem__((3, 0), 0.5), r"\[item 0: transform\]: last row must be 0 0 0 1"),
        (lambda it: it[0].update(transform=np.eye(3)), r"\[item 0: transform\]: expected a numeric array of shape"),
        (lambda it: it[0].update(seq_id=True), r"\[item 0: seq_id\]: expected an integer"),
        (lambda it: it[1].update(frame1=-3), r"\[item 1: frame1\]: must be >= 0"),
        (lambda it: it[1].update(pcd1="downsampled/08/000099.npy"),
         r"000099\.npy: point file not found \(named by .*test\.pkl, item 1: pcd1\)"),
        (lambda it: it[0].update(pcd0="/downsampled/08/000014.npy"), r"\[item 0: pcd0\]: point file path must be"),
    ],
)
def test_hostile_metadata(tmp_path, mutate, pattern):
    items = make_kitti(tmp_path)
    mutate(items)
    _rewrite(tmp_path, "test", items)
    with pytest.raises(DatasetFormatError, match=pattern):
        KittiPairs(tmp_path, "test")


@pytest.mark.parametrize(
    ("payload", "pattern"),
    [
        (np.zeros((5, 4), dtype=np.float32), r"000007\.npy \[points\]: expected points of shape \(N, 3\)"),
        (np.array([[1.0, 2.0, np.nan]]), r"000007\.npy \[points\]: non-finite"),
        (np.array([{"a": 1}], dtype=object), r"000007\.npy: not a plain numeric \.npy array"),
    ],
)
def test_hostile_point_files(tmp_path, payload, pattern):
    make_kitti(tmp_path)
    np.save(tmp_path / "downsampled" / "08" / "000007.npy", payload, allow_pickle=True)
    ds = KittiPairs(tmp_path, "test")
    ds[0]
    with pytest.raises(DatasetFormatError, match=pattern):
        ds[1]


def test_truncated_npy_and_missing_metadata(tmp_path):
    make_kitti(tmp_path)
    path = tmp_path / "downsampled" / "08" / "000000.npy"
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(DatasetFormatError, match=r"000000\.npy: not a"):
        KittiPairs(tmp_path, "test")[0]
    with pytest.raises(DatasetFormatError, match=r"val\.pkl: file not found"):
        KittiPairs(tmp_path, "val")
    _rewrite(tmp_path, "test", {"not": "a list"})
    with pytest.raises(DatasetFormatError, match=r"test\.pkl: expected a list of pair dicts"):
        KittiPairs(tmp_path, "test")
