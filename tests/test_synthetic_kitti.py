"""Procedural streets scanned by a LiDAR, written in GeoTransformer's KITTI layout; ``--data synthetic-kitti``."""

from __future__ import annotations

import hashlib
import math
import pickle
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from imatcher_core.data import KittiPairs, write_synthetic_kitti
from imatcher_core.data.scenes import Room
from imatcher_core.data.streets import StreetLidar, drive, lidar_pose, pair_frames, procedural_street, scan_lidar
from imatcher_core.experiments.datasets.options import DataOptions, parse_data_spec
from imatcher_core.experiments.datasets.resolve import resolve_data

SMALL_LIDAR = StreetLidar(beams=16, azimuth_steps=180)
SMALL = {"num_train_sequences": 1, "num_val_sequences": 1, "num_test_sequences": 1, "frames_per_sequence": 8,
         "lidar": SMALL_LIDAR}  # fmt: skip
SUBSETS = ("train", "val", "test")


def _digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*"))
            if p.is_file()}  # fmt: skip


@pytest.fixture(scope="module")
def small_set(tmp_path_factory) -> tuple[Path, dict]:
    root = tmp_path_factory.mktemp("synthetic-kitti")
    return root, write_synthetic_kitti(root, seed=0, **SMALL)


def test_layout_is_geotransformers_kitti(small_set):
    root, summary = small_set
    assert summary["sequences"] == {"train": [0], "val": [6], "test": [8]}
    for seq in (0, 6, 8):
        files = sorted(p.name for p in (root / "downsampled" / f"{seq:02d}").iterdir())
        assert files == [f"{f:06d}.npy" for f in range(SMALL["frames_per_sequence"])]
    scan = np.load(root / "downsampled" / "08" / "000000.npy", allow_pickle=False)
    assert scan.dtype == np.float32 and scan.ndim == 2 and scan.shape[1] == 3
    for subset in SUBSETS:
        with open(root / "metadata" / f"{subset}.pkl", "rb") as fh:
            items = pickle.load(fh)
        assert len(items) == summary["pairs"][subset] > 0
        item = items[0]
        assert list(item) == ["seq_id", "frame0", "frame1", "transform", "pcd0", "pcd1"]
        assert all(type(item[k]) is int for k in ("seq_id", "frame0", "frame1"))
        assert item["transform"].shape == (4, 4) and item["transform"].dtype == np.float64
        assert item["pcd0"] == f"downsampled/{item['seq_id']:02d}/{item['frame0']:06d}.npy"
        assert item["pcd1"] == f"downsampled/{item['seq_id']:02d}/{item['frame1']:06d}.npy"
        ds = KittiPairs(root, subset)
        assert len(ds) == len(items) and ds.rotation_stats.projected == 0
        got = ds[0]
        assert got["src"].shape[1] == 3 and got["tgt"].shape[1] == 3 and got["transform"].shape == (4, 4)
        assert (got["seq_id"], got["frame0"], got["frame1"]) == (item["seq_id"], item["frame0"], item["frame1"])


def test_summary(small_set):
    _, summary = small_set
    assert summary["scans"] == 3 * SMALL["frames_per_sequence"]
    lo, hi = summary["points_per_scan"]
    assert 500 <= lo <= hi <= SMALL_LIDAR.beams * SMALL_LIDAR.azimuth_steps
    params = summary["params"]
    assert params["frames_per_sequence"] == 8 and params["voxel_size"] == 0.3 and params["seed"] == 0
    assert params["lidar"]["beams"] == 16 and params["min_pair_distance"] == 10.0


