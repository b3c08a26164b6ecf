"""Triangle meshes: the container, surface helpers and the project's procedural objects.

The procedural objects are closed, household-like and asymmetric (no continuous or discrete
symmetry that would make a pose ambiguous), sized like the TUD-L objects (diameters about
170-430 mm). All lengths are millimetres; faces are wound counter-clockwise seen from outside.
"""

from __future__ import annotations

import itertools
from typing import NamedTuple

import numpy as np
from scipy.spatial import ConvexHull
from scipy.spatial.distance import pdist

__all__ = [
    "PROCEDURAL_OBJECTS",
    "Mesh",
    "box_mesh",
    "concat_meshes",
    "mesh_diameter",
    "models_info_entry",
    "procedural_mesh",
    "sample_surface",
    "vertex_normals",
]


class Mesh(NamedTuple):
    """A triangle mesh.

    Attributes:
        vertices: :math:`(V, 3)` float64 positions.
        faces: :math:`(F, 3)` int64 vertex indices.
        normals: :math:`(V, 3)` float64 unit vertex normals, or ``None``.
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray | None = None


def face_normals(vertices: np.ndarray, faces: np.ndarray, *, unit: bool = True) -> np.ndarray:
    """Face normals :math:`(F, 3)` (right-hand rule); with ``unit=False`` their length is 2x the area."""
    tri = vertices[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    if unit:
        n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    return n


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals :math:`(V, 3)`; unreferenced vertices get ``(0, 0, 1)``."""
    fn = face_normals(vertices, faces, unit=False)
    acc = np.zeros_like(vertices, dtype=np.float64)
    for k in range(3):
        np.add.at(acc, faces[:, k], fn)
    norm = np.linalg.norm(acc, axis=1, keepdims=True)
    out = np.where(norm > 0, acc / np.maximum(norm, 1e-300), np.array([0.0, 0.0, 1.0]))
    return out


def concat_meshes(meshes: list[Mesh]) -> Mesh:
    """Concatenate meshes into one (faces re-indexed, normals recomputed)."""
    verts, faces, offset = [], [], 0
    for m in meshes:
        verts.append(m.vertices)
        faces.append(m.faces + offset)
        offset += len(m.vertices)
    v = np.concatenate(verts).astype(np.float64)
    f = np.concatenate(faces).astype(np.int64)
    return Mesh(v, f, vertex_normals(v, f))


