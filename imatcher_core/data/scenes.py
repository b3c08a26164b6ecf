"""Procedural cluttered rooms scanned into fragments, written in GeoTransformer's 3DMatch layout.

A room (:func:`~.scene_rooms.procedural_room`) is a box full of furniture-like props of varied size and
curvature. A fragment (:func:`~.scene_scan.scan_fragment`) is what a virtual RGB-D camera sees from a few
nearby viewpoints (a short pan, like the frames 3DMatch fuses into one fragment), with depth-dependent
noise, in the frame of the fragment's camera, voxel-downsampled at 2.5 cm (GeoTransformer's 3DMatch voxel
size). The cameras of a room follow a pan around it, so fragment pairs overlap by anything from nothing to
most; the pairs kept overlap by ``min_overlap``-``max_overlap`` (10-70 % by default), the overlap computed as
GeoTransformer's ``compute_overlap`` does (the fraction of the reference fragment's points with a
transformed source point within ``overlap_radius``); test pairs above 30 % form the 3DMatch benchmark, the
others (10-30 %) the low-overlap 3DLoMatch one.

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
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.spatial import cKDTree

from .scene_geometry import Room, SceneBox, SceneCylinder, SceneSphere, _camera_pose, _matmul, _rigid_inverse, ray_cast
from .scene_io import voxel_downsample
from .scene_rooms import procedural_room
from .scene_scan import SceneCamera, information_matrix, overlap_ratio, scan_fragment
from .threedmatch import write_gt_info, write_gt_log

__all__ = [
    "THREEDMATCH_TEST_SCENES",
    "THREEDMATCH_VOXEL_SIZE",
    "Room",
    "SceneBox",
    "SceneCamera",
    "SceneCylinder",
    "SceneSphere",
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


# --- the writer -----------------------------------------------------------------------------------------


@dataclass
class _Fragment:
    points: np.ndarray  # (N, 3) float32, fragment frame
    pose: np.ndarray  # (4, 4) camera-to-world


def _room_fragments(
    room: Room, num: int, rng: np.random.Generator, camera: SceneCamera, views: int, noise_std: float, voxel: float
) -> list[_Fragment]:
    """A pan around the room: each fragment turned 25-40 degrees from the last, moved a little, looking down.

    Each fragment looks 15-40 degrees down; its views are a zig-zag sweep (14 degrees of pan, 8 of tilt apart).
    """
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
        pitch, roll = math.radians(float(rng.uniform(15.0, 40.0))), math.radians(float(rng.uniform(-5.0, 5.0)))
        pose = _camera_pose((x, y, z), yaw, pitch, roll)
        pts = scan_fragment(room, pose, rng, camera=camera, views=views, view_step_deg=14.0, view_tilt_deg=8.0,
                            noise_std=noise_std)  # fmt: skip
        frags.append(_Fragment(voxel_downsample(pts, voxel).astype(np.float32), pose))
    return frags


def _relative(f0: _Fragment, f1: _Fragment) -> np.ndarray:
    """The transform of fragment 1's frame into fragment 0's: ``inv(pose0) @ pose1``."""
    return _matmul(_rigid_inverse(f0.pose), f1.pose)


_SPLIT_CODE = {"train": 0, "val": 1, "test": 2}


def _check_params(num_train_rooms: int, num_val_rooms: int, num_test_rooms: int, fragments_per_room: int,
                  min_overlap: float, max_overlap: float) -> list[str]:  # fmt: skip
    """The test rooms' names; a :class:`ValueError` naming the first bad argument of :func:`write_synthetic_3dmatch`."""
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
    return test_names


def _room_pairs(frags: list[_Fragment], prefix: str, scene: str, radius: float, min_overlap: float,
                max_overlap: float) -> list[tuple[int, int, float, np.ndarray, dict[str, Any]]]:  # fmt: skip
    """``(i, j, overlap, transform j -> i, metadata item)`` of every pair ``i < j`` within the overlap range."""
    clouds = [f.points.astype(np.float64) for f in frags]
    trees = [cKDTree(c) for c in clouds]
    out = []
    for i in range(len(frags)):
        for j in range(i + 1, len(frags)):
            t = _relative(frags[i], frags[j])
            ov = overlap_ratio(clouds[i], clouds[j], t, radius, src_tree=trees[j])
            if not min_overlap <= ov <= max_overlap:
                continue
            item = {"overlap": np.float64(ov), "pcd0": f"{prefix}/cloud_bin_{i}.pth",
                    "pcd1": f"{prefix}/cloud_bin_{j}.pth", "rotation": t[:3, :3].copy(),
                    "translation": t[:3, 3].copy(), "scene_name": scene, "frag_id0": i, "frag_id1": j}  # fmt: skip
            out.append((i, j, ov, t, item))
    return out


