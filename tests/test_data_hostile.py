"""Hostile dataset files: every malformed field ends in one DatasetFormatError naming file, key and index."""

from __future__ import annotations

import json
import math
import re
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest

from imatcher_core.data import (
    DatasetFormatError,
    MVPRGPairs,
    TUDLPairs,
    write_ply,
    write_synthetic_mvp,
    write_synthetic_tudl,
)

SIZE = (240, 180)
DIST = (550.0, 1100.0)
P = 64


def _expect(fn: Callable[[], Any], path: Path, key: str, *index: str) -> str:
    """``fn()`` raises DatasetFormatError whose message names ``path``, ``key`` and each ``index`` part."""
    with pytest.raises(DatasetFormatError) as err:
        fn()
    msg = str(err.value)
    assert str(path) in msg, msg
    assert key in msg, msg
    for part in index:
        assert re.search(rf"(?<!\w){re.escape(part)}(?!\w)", msg), msg
    return msg


# --- TUD-L (BOP) ----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def bop(tmp_path_factory) -> Path:
    return write_synthetic_tudl(
        tmp_path_factory.mktemp("hostile") / "tudl", num_frames_per_object=2, objects=[1, 2], seed=0,
        image_size=SIZE, distance_range=DIST, noise=False, occluder_prob=0.0,
    )  # fmt: skip


@pytest.fixture
def copy(bop: Path, tmp_path) -> Path:
    return Path(shutil.copytree(bop, tmp_path / "copy"))


def _edit_json(path: Path, edit: Callable[[Any], None]) -> None:
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))  # NaN / Infinity are written as JSON's extended literals


def _inst(key: str, value: Any) -> Callable[[Any], None]:
    """Set (or with ``value is _POP`` remove) ``key`` of instance 0 of image 1."""

    def edit(data: Any) -> None:
        if value is _POP:
            data["1"][0].pop(key)
        else:
            data["1"][0][key] = value(data["1"][0][key]) if callable(value) else value

    return edit


def _cam(key: str, value: Any) -> Callable[[Any], None]:
    def edit(data: Any) -> None:
        data["1"][key] = value(data["1"][key]) if callable(value) else value

    return edit


def _info(key: str, value: Any) -> Callable[[Any], None]:
    def edit(data: Any) -> None:
        if value is _POP:
            data["1"].pop(key)
        else:
            data["1"][key] = value

    return edit


_POP = object()
_NAN = float("nan")


def _scaled(factor: float) -> Callable[[list], list]:
    return lambda r: [factor * v for v in r]


def _with(i: int, v: Any) -> Callable[[list], list]:
    return lambda r: [v if j == i else x for j, x in enumerate(r)]


GT, CAM, GTI, INFO = "test/000001/scene_gt.json", "test/000001/scene_camera.json", "test/000001/scene_gt_info.json", (
    "models/models_info.json"
)
INST = ("image 1", "instance 0")

