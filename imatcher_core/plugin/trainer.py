"""The trainer protocol: what an adapter module offers ``imatcher train`` / ``imatcher compare``.

An adapter can be trained and compared when it has every attribute of :data:`REQUIRED` (typed in
:class:`TrainableAdapter`); the runner checks that when it loads an adapter (:func:`check_trainer`: one
error naming everything missing). Everything adapter-specific the runner needs beyond that is an optional
hook of :data:`OPTIONAL`, read through :func:`hook` with its default, so a fifth adapter sets only what it
needs and the runner never names an adapter.

Required (8):

* ``PRESETS``: preset name -> :class:`~.kit.AdapterPreset` (``epochs``, ``batch_size``, ``lr``, ...).
* ``build_model(preset, **overrides) -> nn.Module``: the unpatched baseline, in training mode.
* ``patch(net, matcher, preset=..., **matcher_options)``: swap the matcher in place.
* ``set_ground_truth(net, T_gt | None)``: the GT ``(B, 4, 4)`` the next forward records.
* ``estimate(net, src, tgt, **normals) -> (B, 4, 4)``: the pose, through the patched matcher.
* ``training_loss(net, T_gt, threshold, margin=...) -> Tensor``: the training objective of the last forward
  (MDGAT's gap loss for most baselines; GeoTransformer's ``L_oc + L_m``). The older name ``gap_loss`` is still
  accepted for adapters written before the rename (:func:`training_loss_of`).
* ``last_match(net) -> MatchRecord`` (a :class:`~.correspondence_record.CorrespondenceRecord` for a model whose
  matching ends in dense correspondences) and ``inlier_ratio(net, T_gt, threshold) -> (B,)``: for the evaluation.

An adapter built on :class:`~.adapter.Adapter` and :class:`~.layer.MatchingLayer` gets the last four from its
``Adapter`` (``ADAPTER.set_ground_truth``, ``ADAPTER.training_loss``, ``ADAPTER.last_match``,
``ADAPTER.inlier_ratio``). ``docs/adding-an-adapter.md`` walks through a whole one.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import torch
from torch import Tensor, nn

from ..geometry import apply_transform
from ..precision import exact_matmul

__all__ = [
    "LEGACY_NAMES",
    "OPTIONAL",
    "REQUIRED",
    "Hook",
    "TrainableAdapter",
    "TrainerProtocolError",
    "check_trainer",
    "hook",
    "missing_trainer_attributes",
    "moved_source_l1_pose_loss",
    "pose_loss_of",
    "rotation_mse_pose_loss",
    "training_loss_of",
]

#: The attributes every trainable adapter has (see the module docstring).
REQUIRED: tuple[str, ...] = ("PRESETS", "build_model", "patch", "set_ground_truth", "estimate", "training_loss",
                             "last_match", "inlier_ratio")  # fmt: skip

#: Required name -> its older name, still accepted in its place.
LEGACY_NAMES: dict[str, str] = {"training_loss": "gap_loss"}


@runtime_checkable
class TrainableAdapter(Protocol):
    """The required part of the trainer protocol, as types (an adapter is usually a module that has these)."""

    PRESETS: Mapping[str, Any]

    def build_model(self, preset: str, **overrides: Any) -> nn.Module:
        """The unpatched baseline of ``preset``, in training mode."""
        ...

    def patch(self, net: nn.Module, matcher: str = ..., **options: Any) -> nn.Module:
        """Swap the matcher of ``net`` in place; returns ``net``."""
        ...

    def set_ground_truth(self, net: nn.Module, gt_transform: Tensor | None) -> None:
        """The GT :math:`(B, 4, 4)` source -> target the next forward records (None: none)."""
        ...

    def estimate(self, net: nn.Module, src: Tensor, tgt: Tensor, **normals: Tensor) -> Tensor:
        """:math:`(B, 4, 4)` the pose of :math:`(B, M, 3)` ``src`` onto :math:`(B, N, 3)` ``tgt``."""
        ...

    def training_loss(self, net: nn.Module, gt_transform: Tensor, threshold: float, margin: float = ...) -> Tensor:
        """The scalar training objective of the last forward."""
        ...

    def last_match(self, net: nn.Module) -> Any:
        """The last forward's main :class:`~.record.MatchRecord` (or a ``CorrespondenceRecord``)."""
        ...

    def inlier_ratio(self, net: nn.Module, gt_transform: Tensor, threshold: float) -> Tensor:
        """:math:`(B,)` the inlier ratio of :meth:`last_match` under the GT."""
        ...


