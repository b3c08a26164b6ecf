"""Dataset faults that used to pass in silence: an object without its models_info.json entry, damaged h5 data."""

from __future__ import annotations

import json
import shutil
import warnings
from pathlib import Path

import h5py
import numpy as np
import pytest

from imatcher_core.data import DatasetFormatError, MVPRGPairs, TUDLPairs, write_synthetic_mvp, write_synthetic_tudl
from imatcher_core.data.tudl import MissingObjectWarning

# --- TUD-L: an annotated object that models_info.json does not list ------------------------------------


@pytest.fixture(scope="module")
def bop(tmp_path_factory) -> Path:
    return write_synthetic_tudl(
        tmp_path_factory.mktemp("silent") / "tudl", num_frames_per_object=3, objects=[1, 2, 3], seed=0,
        image_size=(240, 180), distance_range=(550.0, 1100.0), noise=False, occluder_prob=0.0,
    )  # fmt: skip


def test_tudl_object_missing_from_models_info_is_named_with_the_pairs_left_out(bop: Path, tmp_path) -> None:
    root = Path(shutil.copytree(bop, tmp_path / "copy"))
    info = root / "models" / "models_info.json"
    listed = json.loads(info.read_text())
    listed.pop("2")
    info.write_text(json.dumps(listed))
    with pytest.warns(MissingObjectWarning) as caught:
        ds = TUDLPairs(root, split="test", min_visible_px=0)
    assert len(caught) == 1
    msg = str(caught[0].message)
    assert str(info) in msg and "object(s) 2 " in msg and "3 annotated instance(s) of 9 were left out" in msg
    assert len(ds) == 6 and {e.obj_id for e in ds.entries} == {1, 3}


def test_tudl_complete_models_info_and_an_explicit_choice_warn_nothing(bop: Path) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error", MissingObjectWarning)
        assert len(TUDLPairs(bop, split="test", min_visible_px=0)) == 9
        assert len(TUDLPairs(bop, split="test", objects=[1], min_visible_px=0)) == 3  # asked for: no warning


# --- MVP-RG: damaged h5 data --------------------------------------------------------------------------

P = 2048  # the published clouds' size: 2 KB of damage lies inside one row


@pytest.fixture(scope="module")
def mvp(tmp_path_factory) -> Path:
    return write_synthetic_mvp(tmp_path_factory.mktemp("silent") / "mvp", num_train=2, num_test=4, seed=0,
                               num_points=P, dense_points=4 * P)  # fmt: skip


def _flip(path: Path, offset: int, count: int = 2048) -> None:
    data = bytearray(path.read_bytes())
    data[offset:offset + count] = bytes(b ^ 0xFF for b in data[offset:offset + count])
    path.write_bytes(bytes(data))


def _read_all(ds: MVPRGPairs) -> None:
    for i in range(len(ds)):
        _ = ds[i]


@pytest.mark.parametrize("key", ["rotated_src", "rotated_tgt"])
def test_mvp_flipped_bytes_in_a_dataset_are_refused_naming_file_and_dataset(mvp: Path, tmp_path, key: str) -> None:
    path = Path(shutil.copy(mvp / "MVP_Test_RG.h5", tmp_path / "test.h5"))
    with h5py.File(path, "r") as fh:
        ds = fh[key]
        offset, size = ds.id.get_offset(), ds.id.get_storage_size()
    _flip(path, offset + size // 2)
    data = MVPRGPairs(path, train=False, num_points=64)  # the file opens: point data is read per item
    with pytest.raises(DatasetFormatError) as err:
        _read_all(data)
    msg = str(err.value)
    assert str(path) in msg and key in msg and "damaged" in msg


def test_mvp_checksummed_file_with_flipped_bytes_fails_its_checksum(mvp: Path, tmp_path) -> None:
    path = tmp_path / "checksummed.h5"
    with h5py.File(mvp / "MVP_Test_RG.h5", "r") as fin, h5py.File(path, "w") as fout:
        for k in fin:
            arr = fin[k][()]
            fout.create_dataset(k, data=arr, fletcher32=True, chunks=arr.shape if arr.ndim else None)
    _read_all(MVPRGPairs(path, train=False, num_points=64))  # intact: reads
    with h5py.File(path, "r") as fh:
        offset = fh["rotated_tgt"].id.get_chunk_info(0).byte_offset
    _flip(path, offset + 100, 16)  # a few bytes: no value check would see them
    with pytest.raises(DatasetFormatError, match=r"\[rotated_tgt, row \d\]: damaged: .*fletcher32"):
        _read_all(MVPRGPairs(path, train=False, num_points=64))


def test_mvp_integer_points_are_not_the_format(mvp: Path, tmp_path) -> None:
    path = tmp_path / "int.h5"
    with h5py.File(mvp / "MVP_Train_RG.h5", "r") as fin, h5py.File(path, "w") as fout:
        for k in fin:
            if k != "src":
                fin.copy(k, fout)
        fout["src"] = (fin["src"][()] * 1000).astype(np.int32)
    with pytest.raises(DatasetFormatError, match=r"\[src\]: expected a floating-point dataset"):
        MVPRGPairs(path, train=True)


def _write(path: Path, src: np.ndarray, tgt: np.ndarray) -> Path:
    with h5py.File(path, "w") as fh:
        fh["src"], fh["tgt"] = src.astype(np.float32), tgt.astype(np.float32)
        fh["cat_label"] = np.zeros(len(src), np.int64)
    return path


def test_mvp_valid_but_unusual_clouds_are_not_rejected(mvp: Path, tmp_path) -> None:
    rng = np.random.default_rng(0)
    n = 512
    rod = np.zeros((n, 3))
    rod[:, 2] = np.linspace(0.0, 2.0, n)  # a thin rod (a chair leg's scan)
    flat = np.c_[rng.uniform(-1, 1, (n, 2)), np.zeros(n)]  # a plane
    blob = rng.normal(0, 0.05, (n, 3))
    blob[: n // 5] = rng.uniform(-1, 1, (n // 5, 3))  # most points bunched, a fifth spread
    repeated = np.repeat(rng.uniform(-1, 1, (n // 8, 3)), 8, axis=0)  # upsampled by repeating points
    clouds = [rod, flat, blob, repeated, 1000.0 * flat + 5000.0]  # millimetres, far from the origin too
    src = np.stack(clouds)
    path = _write(tmp_path / "unusual.h5", src, src[:, ::-1].copy())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _read_all(MVPRGPairs(path, train=True, num_points=None, max_trans=0.0))
    for name, train in (("MVP_Train_RG.h5", True), ("MVP_Test_RG.h5", False)):  # the generated set reads as well
        _read_all(MVPRGPairs(mvp / name, train=train, num_points=64))


def test_mvp_clouds_of_unlike_size_in_one_pair_are_refused(tmp_path) -> None:
    rng = np.random.default_rng(1)
    src = rng.uniform(-1, 1, (2, 256, 3))
    tgt = src.copy()
    tgt[1] *= 1e4  # every byte of one row flipped into coordinates of another scale
    data = MVPRGPairs(_write(tmp_path / "scale.h5", src, tgt), train=True, num_points=None)
    _ = data[0]
    with pytest.raises(DatasetFormatError, match=r"\[row 1\]: the src and tgt clouds of one object differ in size"):
        _ = data[1]
