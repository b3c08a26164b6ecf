"""The user's own GeoTransformer in ``imatcher train`` / ``imatcher compare``: one experiment of their checkout.

With ``--upstream-experiment NAME`` (and ``--upstream-src PATH``, default ``$IMATCHER_GEOTRANSFORMER_SRC``) the
runner trains and evaluates the real model instead of our mini model, through upstream's own code only:

* **Model**: ``experiments/<NAME>/model.py``'s ``create_model(cfg)`` with ``cfg = config.make_cfg()`` (a copy;
  ``--upstream-cfg key.path=value`` changes fields of it; derived fields such as ``backbone.init_radius``
  are not recomputed by upstream's config, set them too). The adapter's :func:`~.adapter.patch` patches it
  as it patches any GeoTransformer.
* **Batches**: upstream's stacked-mode collate, ``geotransformer.utils.data.registration_collate_fn_stack_mode``
  (its C++ grid subsampling and radius search), of an upstream-style item per pair (``ref_points`` = the
  dataset items' ``tgt``, ``src_points`` = ``src``, ones as features, ``transform`` source -> reference),
  with KPConv neighbour limits calibrated once on the training pairs by upstream's own
  ``calibrate_neighbors_stack_mode``, as its ``dataset.py`` does (:func:`calibrate_neighbor_limits`; kept in
  the run's configuration, so a reloaded model gets the same limits).
* **Loss**: the experiment's ``loss.py`` ``OverallLoss(cfg)`` (``L_oc + L_m``: the paper's loss for this
  setting), for both arms.

* **Augmentation** in training, as the experiment's config asks (``train.use_augmentation``; turn it off with
  ``--upstream-cfg train.use_augmentation=False``): :func:`augment_pair`, upstream's recipe written here (its
  dataset classes do it on items we do not use): a random rotation (upstream's ``random_sample_rotation``) of
  one of the two clouds, uniform noise of width ``train.augmentation_noise``, and, where the config has them
  (KITTI), a random scale in ``[augmentation_min_scale, augmentation_max_scale]`` and shifts in
  ``±augmentation_shift``; the GT transform follows. Drawn from numpy's global stream, which the runner seeds.

Without CUDA, upstream's hard-coded moves to the GPU (``Tensor.cuda``, ``Module.cuda``) stay on the CPU during
each forward (:func:`~.compat.upstream_compat`). The experiment's ``config.py`` creates its ``output/`` folders in the
checkout when imported, as it does under upstream's own scripts.
"""

from __future__ import annotations

import contextlib
import copy
import importlib
import os
import sys
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from imatcher_core.plugin import unwrap_parallel
from imatcher_core.plugin.kit import to_device
from imatcher_core.plugin.upstream import Checkout, find_checkout

from .compat import upstream_compat

__all__ = [
    "CHECKOUT",
    "DEFAULT_EXPERIMENTS",
    "SOURCE_ENV",
    "UpstreamExperiment",
    "augment_pair",
    "build_upstream_model",
    "calibrate_neighbor_limits",
    "experiment_config",
    "forward_pair",
    "load_experiment",
    "resolve_source",
    "upstream_loss",
    "upstream_state",
]

#: What the user's GeoTransformer checkout looks like (the kit's rule: ``--upstream-src``, the environment, the
#: installed ``geotransformer`` package).
CHECKOUT = Checkout(name="geotransformer", project="GeoTransformer", repository="qinzheng93/GeoTransformer",
                    markers=("geotransformer/__init__.py", "experiments/"), package="geotransformer")
#: The environment variable naming the user's GeoTransformer checkout.
SOURCE_ENV = CHECKOUT.env
#: The experiment of each preset in upstream's repository (``experiments/<name>``).
DEFAULT_EXPERIMENTS = {
    "3dmatch": "geotransformer.3dmatch.stage4.gse.k3.max.oacl.stage2.sinkhorn",
    "kitti": "geotransformer.kitti.stage5.gse.k3.max.oacl.stage2.sinkhorn",
}
#: The bare module names of an experiment folder (upstream imports them as ``from backbone import ...``).
_EXPERIMENT_MODULES = ("config", "backbone", "model", "loss", "dataset")
_STATE = "_imatcher_upstream"
_CACHE: dict[tuple[str, str, int], UpstreamExperiment] = {}