def test_transforms_are_rigid_and_overlay_the_scans(small_set):
    root, _ = small_set
    for subset in SUBSETS:
        ds = KittiPairs(root, subset)
        for index in range(len(ds)):
            t = ds.pair_info(index)["transform"]
            rot = t[:3, :3]
            np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-12)
            assert np.linalg.det(rot) == pytest.approx(1.0) and np.array_equal(t[3], [0.0, 0.0, 0.0, 1.0])
            assert 10.0 <= np.linalg.norm(t[:3, 3]) <= 20.0  # the distance between the two scans' positions
            item = ds[index]
            src, tgt = item["src"].numpy().astype(np.float64), item["tgt"].numpy().astype(np.float64)
            above = src[src[:, 2] > -1.2]  # off the ground (the sensor is 1.73 m up): the ground matches any shift
            tree = cKDTree(tgt)
            moved = above @ rot.T + t[:3, 3]
            share = float(np.mean(tree.query(moved)[0] < 0.6))
            unmoved = float(np.mean(tree.query(above)[0] < 0.6))
            assert share > 0.45 and share > unmoved + 0.1, (subset, index, share, unmoved)


def test_pairs_are_the_scans_10_to_20_m_apart():
    positions = [(0.0, 0.0, 1.73), (6.0, 0.0, 1.73), (10.0, 0.0, 1.73), (16.0, 8.0, 1.73), (30.0, 0.0, 1.73)]
    pairs = [(i, j) for i, j, _ in pair_frames(positions, 10.0, 20.0)]
    assert pairs == [(0, 2), (0, 3), (1, 3), (2, 3), (2, 4), (3, 4)]  # (2, 3) and (2, 4): 10 m and 20 m exactly
    assert pair_frames(positions, 10.0, 20.0)[0][2] == pytest.approx(10.0)


def test_generation_is_deterministic(tmp_path):
    params = {**SMALL, "lidar": StreetLidar(beams=8, azimuth_steps=90)}
    write_synthetic_kitti(tmp_path / "a", seed=3, **params)
    write_synthetic_kitti(tmp_path / "b", seed=3, **params)
    write_synthetic_kitti(tmp_path / "c", seed=4, **params)
    first = _digest(tmp_path / "a")
    assert first == _digest(tmp_path / "b")
    assert first != _digest(tmp_path / "c")
    listing = "".join(f"{path} {digest}\n" for path, digest in first.items())
    assert hashlib.sha256(listing.encode()).hexdigest() == RECORDED_DIGEST  # the same bytes on every machine


#: sha256 of the sorted (path, sha256) list of the seed-3 set above (numpy 2.x .npy and pickle files).
RECORDED_DIGEST = "3452feb6254cc459285d54201bc7c05d4f49ad21009f5ef6cb9bb289711e88fa"


def test_lidar_scan_of_an_empty_street():
    lidar = StreetLidar(beams=8, azimuth_steps=36)
    dirs = lidar.directions(0.1)
    assert dirs.shape == (8 * 36, 3)
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.degrees(np.arcsin(dirs[[0, -1], 2])), [-24.8, 2.0], atol=1e-9)
    room = Room((400.0, 50.0, 40.0))
    pose = lidar_pose(200.0, 25.0, lidar.height, 0.3)
    pts = scan_lidar(room, pose, np.random.default_rng(0), lidar=lidar, noise_std=0.0)
    ranges = np.linalg.norm(pts, axis=1)
    assert len(pts) > 0 and ((ranges >= lidar.min_range) & (ranges <= lidar.max_range)).all()
    world = pts @ pose[:3, :3].T + pose[:3, 3]
    ground = np.abs(world[:, 2]) < 1e-9
    facade = np.abs(np.abs(world[:, 1] - 25.0) - 25.0) < 1e-9  # the long walls; the ends are out of range
    assert ground.any() and facade.any() and (ground | facade).all()
    np.testing.assert_allclose(pts[ground, 2], -lidar.height, atol=1e-9)


def _inside(street, x: float, y: float, z: float) -> bool:
    """Whether the point is inside one of the street's solids."""
    for b in street.room.boxes:
        c, s = math.cos(b.yaw), math.sin(b.yaw)
        dx, dy = x - b.centre[0], y - b.centre[1]
        local = (c * dx + s * dy, -s * dx + c * dy, z - b.centre[2])
        if all(abs(v) <= h for v, h in zip(local, b.half)):
            return True
    return any((x - q.x) ** 2 + (y - q.y) ** 2 <= q.radius**2 and q.z0 <= z <= q.z1 for q in street.room.cylinders)