def sample_surface(mesh: Mesh, num: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Uniform (area-weighted) random points on the mesh surface.

    Args:
        mesh: the mesh.
        num: number of points.
        rng: generator.

    Returns:
        ``(points, normals)``, both :math:`(num, 3)` float64; normals are the face normals.
    """
    fn = face_normals(mesh.vertices, mesh.faces, unit=False)
    area = 0.5 * np.linalg.norm(fn, axis=1)
    if area.sum() <= 0:
        raise ValueError("mesh has zero surface area")
    face = rng.choice(len(area), size=num, p=area / area.sum())
    r1 = np.sqrt(rng.random(num))
    r2 = rng.random(num)
    tri = mesh.vertices[mesh.faces[face]]
    pts = (
        (1 - r1)[:, None] * tri[:, 0] + (r1 * (1 - r2))[:, None] * tri[:, 1] + (r1 * r2)[:, None] * tri[:, 2]
    )
    nrm = fn[face] / np.maximum(2 * area[face, None], 1e-300)
    return pts, nrm


def mesh_diameter(vertices: np.ndarray) -> float:
    """Largest distance between two vertices (computed on the convex hull)."""
    v = np.asarray(vertices, dtype=np.float64)
    try:
        v = v[ConvexHull(v).vertices]
    except Exception:  # degenerate (flat) inputs: fall back to all points
        pass
    return float(pdist(v).max()) if len(v) > 1 else 0.0


def models_info_entry(vertices: np.ndarray) -> dict[str, float]:
    """BOP ``models_info.json`` entry: diameter, min_x/y/z and size_x/y/z (same unit as input)."""
    lo = vertices.min(axis=0)
    size = vertices.max(axis=0) - lo
    out = {"diameter": round(mesh_diameter(vertices), 6)}
    for k, axis in enumerate("xyz"):
        out[f"min_{axis}"] = round(float(lo[k]), 6)
        out[f"size_{axis}"] = round(float(size[k]), 6)
    return out


# --- building blocks -------------------------------------------------------------------------


def _lathe(radius: np.ndarray, height: np.ndarray, segments: int) -> Mesh:
    """Revolve a profile ``(r_i, z_i)`` about the z axis; ends with r == 0 become poles.

    The profile must run so that the surface normal (profile tangent rotated by -90 deg in the
    r-z plane) points outwards, e.g. bottom-to-top along the outside.
    """
    r = np.asarray(radius, dtype=np.float64)
    z = np.asarray(height, dtype=np.float64)
    ang = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    ring_ids = []
    verts = []
    count = 0
    for ri, zi in zip(r, z):
        if ri <= 0:
            verts.append(np.array([[0.0, 0.0, zi]]))
            ring_ids.append(np.full(segments, count))
            count += 1
        else:
            verts.append(np.stack([ri * np.cos(ang), ri * np.sin(ang), np.full(segments, zi)], axis=1))
            ring_ids.append(np.arange(count, count + segments))
            count += segments
    faces = []
    nxt = np.roll(np.arange(segments), -1)
    for a, b in itertools.pairwise(ring_ids):
        a0, a1, b0, b1 = a, a[nxt], b, b[nxt]
        if a0[0] != a1[0]:
            faces.append(np.stack([a0, a1, b1], axis=1))
        if b0[0] != b1[0]:
            faces.append(np.stack([a0, b1, b0], axis=1))
    v = np.concatenate(verts)
    f = np.concatenate(faces).astype(np.int64)
    return Mesh(v, f, None)


def _tube(path: np.ndarray, radius: float, segments: int = 12) -> Mesh:
    """Closed tube (capped) of circular cross-section swept along a polyline ``(P, 3)``."""
    path = np.asarray(path, dtype=np.float64)
    tang = np.gradient(path, axis=0)
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    ref = np.array([0.0, 0.0, 1.0]) if abs(tang[0, 2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    n0 = np.cross(tang[0], ref)
    n0 /= np.linalg.norm(n0)
    normals = [n0]
    for t in tang[1:]:  # parallel transport of the frame
        n = normals[-1] - np.dot(normals[-1], t) * t
        normals.append(n / np.linalg.norm(n))
    nrm = np.array(normals)
    bin_ = np.cross(tang, nrm)
    ang = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    ring = np.cos(ang)[None, :, None] * nrm[:, None] + np.sin(ang)[None, :, None] * bin_[:, None]
    verts = (path[:, None] + radius * ring).reshape(-1, 3)
    p = len(path)
    idx = np.arange(p * segments).reshape(p, segments)
    nxt = np.roll(np.arange(segments), -1)
    faces = []
    for i in range(p - 1):
        a0, a1, b0, b1 = idx[i], idx[i][nxt], idx[i + 1], idx[i + 1][nxt]
        faces += [np.stack([a0, b0, b1], 1), np.stack([a0, b1, a1], 1)]
    c0, c1 = len(verts), len(verts) + 1
    verts = np.concatenate([verts, path[:1], path[-1:]])
    faces.append(np.stack([np.full(segments, c0), idx[0], idx[0][nxt]], 1))
    faces.append(np.stack([np.full(segments, c1), idx[-1][nxt], idx[-1]], 1))
    f = np.concatenate(faces).astype(np.int64)
    return _orient_outwards(Mesh(verts, f, None))


def _orient_outwards(mesh: Mesh) -> Mesh:
    """Flip all faces when the signed volume of a closed mesh is negative."""
    tri = mesh.vertices[mesh.faces]
    vol = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum()
    if vol < 0:
        return Mesh(mesh.vertices, mesh.faces[:, ::-1].copy(), None)
    return mesh


def _convex(points: np.ndarray) -> Mesh:
    """Convex hull of ``points`` with faces wound outwards."""
    pts = np.asarray(points, dtype=np.float64)
    hull = ConvexHull(pts)
    used = np.unique(hull.simplices)
    remap = np.full(len(pts), -1)
    remap[used] = np.arange(len(used))
    v = pts[used]
    f = remap[hull.simplices]
    centre = v.mean(axis=0)
    n = face_normals(v, f, unit=False)
    flip = np.einsum("ij,ij->i", n, v[f[:, 0]] - centre) < 0
    f[flip] = f[flip][:, ::-1]
    return Mesh(v, f.astype(np.int64), None)


def box_mesh(
    size: np.ndarray | tuple[float, float, float], centre=(0.0, 0.0, 0.0), bevel: float = 0.0
) -> Mesh:
    """Axis-aligned box of edge lengths ``size`` at ``centre``, optionally with chamfered edges.

    Args:
        size: ``(sx, sy, sz)`` edge lengths.
        centre: ``(3,)`` centre.
        bevel: chamfer width (0 for a sharp box).
    """
    h = np.asarray(size, dtype=np.float64) / 2
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
    if bevel <= 0:
        pts = signs * h
    else:
        pts = np.concatenate([signs * (h - bevel * (1 - np.eye(3)[k])) for k in range(3)])
    m = _convex(pts + np.asarray(centre, dtype=np.float64))
    return Mesh(m.vertices, m.faces, vertex_normals(m.vertices, m.faces))


def _arc(centre: np.ndarray, radius: float, a0: float, a1: float, plane: str, num: int) -> np.ndarray:
    """Points on a circular arc in the x-z (``plane='xz'``) or y-z plane, angles in radians."""
    t = np.linspace(a0, a1, num)
    c = np.asarray(centre, dtype=np.float64)
    if plane == "xz":
        return c + radius * np.stack([np.cos(t), np.zeros_like(t), np.sin(t)], axis=1)
    return c + radius * np.stack([np.zeros_like(t), np.cos(t), np.sin(t)], axis=1)


# --- the objects -----------------------------------------------------------------------------


def _mug() -> Mesh:
    """A mug (about 180 mm diameter with handle): hollow revolved cup plus a D-shaped handle."""
    r_out, r_in, h, wall = 55.0, 49.0, 140.0, 7.0
    prof_r = [0.0, r_out - 4, r_out, r_out, r_out + 2, r_in, r_in, r_in - 4, 0.0]
    prof_z = [0.0, 0.0, 4.0, h - 4, h, h, wall + 4, wall, wall]
    cup = _lathe(np.array(prof_r), np.array(prof_z), 48)
    handle = _tube(_arc(np.array([r_out - 12, 0.0, 68.0]), 45.0, -1.35, 1.35, "xz", 24), 7.0, 12)
    logo = box_mesh((4.0, 36.0, 24.0), centre=(-r_out - 1.0, 22.0, 85.0), bevel=1.0)
    return concat_meshes([_orient_outwards(cup), handle, logo])


def _watering_can() -> Mesh:
    """A watering can (about 350 mm): revolved body, slanted spout with a rose, top handle."""
    prof_r = [0.0, 72.0, 80.0, 80.0, 70.0, 34.0, 34.0, 0.0]
    prof_z = [0.0, 0.0, 8.0, 150.0, 175.0, 190.0, 200.0, 200.0]
    body = _orient_outwards(_lathe(np.array(prof_r), np.array(prof_z), 40))
    spout_path = np.linspace([60.0, 0.0, 40.0], [190.0, 0.0, 200.0], 10)
    spout = _tube(spout_path, 11.0, 12)
    rose = _orient_outwards(_lathe(np.array([0.0, 22.0, 22.0, 0.0]), np.array([0.0, 0.0, 12.0, 12.0]), 20))
    axis = (spout_path[-1] - spout_path[0]) / np.linalg.norm(spout_path[-1] - spout_path[0])
    rose_v = _rotate_z_to(rose.vertices, axis) + spout_path[-1]
    handle = _tube(_arc(np.array([-20.0, 0.0, 185.0]), 62.0, 0.25, np.pi - 0.35, "xz", 24), 9.0, 12)
    return concat_meshes([body, spout, Mesh(rose_v, rose.faces), handle])


def _toolbox() -> Mesh:
    """A toolbox-like block (about 400 mm): bevelled box, off-centre lid dome, corner latch, handle."""
    base = box_mesh((300.0, 170.0, 130.0), centre=(0.0, 0.0, 65.0), bevel=12.0)
    dome = _orient_outwards(
        _lathe(np.array([0.0, 60.0, 58.0, 40.0, 0.0]), np.array([0.0, 0.0, 25.0, 48.0, 55.0]), 32)
    )
    dome = Mesh(dome.vertices + np.array([70.0, 20.0, 130.0]), dome.faces)
    latch = box_mesh((30.0, 14.0, 40.0), centre=(-110.0, -90.0, 95.0), bevel=3.0)
    handle = _tube(_arc(np.array([-60.0, 0.0, 128.0]), 45.0, 0.15, np.pi - 0.15, "yz", 18), 7.0, 10)
    return concat_meshes([base, dome, latch, handle])


def _lamp() -> Mesh:
    """A desk lamp (about 330 mm): round base, bent arm tubes, conical shade tilted to one side."""
    base = _orient_outwards(
        _lathe(np.array([0.0, 70.0, 70.0, 55.0, 0.0]), np.array([0.0, 0.0, 14.0, 24.0, 24.0]), 40)
    )
    arm1 = _tube(np.linspace([20.0, 0.0, 20.0], [60.0, 10.0, 180.0], 8), 8.0, 10)
    arm2 = _tube(np.linspace([60.0, 10.0, 180.0], [-70.0, 25.0, 250.0], 8), 7.0, 10)
    shade = _orient_outwards(
        _lathe(np.array([0.0, 20.0, 60.0, 55.0, 0.0]), np.array([0.0, 0.0, 70.0, 75.0, 75.0]), 32)
    )
    tilt = np.array([-0.6, 0.2, -0.77])
    shade_v = _rotate_z_to(shade.vertices, tilt / np.linalg.norm(tilt)) + np.array([-70.0, 25.0, 250.0])
    joint = box_mesh((22.0, 26.0, 22.0), centre=(60.0, 10.0, 180.0), bevel=4.0)
    return concat_meshes([base, arm1, arm2, Mesh(shade_v, shade.faces), joint])


def _rotate_z_to(points: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """Rotate points so that +z maps onto the unit vector ``direction`` (Rodrigues)."""
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(z, direction)
    s, c = np.linalg.norm(v), float(np.dot(z, direction))
    if s < 1e-12:
        return points if c > 0 else points * np.array([1.0, -1.0, -1.0])
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]]) / s
    rot = np.eye(3) + s * k + (1 - c) * (k @ k)
    return points @ rot.T


_BUILDERS = {
    1: ("mug", _mug),
    2: ("watering_can", _watering_can),
    3: ("toolbox", _toolbox),
    4: ("lamp", _lamp),
}

#: ``{obj_id: name}`` of the procedural objects.
PROCEDURAL_OBJECTS: dict[int, str] = {k: v[0] for k, v in _BUILDERS.items()}


def procedural_mesh(obj_id: int) -> Mesh:
    """One of the project's procedural objects, centred on its bounding-box centre (mm).

    Args:
        obj_id: a key of :data:`PROCEDURAL_OBJECTS` (1: mug, 2: watering can, 3: toolbox, 4: lamp).

    Returns:
        The closed mesh with area-weighted vertex normals.
    """
    if obj_id not in _BUILDERS:
        raise ValueError(f"unknown procedural object {obj_id}; choose from {sorted(_BUILDERS)}")
    mesh = _BUILDERS[obj_id][1]()
    v = mesh.vertices - (mesh.vertices.min(axis=0) + mesh.vertices.max(axis=0)) / 2
    return Mesh(v, mesh.faces, vertex_normals(v, mesh.faces))