@dataclass(frozen=True)
class UpstreamExperiment:
    """What the runner uses of one experiment of a checkout.

    Attributes:
        root: the checkout (holds ``geotransformer/`` and ``experiments/``).
        name: the experiment folder's name.
        make_cfg: ``config.make_cfg`` (returns upstream's module-level config; copy it before changing it).
        create_model: ``model.create_model``.
        overall_loss: ``loss.OverallLoss`` (``OverallLoss(cfg)(output_dict, data_dict)["loss"]``).
        collate: ``geotransformer.utils.data.registration_collate_fn_stack_mode``.
        calibrate: ``geotransformer.utils.data.calibrate_neighbors_stack_mode``.
    """

    root: Path
    name: str
    make_cfg: Any
    create_model: Any
    overall_loss: Any
    collate: Any
    calibrate: Any


@dataclass
class _UpstreamRun:
    """What a model built by :func:`build_upstream_model` carries for the runner (not in its state dict)."""

    experiment: UpstreamExperiment
    cfg: Any
    neighbor_limits: list[int] | None
    loss: nn.Module


def resolve_source(src: str | os.PathLike[str] | None) -> Path:
    """The checkout: ``src``, else ``$IMATCHER_GEOTRANSFORMER_SRC``, else the folder of an importable package.

    The kit's rule and messages (:func:`imatcher_core.plugin.upstream.find_checkout`, :data:`CHECKOUT`).

    Raises:
        CheckoutNotFoundError: none of them (a ValueError). NotACheckoutError: not a GeoTransformer checkout (no
            ``geotransformer/`` package or no ``experiments/`` folder; a FileNotFoundError).
    """
    return find_checkout(CHECKOUT, src)


def _experiment_folder(root: Path, name: str) -> Path:
    folder = root / "experiments" / name
    if not (folder / "model.py").is_file():
        known = sorted(p.name for p in (root / "experiments").iterdir() if (p / "model.py").is_file())
        raise FileNotFoundError(f"upstream experiment {name!r}: no experiments/{name}/model.py in {root}; "
                                f"its experiments: {known}")  # fmt: skip
    return folder


def _import_package(root: Path) -> ModuleType:
    """``geotransformer`` from ``root`` (put first on ``sys.path``); refuses one imported from elsewhere."""
    loaded = sys.modules.get("geotransformer")
    if loaded is None:
        if str(root) not in sys.path:
            sys.path.insert(0, str(root))
        loaded = importlib.import_module("geotransformer")
    origin = Path(getattr(loaded, "__file__", "") or "").resolve()
    if root not in origin.parents:
        raise ImportError(f"a geotransformer package is already imported from {origin.parent}, not from the "
                          f"checkout {root}: use one checkout per process")  # fmt: skip
    return loaded


def load_experiment(src: str | os.PathLike[str] | None, name: str) -> UpstreamExperiment:
    """Import one experiment of a checkout (cached per checkout, experiment and imported package).

    The experiment's bare-named modules (``config``, ``backbone``, ``model``, ``loss``) are imported with its
    folder first on ``sys.path`` and then moved out of the way (``sys.modules`` keeps them under
    ``imatcher_upstream.<name>.<module>``), so two experiments (3DMatch and KITTI) load in one process.

    Raises:
        ValueError / FileNotFoundError: see :func:`resolve_source`; a missing experiment lists the checkout's.
        ImportError: the checkout does not import (e.g. its ``geotransformer.ext`` is not built: see the
            adapter README for the CPU build).
    """
    root = resolve_source(src)
    folder = _experiment_folder(root, name)
    package = _import_package(root)
    key = (str(root), name, id(package))
    if key in _CACHE:
        return _CACHE[key]
    saved = {n: sys.modules.pop(n) for n in _EXPERIMENT_MODULES if n in sys.modules}
    sys.path.insert(0, str(folder))
    try:
        config = importlib.import_module("config")
        model = importlib.import_module("model")
        loss = importlib.import_module("loss")
        data = importlib.import_module("geotransformer.utils.data")
    finally:
        sys.path.remove(str(folder))
        for n in _EXPERIMENT_MODULES:
            module = sys.modules.pop(n, None)
            if module is not None:
                sys.modules[f"imatcher_upstream.{name}.{n}"] = module
        sys.modules.update(saved)
    for module, attr in ((config, "make_cfg"), (model, "create_model"), (loss, "OverallLoss"),
                         (data, "registration_collate_fn_stack_mode"), (data, "calibrate_neighbors_stack_mode")):
        if not hasattr(module, attr):
            raise ImportError(f"upstream experiment {name!r}: {module.__name__} has no {attr} (not a "
                              f"GeoTransformer experiment of the layout this adapter targets)")  # fmt: skip
    exp = UpstreamExperiment(root=root, name=name, make_cfg=config.make_cfg, create_model=model.create_model,
                             overall_loss=loss.OverallLoss, collate=data.registration_collate_fn_stack_mode,
                             calibrate=data.calibrate_neighbors_stack_mode)  # fmt: skip
    _CACHE[key] = exp
    return exp


