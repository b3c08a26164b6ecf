"""Procedural indoor scenes scanned into fragments, written in GeoTransformer's 3DMatch layout.

A room is an axis-aligned box (floor, four walls, ceiling: six planes) furnished with oriented boxes and
vertical cylinders: tables and chairs (slabs on legs), shelves against the walls (boards in a frame),
boxes on the floor (some stacked), bins and columns, and panels on the walls. A fragment is what a
virtual depth camera sees from a few nearby viewpoints (a short pan, like the frames 3DMatch fuses into
one fragment): rays are cast analytically against every surface, the first hit kept, Gaussian noise
added along the ray, the views merged in the frame of the fragment's camera and voxel-downsampled at
2.5 cm (GeoTransformer's 3DMatch voxel size). The cameras of a room follow a pan around it, so
fragment pairs overlap by anything from nothing to most; the pairs kept overlap by
``min_overlap``-``max_overlap`` (10-70 % by default), the overlap computed as GeoTransformer's
``compute_overlap`` does (the fraction of the reference fragment's points with a transformed source
point within ``overlap_radius``).

:func:`write_synthetic_3dmatch` writes the set exactly as the real download is laid out
(:mod:`imatcher_core.data.threedmatch`), so :class:`~imatcher_core.data.threedmatch.ThreeDMatchPairs`
and upstream's ``ThreeDMatchPairDataset`` (and its ``eval.py``) read it: test rooms carry the names of
real 3DMatch test scenes, because upstream's evaluator only knows those.

Determinism: every random draw is a float64 draw of a :class:`numpy.random.Generator` seeded from
``(seed, split, room)``; array arithmetic is element-wise (``+ - * /``, ``sqrt``: correctly rounded, no
BLAS), sums are sequential, trigonometry is on scalars only; so the files have the same bytes on every
machine with the same numpy and torch.
"""

from __future__ import annotations

import math
import pickle
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.spatial import cKDTree

from .scene_io import voxel_downsample
from .threedmatch import write_gt_info, write_gt_log

__all__ = [
    "THREEDMATCH_TEST_SCENES",
    "THREEDMATCH_VOXEL_SIZE",
    "Room",
    "SceneBox",
    "SceneCamera",
    "SceneCylinder",
    "information_matrix",
    "overlap_ratio",
    "procedural_room",
    "ray_cast",
    "scan_fragment",
    "write_synthetic_3dmatch",
]

THREEDMATCH_VOXEL_SIZE = 0.025
"""GeoTransformer's 3DMatch voxel size (``backbone.init_voxel_size``), metres."""

THREEDMATCH_TEST_SCENES = {
    "7-scenes-redkitchen": 60,
    "sun3d-home_at-home_at_scan1_2013_jan_1": 60,
    "sun3d-home_md-home_md_scan9_2012_sep_30": 60,
    "sun3d-hotel_uc-scan3": 55,
    "sun3d-hotel_umd-maryland_hotel1": 57,
    "sun3d-hotel_umd-maryland_hotel3": 37,
    "sun3d-mit_76_studyroom-76-1studyroom2": 66,
    "sun3d-mit_lab_hj-lab_hj_tea_nov_2_2012_scan1_erika": 38,
}
"""The 3DMatch test scenes and their fragment counts (upstream's evaluator accepts only these names)."""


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


@dataclass
class Room:
    """A room: the inside of the box ``[0, size[0]] x [0, size[1]] x [0, size[2]]`` and its furniture.

    Attributes:
        size: width (x), depth (y) and height (z), metres.
        boxes: oriented boxes.
        cylinders: vertical cylinders.
    """

    size: tuple[float, float, float]
    boxes: list[SceneBox] = field(default_factory=list)
    cylinders: list[SceneCylinder] = field(default_factory=list)


