"""ThreeDMatchPairs and the benchmark files, on tiny hand-made fixtures in GeoTransformer's exact 3DMatch layout."""

from __future__ import annotations

import io
import os
import pickle
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from imatcher_core.data.errors import DatasetFormatError
from imatcher_core.data.scene_io import load_metadata_pickle, load_torch_points, voxel_downsample
from imatcher_core.data.threedmatch import ThreeDMatchPairs, read_gt_info, read_gt_log
from imatcher_core.gt_rotation import RotationProjectedWarning

SCENE = "7-scenes-redkitchen"


def _transform(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.eye(4)
    t[:3, :3] = Rotation.from_rotvec(rng.normal(size=3) * 0.3).as_matrix()
    t[:3, 3] = rng.normal(size=3) * 0.2
    return t


def _log_text(pairs: list[tuple[int, int, int, np.ndarray]]) -> str:
    """A gt.log / gt.info as the benchmark writes it: tab-separated, 8 significant digits."""
    out = []
    for i, j, n, m in pairs:
        out.append(f"{i}\t {j}\t {n}\t\n")
        out += ["\t ".join(f"{v: .8e}" for v in row) + "\t\n" for row in m]
    return "".join(out)


def _info(points: np.ndarray) -> np.ndarray:
    g = np.zeros((len(points), 3, 6))
    g[:, :3, :3] = np.eye(3)
    x, y, z = points.T
    g[:, 0, 4], g[:, 0, 5], g[:, 1, 3], g[:, 1, 5], g[:, 2, 3], g[:, 2, 4] = z, -y, -z, x, y, -x
    return np.einsum("nki,nkj->ij", g, g)


def make_3dmatch(root: Path, subset: str = "3DMatch", benchmark: bool = True) -> dict:
    """Fragments 0, 1, 2 of one scene: 1 and 2 are parts of 0 moved by the inverse of the GT."""
    rng = np.random.default_rng(0)
    base = rng.uniform(-1, 1, size=(300, 3))
    folder = "test" if subset in ("3DMatch", "3DLoMatch") else "train"
    (root / "data" / folder / SCENE).mkdir(parents=True)
    frags = {0: base}
    gts = {}
    for j, seed in ((1, 1), (2, 2)):
        t = _transform(seed)
        part = base[rng.permutation(300)[:200]]
        frags[j] = (part - t[:3, 3]) @ t[:3, :3]  # inverse: t maps fragment j onto fragment 0
        gts[(0, j)] = t
    for i, pts in frags.items():
        torch.save(pts.astype(np.float32), root / "data" / folder / SCENE / f"cloud_bin_{i}.pth")
    items = [
        {
            "overlap": np.float64(0.6),
            "pcd0": f"{folder}/{SCENE}/cloud_bin_0.pth",
            "pcd1": f"{folder}/{SCENE}/cloud_bin_{j}.pth",
            "rotation": t[:3, :3].copy(),
            "translation": t[:3, 3].copy(),
            "scene_name": SCENE,
            "frag_id0": 0,
            "frag_id1": j,
        }
        for (_, j), t in gts.items()
    ]
    (root / "metadata").mkdir()
    with open(root / "metadata" / f"{subset}.pkl", "wb") as fh:
        pickle.dump(items, fh)
    if benchmark:
        bench = root / "metadata" / "benchmarks" / subset / SCENE
        bench.mkdir(parents=True)
        (bench / "gt.log").write_text(_log_text([(0, j, 3, t) for (_, j), t in gts.items()]))
        (bench / "gt.info").write_text(_log_text([(0, j, 3, _info(frags[0][:50])) for (_, j) in gts]))
    return {"items": items, "frags": frags, "gts": gts}


def _rewrite(root: Path, subset: str, items: list) -> None:
    with open(root / "metadata" / f"{subset}.pkl", "wb") as fh:
        pickle.dump(items, fh)


def test_reads_pairs_and_gt_aligns(tmp_path):
    make_3dmatch(tmp_path)
    ds = ThreeDMatchPairs(tmp_path, "3DMatch")
    assert len(ds) == 2 and set(ds.benchmark) == {SCENE}
    assert ds.rotation_stats.read == 4 and ds.rotation_stats.projected == 0  # metadata and gt.log
    for k in range(len(ds)):
        item = ds[k]
        assert item["src"].dtype == torch.float32 and item["src"].shape == (200, 3)
        assert item["tgt"].shape == (300, 3) and item["transform"].shape == (4, 4)
        assert (item["scene_name"], item["frag_id0"], item["frag_id1"]) == (SCENE, 0, k + 1)
        assert item["overlap"] == pytest.approx(0.6)
        t = item["transform"].double().numpy()
        moved = item["src"].double().numpy() @ t[:3, :3].T + t[:3, 3]
        dist, _ = cKDTree(item["tgt"].double().numpy()).query(moved)
        assert dist.max() < 1e-5  # the GT maps fragment frag_id1 onto fragment frag_id0
    log, info = ds.benchmark[SCENE]
    assert [(p.frag_id0, p.frag_id1, p.num_fragments) for p in log] == [(0, 1, 3), (0, 2, 3)]
    assert info[0].matrix.shape == (6, 6) and info[0].matrix[0, 0] == 50


def test_point_limit_is_deterministic(tmp_path):
    make_3dmatch(tmp_path, subset="train", benchmark=False)
    a = ThreeDMatchPairs(tmp_path, "train", point_limit=64, seed=3)
    b = ThreeDMatchPairs(tmp_path, "train", point_limit=64, seed=3)
    assert a[0]["tgt"].shape == (64, 3)
    assert torch.equal(a[0]["tgt"], b[0]["tgt"]) and torch.equal(a[1]["src"], b[1]["src"])
    assert not torch.equal(a[0]["tgt"], ThreeDMatchPairs(tmp_path, "train", point_limit=64, seed=4)[0]["tgt"])
    tr = ThreeDMatchPairs(tmp_path, "train", point_limit=64, seed=3, train=True)
    first = tr[0]["tgt"]
    tr.set_epoch(1)
    assert not torch.equal(first, tr[0]["tgt"])
    tr.set_epoch(0)
    assert torch.equal(first, tr[0]["tgt"])


def test_overlap_threshold_and_voxel(tmp_path):
    make_3dmatch(tmp_path)
    with pytest.raises(DatasetFormatError, match="no pair with overlap"):
        ThreeDMatchPairs(tmp_path, "3DMatch", overlap_threshold=0.7)
    ds = ThreeDMatchPairs(tmp_path, "3DMatch", voxel_size=0.5)
    assert len(ds[0]["tgt"]) < 300


def test_voxel_downsample_means():
    pts = np.array([[0.01, 0.01, 0.01], [0.02, 0.02, 0.02], [0.3, 0.0, 0.0], [-0.01, 0.0, 0.0]])
    out = voxel_downsample(pts, 0.1)
    np.testing.assert_allclose(out, [[-0.01, 0.0, 0.0], [0.015, 0.015, 0.015], [0.3, 0.0, 0.0]])


def test_loads_numpy_point_files_weights_only_and_old_numpy_names(tmp_path):
    arr = np.arange(12, dtype=np.float32).reshape(4, 3)
    path = tmp_path / "cloud_bin_0.pth"
    torch.save(arr, path)
    np.testing.assert_array_equal(load_torch_points(path), arr)
    torch.save(torch.from_numpy(arr), path)
    np.testing.assert_array_equal(load_torch_points(path), arr)
    # a file written with numpy < 2 names numpy.core.multiarray._reconstruct (legacy torch format, protocol 2)
    buf = io.BytesIO()
    torch.save(arr, buf, _use_new_zipfile_serialization=False)
    raw = buf.getvalue()
    assert b"numpy._core.multiarray\n" in raw
    path.write_bytes(raw.replace(b"numpy._core.multiarray\n", b"numpy.core.multiarray\n"))
    np.testing.assert_array_equal(load_torch_points(path), arr)


def test_metadata_pickle_with_old_numpy_names(tmp_path):
    items = [{"rotation": np.eye(3), "overlap": np.float64(0.5), "frag_id0": np.int64(2)}]
    raw = pickle.dumps(items, protocol=2)
    path = tmp_path / "m.pkl"
    path.write_bytes(raw.replace(b"numpy._core.multiarray\n", b"numpy.core.multiarray\n"))
    out = load_metadata_pickle(path)
    np.testing.assert_array_equal(out[0]["rotation"], np.eye(3))
    assert out[0]["overlap"] == 0.5 and out[0]["frag_id0"] == 2


class _Evil:
    def __init__(self, target: Path) -> None:
        self.target = str(target)

    def __reduce__(self):
        return (os.mkdir, (self.target,))


class _Opaque:
    pass


def test_refuses_pickles_with_other_globals(tmp_path):
    path = tmp_path / "metadata" / "3DMatch.pkl"
    path.parent.mkdir()
    path.write_bytes(pickle.dumps([_Evil(tmp_path / "pwned")]))
    with pytest.raises(DatasetFormatError, match=r"3DMatch\.pkl: not a readable .* \(global 'posix\.mkdir'"):
        ThreeDMatchPairs(tmp_path, "3DMatch")
    assert not (tmp_path / "pwned").exists()
    pth = tmp_path / "cloud_bin_0.pth"
    torch.save({"x": _Opaque()}, pth)
    with pytest.raises(DatasetFormatError, match=r"cloud_bin_0\.pth.*unsafe_load=True"):
        load_torch_points(pth)
    assert isinstance(load_torch_points_trusted(pth), dict)


def load_torch_points_trusted(path: Path):
    return torch.load(path, weights_only=False)  # what unsafe_load=True does, for a file the test wrote


@pytest.mark.parametrize(
    ("mutate", "pattern"),
    [
        (lambda it: it[1].pop("frag_id1"), r"3DMatch\.pkl \[item 1\]: missing key 'frag_id1'"),
        (lambda it: it[0].update(rotation=np.diag([1.0, 1.0, -1.0])), r"3DMatch\.pkl \[item 0: rotation\]: .*reflect"),
        (lambda it: it[0].update(rotation=np.eye(3) * 1.5), r"3DMatch\.pkl \[item 0: rotation\]"),
        (lambda it: it[0].update(rotation=np.eye(4)), r"\[item 0: rotation\]: expected a numeric array of shape"),
        (lambda it: it[1].update(translation=np.array([0.0, np.nan, 0.0])), r"\[item 1: translation\]: non-finite"),
        (lambda it: it[0].update(frag_id0=-1), r"\[item 0: frag_id0\]: must be >= 0"),
        (lambda it: it[0].update(frag_id0="0"), r"\[item 0: frag_id0\]: expected an integer"),
        (lambda it: it[1].update(overlap=1.5), r"\[item 1: overlap\]: expected an overlap in \[0, 1\]"),
        (lambda it: it[0].update(pcd1="../../etc/passwd"), r"\[item 0: pcd1\]: .*without '\.\.'"),
        (lambda it: it[0].update(pcd1="/abs/cloud.pth"), r"\[item 0: pcd1\]"),
        (lambda it: it[1].update(pcd1=f"test/{SCENE}/cloud_bin_9.pth"),
         r"cloud_bin_9\.pth: point file not found \(named by .*3DMatch\.pkl, item 1: pcd1\)"),
        (lambda it: it[1].update(scene_name=""), r"\[item 1: scene_name\]"),
    ],
)
def test_hostile_metadata(tmp_path, mutate, pattern):
    items = make_3dmatch(tmp_path, benchmark=False)["items"]
    mutate(items)
    _rewrite(tmp_path, "3DMatch", items)
    with pytest.raises(DatasetFormatError, match=pattern):
        ThreeDMatchPairs(tmp_path, "3DMatch")


def test_hostile_containers(tmp_path):
    make_3dmatch(tmp_path, benchmark=False)
    for bad, pattern in (({"a": 1}, "expected a list"), ([], "no pairs"), ([3], r"\[item 0\]: expected a dict")):
        _rewrite(tmp_path, "3DMatch", bad)
        with pytest.raises(DatasetFormatError, match=pattern):
            ThreeDMatchPairs(tmp_path, "3DMatch")
    (tmp_path / "metadata" / "3DMatch.pkl").write_bytes(b"\x80\x04garbage")
    with pytest.raises(DatasetFormatError, match=r"3DMatch\.pkl: not a readable metadata pickle"):
        ThreeDMatchPairs(tmp_path, "3DMatch")
    with pytest.raises(DatasetFormatError, match=r"val\.pkl: file not found"):
        ThreeDMatchPairs(tmp_path, "val")


def test_rounded_rotation_is_projected_with_one_warning(tmp_path):
    items = make_3dmatch(tmp_path, benchmark=False)["items"]
    for it in items:
        it["rotation"] = np.round(it["rotation"], 3)
    _rewrite(tmp_path, "3DMatch", items)
    with pytest.warns(RotationProjectedWarning) as record:
        ds = ThreeDMatchPairs(tmp_path, "3DMatch")
    assert len([w for w in record if issubclass(w.category, RotationProjectedWarning)]) == 1
    assert ds.rotation_stats.projected == 2
    r = ds[0]["transform"][:3, :3].double()
    assert torch.allclose(r.T @ r, torch.eye(3, dtype=torch.float64), atol=1e-6)


@pytest.mark.parametrize(
    ("payload", "pattern"),
    [
        (np.zeros((5, 2), dtype=np.float32), r"cloud_bin_1\.pth \[points\]: expected points of shape \(N, 3\)"),
        (np.array([[0.0, np.inf, 0.0]], dtype=np.float32), r"cloud_bin_1\.pth \[points\]: non-finite .*point 0"),
        (np.zeros((0, 3), dtype=np.float32), r"cloud_bin_1\.pth \[points\]: no points"),
        ("not points", r"cloud_bin_1\.pth: expected a saved array or tensor"),
    ],
)
def test_hostile_point_files(tmp_path, payload, pattern):
    make_3dmatch(tmp_path, benchmark=False)
    torch.save(payload, tmp_path / "data" / "test" / SCENE / "cloud_bin_1.pth")
    ds = ThreeDMatchPairs(tmp_path, "3DMatch")
    with pytest.raises(DatasetFormatError, match=pattern):
        ds[0]


def test_truncated_point_file(tmp_path):
    make_3dmatch(tmp_path, benchmark=False)
    path = tmp_path / "data" / "test" / SCENE / "cloud_bin_0.pth"
    path.write_bytes(path.read_bytes()[:40])
    with pytest.raises(DatasetFormatError, match=r"cloud_bin_0\.pth: not a readable torch file"):
        ThreeDMatchPairs(tmp_path, "3DMatch")[0]


def _bench(root: Path) -> Path:
    return root / "metadata" / "benchmarks" / "3DMatch" / SCENE


@pytest.mark.parametrize(
    ("edit", "pattern"),
    [
        (lambda lines: lines.__setitem__(0, "0 1\n"), r"gt\.log \[line 1\]: expected a header 'i j n_fragments'"),
        (lambda lines: lines.__setitem__(0, "0 +-1 3\n"), r"gt\.log \[line 1\]: expected a header"),
        (lambda lines: lines.__setitem__(2, "1.0 0.0 0.0\n"), r"gt\.log \[line 3\]: expected 4 numbers, got 3"),
        (lambda lines: lines.__setitem__(2, "1.0 0.0 zero 0.0\n"), r"gt\.log \[line 3\]: expected 4 numbers"),
        (lambda lines: lines.__setitem__(2, "nan 0 0 0\n"), r"gt\.log \[line 3\]: non-finite"),
        (lambda lines: lines.__setitem__(0, "0\t 7\t 3\t\n"), r"gt\.log \[line 1\]: fragment ids 0, 7"),
        (lambda lines: lines.__setitem__(4, "0 0 0.5 1\n"), r"gt\.log \[pair 0 1, line 1\]: last row must be 0 0 0 1"),
        (lambda lines: lines.__setitem__(1, "-1 0 0 0\n"), r"gt\.log \[pair 0 1, line 1\]: not a rot.* \(det <= 0"),
        (lambda lines: lines.__delitem__(slice(8, 10)), r"gt\.log \[line 6\]: truncated: pair 0 2 has 2 of 4"),
        (lambda lines: lines.__setitem__(5, "0\t 2\t 4\t\n"), r"gt\.log: headers disagree on the number of fragments"),
    ],
)
def test_malformed_gt_log(tmp_path, edit, pattern):
    make_3dmatch(tmp_path)
    path = _bench(tmp_path) / "gt.log"
    lines = path.read_text().splitlines(keepends=True)
    edit(lines)
    path.write_text("".join(lines))
    with pytest.raises(DatasetFormatError, match=pattern):
        ThreeDMatchPairs(tmp_path, "3DMatch")


def test_benchmark_consistency(tmp_path):
    info = make_3dmatch(tmp_path)
    t = info["gts"][(0, 2)]
    log = _bench(tmp_path) / "gt.log"
    good = log.read_text()
    # the transform stored in the wrong direction (fragment 0 into 2)
    log.write_text(_log_text([(0, 1, 3, info["gts"][(0, 1)]), (0, 2, 3, np.linalg.inv(t))]))
    with pytest.raises(DatasetFormatError, match=r"gt\.log \[item 1: .* 0 2, line 6\]: transform differs"):
        ThreeDMatchPairs(tmp_path, "3DMatch")
    log.write_text(_log_text([(0, 1, 3, info["gts"][(0, 1)])]))
    with pytest.raises(DatasetFormatError, match=r"gt\.info: pairs differ from those of"):
        ThreeDMatchPairs(tmp_path, "3DMatch")
    log.write_text(good)
    (_bench(tmp_path) / "gt.info").unlink()
    with pytest.raises(DatasetFormatError, match=r"gt\.info: file not found"):
        ThreeDMatchPairs(tmp_path, "3DMatch")


def test_gt_info_checks(tmp_path):
    path = tmp_path / "gt.info"
    m = _info(np.random.default_rng(0).normal(size=(10, 3)))
    path.write_text(_log_text([(0, 1, 2, m)]))
    assert np.allclose(read_gt_info(path)[0].matrix, m, rtol=1e-7)
    bad = m.copy()
    bad[0, 4] += 1.0
    path.write_text(_log_text([(0, 1, 2, bad)]))
    with pytest.raises(DatasetFormatError, match=r"gt\.info \[line 1\]: information matrix is not symmetric"):
        read_gt_info(path)
    path.write_text(_log_text([(0, 1, 2, np.zeros((6, 6)))]))
    with pytest.raises(DatasetFormatError, match=r"\[0, 0\] > 0"):
        read_gt_info(path)
    path.write_text("\n\n")
    with pytest.raises(DatasetFormatError, match=r"gt\.info: no pairs"):
        read_gt_info(path)


def test_gt_log_real_format_and_blank_lines(tmp_path):
    path = tmp_path / "gt.log"
    t = _transform(5)
    path.write_text("\n" + _log_text([(3, 9, 55, t)]) + "\n\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        (pair,) = read_gt_log(path)
    assert (pair.frag_id0, pair.frag_id1, pair.num_fragments, pair.line) == (3, 9, 55, 2)
    np.testing.assert_allclose(pair.matrix, t, atol=1e-8)


def test_root_benchmarks_folder_is_accepted(tmp_path):
    make_3dmatch(tmp_path)
    (tmp_path / "metadata" / "benchmarks").rename(tmp_path / "benchmarks")
    assert set(ThreeDMatchPairs(tmp_path, "3DMatch").benchmark) == {SCENE}


def test_bad_arguments(tmp_path):
    make_3dmatch(tmp_path)
    for kwargs in ({"point_limit": 0}, {"voxel_size": -1.0}, {"subset": "../x"}):
        with pytest.raises(ValueError):
            ThreeDMatchPairs(tmp_path, **({"subset": "3DMatch"} | kwargs))
    with pytest.raises(IndexError):
        ThreeDMatchPairs(tmp_path, "3DMatch")[2]
