"""Z-buffer depth rendering of triangle meshes with a pinhole camera, and sensor effects (numpy).

Conventions (BOP / OpenCV): the camera looks along +z, image ``u`` grows with x and ``v`` with y;
pixel ``(u, v)`` has its centre at integer coordinates, so a point ``p`` projects to
``u = fx * x / z + cx`` and a pixel of depth ``z`` back-projects to ``x = (u - cx) z / fx``.
Depth maps are float64 ``(H, W)`` in the mesh unit with ``np.inf`` where nothing was hit.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .meshes import Mesh, box_mesh

__all__ = [
    "TUDL_CAMERA",
    "Camera",
    "add_depth_noise",
    "backproject",
    "depth_noise_std",
    "drop_pixels",
    "random_occluders",
    "render_depth",
    "render_scene",
]


@dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics and image size.

    Attributes:
        fx, fy: focal lengths in pixels.
        cx, cy: principal point in pixels.
        width, height: image size in pixels.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @property
    def K(self) -> np.ndarray:
        """The :math:`(3, 3)` intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def resized(self, width: int, height: int) -> Camera:
        """The same field of view at another resolution (intrinsics scaled per axis)."""
        sx, sy = width / self.width, height / self.height
        return replace(
            self,
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
            width=int(width),
            height=int(height),
        )


#: The TUD-L (BOP) camera: fx = fy = 515, cx = 321.566, cy = 214.08, 640 x 480.
TUDL_CAMERA = Camera(515.0, 515.0, 321.566, 214.08, 640, 480)


def render_depth(
    vertices: np.ndarray,
    faces: np.ndarray,
    camera: Camera,
    *,
    cull_backfaces: bool = False,
    near: float = 1e-6,
    max_candidates: int = 1_000_000,
) -> np.ndarray:
    """Rasterise a triangle mesh (in camera coordinates) into a depth map by z-buffering.

    Every triangle in front of the camera contributes the pixel centres inside its 2D bounding
    box as candidates; the ones passing the barycentric inside test get the depth interpolated
    perspective-correctly (``1/z`` is affine in the image), and ``np.minimum.at`` keeps the
    nearest per pixel. Triangles are processed in chunks of at most ``max_candidates``
    candidates to bound memory. Triangles with a vertex at ``z <= near`` are skipped.

    Args:
        vertices: :math:`(V, 3)` vertex positions in the camera frame.
        faces: :math:`(F, 3)` vertex indices.
        camera: intrinsics and image size.
        cull_backfaces: skip triangles whose (right-hand) normal points away from the camera.
        near: near-plane distance.
        max_candidates: chunk size in candidate pixels.

    Returns:
        :math:`(H, W)` float64 depth, ``np.inf`` where no triangle covers the pixel centre.
    """
    w_img, h_img = camera.width, camera.height
    zbuf = np.full(h_img * w_img, np.inf)
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if len(f) == 0:
        return zbuf.reshape(h_img, w_img)
    z = v[:, 2]
    zs = np.where(z > near, z, 1.0)
    u = camera.fx * v[:, 0] / zs + camera.cx
    vv = camera.fy * v[:, 1] / zs + camera.cy
    keep = np.all(z[f] > near, axis=1)
    if cull_backfaces:
        tri = v[f]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        keep &= np.einsum("ij,ij->i", n, tri[:, 0]) < 0
    f = f[keep]
    tu, tv, tiz = u[f], vv[f], 1.0 / z[f]  # (F, 3) each
    area = (tu[:, 1] - tu[:, 0]) * (tv[:, 2] - tv[:, 0]) - (tu[:, 2] - tu[:, 0]) * (tv[:, 1] - tv[:, 0])
    umin = np.maximum(np.ceil(tu.min(axis=1)), 0)
    umax = np.minimum(np.floor(tu.max(axis=1)), w_img - 1)
    vmin = np.maximum(np.ceil(tv.min(axis=1)), 0)
    vmax = np.minimum(np.floor(tv.max(axis=1)), h_img - 1)
    bw = (umax - umin + 1).astype(np.int64)
    bh = (vmax - vmin + 1).astype(np.int64)
    ok = (bw > 0) & (bh > 0) & (np.abs(area) > 1e-12)
    tu, tv, tiz, area = tu[ok], tv[ok], tiz[ok], area[ok]
    umin, vmin, bw, bh = umin[ok].astype(np.int64), vmin[ok].astype(np.int64), bw[ok], bh[ok]
    counts = bw * bh
    ends = np.cumsum(counts)
    start = 0
    while start < len(counts):
        base = ends[start - 1] if start > 0 else 0
        stop = max(int(np.searchsorted(ends, base + max_candidates, side="right")), start + 1)
        sl = slice(start, stop)
        _raster_chunk(zbuf, w_img, tu[sl], tv[sl], tiz[sl], area[sl], umin[sl], vmin[sl], bw[sl], counts[sl])
        start = stop
    return zbuf.reshape(h_img, w_img)


