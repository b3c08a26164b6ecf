"""The solids of the procedural scenes, exact small-matrix helpers and analytic ray casting.

A scene (:class:`Room`) is the inside of an axis-aligned box holding solids: boxes turned about the
vertical (:class:`SceneBox`), vertical capped cylinders (:class:`SceneCylinder`) and spheres
(:class:`SceneSphere`). :func:`ray_cast` returns the distance to the first surface along each ray.

Determinism: array arithmetic is element-wise (``+ - * /``, ``sqrt``: correctly rounded, no BLAS), small
matrix products are Python float sums in a fixed order and trigonometry is on scalars only, so the same
inputs give the same bits on every machine with the same numpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Room", "SceneBox", "SceneCylinder", "SceneSphere", "ray_cast"]


@dataclass(frozen=True)
class SceneBox:
    """A box rotated by ``yaw`` about the vertical axis.

    Attributes:
        centre: :math:`(3,)` centre, metres.
        half: :math:`(3,)` half extents along its own axes.
        yaw: rotation about +z, radians.
    """

    centre: tuple[float, float, float]
    half: tuple[float, float, float]
    yaw: float = 0.0


@dataclass(frozen=True)
class SceneCylinder:
    """A vertical cylinder (side and both caps).

    Attributes:
        x: centre x.
        y: centre y.
        radius: radius, > 0.
        z0: bottom height.
        z1: top height, > z0.
    """

    x: float
    y: float
    radius: float
    z0: float
    z1: float


@dataclass(frozen=True)
class SceneSphere:
    """A sphere.

    Attributes:
        centre: :math:`(3,)` centre, metres.
        radius: radius, > 0.
    """

    centre: tuple[float, float, float]
    radius: float


@dataclass
class Room:
    """A room: the inside of the box ``[0, size[0]] x [0, size[1]] x [0, size[2]]`` and its furniture.

    Attributes:
        size: width (x), depth (y) and height (z), metres.
        boxes: oriented boxes.
        cylinders: vertical cylinders.
        spheres: spheres.
    """

    size: tuple[float, float, float]
    boxes: list[SceneBox] = field(default_factory=list)
    cylinders: list[SceneCylinder] = field(default_factory=list)
    spheres: list[SceneSphere] = field(default_factory=list)


# --- small exact helpers (no BLAS: the same bits everywhere) ----------------------------------------


def _rotate(rot: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """``pts @ rot.T`` by element-wise products and sums, :math:`(N, 3)`."""
    x, y, z = pts[:, 0], pts[:, 1], pts[:, 2]
    return np.stack([rot[i, 0] * x + rot[i, 1] * y + rot[i, 2] * z for i in range(3)], axis=1)


def _transform(t: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply the :math:`(4, 4)` rigid ``t`` to :math:`(N, 3)` points."""
    out = _rotate(t, pts)
    out += t[:3, 3]
    return out


def _matmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Product of two small matrices with Python float sums in a fixed order."""
    out = np.zeros((a.shape[0], b.shape[1]))
    for i in range(a.shape[0]):
        for j in range(b.shape[1]):
            out[i, j] = sum(float(a[i, k]) * float(b[k, j]) for k in range(a.shape[1]))
    return out


def _rigid_inverse(t: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = t[:3, :3].T
    out[:3, 3] = -_matmul(t[:3, :3].T, t[:3, 3:4])[:, 0]
    return out


def _camera_pose(position: tuple[float, float, float], yaw: float, pitch: float, roll: float) -> np.ndarray:
    """Camera-to-world :math:`(4, 4)`: looking along ``yaw`` (about +z), tilted down by ``pitch``, rolled."""
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    fwd = (cp * cy, cp * sy, -sp)
    right = (sy, -cy, 0.0)  # fwd x up, normalised (horizontal)
    down = (  # fwd x right
        fwd[1] * right[2] - fwd[2] * right[1],
        fwd[2] * right[0] - fwd[0] * right[2],
        fwd[0] * right[1] - fwd[1] * right[0],
    )
    cr, sr = math.cos(roll), math.sin(roll)
    x = tuple(cr * r + sr * d for r, d in zip(right, down))
    y = tuple(-sr * r + cr * d for r, d in zip(right, down))
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2] = x, y, fwd
    pose[:3, 3] = position
    return pose


# --- ray casting ----------------------------------------------------------------------------------------


def _slab(o: np.ndarray, d: np.ndarray, lo: float, hi: float) -> tuple[np.ndarray, np.ndarray]:
    """Entry and exit distances of rays ``o + t d`` (one coordinate) through the slab ``[lo, hi]``."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - o) / d, (hi - o) / d
    par = d == 0
    inside = (o >= lo) & (o <= hi)
    near = np.where(par, np.where(inside, -np.inf, np.inf), np.minimum(t1, t2))
    far = np.where(par, np.where(inside, np.inf, -np.inf), np.maximum(t1, t2))
    return near, far