@dataclass(frozen=True)
class SceneCamera:
    """A pinhole depth camera (x right, y down, z forward).

    Attributes:
        width: image width, pixels.
        height: image height, pixels.
        hfov_deg: horizontal field of view, degrees.
        min_depth: nearest valid depth, metres.
        max_depth: farthest valid depth, metres.
    """

    width: int = 64
    height: int = 48
    hfov_deg: float = 60.0
    min_depth: float = 0.3
    max_depth: float = 4.0

    def directions(self) -> np.ndarray:
        """Unit ray directions in the camera frame, :math:`(H W, 3)` float64 (row-major pixel order)."""
        f = 0.5 * self.width / math.tan(math.radians(self.hfov_deg) / 2)
        u = (np.arange(self.width, dtype=np.float64) + 0.5 - 0.5 * self.width) / f
        v = (np.arange(self.height, dtype=np.float64) + 0.5 - 0.5 * self.height) / f
        x = np.tile(u, self.height)
        y = np.repeat(v, self.width)
        norm = np.sqrt(x * x + y * y + 1.0)
        return np.stack([x / norm, y / norm, 1.0 / norm], axis=1)


# --- small exact helpers (no BLAS: the same bits everywhere) --------------------------------------------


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


# --- the room -------------------------------------------------------------------------------------------


def _furniture_boxes(kind: str, x: float, y: float, yaw: float, rng: np.random.Generator) -> list[SceneBox]:
    """The boxes of one piece of furniture whose footprint centre is ``(x, y)``."""
    c, s = math.cos(yaw), math.sin(yaw)

    def at(dx: float, dy: float, z: float, half: tuple[float, float, float]) -> SceneBox:
        return SceneBox((x + c * dx - s * dy, y + s * dx + c * dy, z), half, yaw)

    if kind == "table":
        hw, hd = float(rng.uniform(0.4, 0.8)), float(rng.uniform(0.3, 0.45))
        top = float(rng.uniform(0.70, 0.78))
        parts = [at(0, 0, top, (hw, hd, 0.02))]
        for sx in (-1, 1):
            for sy in (-1, 1):
                parts.append(at(sx * (hw - 0.05), sy * (hd - 0.05), (top - 0.02) / 2, (0.025, 0.025, (top - 0.02) / 2)))
        return parts
    if kind == "chair":
        seat = float(rng.uniform(0.42, 0.48))
        parts = [at(0, 0, seat, (0.22, 0.22, 0.02)), at(-0.2, 0, seat + 0.25, (0.02, 0.22, 0.23))]
        for sx in (-1, 1):
            for sy in (-1, 1):
                parts.append(at(sx * 0.19, sy * 0.19, (seat - 0.02) / 2, (0.02, 0.02, (seat - 0.02) / 2)))
        return parts
    if kind == "shelf":  # x: along the wall, y: depth, its back at dy = +depth / 2
        hw, hd, height = float(rng.uniform(0.4, 0.6)), 0.17, float(rng.uniform(1.2, 1.8))
        parts = [at(0, hd - 0.01, height / 2, (hw, 0.01, height / 2))]
        parts += [at(sx * (hw - 0.01), 0, height / 2, (0.01, hd, height / 2)) for sx in (-1, 1)]
        boards = int(rng.integers(3, 6))
        for k in range(boards):
            parts.append(at(0, 0, 0.02 + k * (height - 0.04) / (boards - 1), (hw, hd, 0.015)))
        for k in range(boards - 1):  # a few books / boxes on the boards
            if rng.uniform() < 0.7:
                bw, bh = float(rng.uniform(0.08, 0.3)), float(rng.uniform(0.1, 0.25))
                bh = min(bh, (height - 0.04) / (boards - 1) - 0.05)
                off = float(rng.uniform(-hw + bw + 0.02, hw - bw - 0.02))
                parts.append(at(off, 0.02, 0.035 + k * (height - 0.04) / (boards - 1) + bh / 2, (bw, 0.12, bh / 2)))
        return parts
    raise ValueError(f"unknown furniture kind {kind!r}")


