"""TUD-L (BOP) loader and the synthetic BOP generator: round trips, determinism, bad inputs."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from imatcher_core.data import (
    DatasetFormatError,
    Mesh,
    TUDLPairs,
    depth_noise_std,
    read_ply,
    sample_surface,
    write_synthetic_tudl,
)
from imatcher_core.geometry import apply_transform, axis_angle_to_matrix

REAL_MODELS = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "tudl" / "models"
SIZE = (240, 180)  # small images keep the tests fast; the default camera is the TUD-L one
DIST = (550.0, 1100.0)


def _snapshot(folder: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns) for p in folder.rglob("*")}


@pytest.fixture(scope="module")
def clean_set(tmp_path_factory) -> Path:
    return write_synthetic_tudl(
        tmp_path_factory.mktemp("bop") / "tudl", num_frames_per_object=3, objects=[1, 3], seed=1,
        image_size=SIZE, distance_range=DIST, noise=False, occluder_prob=0.0,
    )  # fmt: skip


@pytest.fixture(scope="module")
def noisy_set(tmp_path_factory) -> Path:
    return write_synthetic_tudl(
        tmp_path_factory.mktemp("bop") / "tudl", num_frames_per_object=4, objects=[2, 4], seed=2,
        image_size=SIZE, distance_range=DIST, occluder_prob=1.0,
    )  # fmt: skip


def _dense_model(root: Path, obj_id: int, scale: float) -> cKDTree:
    mesh = read_ply(root / "models" / f"obj_{obj_id:06d}.ply")
    pts, _ = sample_surface(Mesh(mesh.vertices, mesh.faces), 150_000, np.random.default_rng(0))
    return cKDTree(pts / scale)


def _residual_mm(item: dict, tree: cKDTree, transform: torch.Tensor | None = None) -> float:
    t = item["transform"] if transform is None else transform
    aligned = apply_transform(t.double(), item["src"].double()).numpy()
    return float(tree.query(aligned)[0].mean() * 256.0)


def test_bop_layout_and_default_camera(tmp_path) -> None:
    root = write_synthetic_tudl(tmp_path / "t", num_frames_per_object=1, objects=[1], seed=0)
    scene = root / "test" / "000001"
    cam = json.loads((scene / "scene_camera.json").read_text())["1"]
    np.testing.assert_allclose(cam["cam_K"], [515, 0, 321.566, 0, 515, 214.08, 0, 0, 1])
    assert cam["depth_scale"] == 0.1
    gt = json.loads((scene / "scene_gt.json").read_text())["1"][0]
    rot = np.array(gt["cam_R_m2c"]).reshape(3, 3)
    np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-9)
    assert 550 - 300 <= gt["cam_t_m2c"][2] <= 1900 + 300
    info = json.loads((scene / "scene_gt_info.json").read_text())["1"][0]
    assert set(info) >= {"bbox_obj", "bbox_visib", "px_count_all", "px_count_visib", "visib_fract"}
    from PIL import Image

    depth = np.array(Image.open(scene / "depth" / "000001.png"))
    assert depth.dtype == np.uint16 and depth.shape == (480, 640)
    mask = np.array(Image.open(scene / "mask" / "000001_000000.png")) > 0
    visib = np.array(Image.open(scene / "mask_visib" / "000001_000000.png")) > 0
    assert mask.sum() == info["px_count_all"] and visib.sum() == info["px_count_visib"]
    x, y, w, h = info["bbox_obj"]
    assert mask[y : y + h, x : x + w].sum() == mask.sum()
    models_info = json.loads((root / "models" / "models_info.json").read_text())
    assert 170 <= models_info["1"]["diameter"] <= 430
    assert {"min_x", "size_x", "min_z", "size_z"} <= set(models_info["1"])


def test_item_layout(clean_set: Path) -> None:
    ds = TUDLPairs(clean_set, normals=True)
    assert len(ds) == 6
    item = ds[0]
    assert item["src"].shape == (512, 3) and item["tgt"].shape == (1024, 3)
    assert item["transform"].shape == (4, 4)
    for key in ("src", "tgt", "transform", "src_normals", "tgt_normals"):
        assert item[key].dtype == torch.float32
    assert item["src_normals"].shape == (512, 3) and item["tgt_normals"].shape == (1024, 3)
    torch.testing.assert_close(item["src_normals"].norm(dim=1), torch.ones(512), atol=1e-4, rtol=0)
    torch.testing.assert_close(item["src"].mean(0), torch.zeros(3), atol=1e-5, rtol=0)
    assert (item["obj_id"], item["scene_id"], item["im_id"], item["gt_id"]) == (1, 1, 1, 0)
    assert [ds[i]["obj_id"] for i in range(len(ds))] == [1, 1, 1, 3, 3, 3]
    # the target is model vertices / 256
    verts = read_ply(clean_set / "models" / "obj_000001.ply").vertices / 256.0
    d, _ = cKDTree(verts).query(item["tgt"].double().numpy())
    assert d.max() < 1e-5


def test_gt_transform_puts_the_scan_on_the_model(clean_set: Path) -> None:
    ds = TUDLPairs(clean_set)
    trees = {o: _dense_model(clean_set, o, 256.0) for o in (1, 3)}
    for i in range(len(ds)):
        item = ds[i]
        tree = trees[item["obj_id"]]
        # noise-free depth: only 0.1 mm quantisation and the dense-sample spacing remain
        good = _residual_mm(item, tree)
        assert good < 1.0
        wrong = item["transform"].clone()
        wrong[:3, :3] = axis_angle_to_matrix(torch.tensor([math.radians(10), 0.0, 0.0])) @ wrong[:3, :3]
        assert _residual_mm(item, tree, wrong) > 3 * good


def test_noisy_occluded_scans_stay_on_the_model(noisy_set: Path) -> None:
    ds = TUDLPairs(noisy_set, normals=True)
    trees = {o: _dense_model(noisy_set, o, 256.0) for o in (2, 4)}
    sigma = float(depth_noise_std(DIST[1] + 200.0))
    for i in range(len(ds)):
        item = ds[i]
        assert _residual_mm(item, trees[item["obj_id"]]) < 1.5 * sigma
        # estimated source normals agree with the model normals once aligned
        rot = item["transform"][:3, :3]
        aligned = apply_transform(item["transform"], item["src"]).numpy()
        _, j = cKDTree(item["tgt"].numpy()).query(aligned)
        cos = (item["src_normals"] @ rot.T * item["tgt_normals"][j]).sum(1).abs()
        assert cos.median() > 0.8
    infos = [json.loads((noisy_set / "test" / f"{o:06d}" / "scene_gt_info.json").read_text()) for o in (2, 4)]
    fracs = [v[0]["visib_fract"] for info in infos for v in info.values()]
    assert min(fracs) >= 0.3 and min(fracs) < 1.0  # occluded, but not hidden


def test_test_time_sampling_is_deterministic(clean_set: Path) -> None:
    a, b = TUDLPairs(clean_set, seed=3), TUDLPairs(clean_set, seed=3)
    for i in (0, 4):
        for key in ("src", "tgt", "transform"):
            torch.testing.assert_close(a[i][key], b[i][key], rtol=0, atol=0)
            torch.testing.assert_close(a[i][key], a[i][key], rtol=0, atol=0)
    a.set_epoch(5)  # no effect at test time
    torch.testing.assert_close(a[0]["src"], b[0]["src"], rtol=0, atol=0)
    assert not torch.equal(TUDLPairs(clean_set, seed=4)[0]["src"], a[0]["src"])


def test_training_sampling_is_seeded_per_epoch(clean_set: Path) -> None:
    ds = TUDLPairs(clean_set, train=True, seed=0)
    e0 = ds[1]["src"]
    ds.set_epoch(1)
    e1 = ds[1]["src"]
    assert not torch.equal(e0, e1)
    ds.set_epoch(0)
    torch.testing.assert_close(ds[1]["src"], e0, rtol=0, atol=0)


def test_options_counts_scale_noise_objects_frames(clean_set: Path) -> None:
    ds = TUDLPairs(
        clean_set, objects=[3], num_src=100, num_tgt=50, scale=1.0, noise_std=2.0, frames_per_object=2
    )
    assert len(ds) == 2 and {ds[i]["obj_id"] for i in range(2)} == {3}
    item = ds[0]
    assert item["src"].shape == (100, 3) and item["tgt"].shape == (50, 3)
    tree = _dense_model(clean_set, 3, 1.0)
    aligned = apply_transform(item["transform"].double(), item["src"].double()).numpy()
    assert 0.8 < tree.query(aligned)[0].mean() < 4.0  # mm: the added noise (std 2) dominates
    assert "src_normals" not in item


def test_loader_never_writes_into_the_dataset(clean_set: Path) -> None:
    before = _snapshot(clean_set)
    ds = TUDLPairs(clean_set, normals=True)
    _ = [ds[i] for i in range(len(ds))]
    assert _snapshot(clean_set) == before


def test_dataloader_batches(clean_set: Path) -> None:
    loader = torch.utils.data.DataLoader(TUDLPairs(clean_set, num_src=64, num_tgt=64), batch_size=3)
    batch = next(iter(loader))
    assert batch["src"].shape == (3, 64, 3) and batch["transform"].shape == (3, 4, 4)


@pytest.mark.skipif(not (REAL_MODELS / "models_info.json").exists(), reason="../shared/data is not available")
def test_real_tudl_models_round_trip(tmp_path) -> None:
    before = _snapshot(REAL_MODELS)
    root = write_synthetic_tudl(
        tmp_path / "real", num_frames_per_object=2, models_dir=REAL_MODELS, seed=0, image_size=SIZE,
        distance_range=DIST, noise=False, occluder_prob=0.0,
    )  # fmt: skip
    assert _snapshot(REAL_MODELS) == before
    for k in (1, 2, 3):
        name = f"obj_{k:06d}.ply"
        assert (root / "models" / name).read_bytes() == (REAL_MODELS / name).read_bytes()
    info = json.loads((root / "models" / "models_info.json").read_text())
    real = json.loads((REAL_MODELS / "models_info.json").read_text())
    for k in ("1", "2", "3"):
        assert info[k]["diameter"] == pytest.approx(real[k]["diameter"], rel=1e-3)
    ds = TUDLPairs(root)
    assert len(ds) == 6
    for i in range(len(ds)):
        item = ds[i]
        assert _residual_mm(item, _dense_model(root, item["obj_id"], 256.0)) < 1.5


@pytest.mark.skipif(not (REAL_MODELS / "models_info.json").exists(), reason="../shared/data is not available")
def test_generator_refuses_to_write_into_the_models_folder() -> None:
    with pytest.raises(ValueError, match="refusing"):
        write_synthetic_tudl(REAL_MODELS.parent, num_frames_per_object=1, models_dir=REAL_MODELS)


def test_generator_refuses_a_non_empty_folder(tmp_path) -> None:
    (tmp_path / "x").write_text("keep me")
    with pytest.raises(FileExistsError):
        write_synthetic_tudl(tmp_path, num_frames_per_object=1, image_size=SIZE)
    assert (tmp_path / "x").read_text() == "keep me"


# --- malformed inputs -------------------------------------------------------------------------


@pytest.fixture
def broken(clean_set: Path, tmp_path) -> Path:
    return Path(shutil.copytree(clean_set, tmp_path / "copy"))


def _edit_json(path: Path, edit) -> None:
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))


def test_missing_depth_scale(broken: Path) -> None:
    path = broken / "test" / "000003" / "scene_camera.json"
    _edit_json(path, lambda d: d["2"].pop("depth_scale"))
    with pytest.raises(DatasetFormatError, match="depth_scale") as err:
        TUDLPairs(broken)
    assert str(path) in str(err.value)


def test_missing_cam_k_and_pose_fields(broken: Path) -> None:
    cam = broken / "test" / "000001" / "scene_camera.json"
    _edit_json(cam, lambda d: d["1"].pop("cam_K"))
    with pytest.raises(DatasetFormatError, match="cam_K") as err:
        TUDLPairs(broken)
    assert str(cam) in str(err.value)
    shutil.copyfile(broken / "test" / "000003" / "scene_camera.json", cam)  # restore a valid one
    gt = broken / "test" / "000001" / "scene_gt.json"
    _edit_json(gt, lambda d: d["2"][0].update(cam_t_m2c=[1.0, 2.0]))
    with pytest.raises(DatasetFormatError, match="cam_t_m2c") as err:
        TUDLPairs(broken)
    assert str(gt) in str(err.value)


def test_missing_mask_png(broken: Path) -> None:
    mask = broken / "test" / "000001" / "mask_visib" / "000002_000000.png"
    mask.unlink()
    ds = TUDLPairs(broken)  # the index reads only JSON
    _ = ds[0]
    with pytest.raises(DatasetFormatError, match="mask PNG not found") as err:
        _ = ds[1]
    assert str(mask) in str(err.value)


def test_corrupt_depth_png(broken: Path) -> None:
    depth = broken / "test" / "000001" / "depth" / "000001.png"
    depth.write_bytes(b"not a png")
    with pytest.raises(DatasetFormatError, match="depth") as err:
        _ = TUDLPairs(broken)[0]
    assert str(depth) in str(err.value)


def test_bad_json(broken: Path) -> None:
    path = broken / "test" / "000003" / "scene_gt.json"
    path.write_text('{"1": [')
    with pytest.raises(DatasetFormatError, match="invalid JSON") as err:
        TUDLPairs(broken)
    assert str(path) in str(err.value)


def test_missing_models_info_entry_and_model(broken: Path) -> None:
    info = broken / "models" / "models_info.json"
    _edit_json(info, lambda d: d.pop("3"))
    with pytest.raises(DatasetFormatError, match="obj_id 3") as err:
        TUDLPairs(broken, objects=[1, 3])
    assert str(info) in str(err.value)
    ply = broken / "models" / "obj_000001.ply"
    ply.unlink()
    with pytest.raises(DatasetFormatError) as err:
        TUDLPairs(broken, objects=[1])
    assert str(ply) in str(err.value)


def test_missing_split_and_unknown_object(broken: Path) -> None:
    with pytest.raises(DatasetFormatError, match="train_real"):
        TUDLPairs(broken, split="train_real")
    with pytest.raises(DatasetFormatError, match="no annotated instance"):
        TUDLPairs(broken, objects=[2])
