"""TUD-L (BOP format) registration pairs, following the DiffusionReg protocol.

A pair is built from one annotated object instance in one depth frame:

* source: the depth pixels inside the object's ``mask_visib`` back-projected to the camera
  frame (``z = d * depth_scale``, ``x = (u - cx) z / fx``, ``y = (v - cy) z / fy``), cropped to
  twice the object's ground-truth 3D bounding box, ``num_src`` points drawn with replacement and
  centred on their mean;
* target: ``num_tgt`` vertices of the object model;
* all lengths (mm) divided by ``scale`` (256);
* ``transform`` maps the source onto the target (camera frame to model frame), from the BOP pose
  ``p_cam = R p_model + t``.
"""

from __future__ import annotations

import json
import math
import operator
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from PIL import Image, UnidentifiedImageError
from scipy.spatial import cKDTree
from torch.utils.data import Dataset

from ..gt_rotation import RotationStats
from .errors import format_error
from .meshes import vertex_normals
from .ply import read_ply
from .render import backproject
from .sampling import random_indices
from .validate import check_intrinsics, check_points, check_rotations, json_number, json_number_rows, json_numbers

__all__ = ["MissingObjectWarning", "TUDLPairs", "estimate_normals", "read_depth_png", "read_json", "read_mask_png"]


class MissingObjectWarning(UserWarning):
    """Instances of objects that ``models_info.json`` does not list were left out (see :class:`TUDLPairs`)."""