def procedural_room(rng: np.random.Generator) -> Room:
    """A furnished room drawn from ``rng`` (float64 draws only).

    The middle of the room (1 m from every wall, 1.2-1.9 m high) is kept free of anything taller than
    a table, so cameras placed there are never inside an object.

    Args:
        rng: the generator.

    Returns:
        The room (3.5-6 m wide, 3-5 m deep, 2.5-3 m high).
    """
    width, depth, height = float(rng.uniform(3.5, 6.0)), float(rng.uniform(3.0, 5.0)), float(rng.uniform(2.5, 3.0))
    room = Room((width, depth, height))
    taken: list[tuple[float, float, float]] = []  # footprint circles (x, y, r)

    def free(x: float, y: float, r: float) -> bool:
        return all((x - a) ** 2 + (y - b) ** 2 > (r + q) ** 2 for a, b, q in taken)

    # shelves against the walls
    for _ in range(int(rng.integers(2, 5))):
        wall = int(rng.integers(0, 4))  # x = 0, x = width, y = 0, y = depth
        along = width if wall in (2, 3) else depth
        t = float(rng.uniform(0.7, along - 0.7))
        x, y = {0: (0.18, t), 1: (width - 0.18, t), 2: (t, 0.18), 3: (t, depth - 0.18)}[wall]
        yaw = {0: math.pi / 2, 1: -math.pi / 2, 2: math.pi, 3: 0.0}[wall]  # the back against the wall
        if free(x, y, 0.6):
            taken.append((x, y, 0.6))
            room.boxes += _furniture_boxes("shelf", x, y, yaw, rng)
    # tables with chairs, boxes, bins anywhere (all below the camera height)
    for kind, count, radius in (("table", int(rng.integers(1, 3)), 0.9), ("chair", int(rng.integers(2, 5)), 0.35)):
        for _ in range(count):
            for _try in range(20):
                x, y = float(rng.uniform(0.5, width - 0.5)), float(rng.uniform(0.5, depth - 0.5))
                if free(x, y, radius):
                    taken.append((x, y, radius))
                    room.boxes += _furniture_boxes(kind, x, y, float(rng.uniform(-math.pi, math.pi)), rng)
                    break
    for _ in range(int(rng.integers(3, 7))):
        for _try in range(20):
            hx, hy, hz = (float(v) for v in rng.uniform(0.1, 0.3, size=3))
            x, y = float(rng.uniform(0.4, width - 0.4)), float(rng.uniform(0.4, depth - 0.4))
            r = math.sqrt(hx * hx + hy * hy)
            if free(x, y, r):
                taken.append((x, y, r))
                yaw = float(rng.uniform(-math.pi, math.pi))
                room.boxes.append(SceneBox((x, y, hz), (hx, hy, hz), yaw))
                if rng.uniform() < 0.4:  # a smaller box on top
                    room.boxes.append(SceneBox((x, y, 2 * hz + 0.6 * hz), (0.7 * hx, 0.7 * hy, 0.6 * hz), yaw + 0.3))
                break
    for _ in range(int(rng.integers(1, 4))):
        for _try in range(20):
            r = float(rng.uniform(0.1, 0.25))
            x, y = float(rng.uniform(0.4, width - 0.4)), float(rng.uniform(0.4, depth - 0.4))
            if free(x, y, r):
                taken.append((x, y, r))
                room.cylinders.append(SceneCylinder(x, y, r, 0.0, float(rng.uniform(0.3, 0.9))))
                break
    # panels (pictures, boards, radiators) on the walls
    for _ in range(int(rng.integers(3, 7))):
        wall = int(rng.integers(0, 4))
        along = width if wall in (2, 3) else depth
        hw, hh, d = float(rng.uniform(0.15, 0.6)), float(rng.uniform(0.15, 0.5)), float(rng.uniform(0.02, 0.12))
        t, z = float(rng.uniform(hw + 0.1, along - hw - 0.1)), float(rng.uniform(0.3 + hh, height - hh - 0.2))
        if wall == 0:
            room.boxes.append(SceneBox((d, t, z), (d, hw, hh)))
        elif wall == 1:
            room.boxes.append(SceneBox((width - d, t, z), (d, hw, hh)))
        elif wall == 2:
            room.boxes.append(SceneBox((t, d, z), (hw, d, hh)))
        else:
            room.boxes.append(SceneBox((t, depth - d, z), (hw, d, hh)))
    return room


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
    for box in room.boxes:
        t = np.minimum(t, _hit_box(box, o, dirs))
    for cyl in room.cylinders:
        t = np.minimum(t, _hit_cylinder(cyl, o, dirs))
    return t