def _set_field(cfg: Any, dotted: str, value: Any) -> None:
    """``cfg.a.b = value`` for ``dotted = "a.b"``; the field must exist (a typo is an error, not a new field)."""
    node = cfg
    parts = dotted.split(".")
    for i, part in enumerate(parts):
        has = part in node if isinstance(node, Mapping) else hasattr(node, part)
        if not has:
            raise KeyError(f"--upstream-cfg {dotted}: the experiment's config has no {'.'.join(parts[:i + 1])}")
        if i == len(parts) - 1:
            if isinstance(node, Mapping):
                node[part] = value  # type: ignore[index]
            setattr(node, part, value)  # EasyDict keeps both views; a namespace has only this one
        else:
            node = node[part] if isinstance(node, Mapping) else getattr(node, part)


def experiment_config(experiment: UpstreamExperiment, cfg_overrides: Mapping[str, Any] | None = None) -> Any:
    """A copy of the experiment's config with ``cfg_overrides`` (``{"backbone.init_dim": 32, ...}``) applied."""
    cfg = copy.deepcopy(experiment.make_cfg())
    for dotted, value in (cfg_overrides or {}).items():
        _set_field(cfg, dotted, value)
    return cfg


def build_upstream_model(src: str | os.PathLike[str] | None, experiment: str,
                         cfg_overrides: Mapping[str, Any] | None = None,
                         neighbor_limits: Sequence[int] | None = None) -> nn.Module:  # fmt: skip
    """The experiment's real model, in training mode, unpatched, carrying what the runner needs.

    Args:
        src: the checkout (None: ``$IMATCHER_GEOTRANSFORMER_SRC``).
        experiment: the experiment folder's name (e.g. :data:`DEFAULT_EXPERIMENTS` ``["3dmatch"]``).
        cfg_overrides: fields of the experiment's config to change (dotted paths).
        neighbor_limits: the KPConv neighbour limits per stage (:func:`calibrate_neighbor_limits`); ``None``
            until calibrated (a forward then raises).

    Returns:
        ``create_model(cfg)``, with the experiment, its config, the limits and ``OverallLoss(cfg)`` attached
        (:func:`upstream_state`), not registered as modules: the state dict is upstream's.
    """
    exp = load_experiment(src, experiment)
    cfg = experiment_config(exp, cfg_overrides)
    limits = None if neighbor_limits is None else [int(n) for n in neighbor_limits]
    if limits is not None and len(limits) != int(cfg.backbone.num_stages):
        raise ValueError(f"neighbor_limits has {len(limits)} values; the experiment has "
                         f"{cfg.backbone.num_stages} backbone stages")  # fmt: skip
    net = exp.create_model(cfg)
    net.__dict__[_STATE] = _UpstreamRun(experiment=exp, cfg=cfg, neighbor_limits=limits, loss=exp.overall_loss(cfg))
    return net.train()


def upstream_state(net: nn.Module) -> _UpstreamRun | None:
    """What :func:`build_upstream_model` attached (``None`` for any other model, e.g. our mini model)."""
    return unwrap_parallel(net).__dict__.get(_STATE)


def _numpy32(x: Tensor) -> np.ndarray:
    return x.detach().to("cpu", torch.float32).numpy()


def upstream_item(ref: Tensor, src: Tensor, transform: Tensor) -> dict[str, np.ndarray]:
    """An item as upstream's pair datasets return it, float32.

    ``ref_points`` (N, 3), ``src_points`` (M, 3), ones as ``ref_feats`` / ``src_feats`` (N, 1) / (M, 1),
    ``transform`` (4, 4) source -> reference.
    """
    return {"ref_points": _numpy32(ref), "src_points": _numpy32(src),
            "ref_feats": np.ones((ref.shape[0], 1), dtype=np.float32),
            "src_feats": np.ones((src.shape[0], 1), dtype=np.float32), "transform": _numpy32(transform)}


