"""Built-in data in the real formats: synthetic TUD-L (BOP folder) and MVP-RG (h5) sets.

Both generators render the project's procedural meshes (or, for TUD-L, real models from a
given folder) with the z-buffer renderer of :mod:`.render`; nothing is downloaded.
"""

from __future__ import annotations

import json
import math
import shutil
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import torch
from PIL import Image
from scipy.spatial import cKDTree

from ..geometry import random_rotation, random_transform
from .meshes import PROCEDURAL_OBJECTS, Mesh, models_info_entry, procedural_mesh, sample_surface
from .ply import read_ply, write_ply
from .render import (
    TUDL_CAMERA,
    Camera,
    add_depth_noise,
    drop_pixels,
    random_occluders,
    render_depth,
    render_scene,
)
from .sampling import farthest_point_sampling

__all__ = ["visible_points", "write_synthetic_mvp", "write_synthetic_tudl"]


def _prepare_out_dir(out_dir: Path, protected: list[Path]) -> None:
    out = out_dir.resolve()
    for p in protected:
        p = p.resolve()
        if out == p or out in p.parents or p in out.parents:
            raise ValueError(f"refusing to write into {out_dir}: it overlaps the input folder {p}")
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(f"{out_dir} exists and is not empty; choose a new folder")
    out.mkdir(parents=True, exist_ok=True)


def _torch_gen(rng: np.random.Generator) -> torch.Generator:
    return torch.Generator().manual_seed(int(rng.integers(0, 2**62)))