def scan_fragment(
    room: Room,
    pose: np.ndarray,
    rng: np.random.Generator,
    *,
    camera: SceneCamera | None = None,
    views: int = 3,
    view_step_deg: float = 12.0,
    noise_std: float = 0.003,
) -> np.ndarray:
    """The points a depth camera sees from ``views`` viewpoints panned about the fragment's camera.

    View ``v`` is the fragment camera turned about its own vertical axis by ``(v - (views - 1) / 2) *
    view_step_deg``; each view's depths get Gaussian noise (``noise_std``) along the ray and are kept
    within the camera's depth range.

    Args:
        room: the scene.
        pose: :math:`(4, 4)` camera-to-world pose of the fragment's camera.
        rng: generator of the noise.
        camera: the depth camera (default :class:`SceneCamera`).
        views: viewpoints merged into the fragment.
        view_step_deg: pan between viewpoints, degrees.
        noise_std: depth noise, metres.

    Returns:
        :math:`(N, 3)` float64 points in the fragment camera's frame (not downsampled).
    """
    cam = camera or SceneCamera()
    base = cam.directions()
    chunks = []
    for v in range(views):
        angle = math.radians((v - (views - 1) / 2) * view_step_deg)
        ca, sa = math.cos(angle), math.sin(angle)
        turn = np.array([[ca, 0.0, sa], [0.0, 1.0, 0.0], [-sa, 0.0, ca]])  # about the camera's y (down) axis
        dirs_frag = _rotate(turn, base)  # in the fragment camera's frame
        dirs_world = _rotate(pose, dirs_frag)
        t = ray_cast(room, pose[:3, 3], dirs_world)
        t = t + rng.standard_normal(len(t)) * noise_std
        depth = t * base[:, 2]  # z in the view's own camera frame
        keep = (depth >= cam.min_depth) & (depth <= cam.max_depth) & np.isfinite(t)
        chunks.append(dirs_frag[keep] * t[keep, None])
    return np.concatenate(chunks, axis=0)


# --- pair statistics (GeoTransformer's definitions) ----------------------------------------------------


def overlap_ratio(
    ref: np.ndarray, src: np.ndarray, transform: np.ndarray, radius: float, *, src_tree: cKDTree | None = None
) -> float:
    """GeoTransformer's ``compute_overlap``: the share of ``ref`` points with a transformed ``src`` point near.

    Computed in the source frame (distances are the same): ``ref`` is moved by the inverse transform and
    looked up in a tree of ``src`` (pass ``src_tree`` to reuse one).

    Args:
        ref: :math:`(N, 3)` reference points (``pcd0``).
        src: :math:`(M, 3)` source points (``pcd1``).
        transform: :math:`(4, 4)` src -> ref.
        radius: the positive radius (a neighbour closer than it counts), metres.
        src_tree: a :class:`scipy.spatial.cKDTree` of ``src``, if already built.

    Returns:
        The overlap in [0, 1].
    """
    tree = src_tree if src_tree is not None else cKDTree(np.asarray(src, dtype=np.float64))
    moved = _transform(_rigid_inverse(np.asarray(transform, dtype=np.float64)), np.asarray(ref, dtype=np.float64))
    dist, _ = tree.query(moved, k=1, distance_upper_bound=radius)
    return float(np.count_nonzero(dist < radius)) / len(ref)