def read_json(path: Path) -> Any:
    """Load a JSON file; a missing file or bad JSON raises :class:`DatasetFormatError`."""
    try:
        with open(path, encoding="utf-8") as fh:
            return json.load(fh)
    except FileNotFoundError:
        raise format_error(path, "file not found") from None
    except json.JSONDecodeError as exc:
        raise format_error(path, f"invalid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise format_error(path, f"cannot read JSON file ({exc})") from None


def _read_png(path: Path, what: str) -> np.ndarray:
    try:
        with Image.open(path) as img:
            arr = np.array(img)
    except FileNotFoundError:
        raise format_error(path, f"{what} PNG not found") from None
    except (UnidentifiedImageError, OSError, ValueError) as exc:
        raise format_error(path, f"not a readable {what} PNG ({exc})") from None
    if arr.ndim == 3:  # a colour-saved mask: use the first channel
        arr = arr[..., 0]
    if arr.ndim != 2:
        raise format_error(path, f"{what} image must be 2-D, got shape {arr.shape}")
    return arr


def read_depth_png(path: Path) -> np.ndarray:
    """A 16-bit depth PNG as an :math:`(H, W)` float64 array of raw values (multiply by depth_scale)."""
    return _read_png(path, "depth").astype(np.float64)


def read_mask_png(path: Path) -> np.ndarray:
    """A mask PNG as an :math:`(H, W)` bool array (non-zero = object)."""
    return _read_png(path, "mask") > 0


def estimate_normals(
    points: np.ndarray, *, k: int = 30, query: np.ndarray | None = None, viewpoint: np.ndarray | None = None
) -> np.ndarray:
    """PCA normals from the ``k`` nearest neighbours (scipy ``cKDTree``).

    Args:
        points: :math:`(N, 3)` the cloud that provides the neighbourhoods.
        k: neighbourhood size (clipped to N).
        query: :math:`(M, 3)` points whose normals are wanted (default: ``points``).
        viewpoint: :math:`(3,)` when given, normals are flipped to face it.

    Returns:
        :math:`(M, 3)` unit normals (the smallest-eigenvalue direction of each neighbourhood).
    """
    pts = np.asarray(points, dtype=np.float64)
    q = pts if query is None else np.asarray(query, dtype=np.float64)
    k = int(min(k, len(pts)))
    if k < 3:
        return np.tile(np.array([0.0, 0.0, -1.0]), (len(q), 1))
    _, nn = cKDTree(pts).query(q, k=k)
    nb = pts[nn]  # (M, k, 3)
    nb = nb - nb.mean(axis=1, keepdims=True)
    cov = np.einsum("mki,mkj->mij", nb, nb)
    _, vecs = np.linalg.eigh(cov)
    normals = vecs[:, :, 0]
    if viewpoint is not None:
        flip = np.einsum("ij,ij->i", normals, np.asarray(viewpoint, dtype=np.float64) - q) < 0
        normals[flip] *= -1
    return normals


@dataclass(frozen=True)
class _Entry:
    scene_id: int
    im_id: int
    gt_id: int
    obj_id: int
    cam_k: np.ndarray  # (3, 3)
    depth_scale: float
    rot: np.ndarray  # (3, 3) model -> camera
    trans: np.ndarray  # (3,) mm
    scene_dir: Path

    @property
    def depth_path(self) -> Path:
        return self.scene_dir / "depth" / f"{self.im_id:06d}.png"

    @property
    def mask_path(self) -> Path:
        return self.scene_dir / "mask_visib" / f"{self.im_id:06d}_{self.gt_id:06d}.png"


@dataclass
class _Pending:
    """An instance of a wanted object whose pose is validated per scene, vectorised."""

    im_id: int
    gt_id: int
    obj_id: int
    cam_k: np.ndarray
    depth_scale: float
    rot: Any  # raw JSON
    trans: Any
    keep: bool


@dataclass(frozen=True)
class _Model:
    points: np.ndarray  # (V, 3) mm
    normals: np.ndarray  # (V, 3)
    box_min: np.ndarray  # (3,) mm, model frame
    box_max: np.ndarray


def _get(mapping: Any, key: str, path: Path, where: str) -> Any:
    if not isinstance(mapping, dict) or key not in mapping:
        raise format_error(path, f"missing key '{key}'", where)
    return mapping[key]


def _obj_id(inst: Any, path: Path, im_id: int, gt_id: int) -> int:
    """The ``obj_id`` of one ``scene_gt.json`` instance: a non-negative JSON integer (O(1) fast path)."""
    if type(inst) is dict:
        obj = inst.get("obj_id")
        if type(obj) is int and obj >= 0:
            return obj
    where = f"image {im_id}, instance {gt_id}"
    if not isinstance(inst, dict):
        raise format_error(path, f"instance entry must be an object, got {inst!r:.60}", where)
    return json_number(_get(inst, "obj_id", path, where), path, f"{where}: obj_id", integer=True, minimum=0)


def _px_count(info: Any, path: Path, im_id: int, gt_id: int) -> int:
    """``px_count_visib`` of one ``scene_gt_info.json`` entry: a non-negative JSON integer."""
    if type(info) is dict:
        px = info.get("px_count_visib")
        if type(px) is int and px >= 0:
            return px
    where = f"image {im_id}, instance {gt_id}"
    if not isinstance(info, dict):
        raise format_error(path, f"instance info must be an object, got {info!r:.60}", f"{where}: px_count_visib")
    px = _get(info, "px_count_visib", path, where)
    return json_number(px, path, f"{where}: px_count_visib", integer=True, minimum=0)


def _camera(cam: Any, path: Path, im_id: int) -> tuple[np.ndarray, float]:
    """``cam_K`` (a pinhole matrix, fx, fy > 0) and ``depth_scale`` (> 0) of one image."""
    where = f"image {im_id}"
    k = json_numbers(_get(cam, "cam_K", path, where), 9, path, f"{where}: cam_K")
    k = check_intrinsics(k, path, f"{where}: cam_K")
    scale = json_number(_get(cam, "depth_scale", path, where), path, f"{where}: depth_scale", positive=True)
    return k, scale


def _positive_int(name: str, value: Any, minimum: int) -> int:
    try:
        if isinstance(value, bool):
            raise TypeError
        out = operator.index(value)
    except TypeError:
        raise ValueError(f"{name} must be an integer, got {value!r}") from None
    if out < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value!r}")
    return out


def _finite(name: str, value: Any, *, positive: bool) -> float:
    out = float(value)
    if not math.isfinite(out) or out < 0 or (positive and out == 0):
        raise ValueError(f"{name} must be a finite number {'> 0' if positive else '>= 0'}, got {value!r}")
    return out