def _raster_chunk(zbuf, w_img, tu, tv, tiz, area, umin, vmin, bw, counts) -> None:
    """Rasterise one chunk of triangles into the flat z-buffer (in place)."""
    tri = np.repeat(np.arange(len(counts)), counts)
    offsets = np.cumsum(counts) - counts
    local = np.arange(int(counts.sum())) - offsets[tri]
    pu = umin[tri] + local % bw[tri]
    pv = vmin[tri] + local // bw[tri]
    fu, fv = pu.astype(np.float64), pv.astype(np.float64)
    u0, u1, u2 = tu[tri, 0], tu[tri, 1], tu[tri, 2]
    v0, v1, v2 = tv[tri, 0], tv[tri, 1], tv[tri, 2]
    inv_area = 1.0 / area[tri]
    l0 = ((u1 - fu) * (v2 - fv) - (u2 - fu) * (v1 - fv)) * inv_area
    l1 = ((u2 - fu) * (v0 - fv) - (u0 - fu) * (v2 - fv)) * inv_area
    l2 = 1.0 - l0 - l1
    eps = -1e-9
    inside = (l0 >= eps) & (l1 >= eps) & (l2 >= eps)
    tri, l0, l1, l2 = tri[inside], l0[inside], l1[inside], l2[inside]
    iz = l0 * tiz[tri, 0] + l1 * tiz[tri, 1] + l2 * tiz[tri, 2]
    pix = pv[inside] * w_img + pu[inside]
    np.minimum.at(zbuf, pix, 1.0 / iz)


