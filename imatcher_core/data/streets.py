"""Procedural streets scanned by a rotating LiDAR, written in GeoTransformer's KITTI odometry layout.

A street (:func:`~.street_props.procedural_street`) is a long box furnished with buildings (some with
articulated facades), parked cars, posts, trees, bollards, benches and shelters.

A vehicle drives along the right-hand lane (swaying gently, small yaw, pitch and roll), one scan every
``frame_step`` metres. A scan is what a velodyne-like LiDAR (:class:`StreetLidar`: by default 32 beams over
-24.8 to +2 degrees of elevation, 360 azimuth steps, mounted 1.73 m above the ground) sees: every ray cast
analytically (:func:`~.scene_geometry.ray_cast`), Gaussian noise added along the ray, returns nearer than
``min_range`` or beyond ``max_range`` dropped, the points expressed in the sensor's frame (KITTI's velodyne
frame: x forward, y left, z up) and voxel-downsampled at 0.3 m (GeoTransformer's KITTI voxel size).

Pairs follow GeoTransformer's KITTI metadata: two scans of one sequence whose positions are at least
``min_pair_distance`` (10 m) apart, here also at most ``max_pair_distance`` (20 m) so that they overlap; the
transform maps the later scan (``pcd1``, the source) onto the earlier (``pcd0``, the reference):
``inv(pose0) @ pose1``. Sequence ids follow upstream's splits (:data:`~.kitti.KITTI_SPLITS`: train 00-05,
val 06-07, test 08-10), so :class:`~imatcher_core.data.KittiPairs` and upstream's ``KittiPairDataset`` read
the set as they read the real one.

Determinism: as in :mod:`.scenes`, every random draw is a float64 draw of a :class:`numpy.random.Generator`
seeded from ``(seed, sequence id)``, array arithmetic is element-wise (no BLAS), small matrix products are
Python float sums in a fixed order and trigonometry is on scalars only, so the files have the same bytes on
every machine with the same numpy.
"""

from __future__ import annotations

import math
import pickle
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .kitti import KITTI_SPLITS
from .scene_geometry import Room, _matmul, _rigid_inverse, _rotate, ray_cast
from .scene_io import voxel_downsample
from .street_props import STREET_HEIGHT, Street, procedural_street

__all__ = [
    "KITTI_VOXEL_SIZE",
    "STREET_HEIGHT",
    "Street",
    "StreetLidar",
    "drive",
    "lidar_pose",
    "pair_frames",
    "procedural_street",
    "scan_lidar",
    "write_synthetic_kitti",
]

KITTI_VOXEL_SIZE = 0.3
"""GeoTransformer's KITTI voxel size (``backbone.init_voxel_size``), metres."""

@dataclass(frozen=True)
class StreetLidar:
    """A rotating multi-beam LiDAR (velodyne-like; frame: x forward, y left, z up).

    Attributes:
        beams: laser beams, evenly spaced in elevation (>= 2).
        elevation_min_deg: the lowest beam's elevation, degrees.
        elevation_max_deg: the highest beam's elevation, degrees.
        azimuth_steps: firings per revolution (>= 1).
        height: mounting height above the ground, metres.
        min_range: nearest valid return, metres.
        max_range: farthest valid return, metres.
    """

    beams: int = 32
    elevation_min_deg: float = -24.8
    elevation_max_deg: float = 2.0
    azimuth_steps: int = 360
    height: float = 1.73
    min_range: float = 2.5
    max_range: float = 80.0

    def directions(self, azimuth_offset: float = 0.0) -> np.ndarray:
        """Unit ray directions in the sensor frame, :math:`(B A, 3)` float64 (beam-major).

        Args:
            azimuth_offset: azimuth of the first firing, radians.

        Returns:
            :math:`(B A, 3)` directions, ``B`` beams by ``A`` azimuth steps.
        """
        step = (self.elevation_max_deg - self.elevation_min_deg) / (self.beams - 1)
        elev = [math.radians(self.elevation_min_deg + b * step) for b in range(self.beams)]
        azim = [azimuth_offset + 2.0 * math.pi * k / self.azimuth_steps for k in range(self.azimuth_steps)]
        ce = np.repeat(np.array([math.cos(e) for e in elev]), self.azimuth_steps)
        se = np.repeat(np.array([math.sin(e) for e in elev]), self.azimuth_steps)
        ca = np.tile(np.array([math.cos(a) for a in azim]), self.beams)
        sa = np.tile(np.array([math.sin(a) for a in azim]), self.beams)
        return np.stack([ce * ca, ce * sa, se], axis=1)


