"""The trainer protocol of ``imatcher train/compare --adapter geotransformer``: the mini model, its loss, its pose.

The model is our GeoTransformer-shaped mini model (:mod:`.mini`), patched by the same :func:`~.adapter.patch`
as the real one. Training follows the paper's "Training parameters" row for this setting: GeoTransformer's
own loss ``L_oc + L_m`` (:func:`~.loss.overlap_circle_loss` on the superpoint features plus
:func:`~.loss.point_matching_loss` on the fine matching scores, our implementations), batch 1, 40 epochs,
Adam 1e-4, iMatcher d = 256 with k = 12 (3DMatch) or k = 32 (KITTI). The runner calls the loss through the
protocol's ``training_loss``: for this adapter ``L_oc + L_m``, for both arms (``gap_loss``, its name in the
protocol before, is kept as an alias).

Evaluation is scene-level (:mod:`imatcher_core.experiments.evaluate.scenes`): the dense correspondences of the
fine matching (``ref_corr_points`` / ``src_corr_points`` / ``corr_scores``, :func:`last_correspondences`)
and the model's ``estimated_transform``. ``set_ground_truth``, ``last_match`` and ``inlier_ratio`` are the kit's
(:data:`~.adapter.ADAPTER`'s, over a :class:`~imatcher_core.plugin.CorrespondenceRecord` of those
correspondences, the GT kept as given: :mod:`.records`), so they need the model patched.

With ``upstream_experiment=`` (``--upstream-experiment NAME``) the model is instead the experiment of the user's
GeoTransformer checkout (:mod:`.upstream`): upstream's model, its stacked-mode collate and its own ``OverallLoss``
(``L_oc + L_m``); the same patch, the same runner, the same evaluation.

The dataset items' ``tgt`` is GeoTransformer's reference (3DMatch ``pcd0``), ``src`` its source, and the
items' ``transform`` maps source onto reference, as upstream's ``transform``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import torch
from torch import Tensor, nn

from imatcher_core.matcher import IMatcherConfig
from imatcher_core.plugin import AdapterPreset, CorrespondenceRecord, unwrap_parallel
from imatcher_core.plugin.kit import check_build_options, check_choice
from imatcher_core.plugin.trainer import moved_source_l1_pose_loss

from .adapter import ADAPTER
from .loss import overlap_circle_loss, point_matching_loss
from .mini import MiniConfig, MiniGeoTransformer, build_data_dict, superpoint_overlaps
from .records import last_outputs, remember_outputs
from .upstream import (
    DEFAULT_EXPERIMENTS,
    build_upstream_model,
    calibrate_neighbor_limits,
    experiment_config,
    forward_pair,
    load_experiment,
    resolve_source,
    upstream_loss,
    upstream_state,
)

__all__ = [
    "DATA_KINDS",
    "EVALUATION_OVERRIDES",
    "LOSSES",
    "MODEL_CONFIGS",
    "PRESETS",
    "SCENE_ORACLE_COARSE",
    "SIZES",
    "CircleLossConfig",
    "build_model",
    "coarse_precision",
    "describe_model",
    "estimate",
    "gap_loss",
    "inlier_ratio",
    "last_correspondences",
    "last_match",
    "last_outputs",
    "overrides_from_data",
    "pose_loss",
    "set_ground_truth",
    "training_loss",
    "upstream_overrides",
]

#: Model options only the evaluation reads (the local-to-global registration's): a trained ``model.pt`` is the same
#: network under other values of them (``imatcher compare --load-dir`` re-evaluates it).
EVALUATION_OVERRIDES = ("acceptance_radius", "confidence_threshold", "correspondence_threshold",
                        "num_refinement_steps")
#: The data kinds this adapter is evaluated on (scene-level metrics).
DATA_KINDS = ("3dmatch", "kitti")
#: The scene evaluation also runs the fine matching on the GT superpoint pairs (``estimate(coarse_oracle=True)``).
SCENE_ORACLE_COARSE = True

#: Paper "Training parameters": GeoTransformer, 3DMatch and KITTI: L_oc + L_m, 40 epochs, batch 1, d = 256,
#: k = 12 (3DMatch) / 32 (KITTI), Adam 1e-4 (upstream: weight decay 1e-6, lr x 0.95 every epoch on 3DMatch,
#: every 4 on KITTI: ``--lr-decay-every 4``). ``match_threshold`` is L_m's positive radius (upstream 0.05 m / 0.6 m).
PRESETS: dict[str, AdapterPreset] = {
    "3dmatch": AdapterPreset(name="3dmatch", matcher=IMatcherConfig.preset("3dmatch"), epochs=40, batch_size=1,
                             lr=1e-4, weight_decay=1e-6, loss="oc+m", match_threshold=0.05, emb_dims=256,
                             data="synthetic-3dmatch"),
    "kitti": AdapterPreset(name="kitti", matcher=IMatcherConfig.preset("kitti"), epochs=40, batch_size=1,
                           lr=1e-4, weight_decay=1e-6, loss="oc+m", match_threshold=0.6, emb_dims=256,
                           data="synthetic-kitti"),
}


@dataclass(frozen=True)
class CircleLossConfig:
    """L_oc's settings (upstream's configs: the margins and optima of both sets; log scale 24 / 40)."""

    positive_margin: float = 0.1
    negative_margin: float = 1.4
    positive_optimal: float = 0.1
    negative_optimal: float = 1.4
    log_scale: float = 24.0
    positive_overlap: float = 0.1


#: L_oc per preset.
LOSSES: dict[str, CircleLossConfig] = {"3dmatch": CircleLossConfig(), "kitti": CircleLossConfig(log_scale=40.0)}

#: The mini model per preset: upstream's 3DMatch / KITTI experiment configs where they have a value (widths,
#: three attention blocks, stages and voxel sizes, patch sizes, radii, the fine matching's top-k and acceptance
#: radius: KITTI's LGR accepts at 0.6 m, its IR radius is 1.0 m).
MODEL_CONFIGS: dict[str, MiniConfig] = {
    "3dmatch": MiniConfig(hidden_dim=256, output_dim=256, num_blocks=3, num_points_in_patch=64,
                          num_correspondences=256, num_targets=128),
    "kitti": MiniConfig(voxel_size=0.3, num_stages=5, hidden_dim=128, output_dim=256, num_blocks=3, num_neighbors=16,
                        num_points_in_patch=128, ground_truth_matching_radius=0.6, num_correspondences=256, sigma_d=4.8,
                        num_targets=128, topk=2, acceptance_radius=0.6),
}

#: ``--size quick`` (a CPU A/B in minutes) and ``--size cpu`` (longer): the mini model on a 5 cm grid, twice
#: upstream's 3DMatch voxel, so upstream's lengths at the fine level double with it: L_m's radius and the GT
#: superpoint radius 0.1 m (upstream 0.05 m), the LGR's acceptance radius 0.2 m (upstream 0.1 m; at 0.1 m the
#: validation RR of both arms was 0.46, at 0.2 m 0.62, seed 0); small widths. With ``--preset kitti`` on
#: upstream's KITTI grid (0.3 m: L_m radius and acceptance radius 0.6 m, upstream's) and ``synthetic-kitti``.
SIZES: dict[str, dict[str, dict[str, Any]]] = {
    "quick": {
        "train": {"epochs": 3, "batch_size": 1, "lr": 1e-3, "gap_threshold": 0.1,
                  "model_overrides": {"voxel_size": 0.05, "ground_truth_matching_radius": 0.1, "acceptance_radius": 0.2,
                                      "hidden_dim": 32, "output_dim": 32, "num_neighbors": 12, "num_blocks": 2,
                                      "num_points_in_patch": 24, "num_correspondences": 24, "num_targets": 48},
                  "matcher_config": {"feature_dim": 32, "k": 8}},
        "data": {"scene_point_limit": 2000, "synth_scene_rooms": (8, 1, 3), "synth_scene_fragments": 10},
        "presets": {"kitti": {  # street scans: upstream's KITTI grid (0.3 m, fine level 0.6 m), L_m radius 0.6 m
            "train": {"gap_threshold": 0.6, "model_overrides": {"voxel_size": 0.3, "ground_truth_matching_radius": 0.6,
                                                                "acceptance_radius": 0.6, "num_points_in_patch": 32}},
            "data": {"scene_point_limit": 3000, "synth_scene_rooms": (2, 1, 1), "synth_scene_fragments": 12}}},
    },
    "cpu": {  # Adam 3e-4 (ours; upstream 1e-4): at 1e-3 the coarse stage's test PIR rose, then fell (0.32 -> 0.26)
        "train": {"epochs": 4, "batch_size": 1, "lr": 3e-4, "gap_threshold": 0.1,
                  "model_overrides": {"voxel_size": 0.05, "ground_truth_matching_radius": 0.1, "acceptance_radius": 0.2,
                                      "hidden_dim": 64, "output_dim": 64, "num_neighbors": 16, "num_blocks": 2,
                                      "num_points_in_patch": 32, "num_correspondences": 64, "num_targets": 64},
                  "matcher_config": {"feature_dim": 64, "k": 12}},
        "data": {"scene_point_limit": 4000, "synth_scene_rooms": (16, 2, 6), "synth_scene_fragments": 12},
        "presets": {"kitti": {
            "train": {"gap_threshold": 0.6, "model_overrides": {"voxel_size": 0.3, "ground_truth_matching_radius": 0.6,
                                                                "acceptance_radius": 0.6, "num_points_in_patch": 64},
                      "matcher_config": {"k": 16}},
            "data": {"scene_point_limit": 6000, "synth_scene_rooms": (4, 1, 2), "synth_scene_fragments": 16}}},
    },
}

#: ``build_model`` options selecting the user's real model (:mod:`.upstream`) instead of the mini model.
UPSTREAM_OPTIONS = ("upstream_src", "upstream_experiment", "upstream_cfg", "neighbor_limits")
_BUILD_OPTIONS = (*MiniConfig.__dataclass_fields__, *UPSTREAM_OPTIONS)
_LOSS = "_imatcher_scene_loss"


def build_model(preset: str = "3dmatch", **overrides: Any) -> nn.Module:
    """The mini GeoTransformer of ``preset`` (:data:`MODEL_CONFIGS`), or the user's real one; training mode, unpatched.

    Args:
        preset: ``"3dmatch"`` or ``"kitti"``.
        **overrides: :class:`~.mini.MiniConfig` fields (``voxel_size``, ``output_dim``, ...), or, for the real
            model of a checkout (:func:`~.upstream.build_upstream_model`): ``upstream_experiment`` (the experiment
            folder's name), ``upstream_src`` (the checkout; default ``$IMATCHER_GEOTRANSFORMER_SRC``),
            ``upstream_cfg`` (``{"dotted.field": value}`` changes of its config) and ``neighbor_limits`` (set by
            :func:`overrides_from_data`).

    Raises:
        ValueError: unknown preset, or upstream options without ``upstream_experiment``. TypeError: unknown
            override, or mini-model options mixed with an upstream experiment.
    """
    check_build_options(preset, PRESETS, overrides, _BUILD_OPTIONS)
    upstream = {k: overrides[k] for k in UPSTREAM_OPTIONS if k in overrides}
    if upstream:
        if not upstream.get("upstream_experiment"):
            raise ValueError(f"{sorted(upstream)} given without upstream_experiment (--upstream-experiment NAME)")
        mini = sorted(set(overrides) - set(UPSTREAM_OPTIONS))
        if mini:
            raise TypeError(f"mini-model option(s) {mini} do not apply to the upstream experiment "
                            f"{upstream['upstream_experiment']!r} (change its config with upstream_cfg)")
        return build_upstream_model(upstream.get("upstream_src"), upstream["upstream_experiment"],
                                    upstream.get("upstream_cfg"), upstream.get("neighbor_limits"))  # fmt: skip
    net = MiniGeoTransformer(replace(MODEL_CONFIGS[preset], **overrides))
    setattr(net, _LOSS, LOSSES[preset])
    return net.train()


def upstream_overrides(preset: str, src: str | None, experiment: str | None,
                       cfg: dict[str, Any] | None = None) -> dict[str, Any]:  # fmt: skip
    """The ``build_model`` options of ``--upstream-src`` / ``--upstream-experiment`` / ``--upstream-cfg``.

    Args:
        preset: ``"3dmatch"`` or ``"kitti"``: the default experiment (:data:`~.upstream.DEFAULT_EXPERIMENTS`).
        src: the checkout; ``None``: ``$IMATCHER_GEOTRANSFORMER_SRC``. Kept resolved (an absolute path).
        experiment: the experiment folder's name; ``None``: the preset's.
        cfg: changes of the experiment's config (dotted paths); checked here against it.

    Raises:
        ValueError / FileNotFoundError / ImportError: no checkout, no such experiment, a checkout that does not
            import; KeyError: a config field the experiment does not have.
    """
    check_choice("preset", preset, sorted(PRESETS))
    root = resolve_source(src)
    name = experiment or DEFAULT_EXPERIMENTS[preset]
    experiment_config(load_experiment(root, name), cfg)  # a wrong field fails now, before any training
    out: dict[str, Any] = {"upstream_src": str(root), "upstream_experiment": name}
    if cfg:
        out["upstream_cfg"] = dict(cfg)
    return out


def describe_model(preset: str, overrides: dict[str, Any]) -> str:
    """One line naming the model the runner trains (for ``table.md`` and ``results.json``)."""
    name = overrides.get("upstream_experiment")
    if name:
        changed = overrides.get("upstream_cfg") or {}
        extra = f", config changes {changed}" if changed else ""
        return f"GeoTransformer experiment `{name}` of the checkout `{overrides.get('upstream_src')}`{extra}"
    return (f"our mini GeoTransformer (`imatcher_geotransformer.mini`, preset {preset}; its numbers are not "
            "GeoTransformer's)")


def overrides_from_data(preset: str, overrides: dict[str, Any], train_set: Any) -> dict[str, Any]:
    """The ``build_model`` options that come from the training data (the runner calls this once, before training).

    For an upstream experiment: KPConv's ``neighbor_limits``, calibrated on ``train_set`` by upstream's own
    ``calibrate_neighbors_stack_mode`` (:func:`~.upstream.calibrate_neighbor_limits`), unless already given.
    The mini model needs none: ``{}``.
    """
    if not overrides.get("upstream_experiment") or overrides.get("neighbor_limits") is not None:
        return {}
    experiment = load_experiment(overrides.get("upstream_src"), overrides["upstream_experiment"])
    cfg = experiment_config(experiment, overrides.get("upstream_cfg"))
    return {"neighbor_limits": calibrate_neighbor_limits(experiment, train_set, cfg)}


def set_ground_truth(net: nn.Module, T_gt: Tensor | None) -> None:
    """The GT ``(B, 4, 4)`` (source -> reference) the next :func:`estimate` puts into ``data_dict["transform"]``.

    ``None`` (evaluation): the identity goes in; the model reads the GT in training mode only. The kit's
    ``ADAPTER.set_ground_truth`` (into the patch record; checked rigid, kept as given: :mod:`.records`).

    Raises:
        ValueError: the model is not patched by this adapter, or ``T_gt`` is not a rigid ``(B, 4, 4)``.
    """
    ADAPTER.set_ground_truth(net, T_gt)


def _ground_truth(root: nn.Module) -> Tensor | None:
    """The GT :func:`set_ground_truth` gave the patched model (None: none, or an unpatched model)."""
    record = ADAPTER.record(root)
    return None if record is None else record.state.get("gt")


def _clouds(x: Tensor | list[Tensor]) -> list[Tensor]:
    return list(x) if isinstance(x, list | tuple) else [c for c in x]


def estimate(net: nn.Module, src: Tensor | list[Tensor], tgt: Tensor | list[Tensor], *, coarse_oracle: bool = False,
             **_: Any) -> Tensor:
    """The pose of each pair: one GeoTransformer forward per pair (upstream's batch size is 1).

    Args:
        net: the (patched) mini model.
        src: :math:`(B, N, 3)` source clouds, or a list of :math:`(N_b, 3)` (variable sizes).
        tgt: :math:`(B, M, 3)` reference clouds, or a list.
        coarse_oracle: (ours, evaluation) the GT superpoint pairs instead of the predicted ones; needs the GT
            (:func:`set_ground_truth`); the fine matcher gets none.

    Returns:
        :math:`(B, 4, 4)` ``estimated_transform`` (source -> reference). Each forward's ``data_dict`` and
        ``output_dict`` are kept for :func:`gap_loss` and :func:`last_correspondences`.
    """
    root = unwrap_parallel(net)
    gt = _ground_truth(root)
    outs = []
    upstream = upstream_state(root) is not None
    if coarse_oracle and gt is None:
        raise ValueError("coarse_oracle=True needs the GT: set_ground_truth(net, T_gt) first")
    for b, (s, t) in enumerate(zip(_clouds(src), _clouds(tgt))):
        transform = gt[b].to(s) if gt is not None else torch.eye(4, dtype=s.dtype, device=s.device)
        if upstream:  # the user's real model: upstream's collate and forward
            outs.append(forward_pair(net, t, s, transform, coarse_oracle=coarse_oracle))
            continue
        data_dict = build_data_dict(t, s, transform, root.config)
        if coarse_oracle:
            data_dict["coarse_oracle"] = True
        outs.append((data_dict, net(data_dict)))
    remember_outputs(root, outs)
    return torch.stack([o["estimated_transform"] for _, o in outs])


def training_loss(net: nn.Module, T_gt: Tensor, threshold: float, margin: float = 0.5) -> Tensor:
    """The training loss of this setting, ``L_oc + L_m``, averaged over the pairs of the last :func:`estimate`.

    (The trainer protocol's objective; this adapter trains with GeoTransformer's loss, not the gap loss:
    ``margin`` is unused. ``gap_loss`` is its older name.)

    Args:
        net: the model (training mode: the GT superpoint pairs are in its outputs).
        T_gt: :math:`(B, 4, 4)` GT, source -> reference.
        threshold: L_m's positive radius.
        margin: unused.

    Returns:
        A scalar.
    """
    root = unwrap_parallel(net)
    if upstream_state(root) is not None:  # the experiment's own OverallLoss (L_oc + L_m), on its data_dict
        return torch.stack([upstream_loss(root, out, data) for data, out in last_outputs(net)]).mean()
    circle = getattr(root, _LOSS, CircleLossConfig())
    losses = []
    for b, (_, out) in enumerate(last_outputs(net)):
        l_m = point_matching_loss(out, T_gt[b], threshold)
        if "gt_node_corr_indices" in out:
            l_oc = overlap_circle_loss(out, **vars(circle))
        else:  # an evaluation-mode forward has no GT superpoint pairs
            l_oc = l_m * 0.0
        losses.append(l_oc + l_m)
    return torch.stack(losses).mean()


#: The protocol's name for the objective before it was called ``training_loss``.
gap_loss = training_loss
#: ``--pose-loss-weight``: the mean L1 distance between the source moved by the estimate and by the GT (ours).
pose_loss = moved_source_l1_pose_loss


def last_correspondences(net: nn.Module) -> list[tuple[Tensor, Tensor, Tensor]]:
    """``(ref_corr_points (C, 3), src_corr_points (C, 3), corr_scores (C,))`` of each pair of the last forward."""
    return [(o["ref_corr_points"], o["src_corr_points"], o["corr_scores"]) for _, o in last_outputs(net)]


def last_match(net: nn.Module) -> CorrespondenceRecord:
    """The protocol's last match: the kit's record of the dense correspondences, ``ADAPTER.last_match``.

    A :class:`~imatcher_core.plugin.CorrespondenceRecord`; its ``.pairs()`` are :func:`last_correspondences`.
    """
    return ADAPTER.last_match(net)


def inlier_ratio(net: nn.Module, T_gt: Tensor, threshold: float) -> Tensor:
    """:math:`(B,)` share of the last forward's dense correspondences within ``threshold`` under the GT (0 if none).

    ``ADAPTER.inlier_ratio`` (:func:`~imatcher_core.plugin.record_correspondence_inlier_ratio`): an upstream
    experiment's training pairs are augmented, so their own GT (in the ``data_dict``) judges them.
    """
    return ADAPTER.inlier_ratio(net, T_gt, threshold)


@torch.no_grad()
def coarse_precision(net: nn.Module, T_gt: Tensor) -> Tensor:
    """:math:`(B,)` upstream's PIR of the last forward: the share of its superpoint correspondences that overlap.

    As upstream's evaluator (``Evaluator.evaluate_coarse``, ``eval.acceptance_overlap = 0``): a predicted pair
    ``(ref_node_corr_indices, src_node_corr_indices)`` counts when its two patches overlap under the GT, i.e.
    some fine point of one lies within the model's ``matching_radius`` (upstream's
    ``ground_truth_matching_radius``) of a GT-moved fine point of the other. The patches are the fine points'
    nearest superpoints (:func:`~.mini.point_to_node_partition`, as upstream's partition); ours: every point of
    a patch is used, where upstream's overlap reads each superpoint's ``num_points_in_patch`` nearest points
    only (the same PIR unless a patch has more points than that). Works on the mini model and on a checkout's
    (both write ``ref/src_points_f``, ``ref/src_points_c`` and the node correspondences).

    Args:
        net: the model after an :func:`estimate` (evaluation mode; the GT was not given to it).
        T_gt: :math:`(B, 4, 4)` GT, source -> reference, one per pair of that forward.

    Returns:
        :math:`(B,)` in [0, 1]; 0 for a pair without superpoint correspondences.

    Raises:
        ValueError: ``T_gt`` has another number of pairs than the last forward.
    """
    outs = last_outputs(net)
    if T_gt.shape[0] != len(outs):
        raise ValueError(f"T_gt: {T_gt.shape[0]} transforms for the {len(outs)} pairs of the last forward")
    root = unwrap_parallel(net)
    radius = float(root.matching_radius)
    values = []
    for b, (_, out) in enumerate(outs):
        ref_f, src_f, ref_c, src_c = (out[k] for k in ("ref_points_f", "src_points_f", "ref_points_c",
                                                       "src_points_c"))  # fmt: skip
        ref_i, src_i = out["ref_node_corr_indices"], out["src_node_corr_indices"]
        if ref_i.numel() == 0:
            values.append(ref_f.new_zeros(()))
            continue
        pairs, _ = superpoint_overlaps(ref_f, src_f, ref_c, src_c, T_gt[b].to(src_f), radius)
        overlap = torch.zeros(ref_c.shape[0], src_c.shape[0], dtype=torch.bool, device=ref_f.device)
        overlap[pairs[:, 0], pairs[:, 1]] = True
        values.append(overlap[ref_i, src_i].to(ref_f.dtype).mean())
    return torch.stack(values)
