"""MVP-RG loader, the synthetic MVP generator, and point sampling."""

from __future__ import annotations

import math
import pickle
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from imatcher_core.data import (
    DatasetFormatError,
    MVPRGPairs,
    farthest_point_sampling,
    random_indices,
    write_synthetic_mvp,
)
from imatcher_core.geometry import apply_transform, rotation_angle

P = 1024  # points per cloud in the test files (the generator's default is MVP's 2048)
MATCH_RADIUS = 0.05


@pytest.fixture(scope="module")
def mvp_dir(tmp_path_factory) -> Path:
    return write_synthetic_mvp(
        tmp_path_factory.mktemp("mvp") / "mvp",
        num_train=6,
        num_test=4,
        seed=0,
        num_points=P,
        dense_points=4096,
    )


def _nn(a: torch.Tensor, b: torch.Tensor) -> np.ndarray:
    return cKDTree(b.double().numpy()).query(a.double().numpy())[0]


# --- sampling -----------------------------------------------------------------------------------


def test_fps_matches_brute_force_and_spreads_points() -> None:
    pts = np.random.default_rng(0).random((300, 3))
    idx = farthest_point_sampling(pts, 40, start=7)
    assert idx[0] == 7 and len(set(idx.tolist())) == 40
    ref = [7]
    d = np.linalg.norm(pts - pts[7], axis=1)
    for _ in range(39):
        ref.append(int(d.argmax()))
        d = np.minimum(d, np.linalg.norm(pts - pts[ref[-1]], axis=1))
    np.testing.assert_array_equal(idx, ref)
    rand = np.random.default_rng(1).permutation(300)[:40]

    def coverage(sel: np.ndarray) -> float:
        return float(cKDTree(pts[sel]).query(pts)[0].max())

    assert coverage(idx) < coverage(rand)
    seeded = [farthest_point_sampling(pts, 5, start=None, rng=np.random.default_rng(3)) for _ in range(2)]
    np.testing.assert_array_equal(*seeded)
    with pytest.raises(ValueError, match="num"):
        farthest_point_sampling(pts, 301)


def test_random_indices_with_and_without_replacement() -> None:
    rng = np.random.default_rng(0)
    a = random_indices(10, 10, rng, replace=False)
    assert sorted(a.tolist()) == list(range(10))
    b = random_indices(5, 20, rng)  # too few: falls back to replacement
    assert len(b) == 20 and b.max() < 5
    c = random_indices(100, 30, np.random.default_rng(4), replace=True)
    np.testing.assert_array_equal(c, random_indices(100, 30, np.random.default_rng(4), replace=True))
    with pytest.raises(ValueError, match="without replacement"):
        random_indices(3, 4, rng, replace=False)
    with pytest.raises(ValueError, match="empty"):
        random_indices(0, 4, rng)


# --- generator + loader -------------------------------------------------------------------------


def test_files_have_the_mvp_keys(mvp_dir: Path) -> None:
    with h5py.File(mvp_dir / "MVP_Train_RG.h5", "r") as fh:
        for key in ("src", "tgt", "complete"):
            assert fh[key].shape == (6, P, 3) and fh[key].dtype == np.float32
        assert fh["cat_label"].shape == (6,) and fh["match_level"].shape == (6,)
        assert isinstance(fh["match_id"], h5py.Group) and sorted(fh["match_id"], key=int) == [
            str(i) for i in range(6)
        ]
        assert np.linalg.norm(fh["complete"][:], axis=2).max() <= 1.0 + 1e-5  # unit-sphere scale
        assert np.linalg.norm(fh["complete"][:], axis=2).max() > 0.8
    with h5py.File(mvp_dir / "MVP_Test_RG.h5", "r") as fh:
        assert fh["rotated_src"].shape == (4, P, 3) and fh["rotated_tgt"].shape == (4, P, 3)
        assert fh["transforms"].shape == (4, 4, 4)
        for key in ("rot_level", "match_level", "pose_src", "pose_tgt"):
            assert key in fh
        t, ps, pt = fh["transforms"][:], fh["pose_src"][:], fh["pose_tgt"][:]
        np.testing.assert_allclose(t @ ps, pt, atol=1e-5)
        angles = rotation_angle(torch.from_numpy(t), torch.eye(3)).numpy()
        assert np.all(angles[fh["rot_level"][:] == 0] <= 45.0 + 1e-3)


