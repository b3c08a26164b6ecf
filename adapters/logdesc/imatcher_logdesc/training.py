"""The trainer protocol for LoGDesc (``imatcher train/compare --adapter logdesc``): MVP-RG, float64.

The paper's MVP-RG row ("Training parameters"): LoGDesc with the iMatcher, 200 epochs, batch 1,
Adam, lr 1e-4, d = 256, k = 12, MDGAT's gap loss (:data:`PRESETS` ``"mvp"``).

* :func:`build_model`: the user's ``LoGDesc_reg`` (:mod:`.upstream`), in float64 as LoGDesc runs.
* :func:`estimate`: full clouds in (MVP-RG's 2048 points: the trainer gives this adapter the
  clouds unsampled, :data:`DATA_OPTIONS`), LoGDesc's inputs built by the user's dataset code
  (:func:`.inputs.logdesc_inputs`: 768 FPS keypoints, LRFs, planarity / omnivariance / anisotropy),
  one forward, the pose: in evaluation from the rule the patch names (``"mutual_top1"`` for the
  iMatcher, the paper's; ``"native"`` for Sinkhorn, our choice: LoGDesc's ``mvp_test.py`` rule,
  :func:`.evaluation.logdesc_vote`), in training a weighted Procrustes on LoGDesc's matches
  (differentiable, only used by ``--pose-loss-weight``).
* :func:`gap_loss`: MDGAT's gap loss on the last forward's ``scores`` (B, N+1, M+1) in float64:
  LoGDesc's own learnable-bin transport for the Sinkhorn arm, the unassigned-mass dustbin for the
  iMatcher (what :mod:`.adapter` writes there). GT matches: nearest keypoint under the GT within
  ``threshold``.
* :func:`last_match` / :func:`inlier_ratio`: a :class:`~imatcher_core.plugin.MatchRecord` of the
  keypoints and the assignment without the dustbin, for the evaluation's IR.
* :func:`rmse_points`: L_RMSE over the source keypoints, as LoGDesc's ``mvp_test.py`` computes it.

GT match radius: 0.05, our choice (see :data:`.adapter.PRESETS`).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from imatcher_core._checks import check_rigid_transform
from imatcher_core.correspondences import ground_truth_matches
from imatcher_core.losses import gap_loss as _gap_loss
from imatcher_core.plugin import check_build_options
from imatcher_core.plugin.patching import unwrap_parallel
from imatcher_core.plugin.trainer import moved_source_l1_pose_loss

from . import upstream
from .adapter import ADAPTER, PRESETS
from .evaluation import estimate_transform
from .inputs import InputSettings, logdesc_inputs

__all__ = ["DATA_OPTIONS", "ESTIMATOR_LABELS", "PRESETS", "build_model", "estimate", "gap_loss", "inlier_ratio",
           "input_settings", "last_match", "last_matches", "pose_loss", "rmse_points", "set_ground_truth",
           "training_loss"]

#: Data options this adapter needs from the trainer: the full clouds (it samples its own keypoints).
DATA_OPTIONS: dict[str, Any] = {"mvp_points": None}
#: Short names of the evaluation estimators, for result tables.
ESTIMATOR_LABELS = {"mutual_top1": "mutual top-1 + weighted Procrustes",
                    "native": "LoGDesc's mvp_test rule (SVD / FPS-patch vote)"}

_CONFIG_KEY = "imatcher_inputs"  # where build_model keeps the InputSettings in the model's config dict
_MODEL_OPTIONS = ("descriptor_dim", "L", "GNN_layers", "sinkhorn_iterations", "use_kpt")
_INPUT_OPTIONS = ("num_keypoints", "patch_points", "sample_radius")


def build_model(preset: str = "mvp", **overrides: Any) -> nn.Module:
    """The user's ``LoGDesc_reg`` as ``mvp_test.py`` builds it (unpatched, float64, training mode).

    Config: ``descriptor_dim`` 132, ``L`` 6 layer pairs ``["self", "cross"]``, 50 Sinkhorn
    iterations, ``use_kpt`` False (with 768 FPS keypoints LoGDesc's top-768 selection keeps them all).

    Args:
        preset: a key of :data:`PRESETS`.
        **overrides: the model's config (``descriptor_dim``, ``L``, ``GNN_layers``,
            ``sinkhorn_iterations``, ``use_kpt``) and the inputs' (:class:`~.inputs.InputSettings`:
            ``num_keypoints``, ``patch_points``, ``sample_radius``), kept in ``config["imatcher_inputs"]``.

    Raises:
        ValueError: unknown preset or an input setting out of range. TypeError: unknown override.
        ImportError: no LoGDesc checkout (see :mod:`.upstream`).
    """
    check_build_options(preset, PRESETS, overrides, _MODEL_OPTIONS + _INPUT_OPTIONS)
    inputs = InputSettings(**{k: v for k, v in overrides.items() if k in _INPUT_OPTIONS})
    config = {"descriptor_dim": PRESETS[preset].emb_dims, "L": 6, "GNN_layers": ["self", "cross"],
              "sinkhorn_iterations": 50, "use_kpt": False, "lr": PRESETS[preset].lr}  # fmt: skip
    config.update({k: v for k, v in overrides.items() if k in _MODEL_OPTIONS})
    net = upstream.model_module().LoGDesc_reg(config)
    net.config[_CONFIG_KEY] = {k: getattr(inputs, k) for k in _INPUT_OPTIONS}
    return net.double().train()


def input_settings(net: nn.Module) -> InputSettings:
    """The input settings :func:`build_model` stored in the model's config (defaults for a model built elsewhere)."""
    return InputSettings.from_dict(getattr(unwrap_parallel(net), "config", {}).get(_CONFIG_KEY))