TUDL_CASES = [
    # obj_id: anything but a non-negative JSON integer
    ("obj_id-string", GT, _inst("obj_id", "1"), "obj_id", INST),
    ("obj_id-missing", GT, _inst("obj_id", _POP), "obj_id", INST),
    ("obj_id-float", GT, _inst("obj_id", 1.0), "obj_id", INST),
    ("obj_id-negative", GT, _inst("obj_id", -1), "obj_id", INST),
    ("obj_id-bool", GT, _inst("obj_id", True), "obj_id", INST),
    ("obj_id-null", GT, _inst("obj_id", None), "obj_id", INST),
    ("obj_id-nan", GT, _inst("obj_id", _NAN), "obj_id", INST),
    # an instance entry that is not an object
    ("instance-list", GT, lambda d: d["1"].__setitem__(0, [1, 2]), "instance", INST),
    ("instance-string", GT, lambda d: d["1"].__setitem__(0, "obj"), "instance", INST),
    ("instance-null", GT, lambda d: d["1"].__setitem__(0, None), "instance", INST),
    # cam_R_m2c: not a rotation
    ("cam_R-zero", GT, _inst("cam_R_m2c", [0.0] * 9), "cam_R_m2c", INST),
    ("cam_R-doubled", GT, _inst("cam_R_m2c", _scaled(2.0)), "cam_R_m2c", INST),
    ("cam_R-reflection", GT, _inst("cam_R_m2c", _scaled(-1.0)), "cam_R_m2c", INST),
    ("cam_R-slightly-scaled", GT, _inst("cam_R_m2c", _scaled(1.01)), "cam_R_m2c", INST),
    ("cam_R-length-8", GT, _inst("cam_R_m2c", lambda r: r[:8]), "cam_R_m2c", INST),
    ("cam_R-nan", GT, _inst("cam_R_m2c", _with(4, _NAN)), "cam_R_m2c", INST),
    ("cam_R-inf", GT, _inst("cam_R_m2c", _with(0, math.inf)), "cam_R_m2c", INST),
    ("cam_R-string-number", GT, _inst("cam_R_m2c", lambda r: [str(v) for v in r]), "cam_R_m2c", INST),
    ("cam_R-bool", GT, _inst("cam_R_m2c", _with(8, True)), "cam_R_m2c", INST),
    ("cam_R-null", GT, _inst("cam_R_m2c", None), "cam_R_m2c", INST),
    ("cam_R-nested", GT, _inst("cam_R_m2c", lambda r: [r[0:3], r[3:6], r[6:9]]), "cam_R_m2c", INST),
    ("cam_R-missing", GT, _inst("cam_R_m2c", _POP), "cam_R_m2c", INST),
    # cam_t_m2c
    ("cam_t-string", GT, _inst("cam_t_m2c", _with(1, "abc")), "cam_t_m2c", INST),
    ("cam_t-nan", GT, _inst("cam_t_m2c", _with(2, _NAN)), "cam_t_m2c", INST),
    ("cam_t-bool", GT, _inst("cam_t_m2c", _with(0, False)), "cam_t_m2c", INST),
    # cam_K: not a pinhole camera
    ("cam_K-zero", CAM, _cam("cam_K", [0.0] * 9), "cam_K", ("image 1",)),
    ("cam_K-negative-fx", CAM, _cam("cam_K", _with(0, -515.0)), "cam_K", ("image 1",)),
    ("cam_K-zero-fy", CAM, _cam("cam_K", _with(4, 0.0)), "cam_K", ("image 1",)),
    ("cam_K-length-6", CAM, _cam("cam_K", lambda k: k[:6]), "cam_K", ("image 1",)),
    ("cam_K-nan-cx", CAM, _cam("cam_K", _with(2, _NAN)), "cam_K", ("image 1",)),
    ("cam_K-string", CAM, _cam("cam_K", _with(2, "321.5")), "cam_K", ("image 1",)),
    ("cam_K-last-row", CAM, _cam("cam_K", _with(8, 0.0)), "cam_K", ("image 1",)),
    ("cam_K-skew", CAM, _cam("cam_K", _with(1, 3.0)), "cam_K", ("image 1",)),
    # depth_scale
    ("depth_scale-zero", CAM, _cam("depth_scale", 0), "depth_scale", ("image 1",)),
    ("depth_scale-negative", CAM, _cam("depth_scale", -1), "depth_scale", ("image 1",)),
    ("depth_scale-string", CAM, _cam("depth_scale", "x"), "depth_scale", ("image 1",)),
    ("depth_scale-numeric-string", CAM, _cam("depth_scale", "0.1"), "depth_scale", ("image 1",)),
    ("depth_scale-null", CAM, _cam("depth_scale", None), "depth_scale", ("image 1",)),
    ("depth_scale-bool", CAM, _cam("depth_scale", True), "depth_scale", ("image 1",)),
    ("depth_scale-nan", CAM, _cam("depth_scale", _NAN), "depth_scale", ("image 1",)),
    ("depth_scale-list", CAM, _cam("depth_scale", [0.1]), "depth_scale", ("image 1",)),
    # px_count_visib
    ("px_count-lots", GTI, _inst("px_count_visib", "lots"), "px_count_visib", INST),
    ("px_count-null", GTI, _inst("px_count_visib", None), "px_count_visib", INST),
    ("px_count-negative", GTI, _inst("px_count_visib", -5), "px_count_visib", INST),
    ("px_count-fraction", GTI, _inst("px_count_visib", 3.5), "px_count_visib", INST),
    ("px_count-bool", GTI, _inst("px_count_visib", True), "px_count_visib", INST),
    ("px_count-nan", GTI, _inst("px_count_visib", _NAN), "px_count_visib", INST),
    ("px_count-info-not-object", GTI, lambda d: d["1"].__setitem__(0, "x"), "px_count_visib", INST),
    # models_info bounding box
    ("min_x-abc", INFO, _info("min_x", "abc"), "min_x", ("obj_id 1",)),
    ("min_y-nan", INFO, _info("min_y", _NAN), "min_y", ("obj_id 1",)),
    ("min_z-null", INFO, _info("min_z", None), "min_z", ("obj_id 1",)),
    ("size_x-abc", INFO, _info("size_x", "abc"), "size_x", ("obj_id 1",)),
    ("size_y-negative", INFO, _info("size_y", -10.0), "size_y", ("obj_id 1",)),
    ("size_z-zero", INFO, _info("size_z", 0), "size_z", ("obj_id 1",)),
    ("size_z-bool", INFO, _info("size_z", True), "size_z", ("obj_id 1",)),
    ("min_x-missing-of-six", INFO, _info("min_x", _POP), "min_x", ("obj_id 1",)),
]