def _bbox(mask: np.ndarray) -> list[int]:
    """BOP bbox ``[x, y, w, h]`` of a mask, ``[-1, -1, -1, -1]`` when empty."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return [-1, -1, -1, -1]
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)]


def _save_png(path: Path, arr: np.ndarray) -> None:
    Image.fromarray(arr).save(path, compress_level=1)


def _load_models(
    objects: list[int] | None, models_dir: Path | None
) -> tuple[dict[int, Mesh], dict[int, Path]]:
    """The meshes to render and, for real models, their source PLY files."""
    if models_dir is None:
        ids = sorted(PROCEDURAL_OBJECTS) if objects is None else [int(o) for o in objects]
        return {o: procedural_mesh(o) for o in ids}, {}
    models_dir = Path(models_dir)
    if objects is None:
        objects = sorted(int(p.stem[4:]) for p in models_dir.glob("obj_*.ply") if p.stem[4:].isdigit())
        if not objects:
            raise FileNotFoundError(f"no obj_XXXXXX.ply files in {models_dir}")
    files = {int(o): models_dir / f"obj_{int(o):06d}.ply" for o in objects}
    return {o: read_ply(p) for o, p in files.items()}, files


def write_synthetic_tudl(
    out_dir: str | Path,
    num_frames_per_object: int = 100,
    objects: list[int] | None = None,
    models_dir: str | Path | None = None,
    seed: int = 0,
    image_size: tuple[int, int] = (640, 480),
    *,
    split: str = "test",
    camera: Camera | None = None,
    depth_scale: float = 0.1,
    distance_range: tuple[float, float] = (550.0, 1900.0),
    noise: bool = True,
    dropout: float = 0.02,
    edge_dropout: float = 0.5,
    occluder_prob: float = 0.5,
    min_visib_fract: float = 0.3,
) -> Path:
    """Render a synthetic TUD-L-style dataset and write it as a BOP folder.

    One scene per object (scene id = object id), ``num_frames_per_object`` depth frames each:
    a random rotation, the object centre 550-1900 mm in front of the camera projecting into the
    central half of the image, optional box occluders, depth-dependent Gaussian noise and
    missing pixels (random and at depth edges). Written: ``models/`` (PLYs in mm +
    ``models_info.json``) and ``<split>/<scene>/{scene_camera.json, scene_gt.json,
    scene_gt_info.json, depth/, mask/, mask_visib/}``, readable by :class:`TUDLPairs`.

    Args:
        out_dir: a new (or empty) folder.
        num_frames_per_object: frames per object.
        objects: object ids (default: all procedural objects, or all ``obj_*.ply`` of ``models_dir``).
        models_dir: a folder of BOP model PLYs (e.g. the real TUD-L models) to render instead of
            the procedural meshes; it is only read, and its files are copied unchanged.
        seed: seed of everything random.
        image_size: ``(width, height)``; the TUD-L camera is rescaled to it.
        split: name of the split folder.
        camera: explicit intrinsics (overrides ``image_size``).
        depth_scale: mm per depth-PNG unit (BOP TUD-L uses 0.1).
        distance_range: range of the object-centre depth, mm.
        noise: add sensor noise and missing pixels.
        dropout: probability of a random missing pixel (see :func:`.render.drop_pixels`).
        edge_dropout: probability of a missing pixel at a depth edge.
        occluder_prob: probability that a frame gets one or two occluding boxes.
        min_visib_fract: occluders are redrawn (up to 5 times, then dropped) until at least
            this fraction of the object stays visible.

    Returns:
        ``out_dir`` as a :class:`~pathlib.Path`.
    """
    out = Path(out_dir)
    meshes, files = _load_models(objects, None if models_dir is None else Path(models_dir))
    _prepare_out_dir(out, [Path(models_dir)] if models_dir is not None else [])
    cam = _tudl_camera(camera, image_size)
    info = _write_models(out, meshes, files)
    sensor = _Sensor(distance_range, noise, dropout, edge_dropout, occluder_prob, min_visib_fract)
    for obj, mesh in meshes.items():
        _write_scene(out / split / f"{obj:06d}", obj, mesh, info[str(obj)]["diameter"] / 2, num_frames_per_object,
                     np.random.default_rng([seed, obj]), cam, depth_scale, sensor)  # fmt: skip
    return out


@dataclass(frozen=True)
class _Sensor:
    """How :func:`write_synthetic_tudl` places, occludes and degrades each frame (its arguments of that name)."""

    distance_range: tuple[float, float]  # object-centre depth, mm
    noise: bool  # sensor noise and missing pixels
    dropout: float  # random missing pixels
    edge_dropout: float  # missing pixels at depth edges
    occluder_prob: float  # chance of one or two occluding boxes
    min_visib_fract: float  # occluders are redrawn until this much of the object stays visible


def _tudl_camera(camera: Camera | None, image_size: tuple[int, int]) -> Camera:
    """``camera``, else the TUD-L camera (rescaled to ``image_size`` when that is not its own size)."""
    if camera is not None:
        return camera
    if tuple(image_size) == (TUDL_CAMERA.width, TUDL_CAMERA.height):
        return TUDL_CAMERA
    return TUDL_CAMERA.resized(*image_size)


def _write_models(out: Path, meshes: dict[int, Mesh], files: dict[int, Path]) -> dict[str, dict[str, float]]:
    """Write ``<out>/models/``: each object's PLY (a given file copied unchanged) and ``models_info.json``.

    Returns:
        ``models_info.json``'s content: object id (str) -> its entry (``diameter``, bounding box, ...).
    """
    (out / "models").mkdir()
    info: dict[str, dict[str, float]] = {}
    for obj, mesh in meshes.items():
        target = out / "models" / f"obj_{obj:06d}.ply"
        if obj in files:
            shutil.copyfile(files[obj], target)
        else:
            write_ply(
                target,
                mesh.vertices,
                mesh.faces,
                mesh.normals,
                comment=f"iMatcher procedural {PROCEDURAL_OBJECTS[obj]}",
            )
        info[str(obj)] = models_info_entry(mesh.vertices)
    (out / "models" / "models_info.json").write_text(json.dumps(info, indent=1))
    return info


def _write_scene(scene: Path, obj: int, mesh: Mesh, radius: float, num_frames: int, rng: np.random.Generator,
                 cam: Camera, depth_scale: float, sensor: _Sensor) -> None:  # fmt: skip
    """Render and write one object's scene folder: ``num_frames`` frames and the three BOP JSON files.

    The random rotations come first (from ``rng`` through a torch generator), then each frame draws
    its placement, occluders and noise from ``rng`` in frame order.
    """
    gen = _torch_gen(rng)
    for sub in ("depth", "mask", "mask_visib"):
        (scene / sub).mkdir(parents=True)
    lo, hi = mesh.vertices.min(axis=0), mesh.vertices.max(axis=0)
    box_centre = (lo + hi) / 2
    cams, gts, gt_infos = {}, {}, {}
    rots = random_rotation(num_frames, generator=gen, dtype=torch.float64).numpy()
    for i in range(num_frames):
        im_id = i + 1
        rot = rots[i]
        centre_cam, trans = _place(rng, rot, box_centre, cam, sensor.distance_range)
        depth, mask, visib = _render_frame(Mesh(mesh.vertices @ rot.T + trans, mesh.faces), cam, rng, centre_cam,
                                           radius, sensor)  # fmt: skip
        raw = _write_frame_images(scene, im_id, depth, mask, visib, depth_scale)
        cams[str(im_id)] = {"cam_K": cam.K.reshape(-1).tolist(), "depth_scale": depth_scale}
        gts[str(im_id)] = [{"cam_R_m2c": rot.reshape(-1).tolist(), "cam_t_m2c": trans.tolist(), "obj_id": obj}]
        gt_infos[str(im_id)] = [_gt_info(mask, visib, raw)]
    for name, data in (("scene_camera", cams), ("scene_gt", gts), ("scene_gt_info", gt_infos)):
        (scene / f"{name}.json").write_text(json.dumps(data, indent=1))


def _place(rng: np.random.Generator, rot: np.ndarray, box_centre: np.ndarray, cam: Camera,
           distance_range: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """A frame's placement: the object centre at a random depth, projecting into the image's central half.

    Returns:
        ``(centre in camera coordinates (3,), translation (3,) of the model -> camera transform)``.
    """
    z = rng.uniform(*distance_range)
    u = rng.uniform(0.25, 0.75) * cam.width
    v = rng.uniform(0.25, 0.75) * cam.height
    centre_cam = np.array([(u - cam.cx) * z / cam.fx, (v - cam.cy) * z / cam.fy, z])
    return centre_cam, centre_cam - rot @ box_centre


def _render_frame(obj_cam: Mesh, cam: Camera, rng: np.random.Generator, centre_cam: np.ndarray, radius: float,
                  sensor: _Sensor) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """Depth (H, W) mm, mask and visible mask (H, W) bool of the posed object, with occluders and sensor noise.

    Occluders (with probability ``occluder_prob``) are redrawn up to 5 times until at least
    ``min_visib_fract`` of the object stays visible, else dropped.
    """
    depth, mask, visib = render_scene(obj_cam, cam)
    if rng.random() < sensor.occluder_prob:
        for _ in range(5):
            occ = random_occluders(rng, centre_cam, radius, count=int(rng.integers(1, 3)))
            d2, _, v2 = render_scene(obj_cam, cam, occ)
            if v2.sum() >= sensor.min_visib_fract * max(mask.sum(), 1):
                depth, visib = d2, v2
                break
    if sensor.noise:
        depth = drop_pixels(
            add_depth_noise(depth, rng), rng, dropout=sensor.dropout, edge_dropout=sensor.edge_dropout
        )
    return depth, mask, visib


def _write_frame_images(scene: Path, im_id: int, depth: np.ndarray, mask: np.ndarray, visib: np.ndarray,
                        depth_scale: float) -> np.ndarray:  # fmt: skip
    """Write the frame's depth PNG (uint16, ``depth_scale`` mm per unit; 0 = missing) and its two masks.

    Returns:
        The depth PNG's values (H, W), before the clip to uint16.
    """
    raw = np.where(np.isfinite(depth), np.round(depth / depth_scale), 0)
    _save_png(scene / "depth" / f"{im_id:06d}.png", np.clip(raw, 0, 65535).astype(np.uint16))
    _save_png(scene / "mask" / f"{im_id:06d}_000000.png", (mask * 255).astype(np.uint8))
    _save_png(scene / "mask_visib" / f"{im_id:06d}_000000.png", (visib * 255).astype(np.uint8))
    return raw


def _gt_info(mask: np.ndarray, visib: np.ndarray, raw: np.ndarray) -> dict[str, object]:
    """The frame's ``scene_gt_info.json`` entry: bounding boxes, pixel counts, visible fraction."""
    n_all, n_vis = int(mask.sum()), int(visib.sum())
    return {
        "bbox_obj": _bbox(mask),
        "bbox_visib": _bbox(visib),
        "px_count_all": n_all,
        "px_count_valid": int((mask & (raw > 0)).sum()),
        "px_count_visib": n_vis,
        "visib_fract": float(n_vis / n_all) if n_all else 0.0,
    }