@dataclass(frozen=True)
class Hook:
    """One optional hook of the trainer protocol: its default and what it is for."""

    default: Any
    doc: str


#: The optional hooks, name -> :class:`Hook` (the default is what the runner uses when an adapter lacks it).
OPTIONAL: dict[str, Hook] = {
    "WARM_IMPORTS": Hook((), "modules imported before the RNG is seeded (imports that consume the RNG)"),
    "SIZES": Hook({}, "size presets, name -> {'train': TrainConfig overrides, 'data': DataOptions overrides, "
                  "'presets': {preset: the same, merged over them}} (--size quick / cpu)"),
    "DATA_OPTIONS": Hook({}, "DataOptions fields forced on the data the trainer builds (not recorded in the "
                         "config), e.g. {'mvp_points': None}: the full clouds"),
    "NEEDS_NORMALS": Hook(False, "the baseline's features need normals: the config and the data get normals=True"),
    "SAME_SIZE_CLOUDS": Hook(False, "the baseline needs source and target clouds of one size: an unset num_tgt "
                             "equals num_src (else 1024)"),
    "pose_loss": Hook(None, "pose_loss(T_est (B,4,4), T_gt (B,4,4), src (B,M,3)) -> Tensor: the baseline's own "
                      "pose loss, added by --pose-loss-weight (None: the option is refused)"),
    "ESTIMATOR_LABELS": Hook({}, "estimator name -> a short label for result tables"),
    "rmse_points": Hook(None, "rmse_points(net) -> (B, K, 3): the points MVP-RG's L_RMSE averages over"),
    "last_correspondences": Hook(None, "last_correspondences(net) -> [(ref (C,3), src (C,3), scores (C,))]: "
                                 "the dense correspondences scene-level evaluation reads"),
    "SCENE_ORACLE_COARSE": Hook(False, "the scene evaluation also runs estimate(coarse_oracle=True)"),
    "SCENE_ESTIMATOR_LABEL": Hook("the model's own", "the label of the scene-level pose estimator"),
    "RUN_COMPAT": Hook(None, "a context-manager factory imatcher run wraps the upstream script in"),
    "min_points": Hook(None, "min_points(preset, model_overrides) -> int: the fewest points per cloud the "
                       "baseline accepts (imatcher register refuses smaller clouds, naming the file)"),
    "set_confidence_threshold": Hook(None, "set_confidence_threshold(net, value): the scene model's fine-matching "
                                     "confidence threshold (chosen per arm on the validation split)"),
    "confidence_threshold_of": Hook(None, "confidence_threshold_of(net) -> float: the threshold the model applies"),
    "evaluation_timing": Hook(None, "evaluation_timing() -> context manager yielding a list the patch appends its "
                              "own overhead (ms) to: timed apart from the user's pipeline"),
    "coarse_precision": Hook(None, "coarse_precision(net, T_gt (B, 4, 4)) -> (B,): the last forward's superpoint "
                             "correspondences' PIR (a coarse-to-fine model; scene evaluation)"),
    "EVALUATION_OVERRIDES": Hook((), "build_model options that only change the evaluation (e.g. a registration's "
                                 "acceptance radius): a model.pt trained under other values loads as the same "
                                 "network (--load-dir), with a notice"),
    "describe_model": Hook(None, "describe_model(preset, model_overrides) -> str: one line naming the model"),
    "overrides_from_data": Hook(None, "overrides_from_data(preset, model_overrides, train_set) -> dict: "
                                "build_model options derived from the training data"),
    "upstream_overrides": Hook(None, "upstream_overrides(preset, src, experiment, cfg) -> dict: build_model "
                               "options of --upstream-src / --upstream-experiment / --upstream-cfg"),
}


class TrainerProtocolError(ValueError):
    """An adapter the runner was asked to train lacks attributes of the trainer protocol."""