def _file_test_pairs(metadata: dict[str, list[dict[str, Any]]], bench: dict[str, dict[str, list[Any]]], scene: str,
                     frags: list[_Fragment], pairs: list[tuple[int, int, float, np.ndarray, dict[str, Any]]],
                     lo_match_threshold: float, voxel_size: float, rng: np.random.Generator) -> None:  # fmt: skip
    """Test pairs into 3DMatch (overlap above ``lo_match_threshold``) or 3DLoMatch, with their ``gt.info``."""
    for i, j, ov, t, item in pairs:
        name = "3DMatch" if ov > lo_match_threshold else "3DLoMatch"
        metadata[name].append(item)
        info = information_matrix(frags[i].points.astype(np.float64), frags[j].points.astype(np.float64), t,
                                  voxel_size, rng)  # fmt: skip
        bench[name].setdefault(scene, []).append((i, j, ov, t, info))


def _save_fragments(folder: Path, frags: list[_Fragment]) -> list[int]:
    """``folder/cloud_bin_<i>.pth`` of each fragment (:func:`torch.save` of the float32 array); their sizes."""
    folder.mkdir(parents=True, exist_ok=True)
    for i, f in enumerate(frags):
        torch.save(f.points, folder / f"cloud_bin_{i}.pth")
    return [len(f.points) for f in frags]


def _write_metadata(out: Path, metadata: dict[str, list[dict[str, Any]]],
                    bench: dict[str, dict[str, list[tuple[int, int, float, np.ndarray, np.ndarray]]]],
                    fragments: int, min_overlap: float, max_overlap: float) -> None:  # fmt: skip
    """``metadata/<subset>.pkl`` and the benchmarks' ``gt.log`` / ``gt.info`` / ``gt_overlap.log``."""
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
            write_gt_log(folder / "gt.log", [(i, j, fragments, t) for i, j, _, t, _ in pairs])
            write_gt_info(folder / "gt.info", [(i, j, fragments, info) for i, j, _, _, info in pairs])
            (folder / "gt_overlap.log").write_text("".join(f"{i},{j},{ov:.4f}\n" for i, j, ov, _, _ in pairs))


def write_synthetic_3dmatch(
    out_dir: str | Path,
    *,
    num_train_rooms: int = 3,
    num_val_rooms: int = 1,
    num_test_rooms: int = 2,
    fragments_per_room: int = 8,
    seed: int = 0,
    voxel_size: float = THREEDMATCH_VOXEL_SIZE,
    noise_std: float = 0.0015,
    views_per_fragment: int = 4,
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
        noise_std: depth noise at 1 m, metres (:func:`~.scene_scan.scan_fragment`).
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
    params = {name: value for name, value in locals().items() if name not in ("out_dir", "camera")}
    test_names = _check_params(num_train_rooms, num_val_rooms, num_test_rooms, fragments_per_room, min_overlap,
                               max_overlap)  # fmt: skip
    cam, out = camera or SceneCamera(), Path(out_dir)
    rooms = ([("train", "train", f"synthetic-room-{k:02d}", k) for k in range(num_train_rooms)]
             + [("val", "train", f"synthetic-room-val-{k:02d}", k) for k in range(num_val_rooms)]
             + [("test", "test", name, k) for k, name in enumerate(test_names)])  # fmt: skip
    metadata: dict[str, list[dict[str, Any]]] = {"train": [], "val": [], "3DMatch": [], "3DLoMatch": []}
    bench: dict[str, dict[str, list[Any]]] = {"3DMatch": {}, "3DLoMatch": {}}
    sizes: list[int] = []
    for split, folder, scene, k in rooms:
        rng = np.random.default_rng(np.random.SeedSequence([seed, _SPLIT_CODE[split], k]))
        frags = _room_fragments(procedural_room(rng), fragments_per_room, rng, cam, views_per_fragment, noise_std,
                                voxel_size)  # fmt: skip
        sizes += _save_fragments(out / "data" / folder / scene, frags)
        pairs = _room_pairs(frags, f"{folder}/{scene}", scene, overlap_radius, min_overlap, max_overlap)
        if split != "test":
            metadata[split] += [item for *_, item in pairs]
        else:
            _file_test_pairs(metadata, bench, scene, frags, pairs, lo_match_threshold, voxel_size, rng)
    _write_metadata(out, metadata, bench, fragments_per_room, min_overlap, max_overlap)
    return {"pairs": {name: len(items) for name, items in metadata.items()}, "fragments": len(sizes),
            "points_per_fragment": (min(sizes), max(sizes)), "params": params}  # fmt: skip