# --- MVP-RG ----------------------------------------------------------------------------------


def _look_at(eye: np.ndarray) -> np.ndarray:
    """Rotation (world -> camera rows) of a camera at ``eye`` looking at the origin."""
    z = -eye / np.linalg.norm(eye)
    up = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])


def visible_points(
    mesh: Mesh,
    points: np.ndarray,
    normals: np.ndarray,
    eye: np.ndarray,
    *,
    size: int = 192,
    tol: float = 0.02,
) -> np.ndarray:
    """Which surface points a camera at ``eye`` (looking at the origin) sees.

    A point is visible when it faces the camera and is no farther than ``tol`` behind the
    z-buffer depth of the mesh at its pixel.

    Args:
        mesh: the mesh (unit-sphere scale, centred on the origin).
        points: :math:`(N, 3)` samples of its surface.
        normals: :math:`(N, 3)` their normals.
        eye: :math:`(3,)` camera centre, outside the unit sphere.
        size: rendered image side in pixels.
        tol: depth tolerance.

    Returns:
        :math:`(N,)` bool.
    """
    rot = _look_at(eye)
    dist = float(np.linalg.norm(eye))
    f = 0.48 * size / math.tan(math.asin(min(1.0 / dist, 0.999)))
    cam = Camera(f, f, (size - 1) / 2, (size - 1) / 2, size, size)
    zbuf = render_depth((mesh.vertices - eye) @ rot.T, mesh.faces, cam)
    pc = (points - eye) @ rot.T
    u = np.clip(np.round(f * pc[:, 0] / pc[:, 2] + cam.cx).astype(int), 0, size - 1)
    v = np.clip(np.round(f * pc[:, 1] / pc[:, 2] + cam.cy).astype(int), 0, size - 1)
    facing = np.einsum("ij,ij->i", normals, eye - points) > 0
    return facing & (pc[:, 2] <= zbuf[v, u] + tol)


