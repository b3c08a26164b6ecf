"""Datasets and data generation: TUD-L (BOP), MVP-RG, 3DMatch and KITTI loaders, PLY I/O, sampling, rendering.

Public API:
    * :class:`TUDLPairs`, :class:`MVPRGPairs`, :class:`ThreeDMatchPairs`, :class:`KittiPairs`: torch datasets
      yielding ``{"src", "tgt", "transform", ...}`` dicts with ``apply_transform(transform, src) ~ tgt``.
    * :func:`write_synthetic_tudl`, :func:`write_synthetic_mvp`, :func:`write_synthetic_3dmatch` (procedural
      indoor scenes in GeoTransformer's 3DMatch layout), :func:`write_synthetic_kitti` (procedural streets
      scanned by a LiDAR, in its KITTI odometry layout): built-in data in the same formats.
    * :func:`read_gt_log`, :func:`read_gt_info`: the 3DMatch benchmark's ground truth.
    * :func:`read_ply`, :func:`write_ply`; :func:`farthest_point_sampling`, :func:`random_indices`;
      :func:`procedural_mesh`; :func:`render_depth`, :func:`render_scene` and sensor effects.
    * :class:`DatasetFormatError`: raised for any malformed input, naming the file and field.
"""

from .errors import DatasetFormatError
from .kitti import KittiPairs
from .meshes import (
    PROCEDURAL_OBJECTS,
    Mesh,
    box_mesh,
    mesh_diameter,
    models_info_entry,
    procedural_mesh,
    sample_surface,
)
from .mvp import MVPRGPairs
from .ply import read_ply, write_ply
from .render import (
    TUDL_CAMERA,
    Camera,
    add_depth_noise,
    backproject,
    depth_noise_std,
    drop_pixels,
    random_occluders,
    render_depth,
    render_scene,
)
from .sampling import farthest_point_sampling, random_indices
from .scenes import write_synthetic_3dmatch
from .streets import write_synthetic_kitti
from .synthetic import visible_points, write_synthetic_mvp, write_synthetic_tudl
from .threedmatch import ThreeDMatchPairs, read_gt_info, read_gt_log
from .tudl import TUDLPairs, estimate_normals, read_depth_png, read_json, read_mask_png

__all__ = [
    "PROCEDURAL_OBJECTS",
    "TUDL_CAMERA",
    "Camera",
    "DatasetFormatError",
    "KittiPairs",
    "MVPRGPairs",
    "Mesh",
    "TUDLPairs",
    "ThreeDMatchPairs",
    "add_depth_noise",
    "backproject",
    "box_mesh",
    "depth_noise_std",
    "drop_pixels",
    "estimate_normals",
    "farthest_point_sampling",
    "mesh_diameter",
    "models_info_entry",
    "procedural_mesh",
    "random_indices",
    "random_occluders",
    "read_depth_png",
    "read_gt_info",
    "read_gt_log",
    "read_json",
    "read_mask_png",
    "read_ply",
    "render_depth",
    "render_scene",
    "sample_surface",
    "visible_points",
    "write_ply",
    "write_synthetic_3dmatch",
    "write_synthetic_kitti",
    "write_synthetic_mvp",
    "write_synthetic_tudl",
]