def test_train_pairs_are_partial_overlapping_views(mvp_dir: Path) -> None:
    with h5py.File(mvp_dir / "MVP_Train_RG.h5", "r") as fh:
        for i in range(6):
            src, tgt = fh["src"][i].astype(np.float64), fh["tgt"][i].astype(np.float64)
            d = cKDTree(tgt).query(src)[0]
            assert 0.05 < (d < MATCH_RADIUS).mean() < 0.999  # overlapping, but partial
            pairs = fh["match_id"][str(i)][:]
            assert pairs.ndim == 2 and pairs.shape[1] == 2
            assert np.all(np.linalg.norm(src[pairs[:, 0]] - tgt[pairs[:, 1]], axis=1) < MATCH_RADIUS)
            assert d.min() > 0  # the two scans never share exact points


@pytest.mark.parametrize("train", [True, False])
def test_gt_transform_aligns_the_overlap(mvp_dir: Path, train: bool) -> None:
    name = "MVP_Train_RG.h5" if train else "MVP_Test_RG.h5"
    ds = MVPRGPairs(mvp_dir / name, train=train, num_points=None)
    assert len(ds) == (6 if train else 4)
    for i in range(len(ds)):
        item = ds[i]
        assert item["src"].shape == (P, 3) and item["transform"].dtype == torch.float32
        res = _nn(apply_transform(item["transform"], item["src"]), item["tgt"])
        unaligned = _nn(item["src"], item["tgt"])
        overlap = res < MATCH_RADIUS
        assert overlap.mean() > 0.05
        assert np.quantile(res, 0.05) < 0.02  # the overlap lies on the target
        assert np.quantile(unaligned, 0.05) > np.quantile(res, 0.05) * 3 or not train
        if not train:
            assert item["rot_level"] in (0, 1)
        assert item["cat_label"] >= 0


def test_train_poses_are_reproducible_and_bounded(mvp_dir: Path) -> None:
    path = mvp_dir / "MVP_Train_RG.h5"
    a = MVPRGPairs(path, train=True, num_points=64, max_angle=30.0, max_trans=0.4, seed=5)
    b = MVPRGPairs(path, train=True, num_points=64, max_angle=30.0, max_trans=0.4, seed=5)
    for i in range(len(a)):
        ia, ib = a[i], b[i]
        for key in ("src", "tgt", "transform"):
            torch.testing.assert_close(ia[key], ib[key], rtol=0, atol=0)
        assert rotation_angle(ia["transform"], torch.eye(3)).item() <= 30.0 + 1e-3
        assert ia["transform"][:3, 3].norm().item() <= 0.2 + 1e-6
    first = a[0]["transform"]
    a.set_epoch(1)
    assert not torch.equal(a[0]["transform"], first)
    a.set_epoch(0)
    torch.testing.assert_close(a[0]["transform"], first, rtol=0, atol=0)
    assert not torch.equal(MVPRGPairs(path, train=True, seed=6, num_points=64)[0]["transform"], first)


def test_full_rotation_range_is_used(mvp_dir: Path) -> None:
    ds = MVPRGPairs(mvp_dir / "MVP_Train_RG.h5", train=True, num_points=16)
    angles = []
    for epoch in range(8):
        ds.set_epoch(epoch)
        angles += [rotation_angle(ds[i]["transform"], torch.eye(3)).item() for i in range(len(ds))]
    assert max(angles) > 120.0 and max(angles) <= 180.0 + 1e-3


def test_keypoints_are_fps_subsets(mvp_dir: Path) -> None:
    path = mvp_dir / "MVP_Test_RG.h5"
    ds = MVPRGPairs(path, train=False, num_points=256)
    item = ds[0]
    assert item["src"].shape == (256, 3) and item["tgt"].shape == (256, 3)
    with h5py.File(path, "r") as fh:
        full = torch.from_numpy(fh["rotated_src"][0])
    assert _nn(item["src"], full).max() < 1e-6
    torch.testing.assert_close(ds[0]["src"], item["src"], rtol=0, atol=0)  # deterministic
    with pytest.raises(ValueError, match="num_points"):
        MVPRGPairs(path, train=False, num_points=P + 1)


