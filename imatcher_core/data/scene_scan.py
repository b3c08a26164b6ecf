"""A depth camera scanning a :class:`~.scene_geometry.Room` into fragments, and the pair statistics of 3DMatch.

A fragment is what a virtual RGB-D camera sees from a few nearby viewpoints (a short pan, like the frames
3DMatch fuses into one fragment): rays are cast analytically against every surface
(:func:`~.scene_geometry.ray_cast`), the first hit kept, Gaussian noise added along the ray (growing with
the square of the depth, as a structured-light sensor's), and the views merged in the frame of the
fragment's camera. :func:`overlap_ratio` and :func:`information_matrix` are GeoTransformer's and the 3DMatch
benchmark's definitions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .scene_geometry import Room, _rigid_inverse, _rotate, _transform, ray_cast

__all__ = ["SceneCamera", "information_matrix", "overlap_ratio", "scan_fragment"]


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



def scan_fragment(
    room: Room,
    pose: np.ndarray,
    rng: np.random.Generator,
    *,
    camera: SceneCamera | None = None,
    views: int = 3,
    view_step_deg: float = 12.0,
    view_tilt_deg: float = 0.0,
    noise_std: float = 0.0015,
) -> np.ndarray:
    """The points a depth camera sees from ``views`` viewpoints panned about the fragment's camera.

    View ``v`` is the fragment camera turned about its own vertical axis by ``(v - (views - 1) / 2) *
    view_step_deg`` and tilted about its horizontal axis by ``-view_tilt_deg`` (even ``v``) or
    ``+view_tilt_deg`` (odd ``v``: a zig-zag sweep); each view's ranges get Gaussian noise along the ray,
    of standard deviation ``noise_std * max(z, 0.5)**2`` at depth ``z`` (a structured-light sensor's
    quadratic growth), and are kept within the camera's depth range.

    Args:
        room: the scene.
        pose: :math:`(4, 4)` camera-to-world pose of the fragment's camera.
        rng: generator of the noise.
        camera: the depth camera (default :class:`SceneCamera`).
        views: viewpoints merged into the fragment.
        view_step_deg: pan between viewpoints, degrees.
        view_tilt_deg: tilt of the viewpoints' zig-zag, degrees.
        noise_std: depth noise at 1 m, metres.

    Returns:
        :math:`(N, 3)` float64 points in the fragment camera's frame (not downsampled).
    """
    cam = camera or SceneCamera()
    base = cam.directions()
    chunks = []
    for v in range(views):
        angle = math.radians((v - (views - 1) / 2) * view_step_deg)
        ca, sa = math.cos(angle), math.sin(angle)
        tilt = math.radians(view_tilt_deg if v % 2 else -view_tilt_deg)
        ct, st = math.cos(tilt), math.sin(tilt)
        turn = np.array([[ca, 0.0, sa], [0.0, 1.0, 0.0], [-sa, 0.0, ca]])  # about the camera's y (down) axis
        nod = np.array([[1.0, 0.0, 0.0], [0.0, ct, -st], [0.0, st, ct]])  # about its x (right) axis
        dirs_frag = _rotate(turn, _rotate(nod, base))  # in the fragment camera's frame
        dirs_world = _rotate(pose, dirs_frag)
        t = ray_cast(room, pose[:3, 3], dirs_world)
        z = np.maximum(t * base[:, 2], 0.5)  # z in the view's own camera frame
        t = t + rng.standard_normal(len(t)) * (noise_std * z * z)
        depth = t * base[:, 2]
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