def _state(net: nn.Module) -> dict[str, Any]:
    record = ADAPTER.record(net)
    if record is None:
        raise ValueError("the model is not patched by imatcher_logdesc (call imatcher_logdesc.patch(net) first)")
    return record.state


#: The GT ``(B, 4, 4)`` source -> target that :func:`estimate` passes as ``T_gt`` in training (None: none); the kit's
#: (:meth:`~imatcher_core.plugin.Adapter.set_ground_truth`: checked, detached, kept in the patch record).
set_ground_truth = ADAPTER.set_ground_truth


def _last_output(net: nn.Module) -> dict[str, Any]:
    output = _state(net).get("output")
    if output is None:
        raise ValueError("no forward pass since the model was patched: run the model first")
    return output


def estimate(net: nn.Module, src: Tensor, tgt: Tensor, *, src_normals: Tensor | None = None,
             tgt_normals: Tensor | None = None) -> Tensor:  # fmt: skip
    """Run LoGDesc on full clouds and return its pose (see the module docstring for the rules).

    Args:
        net: a ``LoGDesc_reg`` patched by this adapter (or a parallel wrapper of one).
        src: :math:`(B, P, 3)` full source clouds.
        tgt: :math:`(B, Q, 3)` full target clouds.
        src_normals: unused (LoGDesc estimates its own normals).
        tgt_normals: unused.

    Returns:
        :math:`(B, 4, 4)` source -> target, float64.
    """
    root = unwrap_parallel(net)
    data: dict[str, Any] = logdesc_inputs(src, tgt, input_settings(root))
    gt = _state(root).get("gt") if root.training else None
    if gt is not None:
        data["T_gt"] = gt.to(device=src.device, dtype=torch.float64)
    output = net(data)
    output.setdefault("keypoints0", data["keypoints0"])
    if root.training:  # differentiable weighted Procrustes on LoGDesc's matches (the pose loss only)
        return estimate_transform(output, estimator="native", solver="procrustes")[0]
    return estimate_transform(output)[0]


#: The last forward's one matching step (keypoints, log S without the dustbin), as the kit builds it from the
#: patch's ``records`` hook (:mod:`.adapter`); ``last_matches`` is it as a list.
last_match, last_matches = ADAPTER.last_match, ADAPTER.last_matches


def gap_loss(net: nn.Module, gt_transform: Tensor, threshold: float, margin: float = 0.5) -> Tensor:
    """MDGAT's gap loss of the last forward's ``scores`` (B, N+1, M+1), without re-running the model.

    Args:
        net: the patched model, after a forward pass (:func:`estimate`).
        gt_transform: :math:`(B, 4, 4)` source -> target.
        threshold: GT match radius (units of the points).
        margin: the gap.

    Returns:
        Scalar loss in the scores' dtype (float64).

    Raises:
        ValueError: ``gt_transform`` not a float rigid ``(B, 4, 4)``, or no forward pass yet.
    """
    gt_transform = check_rigid_transform(gt_transform, "gt_transform")
    output = _last_output(net)
    scores = output["scores"]
    kpts0, kpts1 = output["keypoints0"][..., :3].detach(), output["keypoints1"][..., :3].detach()
    gt0, gt1 = ground_truth_matches(kpts0, kpts1, gt_transform.detach().to(kpts0.dtype), threshold)
    return _gap_loss(scores, gt0, gt1, margin)


#: The trainer protocol's objective (:mod:`imatcher_core.plugin.trainer`): :func:`gap_loss`.
training_loss = gap_loss
#: ``--pose-loss-weight``: the mean L1 distance between the source moved by the estimate and by the GT (ours; LoGDesc
#: releases no training code).
pose_loss = moved_source_l1_pose_loss


#: :math:`(B,)` share of :func:`last_match`'s mutual top-1 pairs within ``threshold`` under the GT (the kit's).
inlier_ratio = ADAPTER.inlier_ratio


def rmse_points(net: nn.Module) -> Tensor:
    """:math:`(B, K, 3)` the points L_RMSE averages over: the last forward's source keypoints (``mvp_test.py``)."""
    return _last_output(net)["keypoints0"][..., :3]