# --- driving and scanning -------------------------------------------------------------------------------


def lidar_pose(x: float, y: float, z: float, yaw: float, pitch: float = 0.0, roll: float = 0.0) -> np.ndarray:
    """Sensor-to-world :math:`(4, 4)` of a LiDAR at ``(x, y, z)``: ``Rz(yaw) Ry(pitch) Rx(roll)`` (radians).

    Args:
        x: position x, metres.
        y: position y.
        z: position z (the sensor's height above the ground).
        yaw: heading about +z.
        pitch: rotation about the sensor's y axis.
        roll: rotation about the sensor's x axis.

    Returns:
        The pose (rotation products by :func:`~.scene_geometry._matmul`: the same bits everywhere).
    """
    cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
    cr, sr = math.cos(roll), math.sin(roll)
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    pose = np.eye(4)
    pose[:3, :3] = _matmul(_matmul(rz, ry), rx)
    pose[:3, 3] = (x, y, z)
    return pose


def drive(street: Street, steps: list[float], start: float, rng: np.random.Generator,
          height: float = 1.73) -> list[np.ndarray]:  # fmt: skip
    """The LiDAR poses of a drive along the street's right-hand lane (driving towards +x).

    The lane's centre is 1.2-2 m right of the road's centre line; the vehicle sways about it (0.2-0.8 m,
    a period of 60-150 m), heading along its path plus up to 0.5 degrees, pitch and roll within 0.5 degrees.

    Args:
        street: the street.
        steps: the distances along x between consecutive scans, metres (one fewer than the scans).
        start: x of the first scan.
        rng: the generator.
        height: the sensor's height above the ground.

    Returns:
        ``len(steps) + 1`` sensor-to-world :math:`(4, 4)` poses.
    """
    lane = street.centre - float(rng.uniform(1.2, 2.0))
    amp, period = float(rng.uniform(0.2, 0.8)), float(rng.uniform(60.0, 150.0))
    phase = float(rng.uniform(0.0, 2.0 * math.pi))
    poses = []
    x = start
    for k in range(len(steps) + 1):
        if k:
            x += steps[k - 1]
        arg = 2.0 * math.pi * x / period + phase
        slope = amp * 2.0 * math.pi / period * math.cos(arg)
        yaw = math.atan(slope) + math.radians(float(rng.uniform(-0.5, 0.5)))
        pitch, roll = (math.radians(float(v)) for v in rng.uniform(-0.5, 0.5, size=2))
        poses.append(lidar_pose(x, lane + amp * math.sin(arg), height, yaw, pitch, roll))
    return poses


def _within_reach(room: Room, origin: np.ndarray, reach: float) -> Room:
    """The room with only the solids whose footprint comes within ``reach`` of ``origin`` (in x, y).

    A solid beyond reach cannot give a return within it, nor hide one, so a scan keeps the same points.
    """
    ox, oy = float(origin[0]), float(origin[1])

    def near(x: float, y: float, r: float) -> bool:
        return math.sqrt((x - ox) ** 2 + (y - oy) ** 2) - r <= reach

    boxes = [b for b in room.boxes if near(b.centre[0], b.centre[1], math.sqrt(b.half[0] ** 2 + b.half[1] ** 2))]
    cyls = [c for c in room.cylinders if near(c.x, c.y, c.radius)]
    return Room(room.size, boxes, cyls)


def scan_lidar(
    room: Room, pose: np.ndarray, rng: np.random.Generator, *, lidar: StreetLidar | None = None,
    noise_std: float = 0.02,
) -> np.ndarray:  # fmt: skip
    """The points one revolution of the LiDAR at ``pose`` returns.

    The first firing's azimuth is drawn from ``rng`` within one azimuth step (scans do not sample the same
    directions); ranges get Gaussian noise (``noise_std``) along the ray; returns outside
    ``[min_range, max_range]`` and any on the ceiling are dropped.

    Args:
        room: the scene (the sensor inside it).
        pose: :math:`(4, 4)` sensor-to-world pose.
        rng: generator of the azimuth offset and the noise.
        lidar: the sensor (default :class:`StreetLidar`).
        noise_std: range noise, metres.

    Returns:
        :math:`(N, 3)` float64 points in the sensor frame (not downsampled).
    """
    lid = lidar or StreetLidar()
    dirs = lid.directions(float(rng.uniform(0.0, 2.0 * math.pi / lid.azimuth_steps)))
    dirs_world = _rotate(pose, dirs)
    origin = pose[:3, 3]
    t = ray_cast(_within_reach(room, origin, lid.max_range + 1.0), origin, dirs_world)
    on_ceiling = origin[2] + t * dirs_world[:, 2] >= room.size[2] - 1e-3
    t = t + rng.standard_normal(len(t)) * noise_std
    keep = np.isfinite(t) & (t >= lid.min_range) & (t <= lid.max_range) & ~on_ceiling
    return dirs[keep] * t[keep, None]