def _hit_box(box: SceneBox, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    c, s = math.cos(box.yaw), math.sin(box.yaw)
    rel = o - np.asarray(box.centre)
    ox, oy = c * rel[0] + s * rel[1], -s * rel[0] + c * rel[1]
    dx, dy = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
    near = np.full(len(d), -np.inf)
    far = np.full(len(d), np.inf)
    for oc, dc, h in ((np.full(len(d), ox), dx, box.half[0]), (np.full(len(d), oy), dy, box.half[1]),
                      (np.full(len(d), rel[2]), d[:, 2], box.half[2])):  # fmt: skip
        n, f = _slab(oc, dc, -h, h)
        near, far = np.maximum(near, n), np.minimum(far, f)
    return np.where((near <= far) & (near > 1e-6), near, np.inf)


def _hit_cylinder(cyl: SceneCylinder, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    ox, oy = o[0] - cyl.x, o[1] - cyl.y
    a = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]
    b = 2.0 * (ox * d[:, 0] + oy * d[:, 1])
    c = ox * ox + oy * oy - cyl.radius * cyl.radius
    disc = b * b - 4.0 * a * c
    with np.errstate(divide="ignore", invalid="ignore"):
        t_side = (-b - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * a)
    z = o[2] + t_side * d[:, 2]
    side_ok = (disc >= 0) & (a > 0) & (t_side > 1e-6) & (z >= cyl.z0) & (z <= cyl.z1)
    best = np.where(side_ok, t_side, np.inf)
    for zc in (cyl.z0, cyl.z1):
        with np.errstate(divide="ignore", invalid="ignore"):
            t_cap = (zc - o[2]) / d[:, 2]
        px, py = ox + t_cap * d[:, 0], oy + t_cap * d[:, 1]
        cap_ok = (d[:, 2] != 0) & (t_cap > 1e-6) & (px * px + py * py <= cyl.radius * cyl.radius)
        best = np.minimum(best, np.where(cap_ok, t_cap, np.inf))
    return best


def _hit_sphere(sph: SceneSphere, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    ox, oy, oz = o[0] - sph.centre[0], o[1] - sph.centre[1], o[2] - sph.centre[2]
    b = ox * d[:, 0] + oy * d[:, 1] + oz * d[:, 2]  # unit directions: t^2 + 2 b t + c = 0
    c = ox * ox + oy * oy + oz * oz - sph.radius * sph.radius
    disc = b * b - c
    t = -b - np.sqrt(np.maximum(disc, 0.0))
    return np.where((disc >= 0) & (t > 1e-6), t, np.inf)


def ray_cast(room: Room, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Distance to the first surface along each ray from ``origin`` (inside the room).

    Args:
        room: the scene.
        origin: :math:`(3,)` ray origin, inside the room.
        dirs: :math:`(R, 3)` unit directions, world frame.

    Returns:
        :math:`(R,)` float64 distances (the walls bound every ray).
    """
    o = np.asarray(origin, dtype=np.float64)
    t = np.full(len(dirs), np.inf)
    for axis in range(3):  # the room's inside: the exit through the walls, floor or ceiling
        _, far = _slab(np.full(len(dirs), o[axis]), dirs[:, axis], 0.0, room.size[axis])
        t = np.minimum(t, far)
    solids = ([(_hit_box, b, b.centre, math.sqrt(b.half[0] ** 2 + b.half[1] ** 2 + b.half[2] ** 2))
               for b in room.boxes]
              + [(_hit_cylinder, c, (c.x, c.y, (c.z0 + c.z1) / 2), math.sqrt(c.radius**2 + ((c.z1 - c.z0) / 2) ** 2))
                 for c in room.cylinders]
              + [(_hit_sphere, sp, sp.centre, sp.radius) for sp in room.spheres])  # fmt: skip
    for hit, solid, centre, radius in solids:
        rays = _rays_near(o, dirs, centre, radius)
        if len(rays):
            t[rays] = np.minimum(t[rays], hit(solid, o, dirs[rays]))
    return t


def _rays_near(o: np.ndarray, d: np.ndarray, centre: tuple[float, float, float], radius: float) -> np.ndarray:
    """Indices of the rays that pass within ``radius`` (plus a margin) of ``centre`` ahead of ``o``.

    A solid inside that bounding sphere can only be hit by these rays; the others skip its test.
    """
    wx, wy, wz = centre[0] - o[0], centre[1] - o[1], centre[2] - o[2]
    proj = wx * d[:, 0] + wy * d[:, 1] + wz * d[:, 2]
    r = radius * 1.001 + 1e-6
    close = (wx * wx + wy * wy + wz * wz) - proj * proj <= r * r
    return np.flatnonzero(close & (proj > -r))