@pytest.mark.parametrize(
    ("rel", "edit", "key", "index"), [c[1:] for c in TUDL_CASES], ids=[c[0] for c in TUDL_CASES]
)
def test_tudl_bad_field_is_reported_at_open(copy: Path, rel: str, edit, key: str, index: tuple[str, ...]) -> None:
    path = copy / rel
    _edit_json(path, edit)
    _expect(lambda: TUDLPairs(copy), path, key, *index)


def test_tudl_bad_instance_of_another_object_is_reported(copy: Path) -> None:
    """A broken entry is an error even when its object is not selected (it is not silently dropped)."""
    path = copy / GT
    _edit_json(path, _inst("obj_id", "2"))
    _expect(lambda: TUDLPairs(copy, objects=[2]), path, "obj_id", *INST)


@pytest.mark.parametrize("value", [0, -1, "x"], ids=["zero", "negative", "string"])
def test_tudl_depth_scale_is_reported_against_scene_camera_not_the_mask(copy: Path, value: Any) -> None:
    path = copy / CAM
    _edit_json(path, _cam("depth_scale", value))
    msg = _expect(lambda: TUDLPairs(copy), path, "depth_scale", "image 1")
    assert "mask" not in msg


@pytest.mark.parametrize("normals", [False, True])
def test_tudl_ply_without_vertices(copy: Path, normals: bool) -> None:
    ply = copy / "models" / "obj_000001.ply"
    write_ply(ply, np.zeros((0, 3)), normals=np.zeros((0, 3)) if normals else None)
    _expect(lambda: TUDLPairs(copy), ply, "vertex", "obj_id 1")


def test_tudl_ply_with_non_finite_normals(copy: Path) -> None:
    ply = copy / "models" / "obj_000001.ply"
    verts = np.random.default_rng(0).random((10, 3))
    nrm = np.tile([0.0, 0.0, 1.0], (10, 1))
    nrm[3] = np.nan
    write_ply(ply, verts, normals=nrm)
    _expect(lambda: TUDLPairs(copy), ply, "normal", "obj_id 1")


def test_tudl_models_info_key_is_not_an_id(copy: Path) -> None:
    path = copy / INFO
    _edit_json(path, lambda d: d.__setitem__("-1", d["1"]))
    _expect(lambda: TUDLPairs(copy), path, "obj_id", "-1")


@pytest.mark.parametrize(
    ("option", "value"),
    [("scale", math.nan), ("noise_std", -1.0), ("crop_factor", 0.0), ("normal_k", 2), ("min_visible_px", -1),
     ("frames_per_object", 0), ("objects", ["a"]), ("objects", [1.5])],
)  # fmt: skip
def test_tudl_bad_option_names_the_option(bop: Path, option: str, value: Any) -> None:
    with pytest.raises(ValueError, match=option):
        TUDLPairs(bop, **{option: value})


def test_tudl_valid_set_still_opens(bop: Path) -> None:
    ds = TUDLPairs(bop)
    assert len(ds) == 4 and ds[0]["src"].shape == (512, 3)


# --- MVP-RG (h5) ----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def mvp(tmp_path_factory) -> Path:
    return write_synthetic_mvp(
        tmp_path_factory.mktemp("hostile") / "mvp", num_train=4, num_test=3, seed=0, num_points=P, dense_points=512
    )


def _rewrite(src: Path, dst: Path, key: str, edit: Callable[[np.ndarray], Any]) -> Path:
    """Copy ``src`` to ``dst`` with dataset ``key`` replaced by ``edit(its array)``."""
    with h5py.File(src, "r") as fin, h5py.File(dst, "w") as fout:
        for k in fin:
            if k != key:
                fin.copy(k, fout)
        fout[key] = edit(fin[key][()])
    return dst


def _at(row: int, value: Any, where: tuple = ()) -> Callable[[np.ndarray], np.ndarray]:
    def edit(arr: np.ndarray) -> np.ndarray:
        arr = arr.astype(np.float64)
        arr[(row, *where)] = value
        return arr

    return edit


def _row(row: int, fn: Callable[[np.ndarray], np.ndarray]) -> Callable[[np.ndarray], np.ndarray]:
    def edit(arr: np.ndarray) -> np.ndarray:
        arr = arr.astype(np.float64)
        arr[row] = fn(arr[row])
        return arr

    return edit


def _strings(arr: np.ndarray) -> np.ndarray:
    return np.char.mod("%.3f", arr).astype("S16")


TRAIN, TEST = "MVP_Train_RG.h5", "MVP_Test_RG.h5"
_reflect = np.diag([1.0, 1.0, -1.0, 1.0])