def pair_frames(positions: list[tuple[float, float, float]], min_distance: float,
                max_distance: float) -> list[tuple[int, int, float]]:  # fmt: skip
    """Every pair ``i < j`` of scans whose positions are ``min_distance``-``max_distance`` apart.

    Args:
        positions: the scans' positions, in order.
        min_distance: the smallest distance of a pair, metres (GeoTransformer's KITTI pairs: 10 m).
        max_distance: the largest distance of a pair.

    Returns:
        ``(i, j, distance)`` in lexicographic order of ``(i, j)``.
    """
    out = []
    for i, a in enumerate(positions):
        for j in range(i + 1, len(positions)):
            b = positions[j]
            dist = math.sqrt((b[0] - a[0]) ** 2 + (b[1] - a[1]) ** 2 + (b[2] - a[2]) ** 2)
            if min_distance <= dist <= max_distance:
                out.append((i, j, dist))
    return out


# --- the writer -----------------------------------------------------------------------------------------


def _check_params(counts: dict[str, int], frames_per_sequence: int, voxel_size: float,
                  frame_step: tuple[float, float], min_pair_distance: float, max_pair_distance: float,
                  noise_std: float, lidar: StreetLidar) -> None:  # fmt: skip
    """Raise a :class:`ValueError` naming the first bad argument of :func:`write_synthetic_kitti`."""
    for subset, num in counts.items():
        limit = len(KITTI_SPLITS[subset])
        if not 1 <= num <= limit:
            raise ValueError(f"num_{subset}_sequences must be in [1, {limit}] (upstream's {subset} sequences "
                             f"{KITTI_SPLITS[subset]}), got {num}")  # fmt: skip
    if frames_per_sequence < 2:
        raise ValueError(f"frames_per_sequence must be >= 2, got {frames_per_sequence}")
    if not (math.isfinite(voxel_size) and voxel_size > 0):
        raise ValueError(f"voxel_size must be a finite number > 0, got {voxel_size}")
    if len(frame_step) != 2 or not 0 < frame_step[0] <= frame_step[1]:
        raise ValueError(f"frame_step must be (low, high) with 0 < low <= high, got {frame_step}")
    if not 0 < min_pair_distance <= max_pair_distance:
        raise ValueError(f"need 0 < min_pair_distance <= max_pair_distance, got {min_pair_distance}, "
                         f"{max_pair_distance}")  # fmt: skip
    if not noise_std >= 0:
        raise ValueError(f"noise_std must be >= 0, got {noise_std}")
    if lidar.beams < 2 or lidar.azimuth_steps < 1:
        raise ValueError(f"lidar needs beams >= 2 and azimuth_steps >= 1, got {lidar.beams}, {lidar.azimuth_steps}")
    if not 0 <= lidar.min_range < lidar.max_range:
        raise ValueError(f"lidar needs 0 <= min_range < max_range, got {lidar.min_range}, {lidar.max_range}")