class _UpstreamItems(Sequence):
    """The runner's training pairs seen as upstream items (for upstream's neighbour calibration)."""

    def __init__(self, dataset: Any) -> None:
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int) -> dict[str, np.ndarray]:  # type: ignore[override]
        item = self.dataset[index]
        return upstream_item(item["tgt"], item["src"], item["transform"])


def _stages(cfg: Any) -> tuple[int, float, float]:
    return int(cfg.backbone.num_stages), float(cfg.backbone.init_voxel_size), float(cfg.backbone.init_radius)


def calibrate_neighbor_limits(net_or_experiment: nn.Module | UpstreamExperiment, dataset: Any,
                              cfg: Any = None) -> list[int]:  # fmt: skip
    """KPConv's neighbour limit per stage, calibrated on ``dataset`` by upstream's ``calibrate_neighbors_stack_mode``.

    Args:
        net_or_experiment: a model from :func:`build_upstream_model`, or an experiment (then ``cfg``).
        dataset: the training pairs (items with ``src`` (M, 3), ``tgt`` (N, 3), ``transform``); read in order
            until upstream's sample threshold is reached (usually the first pair or two).
        cfg: the experiment's config (with an experiment; default its own ``make_cfg()``).

    Returns:
        One limit per backbone stage (ints; the run's configuration keeps them).
    """
    if isinstance(net_or_experiment, nn.Module):
        state = upstream_state(net_or_experiment)
        if state is None:
            raise TypeError("calibrate_neighbor_limits: not a model built from an upstream experiment")
        experiment, cfg = state.experiment, state.cfg
    else:
        experiment = net_or_experiment
        cfg = cfg if cfg is not None else experiment.make_cfg()
    if len(dataset) == 0:
        raise ValueError("calibrate_neighbor_limits: the training set is empty")
    stages, voxel, radius = _stages(cfg)
    limits = experiment.calibrate(_UpstreamItems(dataset), experiment.collate, stages, voxel, radius)
    return [int(n) for n in np.asarray(limits).reshape(-1)]