def information_matrix(
    ref: np.ndarray,
    src: np.ndarray,
    transform: np.ndarray,
    radius: float,
    rng: np.random.Generator,
    max_points: int = 5000,
) -> np.ndarray:
    """The 3DMatch benchmark's 6x6 information matrix of a pair (``gt.info``; translation first).

    For the transformed source points nearest to a reference point within ``radius`` (at most
    ``max_points``, drawn from ``rng``), the sum of ``J^T J`` with ``J = [I, -[p]_x]`` (as upstream's
    ``calibrate_ground_truth``); sums are exact (:func:`math.fsum`).

    Args:
        ref: :math:`(N, 3)` reference points.
        src: :math:`(M, 3)` source points.
        transform: :math:`(4, 4)` src -> ref.
        radius: correspondence radius, metres.
        rng: generator of the subsample.
        max_points: cap on the correspondences.

    Returns:
        :math:`(6, 6)` float64 symmetric matrix (zeros when no correspondence).
    """
    moved = _transform(np.asarray(transform, dtype=np.float64), src)
    dist, idx = cKDTree(moved).query(ref, k=1)
    idx = idx[dist < radius]
    if len(idx) > max_points:
        idx = idx[np.sort(rng.permutation(len(idx))[:max_points])]
    p = moved[idx]
    n = len(p)
    out = np.zeros((6, 6))
    if n == 0:
        return out
    x, y, z = (p[:, k].tolist() for k in range(3))
    sx, sy, sz = math.fsum(x), math.fsum(y), math.fsum(z)
    out[:3, :3] = np.eye(3) * n
    # J^T J = [[n I, -[s]_x], [[s]_x, sum([p]_x^T [p]_x)]]; [p]_x^T [p]_x = |p|^2 I - p p^T
    skew = np.array([[0.0, -sz, sy], [sz, 0.0, -sx], [-sy, sx, 0.0]])
    out[:3, 3:] = -skew
    out[3:, :3] = skew
    sq = {(a, b): math.fsum(u * v for u, v in zip(pa, pb)) for a, pa in enumerate((x, y, z))
          for b, pb in enumerate((x, y, z)) if b >= a}  # fmt: skip
    norm2 = sq[(0, 0)] + sq[(1, 1)] + sq[(2, 2)]
    for a in range(3):
        for b in range(3):
            out[3 + a, 3 + b] = (norm2 if a == b else 0.0) - sq[(min(a, b), max(a, b))]
    return out


# --- the writer -----------------------------------------------------------------------------------------


@dataclass
class _Fragment:
    points: np.ndarray  # (N, 3) float32, fragment frame
    pose: np.ndarray  # (4, 4) camera-to-world


def _room_fragments(
    room: Room, num: int, rng: np.random.Generator, camera: SceneCamera, views: int, noise_std: float, voxel: float
) -> list[_Fragment]:
    """A pan around the room: each fragment turned 25-40 degrees from the last and moved a little."""
    width, depth, _ = room.size
    x, y = float(rng.uniform(1.0, width - 1.0)), float(rng.uniform(1.0, depth - 1.0))
    yaw = float(rng.uniform(-math.pi, math.pi))
    frags = []
    for k in range(num):
        if k:
            yaw += math.radians(float(rng.uniform(25.0, 40.0)))
            x = min(max(x + float(rng.uniform(-0.3, 0.3)), 1.0), width - 1.0)
            y = min(max(y + float(rng.uniform(-0.3, 0.3)), 1.0), depth - 1.0)
        z = float(rng.uniform(1.25, 1.75))
        pitch, roll = math.radians(float(rng.uniform(5.0, 30.0))), math.radians(float(rng.uniform(-5.0, 5.0)))
        pose = _camera_pose((x, y, z), yaw, pitch, roll)
        pts = scan_fragment(room, pose, rng, camera=camera, views=views, noise_std=noise_std)
        frags.append(_Fragment(voxel_downsample(pts, voxel).astype(np.float32), pose))
    return frags


def _relative(f0: _Fragment, f1: _Fragment) -> np.ndarray:
    """The transform of fragment 1's frame into fragment 0's: ``inv(pose0) @ pose1``."""
    return _matmul(_rigid_inverse(f0.pose), f1.pose)