def _scan_sequence(seed: int, seq: int, frames: int, frame_step: tuple[float, float], lidar: StreetLidar,
                   noise_std: float, voxel: float) -> tuple[list[np.ndarray], list[np.ndarray]]:  # fmt: skip
    """The poses and downsampled :math:`(N, 3)` float32 scans of one sequence (a street of its own)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, seq]))
    steps = [float(s) for s in rng.uniform(frame_step[0], frame_step[1], size=frames - 1)]
    margin = lidar.max_range + 10.0  # the street's ends stay out of reach
    street = procedural_street(rng, math.fsum(steps) + 2.0 * margin)
    poses = drive(street, steps, margin, rng, lidar.height)
    scans = [voxel_downsample(scan_lidar(street.room, p, rng, lidar=lidar, noise_std=noise_std), voxel)
             for p in poses]  # fmt: skip
    return poses, [s.astype(np.float32) for s in scans]


def _write_scans(out: Path, seq: int, scans: list[np.ndarray]) -> list[int]:
    """``out/downsampled/<seq>/<frame>.npy`` of each scan; their point counts."""
    folder = out / "downsampled" / f"{seq:02d}"
    folder.mkdir(parents=True, exist_ok=True)
    for frame, scan in enumerate(scans):
        np.save(folder / f"{frame:06d}.npy", scan)
    return [len(scan) for scan in scans]


def write_synthetic_kitti(
    out_dir: str | Path,
    *,
    num_train_sequences: int = 3,
    num_val_sequences: int = 1,
    num_test_sequences: int = 2,
    frames_per_sequence: int = 8,
    seed: int = 0,
    voxel_size: float = KITTI_VOXEL_SIZE,
    noise_std: float = 0.02,
    lidar: StreetLidar | None = None,
    frame_step: tuple[float, float] = (1.5, 2.5),
    min_pair_distance: float = 10.0,
    max_pair_distance: float = 20.0,
) -> dict[str, Any]:
    """Generate procedural streets, drive a LiDAR along them and write the scans in GeoTransformer's KITTI layout.

    Written::

        out_dir/metadata/{train,val,test}.pkl
        out_dir/downsampled/<seq:02d>/<frame:06d>.npy

    Each sequence is a street of its own, scanned ``frames_per_sequence`` times ``frame_step`` metres apart
    (drawn uniformly). Every pair of scans of a sequence :func:`pair_frames` keeps is an item ``{"seq_id",
    "frame0", "frame1", "transform", "pcd0", "pcd1"}`` (Python ints, a :math:`(4, 4)` float64 ``transform``
    mapping ``frame1``'s points onto ``frame0``'s, paths relative to ``out_dir``), as upstream's metadata.
    Scans are :math:`(N, 3)` float32 ``.npy`` files saved with :func:`numpy.save`.

    Args:
        out_dir: output folder (created; existing files are overwritten).
        num_train_sequences: sequences of ``train.pkl`` (ids 00-05, at most 6).
        num_val_sequences: sequences of ``val.pkl`` (ids 06-07, at most 2).
        num_test_sequences: sequences of ``test.pkl`` (ids 08-10, at most 3).
        frames_per_sequence: scans per sequence (at least 2).
        seed: seed of everything.
        voxel_size: voxel downsampling of each scan, metres.
        noise_std: range noise, metres.
        lidar: the sensor (default :class:`StreetLidar`).
        frame_step: ``(low, high)`` distance between consecutive scans, metres.
        min_pair_distance: the smallest distance between the scans of a pair, metres.
        max_pair_distance: the largest distance between the scans of a pair, metres.

    Returns:
        A summary: pairs and sequence ids per subset, scans, points per scan (min, max), and the parameters.

    Raises:
        ValueError: bad parameters (the message names the argument), or a subset that ends up without pairs
            (use more frames per sequence).
    """
    params = {name: value for name, value in locals().items() if name != "out_dir"}
    lid = lidar or StreetLidar()
    params.update(lidar=dict(vars(lid)), frame_step=list(frame_step))
    counts = {"train": num_train_sequences, "val": num_val_sequences, "test": num_test_sequences}
    _check_params(counts, frames_per_sequence, voxel_size, frame_step, min_pair_distance, max_pair_distance,
                  noise_std, lid)  # fmt: skip
    out = Path(out_dir)
    metadata: dict[str, list[dict[str, Any]]] = {name: [] for name in counts}
    sequences = {name: list(KITTI_SPLITS[name][:num]) for name, num in counts.items()}
    sizes = []
    for subset, seqs in sequences.items():
        for seq in seqs:
            poses, scans = _scan_sequence(seed, seq, frames_per_sequence, frame_step, lid, noise_std, voxel_size)
            sizes += _write_scans(out, seq, scans)
            positions = [(float(p[0, 3]), float(p[1, 3]), float(p[2, 3])) for p in poses]
            for i, j, _ in pair_frames(positions, min_pair_distance, max_pair_distance):
                metadata[subset].append({"seq_id": seq, "frame0": i, "frame1": j,
                                         "transform": _matmul(_rigid_inverse(poses[i]), poses[j]),
                                         "pcd0": f"downsampled/{seq:02d}/{i:06d}.npy",
                                         "pcd1": f"downsampled/{seq:02d}/{j:06d}.npy"})  # fmt: skip
    for name, items in metadata.items():
        if not items:
            raise ValueError(f"no {name} pair {min_pair_distance}-{max_pair_distance} m apart: use more "
                             "frames_per_sequence")  # fmt: skip
    (out / "metadata").mkdir(parents=True, exist_ok=True)
    for name, items in metadata.items():
        with open(out / "metadata" / f"{name}.pkl", "wb") as fh:
            pickle.dump(items, fh, protocol=4)
    return {"pairs": {name: len(items) for name, items in metadata.items()}, "sequences": sequences,
            "scans": len(sizes), "points_per_scan": (min(sizes), max(sizes)), "params": params}  # fmt: skip
