"""Procedural indoor scenes: ray casting, fragments, and the generated set in GeoTransformer's 3DMatch layout."""

from __future__ import annotations

import hashlib
import math
import os
import pickle
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from imatcher_core.data.scenes import (
    THREEDMATCH_TEST_SCENES,
    Room,
    SceneBox,
    SceneCamera,
    SceneCylinder,
    SceneSphere,
    information_matrix,
    overlap_ratio,
    procedural_room,
    ray_cast,
    scan_fragment,
    write_synthetic_3dmatch,
)
from imatcher_core.data.threedmatch import BENCHMARKS, ThreeDMatchPairs, read_gt_info, read_gt_log

SMALL = {"num_train_rooms": 1, "num_val_rooms": 1, "num_test_rooms": 1, "fragments_per_room": 6}
SUBSETS = ("train", "val", *BENCHMARKS)


def _digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*"))
            if p.is_file()}  # fmt: skip


@pytest.fixture(scope="module")
def small_set(tmp_path_factory) -> tuple[Path, dict]:
    root = tmp_path_factory.mktemp("synthetic-3dmatch")
    return root, write_synthetic_3dmatch(root, seed=0, **SMALL)


def test_ray_cast_hits_walls_boxes_and_cylinders():
    room = Room((4.0, 3.0, 2.5))
    dirs = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])
    np.testing.assert_allclose(ray_cast(room, np.array([1.0, 1.0, 1.0]), dirs), [3.0, 1.0, 1.0, 1.5, 2.0])
    room.boxes.append(SceneBox((3.0, 1.0, 1.0), (0.2, 0.2, 0.2), yaw=math.pi / 4))
    room.cylinders.append(SceneCylinder(1.0, 2.0, 0.25, 0.0, 0.5))
    t = ray_cast(room, np.array([1.0, 1.0, 1.0]), dirs)
    assert t[0] == pytest.approx(2.0 - 0.2 * math.sqrt(2))  # the rotated box's corner
    # straight down onto the cylinder's top cap, and sideways into its side
    t2 = ray_cast(room, np.array([1.0, 2.0, 1.5]), np.array([[0.0, 0.0, -1.0]]))
    t3 = ray_cast(room, np.array([0.2, 2.0, 0.25]), np.array([[1.0, 0.0, 0.0]]))
    np.testing.assert_allclose([t2[0], t3[0]], [1.0, 0.55])


def test_ray_cast_hits_spheres_and_skips_solids_behind_the_origin():
    room = Room((4.0, 3.0, 2.5))
    room.spheres.append(SceneSphere((3.0, 1.0, 1.0), 0.5))
    room.boxes.append(SceneBox((0.5, 1.0, 1.0), (0.2, 0.2, 0.2)))  # behind the rays below
    dirs = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [math.sqrt(0.5), 0.0, math.sqrt(0.5)]])
    t = ray_cast(room, np.array([1.0, 1.0, 1.0]), dirs)
    assert t[0] == pytest.approx(1.5) and t[1] == pytest.approx(2.0)
    # the diagonal ray passes the sphere's centre 2 * sqrt(0.5) = 1.41 m away: it reaches the ceiling
    assert t[2] == pytest.approx(1.5 / math.sqrt(0.5))


def test_rooms_are_cluttered_with_varied_solids():
    for seed in range(3):
        room = procedural_room(np.random.default_rng(seed))
        assert len(room.boxes) >= 30 and len(room.cylinders) >= 5 and len(room.spheres) >= 2
        radii = [c.radius for c in room.cylinders] + [s.radius for s in room.spheres]
        assert min(radii) < 0.05 < 0.15 < max(radii)  # thin and large curved parts
        width, depth, height = room.size
        for b in room.boxes:  # nothing tall enters the cameras' free middle (1 m from the walls, 1.2-1.9 m)
            inside = 1.0 < b.centre[0] < width - 1.0 and 1.0 < b.centre[1] < depth - 1.0
            if inside and b.centre[2] - b.half[2] < 1.9:
                assert b.centre[2] + b.half[2] < 1.2