def test_the_drive_stays_in_the_free_lane():
    rng = np.random.default_rng(0)
    street = procedural_street(rng, 200.0)
    assert street.room.size[2] == 40.0 and 40.0 <= street.room.size[1] <= 60.0
    assert len(street.room.boxes) > 20 and len(street.room.cylinders) > 5
    poses = drive(street, [2.0] * 40, 10.0, rng)
    lane = np.array([p[1, 3] - street.centre for p in poses])
    assert (lane > -2.8).all() and (lane < -0.4).all()  # the right-hand lane, swaying
    yaw = np.degrees(np.arctan2([p[1, 0] for p in poses], [p[0, 0] for p in poses]))
    assert np.abs(yaw).max() < 10.0 and np.abs(np.diff(yaw)).max() < 5.0
    # a sensor anywhere in the lane band, and 1 m around it, is inside no solid
    for x in np.arange(0.0, 200.0, 0.5):
        for dy in np.arange(-3.6, 0.61, 0.4):
            assert not _inside(street, float(x), street.centre + float(dy), 1.73), (x, dy)


@pytest.mark.parametrize(("kwargs", "name"), [
    ({"num_train_sequences": 7}, "num_train_sequences"),
    ({"num_val_sequences": 0}, "num_val_sequences"),
    ({"num_test_sequences": 4}, "num_test_sequences"),
    ({"frames_per_sequence": 1}, "frames_per_sequence"),
    ({"voxel_size": 0.0}, "voxel_size"),
    ({"frame_step": (2.0, 1.0)}, "frame_step"),
    ({"min_pair_distance": 30.0}, "min_pair_distance"),
    ({"noise_std": -1.0}, "noise_std"),
    ({"lidar": StreetLidar(beams=1)}, "beams"),
])  # fmt: skip
def test_bad_parameters_name_the_argument(tmp_path, kwargs, name):
    with pytest.raises(ValueError, match=name):
        write_synthetic_kitti(tmp_path, **kwargs)
    assert not any(tmp_path.iterdir())  # checked before anything is written


def test_too_few_frames_for_a_pair(tmp_path):
    with pytest.raises(ValueError, match=r"no train pair.*frames_per_sequence"):
        write_synthetic_kitti(tmp_path, **{**SMALL, "frames_per_sequence": 2, "lidar": StreetLidar(4, azimuth_steps=8)})


def test_runner_spec_synthetic_kitti(tmp_path):
    assert parse_data_spec("synthetic-kitti") == ("synthetic-kitti", None)
    opts = DataOptions(synth_scene_rooms=(1, 1, 1), synth_scene_fragments=8, scene_point_limit=1000)
    bundle = resolve_data("synthetic-kitti", opts, cache_dir=tmp_path)
    assert bundle.kind == "kitti" and len(bundle.train) > 0 and len(bundle.test) > 0
    for item in (bundle.train[0], bundle.test[0]):
        assert item["src"].ndim == 2 and item["src"].shape[1] == 3 and item["src"].shape[0] <= 1000
        assert item["tgt"].shape[1] == 3 and item["transform"].shape == (4, 4)
    assert bundle.test[0]["seq_id"] == 8 and bundle.roots["test"].endswith("test.pkl")
    val = resolve_data("synthetic-kitti", replace(opts, eval_split="val"), cache_dir=tmp_path)
    assert val.roots["test"].endswith("val.pkl") and val.test[0]["seq_id"] == 6
    assert len([p for p in tmp_path.iterdir() if p.name.startswith("synthetic-kitti-")]) == 1  # generated once
    other = resolve_data("synthetic-kitti", replace(opts, data_seed=1), cache_dir=tmp_path)
    assert other.roots["train"] != bundle.roots["train"]  # the parameters are in the cache key
    assert math.isfinite(float(other.train[0]["transform"].sum()))