def test_dataloader_workers_and_pickling(mvp_dir: Path) -> None:
    ds = MVPRGPairs(mvp_dir / "MVP_Train_RG.h5", train=True, num_points=32)
    _ = ds[0]  # opens the file in this process
    clone = pickle.loads(pickle.dumps(ds))
    torch.testing.assert_close(clone[1]["transform"], ds[1]["transform"], rtol=0, atol=0)
    loader = torch.utils.data.DataLoader(ds, batch_size=3, num_workers=2)
    batches = list(loader)
    assert len(batches) == 2 and batches[0]["src"].shape == (3, 32, 3)
    torch.testing.assert_close(batches[1]["transform"][0], ds[3]["transform"], rtol=0, atol=0)
    ds.close()


def test_cat_labels_alias(tmp_path) -> None:
    path = tmp_path / "alias.h5"
    with h5py.File(path, "w") as fh:
        fh["src"] = np.random.default_rng(0).random((2, 20, 3)).astype(np.float32)
        fh["tgt"] = np.random.default_rng(1).random((2, 20, 3)).astype(np.float32)
        fh["cat_labels"] = np.array([[3], [5]])
    ds = MVPRGPairs(path, train=True, num_points=None)
    assert [ds[0]["cat_label"], ds[1]["cat_label"]] == [3, 5]
    assert ds[0]["match_level"] == -1


# --- malformed inputs ---------------------------------------------------------------------------


def _copy(
    src: Path, dst: Path, drop: str | None = None, replace: tuple[str, np.ndarray] | None = None
) -> Path:
    with h5py.File(src, "r") as fin, h5py.File(dst, "w") as fout:
        for key in fin:
            if key != drop and (replace is None or key != replace[0]):
                fin.copy(key, fout)
        if replace is not None:
            fout[replace[0]] = replace[1]
    return dst


@pytest.mark.parametrize(
    ("name", "train", "key"),
    [("MVP_Train_RG.h5", True, "tgt"), ("MVP_Train_RG.h5", True, "cat_label"),
     ("MVP_Test_RG.h5", False, "transforms"), ("MVP_Test_RG.h5", False, "rotated_src")],
)  # fmt: skip
def test_missing_key(mvp_dir: Path, tmp_path, name: str, train: bool, key: str) -> None:
    path = _copy(mvp_dir / name, tmp_path / name, drop=key)
    with pytest.raises(DatasetFormatError, match=f"missing key '{key}'") as err:
        MVPRGPairs(path, train=train)
    assert str(path) in str(err.value)


def test_wrong_shapes(mvp_dir: Path, tmp_path) -> None:
    bad = _copy(
        mvp_dir / "MVP_Train_RG.h5", tmp_path / "a.h5", replace=("src", np.zeros((6, P, 2), np.float32))
    )
    with pytest.raises(DatasetFormatError, match=r"\[src\].*\(N, P, 3\)"):
        MVPRGPairs(bad, train=True)
    bad = _copy(mvp_dir / "MVP_Test_RG.h5", tmp_path / "b.h5", replace=("transforms", np.zeros((4, 3, 3))))
    with pytest.raises(DatasetFormatError, match=r"\[transforms\]"):
        MVPRGPairs(bad, train=False)
    bad = _copy(mvp_dir / "MVP_Train_RG.h5", tmp_path / "c.h5", replace=("cat_label", np.zeros(5)))
    with pytest.raises(DatasetFormatError, match=r"\[cat_label\]"):
        MVPRGPairs(bad, train=True)


def test_truncated_non_hdf5_and_missing_files(mvp_dir: Path, tmp_path) -> None:
    raw = (mvp_dir / "MVP_Train_RG.h5").read_bytes()
    truncated = tmp_path / "truncated.h5"
    truncated.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(DatasetFormatError, match="HDF5") as err:
        MVPRGPairs(truncated, train=True)
    assert str(truncated) in str(err.value)
    text = tmp_path / "notes.h5"
    text.write_text("this is not an HDF5 file\n" * 20)
    with pytest.raises(DatasetFormatError, match="not a readable HDF5") as err:
        MVPRGPairs(text, train=True)
    assert str(text) in str(err.value)
    with pytest.raises(DatasetFormatError, match="file not found"):
        MVPRGPairs(tmp_path / "absent.h5", train=False)


def test_wrong_layout_for_the_mode(mvp_dir: Path) -> None:
    with pytest.raises(DatasetFormatError, match="rotated_src"):
        MVPRGPairs(mvp_dir / "MVP_Train_RG.h5", train=False)


def test_angle_argument_is_checked(mvp_dir: Path) -> None:
    with pytest.raises(ValueError, match="max_angle"):
        MVPRGPairs(mvp_dir / "MVP_Train_RG.h5", train=True, max_angle=math.degrees(2 * math.pi))