def write_synthetic_3dmatch(
    out_dir: str | Path,
    *,
    num_train_rooms: int = 3,
    num_val_rooms: int = 1,
    num_test_rooms: int = 2,
    fragments_per_room: int = 8,
    seed: int = 0,
    voxel_size: float = THREEDMATCH_VOXEL_SIZE,
    noise_std: float = 0.003,
    views_per_fragment: int = 3,
    camera: SceneCamera | None = None,
    min_overlap: float = 0.1,
    max_overlap: float = 0.7,
    lo_match_threshold: float = 0.3,
    overlap_radius: float = 0.0375,
) -> dict[str, Any]:
    """Generate procedural rooms, scan them into fragments and write them in GeoTransformer's 3DMatch layout.

    Written::

        out_dir/metadata/{train,val,3DMatch,3DLoMatch}.pkl
        out_dir/metadata/benchmarks/{3DMatch,3DLoMatch}/<scene>/{gt.log,gt.info,gt_overlap.log}
        out_dir/data/train/<scene>/cloud_bin_<i>.pth   (training and validation rooms)
        out_dir/data/test/<scene>/cloud_bin_<i>.pth    (test rooms, named after real 3DMatch test scenes)

    Every pair ``i < j`` of a room whose overlap is within ``[min_overlap, max_overlap]`` is kept (metadata
    ``frag_id0 = i``, ``frag_id1 = j``, the transform of ``j`` into ``i``); test pairs with an overlap above
    ``lo_match_threshold`` go to 3DMatch, the others to 3DLoMatch (the benchmarks' split at 30 %). A test
    pair's ``gt.info`` is :func:`information_matrix` of its correspondences within one voxel, its
    ``gt.log`` the same transform as the metadata, and the header's fragment count the room's.
    Fragment clouds are :math:`(N, 3)` float32 numpy arrays saved with :func:`torch.save`, as in the
    real download (upstream's loader then needs ``TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD=1`` with torch >= 2.6;
    :class:`~imatcher_core.data.threedmatch.ThreeDMatchPairs` loads them weights-only).

    Args:
        out_dir: output folder (created; existing files are overwritten).
        num_train_rooms: rooms of ``train.pkl``.
        num_val_rooms: rooms of ``val.pkl``.
        num_test_rooms: rooms of the two benchmarks (at most 8, one per real test scene name).
        fragments_per_room: fragments scanned per room (at least 2).
        seed: seed of everything.
        voxel_size: voxel downsampling of each fragment, metres.
        noise_std: depth noise, metres.
        views_per_fragment: viewpoints merged into one fragment.
        camera: the depth camera (default :class:`SceneCamera`).
        min_overlap: smallest overlap of a kept pair.
        max_overlap: largest overlap of a kept pair.
        lo_match_threshold: test pairs at or below this overlap belong to 3DLoMatch.
        overlap_radius: radius of the overlap (Predator's 3DMatch value, 1.5 voxels).

    Returns:
        A summary: pairs per subset, fragments, points per fragment (min, max), and the parameters.

    Raises:
        ValueError: bad parameters, or a subset that ends up without pairs (use more fragments per room).
    """
    if not 1 <= num_test_rooms <= len(THREEDMATCH_TEST_SCENES):
        raise ValueError(f"num_test_rooms must be in [1, {len(THREEDMATCH_TEST_SCENES)}], got {num_test_rooms}")
    if num_train_rooms < 1 or num_val_rooms < 1:
        raise ValueError("num_train_rooms and num_val_rooms must be >= 1")
    if fragments_per_room < 2:
        raise ValueError(f"fragments_per_room must be >= 2, got {fragments_per_room}")
    if not 0 <= min_overlap < max_overlap <= 1:
        raise ValueError(f"need 0 <= min_overlap < max_overlap <= 1, got {min_overlap}, {max_overlap}")
    test_names = list(THREEDMATCH_TEST_SCENES)[:num_test_rooms]
    if fragments_per_room > min(THREEDMATCH_TEST_SCENES[n] for n in test_names):
        raise ValueError(f"fragments_per_room must be <= {min(THREEDMATCH_TEST_SCENES[n] for n in test_names)}")
    cam = camera or SceneCamera()
    out = Path(out_dir)
    rooms = (
        [("train", "train", f"synthetic-room-{k:02d}", k) for k in range(num_train_rooms)]
        + [("val", "train", f"synthetic-room-val-{k:02d}", k) for k in range(num_val_rooms)]
        + [("test", "test", name, k) for k, name in enumerate(test_names)]
    )
    split_code = {"train": 0, "val": 1, "test": 2}
    metadata: dict[str, list[dict[str, Any]]] = {"train": [], "val": [], "3DMatch": [], "3DLoMatch": []}
    bench: dict[str, dict[str, list[tuple[int, int, float, np.ndarray, np.ndarray]]]] = {"3DMatch": {}, "3DLoMatch": {}}
    sizes = []
    for split, folder, scene, k in rooms:
        rng = np.random.default_rng(np.random.SeedSequence([seed, split_code[split], k]))
        room = procedural_room(rng)
        frags = _room_fragments(room, fragments_per_room, rng, cam, views_per_fragment, noise_std, voxel_size)
        scene_dir = out / "data" / folder / scene
        scene_dir.mkdir(parents=True, exist_ok=True)
        for i, f in enumerate(frags):
            torch.save(f.points, scene_dir / f"cloud_bin_{i}.pth")
            sizes.append(len(f.points))
        clouds = [f.points.astype(np.float64) for f in frags]
        trees = [cKDTree(c) for c in clouds]
        for i in range(len(frags)):
            for j in range(i + 1, len(frags)):
                t = _relative(frags[i], frags[j])
                ov = overlap_ratio(clouds[i], clouds[j], t, overlap_radius, src_tree=trees[j])
                if not min_overlap <= ov <= max_overlap:
                    continue
                item = {
                    "overlap": np.float64(ov),
                    "pcd0": f"{folder}/{scene}/cloud_bin_{i}.pth",
                    "pcd1": f"{folder}/{scene}/cloud_bin_{j}.pth",
                    "rotation": t[:3, :3].copy(),
                    "translation": t[:3, 3].copy(),
                    "scene_name": scene,
                    "frag_id0": i,
                    "frag_id1": j,
                }
                if split != "test":
                    metadata[split].append(item)
                    continue
                name = "3DMatch" if ov > lo_match_threshold else "3DLoMatch"
                metadata[name].append(item)
                info = information_matrix(clouds[i], clouds[j], t, voxel_size, rng)
                bench[name].setdefault(scene, []).append((i, j, ov, t, info))
    for name, items in metadata.items():
        if not items:
            raise ValueError(f"no {name} pair with an overlap in [{min_overlap}, {max_overlap}]: use more fragments")
    (out / "metadata").mkdir(parents=True, exist_ok=True)
    for name, items in metadata.items():
        with open(out / "metadata" / f"{name}.pkl", "wb") as fh:
            pickle.dump(items, fh, protocol=4)
    for name, scenes in bench.items():
        for scene, pairs in scenes.items():
            folder = out / "metadata" / "benchmarks" / name / scene
            write_gt_log(folder / "gt.log", [(i, j, fragments_per_room, t) for i, j, _, t, _ in pairs])
            write_gt_info(folder / "gt.info", [(i, j, fragments_per_room, info) for i, j, _, _, info in pairs])
            (folder / "gt_overlap.log").write_text("".join(f"{i},{j},{ov:.4f}\n" for i, j, ov, _, _ in pairs))
    return {
        "pairs": {name: len(items) for name, items in metadata.items()},
        "fragments": len(sizes),
        "points_per_fragment": (min(sizes), max(sizes)),
        "params": {
            "num_train_rooms": num_train_rooms,
            "num_val_rooms": num_val_rooms,
            "num_test_rooms": num_test_rooms,
            "fragments_per_room": fragments_per_room,
            "seed": seed,
            "voxel_size": voxel_size,
            "noise_std": noise_std,
            "views_per_fragment": views_per_fragment,
            "min_overlap": min_overlap,
            "max_overlap": max_overlap,
            "lo_match_threshold": lo_match_threshold,
            "overlap_radius": overlap_radius,
        },
    }