def _unit_meshes() -> list[Mesh]:
    out = []
    for obj in sorted(PROCEDURAL_OBJECTS):
        m = procedural_mesh(obj)
        v = m.vertices / np.linalg.norm(m.vertices, axis=1).max()
        out.append(Mesh(v, m.faces, m.normals))
    return out


def _fps_fixed(points: np.ndarray, num: int, rng: np.random.Generator) -> np.ndarray:
    """FPS to exactly ``num`` points (padding with random repeats when there are fewer)."""
    if len(points) >= num:
        return points[farthest_point_sampling(points, num, start=None, rng=rng)]
    extra = rng.integers(0, len(points), size=num - len(points))
    return np.concatenate([points, points[extra]])


def _random_view_pair(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Two viewpoints 2.5-3.5 units from the origin, 25-100 degrees apart."""
    a = rng.standard_normal(3)
    a /= np.linalg.norm(a)
    perp = np.cross(a, rng.standard_normal(3))
    perp /= np.linalg.norm(perp)
    ang = np.deg2rad(rng.uniform(25.0, 100.0))
    b = a * math.cos(ang) + perp * math.sin(ang)
    return a * rng.uniform(2.5, 3.5), b * rng.uniform(2.5, 3.5)


def _make_mvp_pair(
    meshes: list[Mesh], rng: np.random.Generator, num_points: int, dense: int, match_radius: float
):
    cat = int(rng.integers(len(meshes)))
    mesh = meshes[cat]
    # Each scan sees its own surface samples, so that src and tgt never share exact points.
    pts1, nrm1 = sample_surface(mesh, dense, rng)
    pts2, nrm2 = sample_surface(mesh, dense, rng)
    while True:
        eye1, eye2 = _random_view_pair(rng)
        vis1 = visible_points(mesh, pts1, nrm1, eye1)
        vis2 = visible_points(mesh, pts2, nrm2, eye2)
        if vis1.sum() >= 64 and vis2.sum() >= 64:
            break
    src = _fps_fixed(pts1[vis1], num_points, rng)
    tgt = _fps_fixed(pts2[vis2], num_points, rng)
    complete = _fps_fixed(np.concatenate([pts1, pts2]), num_points, rng)
    dist, nn = cKDTree(tgt).query(src)
    matched = np.nonzero(dist < match_radius)[0]
    overlap = len(matched) / num_points
    match_level = 0 if overlap >= 0.5 else (1 if overlap >= 0.25 else 2)
    match_id = np.stack([matched, nn[matched]], axis=1).astype(np.int32)
    return src, tgt, complete, cat, match_level, match_id


def write_synthetic_mvp(
    out_dir: str | Path,
    num_train: int = 64,
    num_test: int = 32,
    seed: int = 0,
    *,
    num_points: int = 2048,
    dense_points: int = 8192,
    max_trans: float = 0.5,
    match_radius: float = 0.05,
) -> Path:
    """Write MVP-RG-style ``MVP_Train_RG.h5`` and ``MVP_Test_RG.h5`` from two virtual scans per mesh.

    Each pair renders one procedural mesh (scaled into the unit sphere, as MVP is) from two
    viewpoints 25-100 degrees apart; the partial clouds are the densely sampled surface points
    that the z-buffer sees, farthest-point sampled to ``num_points``.

    Train keys: ``src``, ``tgt``, ``complete`` (N, P, 3) in the shared object frame (aligned),
    ``cat_label`` (N,), ``match_level`` (N,), ``match_id`` (group of (K, 2) int32 src/tgt index
    pairs closer than ``match_radius``, one dataset per pair named "0", "1", ...). Test keys:
    ``rotated_src``, ``rotated_tgt`` (N, P, 3), ``transforms`` (N, 4, 4) src->tgt, ``rot_level``
    (0: rotation <= 45 deg, 1: any), ``match_level``, ``pose_src``, ``pose_tgt`` (N, 4, 4),
    ``cat_label``; with ``transform = random_pose(max_angle, max_trans / 2)``,
    ``pose_src = random_pose(pi, max_trans)``, ``pose_tgt = transform @ pose_src``.
    ``match_level`` is this generator's overlap bucket (0: >= 50 % of src matched, 1: >= 25 %,
    2: less).

    Args:
        out_dir: a new (or empty) folder.
        num_train: number of training pairs.
        num_test: number of test pairs.
        seed: seed of everything random.
        num_points: points per cloud.
        dense_points: surface samples per mesh before visibility and FPS.
        max_trans: translation bound of the test poses.
        match_radius: distance (unit-sphere units) under which points count as matched.

    Returns:
        ``out_dir`` as a :class:`~pathlib.Path`.
    """
    out = Path(out_dir)
    _prepare_out_dir(out, [])
    meshes = _unit_meshes()
    for name, count, is_train in (("MVP_Train_RG.h5", num_train, True), ("MVP_Test_RG.h5", num_test, False)):
        rng = np.random.default_rng([seed, int(is_train)])
        gen = _torch_gen(rng)
        pairs = [_make_mvp_pair(meshes, rng, num_points, dense_points, match_radius) for _ in range(count)]
        src = np.stack([p[0] for p in pairs]).astype(np.float32).reshape(count, num_points, 3)
        tgt = np.stack([p[1] for p in pairs]).astype(np.float32).reshape(count, num_points, 3)
        cats = np.array([p[3] for p in pairs], dtype=np.int64)
        levels = np.array([p[4] for p in pairs], dtype=np.int64)
        with h5py.File(out / name, "w") as fh:
            if is_train:
                fh["src"], fh["tgt"] = src, tgt
                fh["complete"] = (
                    np.stack([p[2] for p in pairs]).astype(np.float32).reshape(count, num_points, 3)
                )
                fh["cat_label"], fh["match_level"] = cats, levels
                grp = fh.create_group("match_id")
                for i, p in enumerate(pairs):
                    grp[str(i)] = p[5]
            else:
                rot_level = np.arange(count) % 2
                trans = np.zeros((count, 4, 4))
                for i in range(count):
                    max_angle = math.pi / 4 if rot_level[i] == 0 else math.pi
                    trans[i] = random_transform(
                        1,
                        max_angle=max_angle,
                        max_translation=max_trans / 2,
                        dtype=torch.float64,
                        generator=gen,
                    )[0].numpy()
                pose_src = random_transform(
                    count, max_angle=math.pi, max_translation=max_trans, dtype=torch.float64, generator=gen
                ).numpy()
                pose_tgt = trans @ pose_src
                rotated_src = src @ pose_src[:, :3, :3].transpose(0, 2, 1) + pose_src[:, None, :3, 3]
                rotated_tgt = tgt @ pose_tgt[:, :3, :3].transpose(0, 2, 1) + pose_tgt[:, None, :3, 3]
                fh["rotated_src"] = rotated_src.astype(np.float32)
                fh["rotated_tgt"] = rotated_tgt.astype(np.float32)
                fh["transforms"] = trans.astype(np.float32)
                fh["pose_src"], fh["pose_tgt"] = pose_src.astype(np.float32), pose_tgt.astype(np.float32)
                fh["rot_level"], fh["match_level"], fh["cat_label"] = rot_level.astype(np.int64), levels, cats
    return out
