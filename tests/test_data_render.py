"""Rendering, PLY I/O and procedural meshes: checked against geometry that is known exactly."""

from __future__ import annotations

import math

import numpy as np
import pytest

from imatcher_core.data import (
    PROCEDURAL_OBJECTS,
    TUDL_CAMERA,
    Camera,
    DatasetFormatError,
    Mesh,
    add_depth_noise,
    backproject,
    box_mesh,
    depth_noise_std,
    drop_pixels,
    mesh_diameter,
    procedural_mesh,
    random_occluders,
    read_ply,
    render_depth,
    render_scene,
    write_ply,
)

SMALL = TUDL_CAMERA.resized(160, 120)


def _quad(z: float | np.ndarray, half: float) -> tuple[np.ndarray, np.ndarray]:
    xy = np.array([[-half, -half], [half, -half], [half, half], [-half, half]], dtype=np.float64)
    zz = np.broadcast_to(np.asarray(z, dtype=np.float64), (4,))
    return np.column_stack([xy, zz]), np.array([[0, 1, 2], [0, 2, 3]])


def test_default_camera_is_tudl() -> None:
    assert (TUDL_CAMERA.fx, TUDL_CAMERA.fy, TUDL_CAMERA.cx, TUDL_CAMERA.cy) == (515.0, 515.0, 321.566, 214.08)
    assert (TUDL_CAMERA.width, TUDL_CAMERA.height) == (640, 480)
    np.testing.assert_allclose(TUDL_CAMERA.K, [[515, 0, 321.566], [0, 515, 214.08], [0, 0, 1]])


def test_fronto_parallel_plane_has_exact_depth() -> None:
    v, f = _quad(1000.0, 5000.0)
    depth = render_depth(v, f, SMALL)
    assert depth.shape == (120, 160)
    assert np.isfinite(depth).all()
    np.testing.assert_allclose(depth, 1000.0, rtol=0, atol=1e-9)


def test_tilted_plane_backprojects_onto_the_plane() -> None:
    v, f = _quad(0.0, 400.0)
    v[:, 2] = 1000.0 + 0.4 * v[:, 0] - 0.2 * v[:, 1]  # plane z = 1000 + 0.4 x - 0.2 y
    depth = render_depth(v, f, SMALL)
    pts = backproject(depth, SMALL)
    assert len(pts) > 1000
    np.testing.assert_allclose(pts[:, 2], 1000.0 + 0.4 * pts[:, 0] - 0.2 * pts[:, 1], atol=1e-8)
    assert np.abs(pts[:, :2]).max() <= 400.0 + 1e-6  # nothing outside the quad


@pytest.mark.parametrize("camera", [SMALL, TUDL_CAMERA])
def test_cube_silhouette_pixel_count_and_depth(camera: Camera) -> None:
    cube = box_mesh((100.0, 100.0, 100.0), centre=(0.0, 0.0, 1000.0))
    depth = render_depth(cube.vertices, cube.faces, camera)
    hit = np.isfinite(depth)
    # The front face z = 950, |x|, |y| <= 50 hides the rest; count the pixel centres inside it.
    u_lo, u_hi = camera.fx * -50 / 950 + camera.cx, camera.fx * 50 / 950 + camera.cx
    v_lo, v_hi = camera.fy * -50 / 950 + camera.cy, camera.fy * 50 / 950 + camera.cy
    expected = (math.floor(u_hi) - math.ceil(u_lo) + 1) * (math.floor(v_hi) - math.ceil(v_lo) + 1)
    assert hit.sum() == expected
    np.testing.assert_allclose(depth[hit], 950.0, atol=1e-9)
    cols = np.nonzero(hit.any(axis=0))[0]
    assert cols.min() == math.ceil(u_lo) and cols.max() == math.floor(u_hi)


def test_resized_camera_keeps_the_field_of_view() -> None:
    p = np.array([120.0, -80.0, 900.0])
    full = TUDL_CAMERA
    small = full.resized(320, 240)
    u_full = full.fx * p[0] / p[2] + full.cx
    u_small = small.fx * p[0] / p[2] + small.cx
    assert u_small == pytest.approx((u_full + 0.5) / 2 - 0.5)


@pytest.mark.parametrize("obj_id", sorted(PROCEDURAL_OBJECTS))
def test_procedural_meshes_are_closed_outward_and_tudl_sized(obj_id: int) -> None:
    mesh = procedural_mesh(obj_id)
    f = mesh.faces
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    directed = set(map(tuple, edges.tolist()))
    assert len(directed) == len(edges)  # no edge used twice in one direction
    assert all((b, a) in directed for a, b in directed)  # closed and consistently wound
    tri = mesh.vertices[f]
    volume = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6
    assert volume > 0
    assert 170.0 <= mesh_diameter(mesh.vertices) <= 430.0
    # closed + outward: back-face culling cannot change the picture
    v = mesh.vertices + np.array([0.0, 0.0, 800.0])
    a = render_depth(v, f, SMALL)
    b = render_depth(v, f, SMALL, cull_backfaces=True)
    np.testing.assert_array_equal(a, b)