class TUDLPairs(Dataset):
    r"""Source-scan / model pairs from a BOP-format TUD-L folder.

    Layout read: ``root/models/{models_info.json, obj_XXXXXX.ply}`` and
    ``root/<split>/<scene:06d>/{scene_camera.json, scene_gt.json, scene_gt_info.json,
    depth/<im:06d>.png, mask_visib/<im:06d>_<gt:06d>.png}``. The index is built once from the
    JSON files; PNGs are read per item. Nothing is ever written into ``root``.

    Validation: every field read is checked when the dataset is built (all JSON metadata is
    cheap), and a failure is a :class:`DatasetFormatError` naming the file, the key and the
    image / instance (or ``obj_id``): ``obj_id`` of every instance (a non-negative JSON integer;
    instances that are not objects are errors, never dropped), ``cam_R_m2c`` (9 finite numbers
    forming a rotation: det > 0 and ``max |R^T R - I|`` within 2e-2, the published rounding replaced by
    the nearest rotation with one warning per ``scene_gt.json``; see :mod:`imatcher_core.gt_rotation`),
    ``cam_t_m2c`` (3 finite numbers),
    ``cam_K`` (finite ``[fx, 0, cx, 0, fy, cy, 0, 0, 1]`` with fx, fy > 0), ``depth_scale`` (> 0),
    ``px_count_visib`` (a non-negative integer; read only when ``min_visible_px > 0``), the
    ``models_info.json`` box (``min_*`` finite, ``size_*`` > 0, all six or none) and the model PLY
    (at least one vertex, finite normals). Strings, bools, nulls and NaN are never taken for
    numbers. Pose checks are vectorised per scene. The PNGs are checked when an item is read.

    An object that ``scene_gt.json`` annotates but ``models_info.json`` does not list (so it has no
    model box to crop with) cannot give pairs. Without ``objects``, its instances are left out with
    one :class:`MissingObjectWarning` naming ``models_info.json``, the object ids and how many
    annotated instances were left out; the listed objects' pairs are complete and valid, and a
    folder without a way to choose objects (``--data tudl:PATH``) stays usable. A warning rather
    than an error for that reason; an ``objects`` list naming such an id is an error (no model).

    Sampling is deterministic: at test time (``train=False``) it depends on ``(seed, index)``
    only, in training on ``(seed, epoch, index)`` with the epoch set by :meth:`set_epoch`.

    Args:
        root: the dataset folder (holding ``models/`` and the split folders).
        split: split folder name, e.g. ``"test"``, ``"train_real"``.
        objects: object ids to keep (default: every object of ``models_info.json``).
        num_src: source points, drawn with replacement.
        num_tgt: target (model vertex) points, drawn without replacement when possible.
        scale: lengths (mm) are divided by this.
        normals: also return ``src_normals`` (kNN-PCA on the depth points, facing the camera)
            and ``tgt_normals`` (from the PLY, else from its faces).
        noise_std: std of Gaussian noise added to the source points, in output units.
        train: training mode (per-epoch sampling).
        seed: base seed.
        frames_per_object: keep at most this many instances per object, evenly spaced over the
            sorted (scene, image, instance) list; ``None`` keeps all.
        min_visible_px: skip instances whose ``px_count_visib`` (``scene_gt_info.json``, when
            present) is below this.
        crop_factor: the crop box is the model's bounding box scaled by this about its centre.
        normal_k: neighbourhood size for the source normals.

    Items are dicts: ``src`` :math:`(num\_src, 3)`, ``tgt`` :math:`(num\_tgt, 3)`,
    ``transform`` :math:`(4, 4)` (float32 tensors; ``apply_transform(transform, src)`` lies on the
    target surface), optional ``src_normals`` / ``tgt_normals``, and int ``obj_id``,
    ``scene_id``, ``im_id``, ``gt_id``.
    """

    def __init__(
        self,
        root: str | Path,
        split: str = "test",
        objects: list[int] | tuple[int, ...] | None = None,
        num_src: int = 512,
        num_tgt: int = 1024,
        scale: float = 256.0,
        normals: bool = False,
        noise_std: float = 0.0,
        train: bool = False,
        seed: int = 0,
        frames_per_object: int | None = None,
        *,
        min_visible_px: int = 30,
        crop_factor: float = 2.0,
        normal_k: int = 30,
    ) -> None:
        if num_src <= 0 or num_tgt <= 0:
            raise ValueError(f"num_src and num_tgt must be positive, got {num_src}, {num_tgt}")
        self.root = Path(root)
        self.split = split
        self.num_src, self.num_tgt = int(num_src), int(num_tgt)
        self.scale = _finite("scale", scale, positive=True)
        self.normals = bool(normals)
        self.noise_std = _finite("noise_std", noise_std, positive=False)
        self.train = bool(train)
        self.seed = int(seed)
        self.crop_factor = _finite("crop_factor", crop_factor, positive=True)
        self.normal_k = _positive_int("normal_k", normal_k, 3)
        min_visible_px = _positive_int("min_visible_px", min_visible_px, 0)
        if frames_per_object is not None:
            frames_per_object = _positive_int("frames_per_object", frames_per_object, 1)
        self.epoch = 0
        #: the GT rotations read and those projected to the nearest rotation (rounded annotations)
        self.rotation_stats = RotationStats()
        info_path = self.root / "models" / "models_info.json"
        models_info = read_json(info_path)
        if not isinstance(models_info, dict):
            raise format_error(info_path, "expected an object mapping obj_id to its info")
        listed_only = objects is None
        if objects is None:
            bad = next((k for k in models_info if not k.isdigit()), None)
            if bad is not None:
                raise format_error(info_path, "keys must be object ids (non-negative integers)", f"obj_id {bad!r}")
            objects = sorted(int(k) for k in models_info)
        self.objects = [_positive_int("objects", o, 0) for o in objects]
        #: instances per object id of the objects annotated but not listed in models_info.json (objects=None)
        self._unlisted: dict[int, int] | None = {} if listed_only else None
        self._listed_instances = 0
        self.entries = self._build_index(min_visible_px, frames_per_object)
        if self._unlisted:
            self._warn_unlisted(info_path)
        self.models = {o: self._load_model(o, models_info, info_path) for o in self.objects}

    def _warn_unlisted(self, info_path: Path) -> None:
        """One warning: the annotated objects that ``models_info.json`` lacks, and how many instances were left out."""
        assert self._unlisted
        ids = sorted(self._unlisted)
        left = sum(self._unlisted.values())
        total = left + self._listed_instances
        warnings.warn(
            f"{info_path}: no entry for object(s) {', '.join(map(str, ids))} that "
            f"{self.root / self.split}/*/scene_gt.json annotate(s): their {left} annotated instance(s) of {total} "
            f"were left out "
            f"({', '.join(f'object {o}: {n}' for o, n in sorted(self._unlisted.items()))}); the pairs use "
            f"object(s) {self.objects} only (restore the entries to use them all)",
            MissingObjectWarning,
            stacklevel=3,
        )

    # --- index --------------------------------------------------------------------------

    def _build_index(self, min_visible_px: int, frames_per_object: int | None) -> list[_Entry]:
        split_dir = self.root / self.split
        if not split_dir.is_dir():
            raise format_error(split_dir, f"split folder '{self.split}' not found")
        scenes = sorted(p for p in split_dir.iterdir() if p.is_dir() and p.name.isdigit())
        if not scenes:
            raise format_error(split_dir, "no scene folders (6-digit names)")
        wanted = set(self.objects)
        per_obj: dict[int, list[_Entry]] = {o: [] for o in self.objects}
        for scene in scenes:
            for entry in self._scene_entries(scene, wanted, min_visible_px):
                per_obj[entry.obj_id].append(entry)
        entries: list[_Entry] = []
        for obj in self.objects:
            lst = per_obj[obj]
            if frames_per_object is not None and len(lst) > frames_per_object:
                keep = np.unique(np.linspace(0, len(lst) - 1, frames_per_object).round().astype(int))
                lst = [lst[i] for i in keep]
            entries += lst
        if not entries:
            raise format_error(split_dir, f"no annotated instance of objects {self.objects}")
        return entries

    def _scene_entries(self, scene: Path, wanted: set[int], min_visible_px: int) -> list[_Entry]:
        """The instances of ``wanted`` objects in one scene folder, every field read validated."""
        cam_path, gt_path, info_path = (
            scene / n for n in ("scene_camera.json", "scene_gt.json", "scene_gt_info.json")
        )
        cams, gts = read_json(cam_path), read_json(gt_path)
        infos = read_json(info_path) if min_visible_px > 0 and info_path.exists() else None
        if not isinstance(gts, dict):
            raise format_error(gt_path, "expected an object keyed by image id")
        if not isinstance(cams, dict):
            raise format_error(cam_path, "expected an object keyed by image id")
        if infos is not None and not isinstance(infos, dict):
            raise format_error(info_path, "expected an object keyed by image id")
        pending: list[_Pending] = []
        for im_key in sorted(gts, key=lambda s: int(s) if s.isdigit() else -1):
            if not im_key.isdigit():
                raise format_error(gt_path, "image ids must be integers", f"'{im_key}'")
            im_id = int(im_key)
            insts = gts[im_key]
            if not isinstance(insts, list):
                raise format_error(gt_path, "expected a list of instances", f"image {im_id}")
            # every instance's obj_id is checked, also those of objects not selected
            ids = [_obj_id(g, gt_path, im_id, k) for k, g in enumerate(insts)]
            sel = [(gt_id, o) for gt_id, o in enumerate(ids) if o in wanted]
            self._listed_instances += len(sel)
            if self._unlisted is not None:
                for o in ids:
                    if o not in wanted:
                        self._unlisted[o] = self._unlisted.get(o, 0) + 1
            if not sel:
                continue
            cam_k, depth_scale = _camera(_get(cams, im_key, cam_path, f"image {im_id}"), cam_path, im_id)
            inf_list = None
            if infos is not None:
                inf_list = _get(infos, im_key, info_path, f"image {im_id}")
                if not isinstance(inf_list, list):
                    raise format_error(info_path, "expected a list of instance infos", f"image {im_id}")
            for gt_id, obj_id in sel:
                g = insts[gt_id]
                if "cam_R_m2c" not in g or "cam_t_m2c" not in g:
                    where = f"image {im_id}, instance {gt_id}"
                    _get(g, "cam_R_m2c", gt_path, where)
                    _get(g, "cam_t_m2c", gt_path, where)
                keep = True
                if inf_list is not None:
                    if gt_id >= len(inf_list):
                        raise format_error(info_path, "no entry for this instance", f"image {im_id}, instance {gt_id}")
                    keep = _px_count(inf_list[gt_id], info_path, im_id, gt_id) >= min_visible_px
                pending.append(
                    _Pending(im_id, gt_id, obj_id, cam_k, depth_scale, g["cam_R_m2c"], g["cam_t_m2c"], keep)
                )
        if not pending:
            return []

        def field(key: str) -> Any:
            return lambda i: f"image {pending[i].im_id}, instance {pending[i].gt_id}: {key}"

        rots = json_number_rows([p.rot for p in pending], 9, gt_path, field("cam_R_m2c")).reshape(-1, 3, 3)
        trans = json_number_rows([p.trans for p in pending], 3, gt_path, field("cam_t_m2c"))
        rots, repair = check_rotations(rots, gt_path, field("cam_R_m2c"))
        self.rotation_stats.add(repair)
        scene_id = int(scene.name)
        return [
            _Entry(scene_id, p.im_id, p.gt_id, p.obj_id, p.cam_k, p.depth_scale, rots[i], trans[i], scene)
            for i, p in enumerate(pending)
            if p.keep
        ]

    def _load_model(self, obj_id: int, models_info: dict, info_path: Path) -> _Model:
        info = _get(models_info, str(obj_id), info_path, f"obj_id {obj_id}")
        if not isinstance(info, dict):
            raise format_error(info_path, f"expected an object, got {info!r:.60}", f"obj_id {obj_id}")
        ply_path = self.root / "models" / f"obj_{obj_id:06d}.ply"
        mesh = read_ply(ply_path)
        pts = check_points(mesh.vertices, ply_path, f"obj_id {obj_id}: element vertex")
        if mesh.normals is not None:
            if not np.isfinite(mesh.normals).all():
                raise format_error(ply_path, "non-finite normals", f"obj_id {obj_id}: element vertex (nx, ny, nz)")
            nrm = mesh.normals / np.maximum(np.linalg.norm(mesh.normals, axis=1, keepdims=True), 1e-12)
        elif len(mesh.faces):
            nrm = vertex_normals(pts, mesh.faces)
        else:
            nrm = estimate_normals(pts, viewpoint=None)
        keys = [f"{p}_{a}" for p in ("min", "size") for a in "xyz"]
        present = [k for k in keys if k in info]
        if present:  # the 3D box from models_info.json: all six fields, sizes > 0
            where = f"obj_id {obj_id}"
            vals = [
                json_number(_get(info, k, info_path, where), info_path, f"{where}: {k}", positive=k[0] == "s")
                for k in keys
            ]
            lo = np.array(vals[:3], dtype=np.float64)
            hi = lo + np.array(vals[3:], dtype=np.float64)
        else:
            lo, hi = pts.min(axis=0), pts.max(axis=0)
        return _Model(pts, nrm, lo, hi)

    # --- items --------------------------------------------------------------------------

    def set_epoch(self, epoch: int) -> None:
        """Select the training sampling of ``epoch`` (no effect when ``train=False``)."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.entries)

    def _rng(self, index: int) -> np.random.Generator:
        key = [self.seed, self.epoch, index] if self.train else [self.seed, index]
        return np.random.default_rng(key)

    def source_points(self, index: int) -> np.ndarray:
        """All cropped observed points of item ``index`` in the camera frame, :math:`(N, 3)` mm."""
        e = self.entries[index]
        depth = read_depth_png(e.depth_path)
        mask = read_mask_png(e.mask_path)
        if depth.shape != mask.shape:
            raise format_error(e.mask_path, f"mask shape {mask.shape} differs from depth shape {depth.shape}")
        pts = backproject(depth * e.depth_scale, e.cam_k, mask)
        model = self.models[e.obj_id]
        local = (pts - e.trans) @ e.rot  # model frame: R^T (p - t)
        centre = (model.box_min + model.box_max) / 2
        half = (model.box_max - model.box_min) / 2 * self.crop_factor
        pts = pts[np.all(np.abs(local - centre) <= half, axis=1)]
        if len(pts) == 0:
            raise format_error(
                e.mask_path,
                "no valid depth pixel inside the mask and the crop box",
                f"scene {e.scene_id}, image {e.im_id}, instance {e.gt_id}",
            )
        return pts

    def __getitem__(self, index: int) -> dict[str, Any]:
        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} items")
        e = self.entries[index]
        rng = self._rng(index)
        obs = self.source_points(index)
        pick = rng.integers(0, len(obs), size=self.num_src)
        src_mm = obs[pick]
        centre = src_mm.mean(axis=0)
        src = (src_mm - centre) / self.scale
        if self.noise_std > 0:
            src = src + rng.standard_normal(src.shape) * self.noise_std
        model = self.models[e.obj_id]
        tpick = random_indices(len(model.points), self.num_tgt, rng)
        tgt = model.points[tpick] / self.scale
        transform = np.eye(4)
        transform[:3, :3] = e.rot.T
        transform[:3, 3] = e.rot.T @ (centre - e.trans) / self.scale
        item: dict[str, Any] = {
            "src": torch.from_numpy(src.astype(np.float32)),
            "tgt": torch.from_numpy(tgt.astype(np.float32)),
            "transform": torch.from_numpy(transform.astype(np.float32)),
            "obj_id": e.obj_id,
            "scene_id": e.scene_id,
            "im_id": e.im_id,
            "gt_id": e.gt_id,
        }
        if self.normals:
            sn = estimate_normals(obs, k=self.normal_k, query=src_mm, viewpoint=np.zeros(3))
            item["src_normals"] = torch.from_numpy(sn.astype(np.float32))
            item["tgt_normals"] = torch.from_numpy(model.normals[tpick].astype(np.float32))
        return item

    def __repr__(self) -> str:
        return (
            f"TUDLPairs(root={str(self.root)!r}, split={self.split!r}, objects={self.objects}, "
            f"items={len(self)}, train={self.train})"
        )