# (id, file, key, edit, index part or None when the whole dataset is wrong, read the item?)
MVP_CASES = [
    ("src-nan", TRAIN, "src", _at(2, np.nan, (5, 1)), "row 2", True),
    ("src-inf", TRAIN, "src", _at(1, np.inf, (0, 0)), "row 1", True),
    ("tgt-neg-inf", TRAIN, "tgt", _at(3, -np.inf, (7, 2)), "row 3", True),
    ("rotated_src-nan", TEST, "rotated_src", _at(1, np.nan, (3, 0)), "row 1", True),
    ("rotated_tgt-inf", TEST, "rotated_tgt", _at(2, np.inf, (0, 2)), "row 2", True),
    ("src-string", TRAIN, "src", _strings, None, False),
    ("rotated_tgt-string", TEST, "rotated_tgt", _strings, None, False),
    ("src-bool", TRAIN, "src", lambda a: a > 0, None, False),
    ("transforms-nan", TEST, "transforms", _at(1, np.nan, (0, 3)), "row 1", False),
    ("transforms-zero", TEST, "transforms", _row(2, np.zeros_like), "row 2", False),
    ("transforms-doubled", TEST, "transforms", _row(0, lambda t: np.diag([2.0, 2, 2, 1]) @ t), "row 0", False),
    ("transforms-reflection", TEST, "transforms", _row(1, lambda t: _reflect @ t), "row 1", False),
    ("transforms-last-row", TEST, "transforms", _at(2, 1.0, (3, 0)), "row 2", False),
    ("transforms-3x4-nan", TEST, "transforms", lambda a: _at(0, np.nan, (1, 1))(a[:, :3]), "row 0", False),
    ("transforms-string", TEST, "transforms", _strings, None, False),
    ("cat_label-nan", TRAIN, "cat_label", _at(2, np.nan), "row 2", False),
    ("cat_label-inf", TEST, "cat_label", _at(0, np.inf), "row 0", False),
    ("cat_label-fraction", TRAIN, "cat_label", _at(1, 2.5), "row 1", False),
    ("cat_label-negative", TRAIN, "cat_label", _at(3, -4), "row 3", False),
    ("cat_label-string", TRAIN, "cat_label", lambda a: np.array([b"chair"] * len(a)), None, False),
    ("cat_label-scalar", TRAIN, "cat_label", lambda a: np.int64(3), None, False),
    ("match_level-nan", TRAIN, "match_level", _at(0, np.nan), "row 0", False),
    ("rot_level-nan", TEST, "rot_level", _at(2, np.nan), "row 2", False),
    ("rot_level-scalar", TEST, "rot_level", lambda a: np.int64(1), None, False),
    ("src-2d", TRAIN, "src", lambda a: a[:, :, 0], None, False),
    ("tgt-no-points", TRAIN, "tgt", lambda a: a[:, :0], None, False),
    ("transforms-3x3", TEST, "transforms", lambda a: a[:, :3, :3], None, False),
    ("transforms-scalar", TEST, "transforms", lambda a: np.float64(1.0), None, False),
]


@pytest.mark.parametrize(
    ("name", "key", "edit", "index", "per_item"), [c[1:] for c in MVP_CASES], ids=[c[0] for c in MVP_CASES]
)
def test_mvp_bad_dataset(mvp: Path, tmp_path, name: str, key: str, edit, index: str | None, per_item: bool) -> None:
    path = _rewrite(mvp / name, tmp_path / name, key, edit)
    train = name == TRAIN
    parts = () if index is None else (index,)
    if per_item:  # large arrays are checked when the item is read: the file opens, the bad row fails
        ds = MVPRGPairs(path, train=train, num_points=16)
        row = int(index.split()[1])
        for i in range(len(ds)):
            if i != row:
                _ = ds[i]
        _expect(lambda: ds[row], path, key, *parts)
    else:  # metadata, dtypes, shapes and the small arrays are checked when the file is opened
        _expect(lambda: MVPRGPairs(path, train=train, num_points=16), path, key, *parts)


@pytest.mark.parametrize(("option", "value"), [("max_trans", math.nan), ("max_trans", -0.5)])
def test_mvp_bad_option_names_the_option(mvp: Path, option: str, value: float) -> None:
    with pytest.raises(ValueError, match=option):
        MVPRGPairs(mvp / TRAIN, train=True, **{option: value})


def test_mvp_valid_files_still_open(mvp: Path) -> None:
    for name, train in ((TRAIN, True), (TEST, False)):
        ds = MVPRGPairs(mvp / name, train=train, num_points=16)
        item = ds[len(ds) - 1]
        assert item["src"].shape == (16, 3) and item["cat_label"] >= 0