def render_scene(
    obj: Mesh, camera: Camera, occluders: list[Mesh] | None = None, *, cull_backfaces: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Render an object (and optional occluders), all already in camera coordinates.

    Args:
        obj: the object mesh in the camera frame.
        camera: intrinsics and image size.
        occluders: further meshes in the camera frame that may hide the object.
        cull_backfaces: passed to :func:`render_depth`.

    Returns:
        ``(depth, mask, mask_visib)``: the :math:`(H, W)` scene depth (``inf`` = no return), the
        object's full silhouette and its visible part (bool, :math:`(H, W)`).
    """
    d_obj = render_depth(obj.vertices, obj.faces, camera, cull_backfaces=cull_backfaces)
    mask = np.isfinite(d_obj)
    if occluders:
        verts = np.concatenate([m.vertices for m in occluders])
        offs = np.cumsum([0] + [len(m.vertices) for m in occluders[:-1]])
        faces = np.concatenate([m.faces + o for m, o in zip(occluders, offs)])
        d_occ = render_depth(verts, faces, camera, cull_backfaces=cull_backfaces)
    else:
        d_occ = np.full_like(d_obj, np.inf)
    visib = mask & (d_obj <= d_occ)
    return np.minimum(d_obj, d_occ), mask, visib


def backproject(depth: np.ndarray, camera: Camera | np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Back-project depth pixels to camera-frame points ``z = d, x = (u-cx) z/fx, y = (v-cy) z/fy``.

    Args:
        depth: :math:`(H, W)` depth; pixels that are 0 or non-finite are skipped.
        camera: a :class:`Camera` or a :math:`(3, 3)` intrinsic matrix.
        mask: optional :math:`(H, W)` bool selection.

    Returns:
        :math:`(N, 3)` float64 points, in row-major pixel order.
    """
    k = camera.K if isinstance(camera, Camera) else np.asarray(camera, dtype=np.float64).reshape(3, 3)
    valid = np.isfinite(depth) & (depth > 0)
    if mask is not None:
        valid &= mask
    vs, us = np.nonzero(valid)
    z = depth[vs, us].astype(np.float64)
    x = (us - k[0, 2]) * z / k[0, 0]
    y = (vs - k[1, 2]) * z / k[1, 1]
    return np.stack([x, y, z], axis=1)


def depth_noise_std(z: np.ndarray, base: float = 0.5, quadratic: float = 1.2e-6) -> np.ndarray:
    """Depth-dependent sensor noise ``sigma(z) = base + quadratic * z^2`` (mm for z in mm).

    The defaults give about 1.7 mm at 1 m and 4.8 mm at 1.9 m, the order of a structured-light
    sensor such as the Kinect used for TUD-L.
    """
    return base + quadratic * np.square(z)


def add_depth_noise(
    depth: np.ndarray, rng: np.random.Generator, *, base: float = 0.5, quadratic: float = 1.2e-6
) -> np.ndarray:
    """Add Gaussian noise with :func:`depth_noise_std` to the finite pixels of ``depth`` (a copy)."""
    out = depth.copy()
    fin = np.isfinite(out)
    out[fin] += rng.standard_normal(int(fin.sum())) * depth_noise_std(out[fin], base, quadratic)
    return out


def drop_pixels(
    depth: np.ndarray,
    rng: np.random.Generator,
    *,
    dropout: float = 0.02,
    edge_dropout: float = 0.5,
    edge_threshold: float = 20.0,
) -> np.ndarray:
    """Sensor-like missing pixels: random dropout plus dropout at depth discontinuities.

    A pixel is on an edge when one of its 4-neighbours differs in depth by more than
    ``edge_threshold`` (or has no return).

    Args:
        depth: :math:`(H, W)` depth, ``inf`` (or 0) for no return.
        rng: generator.
        dropout: probability of losing any pixel.
        edge_dropout: probability of losing an edge pixel.
        edge_threshold: depth jump that makes an edge (depth unit).

    Returns:
        A copy of ``depth`` with the lost pixels set to ``inf``.
    """
    d = np.where(np.isfinite(depth) & (depth > 0), depth, np.inf)
    big = np.where(np.isfinite(d), d, 1e12)
    pad = np.pad(big, 1, mode="edge")
    jump = np.zeros(d.shape, dtype=bool)
    for sl in (
        (slice(0, -2), slice(1, -1)),
        (slice(2, None), slice(1, -1)),
        (slice(1, -1), slice(0, -2)),
        (slice(1, -1), slice(2, None)),
    ):
        jump |= np.abs(pad[sl] - big) > edge_threshold
    r = rng.random(d.shape)
    lost = (r < dropout) | (jump & (r < dropout + edge_dropout))
    out = d.copy()
    out[lost] = np.inf
    return out


def random_occluders(
    rng: np.random.Generator,
    centre: np.ndarray,
    radius: float,
    *,
    count: int = 1,
    min_depth: float = 150.0,
) -> list[Mesh]:
    """Boxes between the camera and an object that cover part of its image.

    Each box sits at a random fraction (45-85 %) of the object's distance, shifted sideways by
    0.5-1.1 object radii (scaled to that depth) so that it hides an edge of the object rather
    than all of it, with a random in-plane rotation.

    Args:
        rng: generator.
        centre: :math:`(3,)` object centre in the camera frame.
        radius: object radius (half its diameter).
        count: number of boxes.
        min_depth: smallest depth of a box centre.

    Returns:
        Box meshes in the camera frame.
    """
    c = np.asarray(centre, dtype=np.float64)
    out = []
    for _ in range(count):
        frac = rng.uniform(0.45, 0.85)
        z = max((c[2] - radius) * frac, min_depth)
        s = z / c[2]
        ang = rng.uniform(0, 2 * np.pi)
        shift = rng.uniform(0.5, 1.1) * radius * s * np.array([np.cos(ang), np.sin(ang), 0.0])
        pos = c * s + shift
        size = np.array([rng.uniform(0.4, 1.0), rng.uniform(0.4, 1.0), 0.3]) * radius * s
        box = box_mesh(size, bevel=0.0)
        rot_ang = rng.uniform(0, np.pi)
        rot = np.array(
            [[np.cos(rot_ang), -np.sin(rot_ang), 0], [np.sin(rot_ang), np.cos(rot_ang), 0], [0, 0, 1]]
        )
        out.append(Mesh(box.vertices @ rot.T + pos, box.faces, None))
    return out
