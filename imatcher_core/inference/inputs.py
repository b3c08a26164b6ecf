"""Bring a user's clouds to what a trained model was trained on: point counts, centring, normals, a scale check.

The plan (:func:`input_plan`) comes from the run's own configuration, through the runner's functions
(:func:`~imatcher_core.experiments.train.config.data_options_for`,
:func:`~imatcher_core.experiments.train.config.data_spec_for`):

* object-level data (TUD-L, MVP-RG kinds): each cloud is drawn down to the training pairs' point counts
  (``num_src`` / ``num_tgt``; MVP-RG: its cloud size), uniformly without replacement (a seeded generator), and
  a cloud with fewer points keeps all of them; when the training pairs had equal counts (DCP) both clouds get
  the smaller count. A TUD-L-kind source is centred on its mean (the training sources are); any cloud whose
  centroid lies farther from the origin than :data:`OFFSET_FACTOR` times the training data's typical radius is
  centred too (a note says so), and the other clouds keep their frame (the models are not translation invariant:
  training-like clouds get exactly what the evaluation gives them). The shifts are undone on the returned pose;
* scene-level data (3DMatch, KITTI kinds): at most ``scene_point_limit`` points (upstream's ``point_limit``),
  no centring: the model voxelises the clouds itself, at its training voxel size;
* normals when the training pairs carried them (RPMNet): the file's, else PCA over the 30 nearest neighbours,
  flipped away from the cloud's centroid (the rule of
  :class:`~imatcher_core.experiments.datasets.wrappers.WithNormals`);
* a note when a cloud's RMS radius is more than :data:`SCALE_TOLERANCE` times off the training data's typical
  one (:data:`TYPICAL_RADIUS`, per data kind).

Minimum points: the adapter's optional ``min_points(preset, model_overrides) -> int`` (DCP: DGCNN's 20
neighbours), at least the iMatcher's ``k + 1`` and 3.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
from torch import nn

from ..data.errors import format_error
from ..experiments.datasets.options import parse_data_spec
from ..experiments.datasets.scenes import SCENE_KINDS
from ..experiments.train.config import TrainConfig, data_options_for, data_spec_for

__all__ = ["OFFSET_FACTOR", "SCALE_TOLERANCE", "TYPICAL_RADIUS", "InputPlan", "Prepared", "data_kind", "input_plan",
           "prepare_pair"]

#: Typical RMS radius (about the centroid) of a training cloud per data kind, in the data's units: TUD-L's
#: normalised units (mm / 256; the synthetic set's clouds measure 0.25-0.45), MVP-RG's unit sphere (0.63-0.66), 3DMatch
#: fragments and KITTI scans in metres.
TYPICAL_RADIUS = {"tudl": 0.35, "mvp": 0.65, "3dmatch": 1.5, "kitti": 15.0}
#: An object-level cloud whose centroid lies farther than this many typical radii from the origin is centred (the
#: synthetic training clouds' centroids: TUD-L targets within 0.75 of it with ``max_rotation_deg`` re-posing them,
#: MVP-RG clouds within 0.6).
OFFSET_FACTOR = 3.0
#: A cloud whose RMS radius is more than this factor off :data:`TYPICAL_RADIUS` gets a note.
SCALE_TOLERANCE = 4.0
_NORMAL_K = 30


def data_kind(cfg: TrainConfig) -> str:
    """The evaluation kind (``"tudl"``, ``"mvp"``, ``"3dmatch"``, ``"kitti"``) of the data ``cfg`` trained on."""
    name, _ = parse_data_spec(data_spec_for(cfg))
    if name in SCENE_KINDS:
        return SCENE_KINDS[name]
    return "mvp" if name.endswith("mvp") else "tudl"


@dataclass(frozen=True)
class InputPlan:
    """How clouds are prepared for one model (see the module docstring)."""

    kind: str
    num_src: int | None  # None: every point
    num_tgt: int | None
    equal_counts: bool
    centre_src: bool  # always centre the source (TUD-L's training sources are centred)
    recentre_far: bool  # centre a cloud whose centroid is far from the origin (object-level data)
    normals: bool
    min_points: int
    typical_radius: float


@dataclass
class Prepared:
    """One cloud as the model gets it.

    Attributes:
        points: :math:`(n, 3)` float32, centred when the plan says so.
        index: :math:`(n,)` int64 rows of the original cloud.
        offset: :math:`(3,)` the centre subtracted (zeros when not centred).
        normals: :math:`(n, 3)` float32 or None.
        notes: what was done (printed by the command).
    """

    points: np.ndarray
    index: np.ndarray
    offset: np.ndarray
    normals: np.ndarray | None = None
    notes: list[str] = field(default_factory=list)


def _min_points(adapter: ModuleType, cfg: TrainConfig, net: nn.Module) -> int:
    from ..plugin.layer import matching_layers
    from ..plugin.trainer import hook

    need = 3
    for layer in matching_layers(net):
        config = getattr(getattr(layer, "imatcher", None), "config", None)
        if config is not None:
            need = max(need, int(config.k) + 1)
    adapter_min = hook(adapter, "min_points")
    if adapter_min is not None:
        need = max(need, int(adapter_min(cfg.preset, dict(cfg.model_overrides))))
    return need


def input_plan(adapter: ModuleType, cfg: TrainConfig, net: nn.Module) -> InputPlan:
    """The :class:`InputPlan` of the model ``net`` trained with ``cfg`` (its adapter ``adapter``)."""
    opts = data_options_for(cfg)
    kind = data_kind(cfg)
    if kind in ("3dmatch", "kitti"):
        limit = opts.scene_point_limit
        num_src = num_tgt = int(limit) if limit else None
        equal, centre, far = False, False, False
    elif kind == "mvp":
        num_src = num_tgt = int(opts.mvp_points or opts.synth_mvp_points)
        equal, centre, far = False, False, True
    else:
        num_src, num_tgt = int(opts.num_src), int(opts.num_tgt or opts.num_src)
        equal, centre, far = num_src == num_tgt, True, True
    return InputPlan(kind, num_src, num_tgt, equal, centre, far, bool(opts.normals), _min_points(adapter, cfg, net),
                     TYPICAL_RADIUS[kind])  # fmt: skip


def _normals(points: np.ndarray) -> np.ndarray:
    from ..data import estimate_normals

    nrm = estimate_normals(points.astype(np.float64), k=_NORMAL_K)
    away = np.einsum("ij,ij->i", nrm, points - points.mean(axis=0)) < 0
    nrm[away] *= -1
    return nrm


def _prepare(points: np.ndarray, normals: np.ndarray | None, count: int | None, plan: InputPlan, role: str,
             rng: np.random.Generator, centre: bool) -> Prepared:  # fmt: skip
    n = len(points)
    notes = []
    if count is not None and n > count:
        index = np.sort(rng.choice(n, size=count, replace=False))
        notes.append(f"{role}: {count} of its {n} points drawn at random (the training pairs' count)")
    else:
        index = np.arange(n)
    pts = points[index]
    radius = float(np.sqrt(((pts - pts.mean(axis=0)) ** 2).sum(axis=1).mean()))
    ratio = radius / plan.typical_radius
    if not 1.0 / SCALE_TOLERANCE <= ratio <= SCALE_TOLERANCE:
        notes.append(f"{role}: its RMS radius {radius:.3g} is {ratio:.3g}x the training data's "
                     f"(~{plan.typical_radius:g}, {plan.kind}); the model may fail at this scale: express the clouds "
                     "in the training units")
    centroid = pts.mean(axis=0)
    far = plan.recentre_far and float(np.linalg.norm(centroid)) > OFFSET_FACTOR * plan.typical_radius
    if far:
        notes.append(f"{role}: centred (its centroid is {np.linalg.norm(centroid):.3g} from the origin, the training "
                     f"clouds' within ~{OFFSET_FACTOR * plan.typical_radius:.3g}); the pose is given in your frames")
    offset = centroid if centre or far else np.zeros(3)
    nrm = None
    if plan.normals:
        if normals is not None:
            nrm = normals[index]
            notes.append(f"{role}: the file's normals used")
        else:
            nrm = _normals(pts)
            notes.append(f"{role}: normals estimated (PCA over {_NORMAL_K} nearest neighbours, oriented away from "
                         "the centroid); the model needs them")  # fmt: skip
        nrm = nrm.astype(np.float32)
    return Prepared((pts - offset).astype(np.float32), index.astype(np.int64), offset, nrm, notes)


def prepare_pair(plan: InputPlan, src: np.ndarray, tgt: np.ndarray, *, src_normals: np.ndarray | None = None,
                 tgt_normals: np.ndarray | None = None, seed: int = 0,
                 names: tuple[Any, Any] = ("source", "target")) -> tuple[Prepared, Prepared]:  # fmt: skip
    """Both clouds of a pair as the model gets them (see the module docstring).

    Args:
        plan: the model's :class:`InputPlan`.
        src: :math:`(M, 3)` source points.
        tgt: :math:`(N, 3)` target points.
        src_normals: :math:`(M, 3)` or None (estimated when the model needs normals).
        tgt_normals: :math:`(N, 3)` or None.
        seed: the sampling seed.
        names: how errors and notes name the clouds (file paths for the command).

    Raises:
        DatasetFormatError: a cloud with fewer points than the model needs; the message names it.
    """
    for pts, name in ((src, names[0]), (tgt, names[1])):
        if len(pts) < plan.min_points:
            raise format_error(Path(str(name)), f"{len(pts)} point(s); this model needs at least {plan.min_points}")
    rng = np.random.default_rng(seed)
    num_src, num_tgt = plan.num_src, plan.num_tgt
    if plan.equal_counts:
        num_src = num_tgt = min(num_src or len(src), len(src), len(tgt))
    a = _prepare(np.asarray(src, dtype=np.float64), src_normals, num_src, plan, str(names[0]), rng, plan.centre_src)
    b = _prepare(np.asarray(tgt, dtype=np.float64), tgt_normals, num_tgt, plan, str(names[1]), rng, False)
    return a, b