def test_scan_fragment_sees_the_surfaces():
    rng = np.random.default_rng(0)
    room = procedural_room(rng)
    pose = np.eye(4)
    pose[:3, :3] = [[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]  # looking along +x, image y down
    pose[:3, 3] = (1.0, room.size[1] / 2, 1.5)
    cam = SceneCamera(width=32, height=24)
    pts = scan_fragment(room, pose, rng, camera=cam, views=1, noise_std=0.0)
    assert 0 < len(pts) <= 32 * 24
    world = pts @ pose[:3, :3].T + pose[:3, 3]
    size = np.array(room.size)
    assert (world > -1e-6).all() and (world < size + 1e-6).all()
    assert ((pts[:, 2] >= cam.min_depth) & (pts[:, 2] <= cam.max_depth)).all()
    # noise is along the ray only
    noisy = scan_fragment(room, pose, np.random.default_rng(1), camera=cam, views=1, noise_std=0.01)
    if len(noisy) == len(pts):
        cos = np.sum(noisy * pts, axis=1) / (np.linalg.norm(noisy, axis=1) * np.linalg.norm(pts, axis=1))
        assert np.allclose(cos, 1.0, atol=1e-9)


def test_overlap_and_information_follow_geotransformer():
    rng = np.random.default_rng(0)
    ref = rng.uniform(0, 1, size=(500, 3))
    t = np.eye(4)
    t[:3, 3] = (0.3, 0.0, 0.0)
    src = ref[:250] - t[:3, 3]  # half of ref, moved
    assert overlap_ratio(ref, src, t, 1e-6) == pytest.approx(0.5)
    assert overlap_ratio(ref, src, np.eye(4), 1e-6) < 0.05
    info = information_matrix(ref, src, t, 1e-6, rng)
    p = ref[:250]
    assert info[0, 0] == 250 and np.allclose(info, info.T)
    np.testing.assert_allclose(info[:3, 3:], [[0, p[:, 2].sum(), -p[:, 1].sum()],
                                              [-p[:, 2].sum(), 0, p[:, 0].sum()],
                                              [p[:, 1].sum(), -p[:, 0].sum(), 0]])  # fmt: skip
    assert np.linalg.eigvalsh(info).min() > -1e-9
    capped = information_matrix(ref, src, t, 1e-6, rng, max_points=100)
    assert capped[0, 0] == 100


def test_layout_is_geotransformers(small_set):
    root, summary = small_set
    train_scene, val_scene = "synthetic-room-00", "synthetic-room-val-00"
    test_scene = next(iter(THREEDMATCH_TEST_SCENES))
    for name in SUBSETS:
        assert (root / "metadata" / f"{name}.pkl").is_file()
        assert summary["pairs"][name] > 0
    for i in range(SMALL["fragments_per_room"]):
        for folder, scene in (("train", train_scene), ("train", val_scene), ("test", test_scene)):
            assert (root / "data" / folder / scene / f"cloud_bin_{i}.pth").is_file()
    for name in BENCHMARKS:
        for file in ("gt.log", "gt.info", "gt_overlap.log"):
            assert (root / "metadata" / "benchmarks" / name / test_scene / file).is_file()
    with open(root / "metadata" / "3DMatch.pkl", "rb") as fh:
        item = pickle.load(fh)[0]
    assert list(item) == ["overlap", "pcd0", "pcd1", "rotation", "translation", "scene_name", "frag_id0", "frag_id1"]
    assert item["rotation"].shape == (3, 3) and item["translation"].shape == (3,)
    assert item["pcd0"] == f"test/{test_scene}/cloud_bin_{item['frag_id0']}.pth"
    lo, hi = summary["points_per_fragment"]
    assert 1000 <= lo <= hi <= 20000


def test_overlaps_are_partial_and_recomputable(small_set):
    root, _ = small_set
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # generated rotations are exact: nothing to project
        sets = {name: ThreeDMatchPairs(root, name) for name in SUBSETS}
    for name, ds in sets.items():
        for k in range(len(ds)):
            info = ds.pair_info(k)
            assert 0.1 <= info["overlap"] <= 0.7
            if name == "3DMatch":
                assert info["overlap"] > 0.3
            if name == "3DLoMatch":
                assert info["overlap"] <= 0.3
            assert info["frag_id0"] < info["frag_id1"]
        item = ds[0]
        ref, src = item["tgt"].double().numpy(), item["src"].double().numpy()
        t = item["transform"].double().numpy()
        dist, _ = cKDTree(src @ t[:3, :3].T + t[:3, 3]).query(ref)
        assert np.mean(dist < 0.0375) == pytest.approx(item["overlap"], abs=0.01)  # GT aligns the pair
        assert np.median(dist[dist < 0.0375]) < 0.02
    for name in BENCHMARKS:
        ds = sets[name]
        assert set(ds.benchmark) == {next(iter(THREEDMATCH_TEST_SCENES))}
        bench = root / "metadata" / "benchmarks" / name / next(iter(THREEDMATCH_TEST_SCENES))
        log, info = read_gt_log(bench / "gt.log"), read_gt_info(bench / "gt.info")
        assert len(log) == len(info) == len(ds)
        for k, pair in enumerate(log):
            assert (pair.frag_id0, pair.frag_id1) == (ds.pairs[k].frag_id0, ds.pairs[k].frag_id1)
            assert np.abs(pair.matrix - ds.pairs[k].transform).max() < 1e-7
            assert info[k].matrix[0, 0] >= 100


def test_deterministic_bytes(small_set, tmp_path):
    root, summary = small_set
    again = write_synthetic_3dmatch(tmp_path / "again", seed=0, **SMALL)
    assert again == summary
    assert _digest(tmp_path / "again") == _digest(root)
    write_synthetic_3dmatch(tmp_path / "other", seed=1, **SMALL)
    assert _digest(tmp_path / "other") != _digest(root)


#: sha256 of the sorted (path, sha256) list of ``write_synthetic_3dmatch(seed=0, **SMALL)``: the same bytes on every
#: machine (with numpy 2.x and torch 2.x, whose pickles these files are).
RECORDED_DIGEST = "98b5860da0d365a8b07d8d86dadf18d352608ea3dfac980ab691cbbace6c74a2"


def test_recorded_digest(small_set):
    root, _ = small_set
    listing = "".join(f"{path} {digest}\n" for path, digest in _digest(root).items())
    assert hashlib.sha256(listing.encode()).hexdigest() == RECORDED_DIGEST


def test_default_set_is_small_and_fast(tmp_path):
    start = time.process_time()
    summary = write_synthetic_3dmatch(tmp_path)
    assert time.process_time() - start < 30
    assert summary["fragments"] == 48
    assert all(n >= 5 for n in summary["pairs"].values())
    lo, hi = summary["points_per_fragment"]
    assert 1000 <= lo <= hi <= 20000


def test_bad_parameters(tmp_path):
    for kwargs in ({"num_test_rooms": 9}, {"fragments_per_room": 1}, {"min_overlap": 0.8, "max_overlap": 0.7},
                   {"num_train_rooms": 0}, {"fragments_per_room": 61}):  # fmt: skip
        with pytest.raises(ValueError):
            write_synthetic_3dmatch(tmp_path, **kwargs)
    one_pair = SMALL | {"fragments_per_room": 2}  # one pair per room: 3DMatch and 3DLoMatch cannot both have one
    with pytest.raises(ValueError, match=r"no \w+ pair"):
        write_synthetic_3dmatch(tmp_path, **one_pair)


@pytest.mark.skipif(not os.environ.get("IMATCHER_GEOTRANSFORMER_SRC"), reason="needs a GeoTransformer checkout")
def test_upstream_dataset_reads_the_set(small_set, monkeypatch):
    """Upstream's own ThreeDMatchPairDataset reads the generated set and yields the same pairs."""
    root, _ = small_set
    monkeypatch.syspath_prepend(os.environ["IMATCHER_GEOTRANSFORMER_SRC"])
    monkeypatch.setenv("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", "1")  # upstream loads its numpy .pth files unsafely
    dataset = pytest.importorskip("geotransformer.datasets.registration.threedmatch.dataset")
    for name in SUBSETS:
        ours = ThreeDMatchPairs(root, name)
        theirs = dataset.ThreeDMatchPairDataset(str(root), name)
        assert len(theirs) == len(ours)
        a, b = ours[0], theirs[0]
        np.testing.assert_array_equal(a["src"].numpy(), b["src_points"])
        np.testing.assert_array_equal(a["tgt"].numpy(), b["ref_points"])
        np.testing.assert_array_equal(a["transform"].numpy(), b["transform"])
    sys.modules.pop("geotransformer", None)