def _has(adapter: Any, attr: str) -> bool:
    return hasattr(adapter, attr) or (attr in LEGACY_NAMES and hasattr(adapter, LEGACY_NAMES[attr]))


def missing_trainer_attributes(adapter: Any) -> list[str]:
    """The :data:`REQUIRED` attributes ``adapter`` lacks, in protocol order (empty: it can be trained)."""
    return [attr for attr in REQUIRED if not _has(adapter, attr)]


def check_trainer(adapter: Any, name: str | None = None) -> Any:
    """``adapter`` once it has every :data:`REQUIRED` attribute.

    Args:
        adapter: an adapter module (or any object with attributes).
        name: its name for the message (default: its ``__name__``).

    Returns:
        ``adapter``.

    Raises:
        TrainerProtocolError: naming every missing attribute.
    """
    missing = missing_trainer_attributes(adapter)
    if missing:
        label = name or getattr(adapter, "__name__", type(adapter).__name__)
        raise TrainerProtocolError(f"adapter {label!r} cannot be trained (it lacks {', '.join(missing)}; "
                                   "see imatcher_core.plugin.trainer)")  # fmt: skip
    return adapter


def hook(adapter: Any, name: str) -> Any:
    """The optional hook ``name`` of ``adapter``, or its :data:`OPTIONAL` default.

    Raises:
        KeyError: ``name`` is not an optional hook of the protocol.
    """
    if name not in OPTIONAL:
        raise KeyError(f"{name!r} is not an optional hook of the trainer protocol; hooks: {sorted(OPTIONAL)}")
    return getattr(adapter, name, OPTIONAL[name].default)


def training_loss_of(adapter: Any) -> Callable[..., Tensor]:
    """The adapter's training objective: ``training_loss``, or ``gap_loss`` (its name before the rename).

    Raises:
        TrainerProtocolError: it has neither.
    """
    loss = getattr(adapter, "training_loss", None) or getattr(adapter, "gap_loss", None)
    if loss is None:
        check_trainer(adapter)
    return loss  # type: ignore[return-value]


def pose_loss_of(adapter: Any, name: str | None = None) -> Callable[[Tensor, Tensor, Tensor], Tensor]:
    """The adapter's ``pose_loss`` hook (what ``--pose-loss-weight`` adds).

    Raises:
        ValueError: the adapter declares none.
    """
    loss = hook(adapter, "pose_loss")
    if loss is None:
        label = name or getattr(adapter, "__name__", type(adapter).__name__)
        raise ValueError(f"pose_loss_weight > 0 (--pose-loss-weight): adapter {label!r} has no pose loss "
                         "(it declares no pose_loss)")  # fmt: skip
    return loss


def rotation_mse_pose_loss(T_est: Tensor, T_gt: Tensor, src: Tensor) -> Tensor:
    """DCP's pose loss (WangYueFt/dcp): ``MSE(R_estᵀ R_gt, I) + MSE(t_est, t_gt)``.

    Args:
        T_est: :math:`(B, 4, 4)` estimated source -> target.
        T_gt: :math:`(B, 4, 4)` GT.
        src: :math:`(B, M, 3)` source points (unused; the protocol's signature).

    Returns:
        Scalar.
    """
    eye = torch.eye(3, dtype=T_est.dtype, device=T_est.device).expand(T_est.shape[0], 3, 3)
    rot = exact_matmul(T_est[:, :3, :3].transpose(1, 2), T_gt[:, :3, :3])
    return nn.functional.mse_loss(rot, eye) + nn.functional.mse_loss(T_est[:, :3, 3], T_gt[:, :3, 3])


def moved_source_l1_pose_loss(T_est: Tensor, T_gt: Tensor, src: Tensor) -> Tensor:
    """RPMNet's pose loss (yewzijian/RPMNet, without its inlier term): the mean L1 distance of the moved sources.

    Args:
        T_est: :math:`(B, 4, 4)` estimated source -> target.
        T_gt: :math:`(B, 4, 4)` GT.
        src: :math:`(B, M, 3)` source points.

    Returns:
        Scalar.
    """
    return (apply_transform(T_est, src) - apply_transform(T_gt, src)).abs().mean()
