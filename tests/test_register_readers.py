"""Point cloud readers of ``imatcher register``: every format round-trips, every bad file is one error naming it."""

from __future__ import annotations

import numpy as np
import pytest

from imatcher_core.data import DatasetFormatError, write_ply
from imatcher_core.inference import read_cloud, read_transform

POINTS = np.random.default_rng(3).normal(size=(57, 3)).astype(np.float32)
NORMALS = POINTS / np.linalg.norm(POINTS, axis=1, keepdims=True)


def _pcd(path, points, binary: bool, normals=None, height: int = 1):
    fields = ["x", "y", "z"] + (["normal_x", "normal_y", "normal_z"] if normals is not None else [])
    table = points if normals is None else np.concatenate([points, normals], axis=1).astype(np.float32)
    n = len(fields)
    head = ["# .PCD v0.7 - Point Cloud Data file format", "VERSION 0.7", f"FIELDS {' '.join(fields)}",
            f"SIZE {' '.join(['4'] * n)}", f"TYPE {' '.join(['F'] * n)}", f"COUNT {' '.join(['1'] * n)}",
            f"WIDTH {len(points) // height}", f"HEIGHT {height}", "VIEWPOINT 0 0 0 1 0 0 0",
            f"POINTS {len(points)}", f"DATA {'binary' if binary else 'ascii'}"]  # fmt: skip
    body = table.astype("<f4").tobytes() if binary else "".join(" ".join(f"{v:.9g}" for v in row) + "\n"
                                                                for row in table).encode()  # fmt: skip
    path.write_bytes(("\n".join(head) + "\n").encode() + body)
    return path


def _formats(tmp_path):
    """Every readable format holding POINTS: name -> (file, whether it carries the normals)."""
    out = {}
    out["ply-ascii"] = (write_ply(tmp_path / "a.ply", POINTS, normals=NORMALS), True)
    out["ply-binary"] = (write_ply(tmp_path / "b.ply", POINTS, binary=True), False)
    out["pcd-ascii"] = (_pcd(tmp_path / "a.pcd", POINTS, binary=False, normals=NORMALS), True)
    out["pcd-binary"] = (_pcd(tmp_path / "b.pcd", POINTS, binary=True), False)
    kitti = np.concatenate([POINTS, np.full((len(POINTS), 1), 0.5, np.float32)], axis=1)
    (tmp_path / "scan.bin").write_bytes(kitti.astype("<f4").tobytes())
    out["kitti-bin"] = (tmp_path / "scan.bin", False)
    np.save(tmp_path / "c.npy", POINTS)
    out["npy"] = (tmp_path / "c.npy", False)
    np.savez(tmp_path / "c.npz", points=POINTS, normals=NORMALS)
    out["npz"] = (tmp_path / "c.npz", True)
    np.savetxt(tmp_path / "c.xyz", POINTS, fmt="%.9g")
    out["xyz"] = (tmp_path / "c.xyz", False)
    (tmp_path / "c.txt").write_text("x,y,z,intensity\n" + "".join(f"{a:.9g},{b:.9g},{c:.9g},7\n" for a, b, c in POINTS))
    out["txt-csv-header"] = (tmp_path / "c.txt", False)
    return out


def test_every_format_reads_the_same_points(tmp_path):
    for name, (path, has_normals) in _formats(tmp_path).items():
        cloud = read_cloud(path)
        assert cloud.points.shape == POINTS.shape and cloud.points.dtype == np.float64, name
        # float32 files are exact; the ASCII PLY writer keeps 6 significant digits
        np.testing.assert_allclose(cloud.points, POINTS, rtol=1e-5, atol=1e-6, err_msg=name)
        assert (cloud.normals is not None) == has_normals, name
        if has_normals:
            np.testing.assert_allclose(cloud.normals, NORMALS, rtol=1e-5, atol=1e-6, err_msg=name)


def test_organised_pcd_drops_missing_returns(tmp_path):
    pts = POINTS[:56].copy()
    pts[5] = np.nan  # an organised scan marks a missing return with NaN
    cloud = read_cloud(_pcd(tmp_path / "o.pcd", pts, binary=True, height=8))
    assert len(cloud.points) == 55 and np.isfinite(cloud.points).all()


def _bad_files(tmp_path):
    (tmp_path / "empty.ply").write_bytes(b"")
    (tmp_path / "cloud.obj").write_text("v 0 0 0\n")
    np.savetxt(tmp_path / "nan.xyz", np.array([[0, 0, 0], [np.nan, 1, 2], [1, 1, 1]]))
    inf = POINTS.copy()
    inf[3, 1] = np.inf
    np.save(tmp_path / "inf.npy", inf)
    (tmp_path / "odd.bin").write_bytes(b"\0" * 10)
    (tmp_path / "not.ply").write_text("hello\n")
    (tmp_path / "compressed.pcd").write_text("FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nPOINTS 1\n"
                                             "DATA binary_compressed\n")  # fmt: skip
    np.save(tmp_path / "flat.npy", np.zeros((4, 2)))
    np.savez(tmp_path / "many.npz", a=POINTS, b=POINTS)
    (tmp_path / "text.xyz").write_text("0 0 0\n1 1 one\n")
    return {"missing.ply": "no such file", "empty.ply": "empty file", "cloud.obj": "unknown point cloud format",
            "nan.xyz": "NaN or Inf", "inf.npy": "NaN or Inf", "odd.bin": "not a KITTI scan", "not.ply": "not a PLY",
            "compressed.pcd": "binary_compressed", "flat.npy": "(N, 3)", "many.npz": "no point array",
            "text.xyz": "not numeric"}  # fmt: skip


def test_each_bad_file_is_one_error_naming_it(tmp_path):
    for name, what in _bad_files(tmp_path).items():
        with pytest.raises(DatasetFormatError) as err:
            read_cloud(tmp_path / name)
        message = str(err.value)
        assert message.startswith(str(tmp_path / name)) and what in message, message
        assert "\n" not in message


def test_transform_files(tmp_path):
    T = np.eye(4)
    T[:3, :3] = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    T[:3, 3] = [0.1, -2.0, 3.5]
    np.savetxt(tmp_path / "T.txt", T)
    np.save(tmp_path / "T.npy", T)
    np.savetxt(tmp_path / "Rt.txt", T[:3])
    for name in ("T.txt", "T.npy", "Rt.txt"):
        np.testing.assert_allclose(read_transform(tmp_path / name), T, atol=1e-12)
    np.savetxt(tmp_path / "scaled.txt", 2 * T)
    np.savetxt(tmp_path / "small.txt", np.eye(3))
    for name, what in (("scaled.txt", "not a rigid"), ("small.txt", "4x4"), ("none.txt", "no such file")):
        with pytest.raises(DatasetFormatError, match=what) as err:
            read_transform(tmp_path / name)
        assert str(err.value).startswith(str(tmp_path / name))