def augment_pair(cfg: Any, ref: np.ndarray, src: np.ndarray, transform: np.ndarray,
                 rotation_sampler: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """Upstream's training augmentation of one pair (see the module docstring), with ``ref = src R^T + t`` kept.

    Args:
        cfg: the experiment's config (``train.augmentation_*``).
        ref: :math:`(N, 3)` reference points (float32).
        src: :math:`(M, 3)` source points (float32).
        transform: :math:`(4, 4)` source -> reference.
        rotation_sampler: upstream's ``random_sample_rotation(rotation_factor) -> (3, 3)``.

    Returns:
        The augmented ``(ref, src, transform)``, float32.
    """
    train = cfg.train
    rotation, translation = transform[:3, :3].astype(np.float64), transform[:3, 3].astype(np.float64)
    ref, src = ref.astype(np.float64), src.astype(np.float64)
    kitti = hasattr(train, "augmentation_min_scale")
    noise = float(train.augmentation_noise)

    def jitter(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return (a + (np.random.rand(*a.shape) - 0.5) * noise,  # noqa: NPY002 - upstream's stream
                b + (np.random.rand(*b.shape) - 0.5) * noise)  # noqa: NPY002

    if kitti:  # KITTI's order: noise first
        ref, src = jitter(ref, src)
    aug = np.asarray(rotation_sampler(float(train.augmentation_rotation)), dtype=np.float64)
    if np.random.rand() > 0.5:  # noqa: NPY002 - rotate the reference
        ref = ref @ aug.T
        rotation, translation = aug @ rotation, aug @ translation
    else:  # rotate the source
        src = src @ aug.T
        rotation = rotation @ aug.T
    if not kitti:
        ref, src = jitter(ref, src)
    else:
        lo, hi = float(train.augmentation_min_scale), float(train.augmentation_max_scale)
        scale = lo + (hi - lo) * np.random.rand()  # noqa: NPY002
        ref, src, translation = ref * scale, src * scale, translation * scale
        shift = float(train.augmentation_shift)
        ref_shift = np.random.uniform(-shift, shift, 3)  # noqa: NPY002
        src_shift = np.random.uniform(-shift, shift, 3)  # noqa: NPY002
        ref, src = ref + ref_shift, src + src_shift
        translation = translation + ref_shift - rotation @ src_shift
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = rotation, translation
    return ref.astype(np.float32), src.astype(np.float32), out.astype(np.float32)


def _augments(cfg: Any) -> bool:
    train = getattr(cfg, "train", None)
    return bool(getattr(train, "use_augmentation", False)) and hasattr(train, "augmentation_noise")


@contextlib.contextmanager
def _coarse_oracle(root: nn.Module, on: bool) -> Iterator[None]:
    """Upstream's forward with the GT superpoint pairs (its training-mode branch) while every module stays in eval.

    Only the root's ``training`` flag is set: upstream reads it for ``coarse_target`` alone; the backbone,
    transformer, iMatcher and fine matching run as in evaluation. ``coarse_target`` samples with numpy's
    global stream: seeded here (and restored after), so that both arms get the same GT pairs of a pair.
    """
    if not on:
        yield
        return
    flags = [(m, m.training) for m in root.modules()]
    rng = np.random.get_state()  # noqa: NPY002 - upstream samples from the legacy global stream
    root.eval()
    root.training = True
    np.random.seed(0)  # noqa: NPY002
    try:
        yield
    finally:
        np.random.set_state(rng)  # noqa: NPY002
        for m, flag in flags:
            m.training = flag


def forward_pair(net: nn.Module, ref: Tensor, src: Tensor, transform: Tensor, *,
                 coarse_oracle: bool = False) -> tuple[dict[str, Any], dict[str, Any]]:  # fmt: skip
    """One upstream forward of one pair: upstream's collate on the CPU, then the (patched) model on ``ref``'s device.

    Args:
        net: a model from :func:`build_upstream_model` (patched or not; possibly wrapped for data parallelism).
        ref: :math:`(N, 3)` reference cloud (the items' ``tgt``).
        src: :math:`(M, 3)` source cloud.
        transform: :math:`(4, 4)` source -> reference (read by upstream in training mode and by its loss).
        coarse_oracle: (ours, evaluation) the GT superpoint pairs instead of the predicted ones.

    Returns:
        ``(data_dict, output_dict)`` as upstream's trainer sees them; in training the pair is augmented as the
        experiment's config asks (:func:`augment_pair`) and ``data_dict["transform"]`` is the augmented GT.

    Raises:
        RuntimeError: the neighbour limits were never calibrated.
    """
    root = unwrap_parallel(net)
    state = upstream_state(root)
    if state is None:
        raise TypeError("forward_pair: not a model built from an upstream experiment")
    if state.neighbor_limits is None:
        raise RuntimeError("the upstream model's KPConv neighbour limits are not calibrated: the runner calibrates "
                           "them on the training pairs (calibrate_neighbor_limits) before the first forward")
    stages, voxel, radius = _stages(state.cfg)
    item = upstream_item(ref, src, transform)
    if root.training and not coarse_oracle and _augments(state.cfg):
        sampler = importlib.import_module("geotransformer.utils.pointcloud").random_sample_rotation
        item["ref_points"], item["src_points"], item["transform"] = augment_pair(
            state.cfg, item["ref_points"], item["src_points"], item["transform"], sampler)
    data_dict = state.experiment.collate([item], stages, voxel, radius, state.neighbor_limits)
    # contiguous, as upstream's to_cuda copy makes them: its KPConv views the sliced neighbour tables
    data_dict = to_device(data_dict, ref.device, contiguous=True)
    with upstream_compat(weights_only_env=False, kdtree_n_jobs=False, cuda_on_cpu=ref.device.type != "cuda"), \
            _coarse_oracle(root, coarse_oracle):  # fmt: skip
        output_dict = net(data_dict)
    return data_dict, output_dict


def upstream_loss(net: nn.Module, output_dict: dict[str, Any], data_dict: dict[str, Any]) -> Tensor:
    """The experiment's ``OverallLoss(cfg)(output_dict, data_dict)["loss"]`` (a scalar: L_oc + L_m)."""
    state = upstream_state(net)
    if state is None:
        raise TypeError("upstream_loss: not a model built from an upstream experiment")
    return state.loss(output_dict, data_dict)["loss"]
