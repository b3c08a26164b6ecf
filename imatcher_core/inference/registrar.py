"""A trained model applied to a user's clouds: :func:`load` a run folder, then :meth:`Registrar.register` pairs.

:func:`find_model` finds the ``model.pt`` of a folder: a ``train`` folder (``<run>/model.pt``), a
``compare`` folder (``<run>/train/<arm>/model.pt``) or a multi-seed compare folder
(``<run>/seed-<s>/train/<arm>/model.pt``), or a ``model.pt`` itself. The model is rebuilt from the
configuration saved in it (:func:`~imatcher_core.experiments.train.build.build_patched_model`, the runner's own),
its digest checked (:func:`~imatcher_core.experiments.io.checkpoint.load_checkpoint`).

Registration follows the evaluation's protocol (:mod:`imatcher_core.experiments.evaluate`): evaluation mode,
no gradients, no ground truth given to the model (``set_ground_truth(net, None)``), the pose from the
arm's estimator (the run's, or ``estimator=``); the clouds are prepared as :mod:`.inputs` says and the pose
is returned in the frames of the clouds passed in (source -> target).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..data.errors import format_error
from ..experiments.io.checkpoint import load_checkpoint
from ..experiments.train.config import TrainConfig, load_adapter
from .inputs import InputPlan, Prepared, data_kind, input_plan, prepare_pair
from .matches import kept_correspondences, nearest_indices

__all__ = ["ESTIMATORS", "Registrar", "Registration", "find_model", "load"]

#: ``estimator=`` values (as ``imatcher compare --estimator``).
ESTIMATORS = ("default", "mutual_top1", "native")


@dataclass
class Registration:
    """One registered pair.

    Attributes:
        transform: :math:`(4, 4)` float64, source -> target, in the frames of the clouds passed in.
        src_index: :math:`(C,)` int64 rows of the source passed in, one per kept correspondence.
        tgt_index: :math:`(C,)` int64 rows of the target passed in.
        scores: :math:`(C,)` float64, the model's score of each (higher is better).
        time_s: wall time of the model's forward and pose (data preparation excluded).
        notes: what was done to the clouds (sampling, normals, scale).
        src_used: :math:`(m,)` rows of the source the model was given (a subset when drawn down).
        tgt_used: :math:`(n,)` rows of the target the model was given.
    """

    transform: np.ndarray
    src_index: np.ndarray
    tgt_index: np.ndarray
    scores: np.ndarray
    time_s: float
    notes: list[str] = field(default_factory=list)
    src_used: np.ndarray | None = None
    tgt_used: np.ndarray | None = None


def _seed_folder(root: Path, seed: int | None) -> Path:
    seeds = sorted(int(p.name[5:]) for p in root.glob("seed-*") if p.name[5:].isdigit() and p.is_dir())
    if seed is None:
        if len(seeds) > 1:
            raise ValueError(f"{root}: a multi-seed compare folder (seeds {seeds}); choose one with --seed / seed=")
        seed = seeds[0]
    if seed not in seeds:
        raise ValueError(f"{root}: no seed-{seed}/ (its seeds: {seeds})")
    return root / f"seed-{seed}"


def find_model(run_dir: str | Path, arm: str | None = None, seed: int | None = None) -> Path:
    """The ``model.pt`` of a run folder (see the module docstring).

    Args:
        run_dir: a ``train`` or ``compare`` folder, or a ``model.pt``.
        arm: a compare folder's arm (``"imatcher"``, ``"sinkhorn"``, ``"imatcher-a"``...; None: ``"imatcher"``).
        seed: a multi-seed compare folder's seed (None: its only one).

    Raises:
        FileNotFoundError: no such folder, or a folder without a trained model (the message names it and
            what it lacks: an unfinished training, a missing arm).
        ValueError: an ambiguous multi-seed folder.
    """
    root = Path(run_dir)
    if root.is_file():
        return root
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no such run folder")
    if (root / "model.pt").is_file():
        return root / "model.pt"
    if not (root / "train").is_dir() and any(root.glob("seed-*")):
        root = _seed_folder(root, seed)
    if (root / "train").is_dir():
        arms = sorted(p.name for p in (root / "train").iterdir() if (p / "model.pt").is_file())
        path = root / "train" / (arm or "imatcher") / "model.pt"
        if not path.is_file():
            raise FileNotFoundError(f"{root}: no trained {arm or 'imatcher'} arm (train/{arm or 'imatcher'}/model.pt);"
                                    f" its trained arms: {arms or 'none'}")  # fmt: skip
        return path
    if (root / "checkpoints" / "last.pt").is_file():
        raise FileNotFoundError(f"{root}: its training has not finished (checkpoints/last.pt, no model.pt); resume it "
                                "with imatcher train --resume")  # fmt: skip
    raise FileNotFoundError(f"{root}: no trained model (neither model.pt of imatcher train nor train/<arm>/model.pt "
                            "of imatcher compare)")  # fmt: skip


def _restore(path: Path, device: torch.device, adapter: str | None, estimator: str) -> tuple[Any, Any, TrainConfig]:
    """``(net in eval mode on device, its adapter, its TrainConfig)`` of a ``model.pt``."""
    from ..experiments.train.build import build_patched_model

    ckpt = load_checkpoint(path, map_location="cpu")  # CheckpointError naming the file (digest, damage)
    saved = ckpt.get("config")
    if not isinstance(saved, dict) or "adapter" not in saved:
        raise format_error(path, "no training configuration (not written by imatcher train / compare)")
    cfg = TrainConfig.from_dict(saved)
    if adapter is not None and adapter != cfg.adapter:
        raise ValueError(f"{path}: a model of the {cfg.adapter!r} adapter, not of {adapter!r}")
    try:
        module = load_adapter(cfg.adapter)
    except ValueError as err:
        raise ValueError(f"{path}: a model of the adapter {cfg.adapter!r}, which cannot be loaded here "
                         f"({err})") from None
    if estimator != "default":
        if data_kind(cfg) in ("3dmatch", "kitti"):
            raise ValueError(f"{path}: --estimator {estimator}: a scene-level model ({data_kind(cfg)}) uses its own "
                             "pose (estimator 'default')")
        cfg = replace(cfg, estimator=estimator)
    try:
        net, _ = build_patched_model(cfg, module)
    except (ImportError, OSError, TypeError, ValueError) as err:
        raise ValueError(f"{path}: its {cfg.adapter} model cannot be built here ({' '.join(str(err).split())[:200]})")\
            from None  # fmt: skip
    try:
        net.load_state_dict(ckpt["model"])
    except (RuntimeError, ValueError) as err:
        first = str(err).strip().splitlines()[0][:200]
        raise ValueError(f"{path}: its weights do not fit the {cfg.adapter} model its configuration builds "
                         f"({first})") from None  # fmt: skip
    return net.to(device).eval(), module, cfg


def _as_array(x: Any, name: str) -> np.ndarray:
    arr = x.detach().cpu().double().numpy() if isinstance(x, Tensor) else np.asarray(x, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must be (N, 3) points, got shape {tuple(arr.shape)}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} has NaN or Inf coordinates")
    return arr


def _uncentre(T: np.ndarray, src_offset: np.ndarray, tgt_offset: np.ndarray) -> np.ndarray:
    """The pose between the clouds passed in from the pose between the centred ones."""
    out = T.copy()
    out[:3, 3] = T[:3, 3] + tgt_offset - T[:3, :3] @ src_offset
    return out


class Registrar:
    """A trained model ready to register pairs (made by :func:`load`).

    Attributes:
        adapter: the adapter module.
        net: the patched model (eval mode, on ``device``).
        config: the :class:`~imatcher_core.experiments.train.config.TrainConfig` it was trained with.
        plan: how clouds are prepared (:class:`~.inputs.InputPlan`).
        model_path: the ``model.pt`` loaded.
        device: where it runs.
    """

    def __init__(self, net: torch.nn.Module, adapter: Any, config: TrainConfig, model_path: Path,
                 device: torch.device, estimator: str = "default", seed: int = 0) -> None:  # fmt: skip
        self.net, self.adapter, self.config, self.model_path, self.device = net, adapter, config, model_path, device
        self.plan: InputPlan = input_plan(adapter, config, net)
        self.estimator, self.seed = estimator, int(seed)
        if self.plan.kind in ("3dmatch", "kitti") and estimator != "default":
            raise ValueError(f"estimator {estimator!r}: a scene-level model ({self.plan.kind}) uses its own pose "
                             "(estimator 'default')")  # fmt: skip

    @property
    def arm(self) -> str:
        """The matcher of the model (``"imatcher"``, ``"sinkhorn"``, ...)."""
        return self.config.matcher

    def _forward(self, pairs: list[tuple[Prepared, Prepared]]) -> tuple[list[np.ndarray], list, float]:
        """One forward over pairs of equal shapes: poses (centred frames), correspondences, seconds."""
        from ..experiments.train.batches import estimate_pose as _estimate
        from ..plugin.layer import evaluation_estimator

        batch: dict[str, Tensor] = {"src": torch.from_numpy(np.stack([a.points for a, _ in pairs])),
                                    "tgt": torch.from_numpy(np.stack([b.points for _, b in pairs]))}  # fmt: skip
        if self.plan.normals:
            batch["src_normals"] = torch.from_numpy(np.stack([a.normals for a, _ in pairs]))
            batch["tgt_normals"] = torch.from_numpy(np.stack([b.normals for _, b in pairs]))
        self.adapter.set_ground_truth(self.net, None)
        estimator = None if self.estimator == "default" else self.estimator
        with torch.no_grad(), evaluation_estimator(self.net, estimator):
            if self.device.type == "cuda":
                torch.cuda.synchronize(self.device)
            t0 = time.perf_counter()
            T = _estimate(self.adapter, self.net, batch, self.device)
            corr = kept_correspondences(self.adapter, self.net)
            if self.device.type == "cuda":
                torch.cuda.synchronize(self.device)
            dt = time.perf_counter() - t0
        poses = [t.double().cpu().numpy() for t in T]
        corr = [tuple(c.detach().double().cpu().numpy() for c in item) for item in corr]
        return poses, corr, dt

    def register_pairs(self, pairs: list[tuple[Any, Any]], normals: list[tuple[Any, Any]] | None = None,
                       names: list[tuple[Any, Any]] | None = None) -> list[Registration]:  # fmt: skip
        """Register pairs of clouds, batched where their prepared shapes agree.

        Args:
            pairs: ``(src (M, 3), tgt (N, 3))`` arrays or tensors.
            normals: per pair ``(src_normals, tgt_normals)`` (each None or :math:`(M, 3)`), or None.
            names: per pair how notes and errors name the clouds (file paths).

        Returns:
            One :class:`Registration` per pair, in order.
        """
        prepared, originals = [], []
        for i, (s, t) in enumerate(pairs):
            name = names[i] if names else (f"source {i}", f"target {i}")
            src, tgt = _as_array(s, str(name[0])), _as_array(t, str(name[1]))
            ns, nt = normals[i] if normals else (None, None)
            prepared.append(prepare_pair(self.plan, src, tgt, src_normals=ns, tgt_normals=nt, seed=self.seed,
                                         names=name))  # fmt: skip
            originals.append((src, tgt))
        groups: dict[tuple[int, int], list[int]] = {}
        for i, (a, b) in enumerate(prepared):
            groups.setdefault((len(a.points), len(b.points)), []).append(i)
        out: list[Registration | None] = [None] * len(pairs)
        for indices in groups.values():
            poses, corr, dt = self._forward([prepared[i] for i in indices])
            for j, i in enumerate(indices):
                out[i] = self._result(prepared[i], poses[j], corr[j], dt / len(indices))
        return out  # type: ignore[return-value]

    @staticmethod
    def _result(pair: tuple[Prepared, Prepared], pose: np.ndarray, corr: tuple, seconds: float) -> Registration:
        a, b = pair
        src_pts, tgt_pts, scores = corr
        src_idx = a.index[nearest_indices(a.points, src_pts)]
        tgt_idx = b.index[nearest_indices(b.points, tgt_pts)]
        order = np.argsort(-scores, kind="stable")
        return Registration(_uncentre(pose, a.offset, b.offset), src_idx[order], tgt_idx[order], scores[order],
                            seconds, a.notes + b.notes, a.index, b.index)  # fmt: skip

    def register(self, src: Any, tgt: Any, src_normals: Any = None,
                 tgt_normals: Any = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
        """Register one pair, or a batch.

        Args:
            src: :math:`(M, 3)` source points (array or tensor), or :math:`(B, M, 3)` for a batch.
            tgt: :math:`(N, 3)` target points, or :math:`(B, N, 3)`.
            src_normals: optional normals of the same shape as ``src`` (estimated when the model needs them).
            tgt_normals: optional normals of the same shape as ``tgt``.

        Returns:
            ``(transform (4, 4), correspondences (C, 2) int64 rows of (src, tgt), scores (C,))``, float64, the
            correspondences sorted by decreasing score; for a batch: ``transform (B, 4, 4)`` and lists of the
            others.
        """
        batched = np.ndim(src) == 3
        if batched != (np.ndim(tgt) == 3):
            raise ValueError(f"src and tgt must both be (N, 3) or both (B, N, 3), got {np.shape(src)} and "
                             f"{np.shape(tgt)}")  # fmt: skip
        pairs = list(zip(src, tgt)) if batched else [(src, tgt)]
        normals = None
        if src_normals is not None or tgt_normals is not None:
            ns = list(src_normals) if batched and src_normals is not None else [src_normals] * len(pairs)
            nt = list(tgt_normals) if batched and tgt_normals is not None else [tgt_normals] * len(pairs)
            normals = [(_opt(a), _opt(b)) for a, b in zip(ns, nt)]
        regs = self.register_pairs(pairs, normals)
        corr = [np.stack([r.src_index, r.tgt_index], axis=1) for r in regs]
        if not batched:
            return regs[0].transform, corr[0], regs[0].scores
        return np.stack([r.transform for r in regs]), corr, [r.scores for r in regs]  # type: ignore[return-value]


def _opt(x: Any) -> np.ndarray | None:
    if x is None:
        return None
    return x.detach().cpu().double().numpy() if isinstance(x, Tensor) else np.asarray(x, dtype=np.float64)


def load(run_dir: str | Path, arm: str | None = "imatcher", *, seed: int | None = None,
         device: str | torch.device = "cpu", estimator: str = "default", adapter: str | None = None,
         sampling_seed: int = 0) -> Registrar:  # fmt: skip
    """Load a trained model from a ``train`` or ``compare`` folder, ready to register clouds.

    Args:
        run_dir: the folder (or a ``model.pt``).
        arm: a compare folder's arm (``"imatcher"``, ``"sinkhorn"``, ``"imatcher-a"``...); ignored for a train folder.
        seed: a multi-seed compare folder's seed (None: its only seed).
        device: ``"cpu"``, ``"cuda"``, ``"auto"``, ...
        estimator: the pose, as ``imatcher compare --estimator``: ``"default"`` (the arm's), ``"mutual_top1"``
            or ``"native"``.
        adapter: when given, the adapter the model must be of (an error otherwise).
        sampling_seed: the seed of the random draw down to the training point counts.

    Returns:
        A :class:`Registrar`: ``register(src, tgt) -> (transform, correspondences, scores)``.

    Raises:
        FileNotFoundError: no such folder, or no trained model in it (the message names it).
        CheckpointError: a damaged ``model.pt`` (its digest does not match), naming the file.
        ValueError: a model of another adapter, one that cannot be built here or whose weights do not fit, a bad
            ``estimator``.
    """
    from ..experiments.train.distributed import resolve_device

    if estimator not in ESTIMATORS:
        raise ValueError(f"estimator must be one of {list(ESTIMATORS)}, got {estimator!r}")
    path = find_model(run_dir, arm, seed)
    dev = resolve_device(device)
    net, module, cfg = _restore(path, dev, adapter, estimator)
    return Registrar(net, module, cfg, path, dev, estimator=estimator, seed=sampling_seed)