def test_procedural_meshes_are_not_symmetric() -> None:
    # A rotation by 180 degrees about each principal axis must move the shape (no symmetry).
    from scipy.spatial import cKDTree

    for obj_id in PROCEDURAL_OBJECTS:
        v = procedural_mesh(obj_id).vertices
        c = v - v.mean(axis=0)
        _, axes = np.linalg.eigh(c.T @ c)
        tree = cKDTree(c)
        for k in range(3):
            a = axes[:, k]
            rot = 2 * np.outer(a, a) - np.eye(3)  # 180 deg about a
            for r in (rot, _rodrigues(a, np.pi / 2)):
                d, _ = tree.query(c @ r.T)
                assert d.max() > 10.0, (obj_id, k)


def _rodrigues(axis: np.ndarray, angle: float) -> np.ndarray:
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k


def test_occluder_hides_part_of_the_object() -> None:
    cube = box_mesh((200.0, 200.0, 200.0), centre=(0.0, 0.0, 1200.0))
    wall = box_mesh((400.0, 400.0, 10.0), centre=(-200.0, 0.0, 600.0))  # covers x < 0
    depth, mask, visib = render_scene(cube, SMALL, [wall])
    assert 0.3 < visib.sum() / mask.sum() < 0.7
    assert not (visib & ~mask).any()
    hidden = mask & ~visib
    np.testing.assert_allclose(depth[hidden], 595.0, atol=1e-6)
    np.testing.assert_allclose(depth[visib], 1100.0, atol=1e-6)


def test_random_occluders_sit_between_camera_and_object() -> None:
    rng = np.random.default_rng(0)
    centre = np.array([50.0, -30.0, 1500.0])
    for box in random_occluders(rng, centre, 150.0, count=5):
        assert box.vertices[:, 2].max() < centre[2] - 150.0


def test_depth_noise_follows_the_sensor_model() -> None:
    depth = np.full((200, 200), 1500.0)
    noisy = add_depth_noise(depth, np.random.default_rng(0))
    assert np.std(noisy - depth) == pytest.approx(depth_noise_std(1500.0), rel=0.05)
    assert depth_noise_std(1900.0) > depth_noise_std(600.0)


def test_missing_pixels_random_and_at_edges() -> None:
    depth = np.full((100, 100), 1000.0)
    depth[:, 50:] = 1300.0  # a step edge between columns 49 and 50
    out = drop_pixels(depth, np.random.default_rng(0), dropout=0.05, edge_dropout=0.6)
    lost = ~np.isfinite(out)
    interior = np.ones_like(lost)
    interior[:, 48:52] = False
    assert lost[interior].mean() == pytest.approx(0.05, abs=0.015)
    assert lost[:, 49:51].mean() == pytest.approx(0.65, abs=0.1)
    np.testing.assert_array_equal(out[~lost], depth[~lost])


@pytest.mark.parametrize("binary", [False, True])
def test_ply_round_trip(tmp_path, binary: bool) -> None:
    mesh = procedural_mesh(2)
    path = write_ply(tmp_path / "m.ply", mesh.vertices, mesh.faces, mesh.normals, binary=binary)
    back = read_ply(path)
    np.testing.assert_allclose(back.vertices, mesh.vertices, atol=1e-3)
    np.testing.assert_array_equal(back.faces, mesh.faces)
    np.testing.assert_allclose(back.normals, mesh.normals, atol=1e-5)


def test_ply_reads_polygons_and_skips_other_properties(tmp_path) -> None:
    text = (
        "ply\nformat ascii 1.0\ncomment test\nelement vertex 4\nproperty float x\nproperty float y\n"
        "property float z\nproperty uchar red\nelement face 1\nproperty list uchar int vertex_indices\n"
        "end_header\n0 0 0 1\n1 0 0 2\n1 1 0 3\n0 1 0 4\n4 0 1 2 3\n"
    )
    (tmp_path / "q.ply").write_text(text)
    mesh = read_ply(tmp_path / "q.ply")
    assert mesh.normals is None
    np.testing.assert_array_equal(mesh.faces, [[0, 1, 2], [0, 2, 3]])


@pytest.mark.parametrize(
    ("body", "fragment"),
    [
        ("nope\n", "header"),
        ("ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\n", "end_header"),
        ("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
         "end_header\n0 0 0\n1 1 1\n", "element vertex"),
        ("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\n"
         "element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n3 0 1 7\n",
         "element face"),
        ("ply\nformat ascii 1.0\nelement vertex 1\nproperty float a\nend_header\n1\n", "element vertex"),
    ],
)  # fmt: skip
def test_malformed_ply_names_file_and_element(tmp_path, body: str, fragment: str) -> None:
    path = tmp_path / "bad.ply"
    path.write_text(body)
    with pytest.raises(DatasetFormatError, match=fragment) as err:
        read_ply(path)
    assert str(path) in str(err.value)


def test_truncated_binary_ply(tmp_path) -> None:
    mesh = procedural_mesh(1)
    path = write_ply(tmp_path / "m.ply", mesh.vertices, mesh.faces, binary=True)
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) - 100])
    with pytest.raises(DatasetFormatError, match="element face"):
        read_ply(path)
    with pytest.raises(DatasetFormatError, match="cannot read"):
        read_ply(tmp_path / "missing.ply")


def test_empty_mesh_renders_nothing() -> None:
    empty = Mesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
    assert not np.isfinite(render_depth(empty.vertices, empty.faces, SMALL)).any()
