"""The trainer protocol of RPMNet (:mod:`imatcher_core.plugin.trainer`): the model, its pose, its loss, its hooks.

``set_ground_truth`` / ``last_match`` / ``inlier_ratio`` are the kit's (the patch's :class:`MatchingLayer`
records every iteration); :func:`gap_loss` weights the iterations as RPMNet weights its own loss.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from imatcher_core._checks import check_rigid_transform
from imatcher_core.geometry import make_transform
from imatcher_core.plugin.kit import check_build_options
from imatcher_core.plugin.layer import MatchRecord, iteration_weights, record_gap_loss
from imatcher_core.plugin.patching import unwrap_parallel
from imatcher_core.plugin.trainer import moved_source_l1_pose_loss

from . import upstream
from .adapter import ADAPTER, PRESETS, detect

__all__ = ["NEEDS_NORMALS", "WARM_IMPORTS", "build_model", "estimate", "gap_loss", "inlier_ratio", "last_match",
           "last_matches", "pose_loss", "set_ground_truth", "training_loss"]

last_match, inlier_ratio = ADAPTER.last_match, ADAPTER.inlier_ratio
set_ground_truth = ADAPTER.set_ground_truth


def last_matches(net: nn.Module) -> list[MatchRecord]:
    """One record per iteration of the last forward pass.

    Iteration ``i``'s ``src_xyz`` is the source moved by iteration ``i-1``'s (detached) estimate;
    its ``src_to_input`` is the inverse of that estimate (identity for the first).
    """
    return ADAPTER.last_matches(net)


def gap_loss(
    net: nn.Module, gt_transform: Tensor, threshold: float, margin: float = 0.5, iterations: str = "all"
) -> Tensor:
    """MDGAT's gap loss of the last forward pass's assignments, without re-running the model.

    Each iteration's dustbin is the patch's ``dustbin`` (:func:`imatcher_core.plugin.record_gap_loss`).

    Args:
        net: the patched model, after a forward pass.
        gt_transform: :math:`(B, 4, 4)` source -> template.
        threshold: GT match radius (units of the points).
        margin: the gap.
        iterations: ``"all"`` (default): sum over iterations weighted ``0.5 ** (n - 1 - i)``, as
            RPMNet weights its own loss; ``"last"``: the last iteration only.

    Returns:
        Scalar loss.

    Raises:
        ValueError: ``gt_transform`` is not a float ``(B, 4, 4)`` rigid transform, or a bad ``iterations``.
    """
    if iterations not in ("all", "last"):
        raise ValueError(f"iterations must be 'all' or 'last', got {iterations!r}")
    gt_transform = check_rigid_transform(gt_transform, "gt_transform")
    records = ADAPTER.last_matches(net)
    if iterations == "last":
        return record_gap_loss(records[-1], gt_transform, threshold, margin)
    weights = iteration_weights(len(records), 0.5)
    return sum(w * record_gap_loss(r, gt_transform, threshold, margin) for w, r in zip(weights, records))  # type: ignore[return-value]


#: The trainer protocol's objective (:mod:`imatcher_core.plugin.trainer`): :func:`gap_loss` over all iterations.
training_loss = gap_loss

# The trainer protocol's optional hooks (imatcher_core.plugin.trainer.OPTIONAL).
#: learning3d's import builds default modules and so consumes the RNG: import it before seeding.
WARM_IMPORTS = ("learning3d.models",)
#: RPMNet's PPF features need normals: the trainer's data carry them.
NEEDS_NORMALS = True
#: RPMNet's own pose loss (yewzijian/RPMNet, without its Sinkhorn-specific inlier term): the mean L1 distance
#: between the source moved by the estimate and by the GT.
pose_loss = moved_source_l1_pose_loss


def estimate(
    net: nn.Module, src: Tensor, tgt: Tensor, *,
    max_iterations: int | None = None,
    src_normals: Tensor | None = None,
    tgt_normals: Tensor | None = None,
    preset: str = "tudl",
) -> Tensor:
    """Run the model and return its pose.

    Args:
        net: a supported RPMNet (patched or not).
        src: :math:`(B, M, 3)` source points.
        tgt: :math:`(B, N, 3)` target (template) points.
        max_iterations: RPMNet iterations; default the preset's (2 in training mode, 5 in eval).
        src_normals: :math:`(B, M, 3)` source normals.
        tgt_normals: :math:`(B, N, 3)` target normals (both zeros when omitted;
            PPF features then degenerate).
        preset: where the default iteration counts come from.

    Returns:
        :math:`(B, 4, 4)` source -> target.
    """
    flavor, root = detect(net), unwrap_parallel(net)
    p = PRESETS[preset]
    if max_iterations is None:
        max_iterations = p.train_iterations if root.training else p.eval_iterations
    neighbours = getattr(root.feat_extractor, "n_sample", None)  # PPF neighbourhood size
    if isinstance(neighbours, int) and min(src.shape[1], tgt.shape[1]) < neighbours:
        raise ValueError(
            f"RPMNet's PPF features group {neighbours} neighbours per point, but src has {src.shape[1]} and "
            f"tgt {tgt.shape[1]} points: give each cloud at least {neighbours} points (or build the model "
            "with a smaller num_neighbors)"
        )
    if flavor == "learning3d":
        source = src if src_normals is None else torch.cat([src, src_normals], dim=-1)
        template = tgt if tgt_normals is None else torch.cat([tgt, tgt_normals], dim=-1)
        return net(template, source, max_iterations=max_iterations)["est_T"]
    data = {
        "points_src": torch.cat([src, src_normals if src_normals is not None else torch.zeros_like(src)], dim=-1),
        "points_ref": torch.cat([tgt, tgt_normals if tgt_normals is not None else torch.zeros_like(tgt)], dim=-1),
    }
    transforms, _ = net(data, max_iterations)
    last = transforms[-1]
    return make_transform(last[:, :3, :3], last[:, :3, 3])


_BUILD_OPTIONS = ("emb_dims", "radius", "num_neighbors", "features", "feature_model")


def build_model(preset: str = "tudl", **overrides: Any) -> nn.Module:
    """The learning3d RPMNet of the paper's TUD-L setup (unpatched).

    ``RPMNet(feature_model=PPFNet(features=["ppf", "dxyz", "xyz"], emb_dims=96, radius=0.3,
    num_neighbors=64))``: RPMNet's early-fusion PPF features (learning3d's defaults, RPMNet's
    ModelNet values), built here, never learning3d's shared default instance.

    Args:
        preset: a key of :data:`PRESETS` (its ``emb_dims``).
        **overrides: ``emb_dims``, ``radius``, ``num_neighbors``, ``features``, or
            ``feature_model`` (a replacement feature extractor).

    Returns:
        A ``learning3d.models.RPMNet`` in training mode.
    """
    check_build_options(preset, PRESETS, overrides, _BUILD_OPTIONS)
    models = upstream.learning3d_models()
    PPFNet, RPMNet = models.PPFNet, models.RPMNet

    feature_model = overrides.get("feature_model") or PPFNet(
        features=list(overrides.get("features", ["ppf", "dxyz", "xyz"])),
        emb_dims=int(overrides.get("emb_dims", PRESETS[preset].emb_dims)),
        radius=float(overrides.get("radius", 0.3)),
        num_neighbors=int(overrides.get("num_neighbors", 64)),
    )
    return RPMNet(feature_model=feature_model)
