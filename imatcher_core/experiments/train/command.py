"""The command line of ``imatcher train`` (and the options ``imatcher compare`` shares): parser and config.

:func:`add_arguments` declares the options, :func:`config_from_args` turns parsed options into a
:class:`~.config.TrainConfig` (the size preset of ``--size`` / ``--quick``, :func:`size_of`, applied first,
then the command line's own options), :func:`run` trains with them.
"""

from __future__ import annotations

import argparse
import copy
import os
import time
from typing import Any

from ...matcher.config import SCORE_SCALES
from ...plugin.layer import DUSTBINS, GT_MATCHES
from ...plugin.trainer import hook
from .. import registry
from ..argtypes import float_in, int_at_least, seed_value
from ..datasets.options import DataOptions
from .config import TrainConfig, load_adapter, size_presets
from .distributed import cleanup_distributed
from .loop import train

__all__ = ["add_arguments", "add_data_arguments", "add_model_arguments", "config_from_args", "run", "size_for_preset",
           "size_of"]

_POS = int_at_least(1)  # a positive count


def add_data_arguments(p: argparse.ArgumentParser) -> None:
    """The data options of ``imatcher train`` / ``compare`` (the ``data`` group)."""
    g = p.add_argument_group("data")
    g.add_argument("--data", default=None,
                   help="tudl:PATH | mvp:PATH | synthetic-tudl | synthetic-mvp | 3dmatch:PATH | kitti:PATH | "
                   "synthetic-3dmatch | synthetic-kitti (default: the built-in set of the adapter's preset, e.g. "
                   "synthetic-tudl)")
    g.add_argument("--cache-dir", default=None, help="where synthetic sets are generated (default ~/.cache/imatcher)")
    g.add_argument("--num-src", type=_POS, default=None, help="source points per pair (TUD-L default 512)")
    g.add_argument("--num-tgt", type=_POS, default=None, help="target points per pair (TUD-L default 1024)")
    g.add_argument("--mvp-points", type=_POS, default=None, help="MVP-RG keypoints per cloud (default 768)")
    g.add_argument("--train-split", default=None, help="tudl:PATH training split (default train_real)")
    g.add_argument("--test-split", default=None, help="tudl:PATH test split (default test)")
    g.add_argument("--max-train-pairs", type=_POS, default=None)
    g.add_argument("--max-test-pairs", type=_POS, default=None)
    g.add_argument("--synthetic-frames", type=_POS, nargs=2, default=None, metavar=("TRAIN", "TEST"),
                   help="frames per object of the synthetic TUD-L train/test sets")
    g.add_argument("--eval-split", choices=("test", "val"), default=None,
                   help="evaluate on the test split (default) or on a validation split carved from the training "
                   "data (held out of training; use it to choose settings)")
    g.add_argument("--val-fraction", type=float_in(0.0, 1.0, high_open=True), default=None,
                   help="share of each object's training instances held out by --eval-split val (default 0.2)")
    g.add_argument("--scene-point-limit", type=_POS, default=None,
                   help="3dmatch / kitti / synthetic-3dmatch / synthetic-kitti: at most this many points per cloud "
                   "(default: all; a size preset may set it)")
    g.add_argument("--scene-test-subset", choices=("3DMatch", "3DLoMatch"), default=None,
                   help="3dmatch:PATH / synthetic-3dmatch test benchmark (default 3DMatch)")
    g.add_argument("--synthetic-models", default=None,
                   help="render these BOP model PLYs in the synthetic TUD-L set (e.g. the real TUD-L models)")


def add_model_arguments(p: argparse.ArgumentParser) -> None:
    """The model and optimisation options of ``imatcher train`` / ``compare``."""
    g = p.add_argument_group("model and optimisation")
    g.add_argument("--adapter", choices=registry.trainable_adapters(), default=registry.default_adapter(),
                   help="the adapter (the registry's: installed, bundled, $IMATCHER_ADAPTERS; default: %(default)s)")
    g.add_argument("--preset", default=None, help="adapter preset (paper table row; default: the adapter's first)")
    g.add_argument("--init", default=None, metavar="CHECKPOINT",
                   help="load these backbone weights (strict=False: the matcher's are expected to be missing)")
    g.add_argument("--size", choices=sorted(size_presets()), default=None,
                   help="size preset (each adapter's SIZES): quick (a CPU run in minutes) or cpu (<= 15 min per arm "
                   "on 2 cores, the paper's d, more epochs); --preset is the paper table row")
    g.add_argument("--quick", action="store_true", help="the same as --size quick")
    g.add_argument("--epochs", type=_POS, default=None)
    g.add_argument("--batch-size", type=_POS, default=None, help="per process")
    g.add_argument("--lr", type=float_in(0.0), default=None)
    g.add_argument("--lr-decay", type=float_in(0.0, 1.0), default=0.95, help="in (0, 1]")
    g.add_argument("--lr-decay-every", type=_POS, default=1)
    g.add_argument("--grad-clip", type=float_in(0.0), default=None)
    g.add_argument("--gap-threshold", type=float_in(0.0), default=None,
                   help="GT match radius of the gap loss (default: from the data's point density, "
                   "see imatcher data-stats)")
    g.add_argument("--gap-radius-factor", type=float_in(0.0), default=None,
                   help="without --gap-threshold: the radius in units of the median GT nearest-target distance "
                   "(default 2, ours; 1 won on the validation split, benchmarks/matching_budgets)")
    g.add_argument("--gap-margin", type=float_in(0.0, low_open=False), default=None)
    g.add_argument("--pose-loss-weight", type=float_in(0.0, low_open=False), default=0.0,
                   help="add the baseline's own pose loss")
    g.add_argument("--estimator", choices=("default", "mutual_top1", "native"), default="default",
                   help="evaluation pose of both arms: default (mutual top-1 + score-weighted Procrustes for the "
                   "iMatcher; for Sinkhorn the adapter's choice, its DEFAULT_ESTIMATORS), "
                   "mutual_top1 or native (the baseline's own)")
    g.add_argument("--imatcher-dustbin", choices=DUSTBINS, default="unassigned",
                   help="dustbin of the iMatcher's gap loss in training: unassigned (default: the leftover mass "
                   "log(1 - sum S)), learned (ours: a learned scalar bin score) or none (ours: no dustbin, matched "
                   "points only as anchors)")
    g.add_argument("--imatcher-confidence-threshold", type=float_in(0.0, 1.0, low_open=False, high_open=True),
                   default=None, metavar="T",
                   help="(ours) a dense matching's confidence threshold on the iMatcher's scores, for adapters "
                   "whose patch takes confidence_threshold (default: the model's own, set for its Sinkhorn); the "
                   "Sinkhorn arm keeps its own")
    g.add_argument("--gt-matches", choices=GT_MATCHES, default="nearest",
                   help="GT matches of the gap loss in training, both arms: nearest (MDGAT's, default: each point's "
                   "nearest GT neighbour within the radius) or mutual (ours: mutual nearest pairs only)")
    g.add_argument("--train-warp", choices=("gt", "predicted"), default=None,
                   help="iMatcher repositioning warp in training: gt (the paper, default) or predicted (ours: the "
                   "guided-Procrustes estimate, as in evaluation)")
    g.add_argument("--matcher-d", type=_POS, default=None, help="iMatcher feature_dim d")
    g.add_argument("--matcher-k", type=_POS, default=None, help="iMatcher graph neighbours k")
    g.add_argument("--emb-dims", type=_POS, default=None, help="backbone width (build_model's emb_dims)")
    g.add_argument("--seed", type=seed_value, default=0)
    g.add_argument("--score-scale", choices=SCORE_SCALES, default=None,
                   help="iMatcher S_hat scaling: none (the paper, default) or sqrt_d (ours: / sqrt(d))")
    g.add_argument("--device", default="auto")
    g.add_argument("--num-workers", type=int_at_least(0), default=0)
    g.add_argument("--threads", type=_POS, default=None,
                   help="torch CPU threads (default: torch's); use 1 on a shared/oversubscribed machine")
    g.add_argument("--no-progress", action="store_true")
    g = p.add_argument_group("the real upstream model (adapters with upstream_overrides: a checkout of the baseline)")
    g.add_argument("--upstream-src", default=None, metavar="PATH",
                   help="train and evaluate the experiment of this checkout instead of the built-in mini model "
                   "(default with --upstream-experiment: $IMATCHER_<ADAPTER>_SRC)")
    g.add_argument("--upstream-experiment", default=None, metavar="NAME",
                   help="the experiment folder under experiments/ (default: the preset's)")
    g.add_argument("--upstream-cfg", action="append", default=None, metavar="KEY=VALUE",
                   help="change a field of the experiment's config (dotted path, Python literal value), e.g. "
                   "backbone.init_dim=32; repeatable")


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``imatcher train``."""
    p.add_argument("--matcher", choices=("imatcher", "sinkhorn", "softmax"), default="imatcher")
    p.add_argument("--ablation", choices=("a", "b", "c", "d", "e"), default=None, help="paper ablation row")
    p.add_argument("--out", default=None, help="output folder (default runs/train-<adapter>-<matcher>-<time>)")
    p.add_argument("--resume", action="store_true", help="continue from <out>/checkpoints/last.pt")
    p.add_argument("--overwrite", action="store_true",
                   help="start afresh in an --out that holds an earlier run's model.pt / checkpoints/last.pt: "
                   "they are moved to <out>/previous-<time>/ (without it such a run refuses)")
    p.add_argument("--save-every", type=_POS, default=None, help="also checkpoint every N steps")
    p.add_argument("--stop-after-epochs", type=_POS, default=None, help="stop after N epochs (resume later)")
    add_model_arguments(p)
    add_data_arguments(p)


def size_of(args: argparse.Namespace) -> str | None:
    """The size preset the parsed arguments ask for (``--size``, or ``--quick`` = ``--size quick``), or None.

    Raises:
        ValueError: ``--quick`` together with another ``--size``.
    """
    size, quick = getattr(args, "size", None), bool(getattr(args, "quick", False))
    if quick and size not in (None, "quick"):
        raise ValueError(f"--quick is --size quick; it contradicts --size {size}")
    if size is not None and size not in size_presets():
        raise ValueError(f"unknown size preset {size!r}; valid sizes: {sorted(size_presets())}")
    return "quick" if quick else size


def _size_settings(args: argparse.Namespace) -> dict[str, Any]:
    """The size preset's settings (:func:`size_of`) for the adapter and its paper preset: ``{"train", "data"}``."""
    size = size_of(args)
    sizes = size_presets()
    if size and args.adapter not in sizes[size]:
        raise ValueError(f"size preset {size!r} has no settings for adapter {args.adapter!r}; "
                         f"it has {sorted(sizes[size])}")  # fmt: skip
    if not size:
        return {"train": {}, "data": {}}
    return size_for_preset(sizes[size][args.adapter], args.preset or next(iter(load_adapter(args.adapter).PRESETS)))


def config_from_args(
    args: argparse.Namespace, matcher: str | None = None, ablation: str | None = "args"
) -> TrainConfig:
    """A TrainConfig from parsed ``train``/``compare`` arguments (the size preset, :func:`size_of`, applied first)."""
    quick = _size_settings(args)
    opts = DataOptions(**quick["data"])
    for attr, key in (("num_src", "num_src"), ("num_tgt", "num_tgt"), ("mvp_points", "mvp_points"),
                      ("train_split", "train_split"), ("test_split", "test_split"),
                      ("max_train_pairs", "max_train_pairs"), ("max_test_pairs", "max_test_pairs"),
                      ("eval_split", "eval_split"), ("val_fraction", "val_fraction"),
                      ("scene_point_limit", "scene_point_limit"),
                      ("scene_test_subset", "scene_test_subset")):  # fmt: skip
        val = getattr(args, attr, None)
        if val is not None:
            setattr(opts, key, val)
    if getattr(args, "val_fraction", None) is not None and opts.eval_split != "val":
        raise ValueError(f"--val-fraction {args.val_fraction} sizes the validation split of --eval-split val, but the "
                         f"evaluation is on the {opts.eval_split} split: add --eval-split val, or drop --val-fraction")
    if getattr(args, "synthetic_frames", None):
        opts.synth_train_frames, opts.synth_test_frames = args.synthetic_frames
    if getattr(args, "synthetic_models", None):
        opts.synth_models_dir = args.synthetic_models
    if hook(load_adapter(args.adapter), "NEEDS_NORMALS"):
        opts.normals = True
    t = copy.deepcopy(quick["train"])
    mcfg = dict(t.pop("matcher_config", {}))
    mover = dict(t.pop("model_overrides", {}))
    if args.matcher_d is not None:
        mcfg["feature_dim"] = args.matcher_d
    if args.matcher_k is not None:
        mcfg["k"] = args.matcher_k
    if getattr(args, "score_scale", None) is not None:
        mcfg["score_scale"] = args.score_scale
    if getattr(args, "train_warp", None) is not None:
        mcfg["use_gt_in_training"] = args.train_warp == "gt"
    if getattr(args, "emb_dims", None) is not None:
        mover["emb_dims"] = args.emb_dims
    if getattr(args, "imatcher_confidence_threshold", None) is not None:
        import inspect

        if "confidence_threshold" not in inspect.signature(load_adapter(args.adapter).patch).parameters:
            raise ValueError(f"--imatcher-confidence-threshold: adapter {args.adapter!r} has no fine matching "
                             "threshold to set (its patch takes no confidence_threshold)")  # fmt: skip
    upstream = _upstream_overrides(args)
    if upstream:  # the experiment defines the model: the size preset's mini-model and matcher widths do not apply
        mover = {**{k: v for k, v in mover.items() if k == "emb_dims"}, **upstream}
        mcfg = {k: v for k, v in mcfg.items() if k in _matcher_keys_given(args)}
    for key in ("epochs", "batch_size", "lr", "gap_threshold", "gap_margin", "grad_clip"):
        val = getattr(args, key, None)
        if val is not None:
            t[key] = val
    return TrainConfig(
        adapter=args.adapter,
        matcher=matcher or args.matcher,
        preset=args.preset or next(iter(load_adapter(args.adapter).PRESETS)),
        init_checkpoint=getattr(args, "init", None),
        data=args.data,
        data_options=opts,
        lr_decay=args.lr_decay,
        lr_decay_every=args.lr_decay_every,
        pose_loss_weight=args.pose_loss_weight,
        matcher_config=mcfg,
        estimator=getattr(args, "estimator", "default"),
        imatcher_dustbin=getattr(args, "imatcher_dustbin", "unassigned"),
        imatcher_confidence_threshold=getattr(args, "imatcher_confidence_threshold", None),
        gt_matches=getattr(args, "gt_matches", "nearest"),
        **({"gap_radius_factor": args.gap_radius_factor} if getattr(args, "gap_radius_factor", None) else {}),
        model_overrides=mover,
        ablation=getattr(args, "ablation", None) if ablation == "args" else ablation,
        seed=args.seed,
        device=args.device,
        num_workers=args.num_workers,
        progress=not args.no_progress,
        cache_dir=args.cache_dir,
        threads=args.threads,
        **t,
    )


def size_for_preset(settings: dict, preset: str) -> dict:
    """An adapter's size settings for one of its presets: ``settings["presets"][preset]`` merged over the rest.

    A size preset may differ per paper preset (a ``quick`` size on KITTI-scale scenes may need other voxel
    sizes than on 3DMatch-scale rooms): its optional ``"presets"`` entry maps a preset name to ``{"train": ...,
    "data": ...}`` overrides, merged key by key (the ``model_overrides`` and ``matcher_config`` dicts too).
    """
    out = {"train": copy.deepcopy(settings.get("train", {})), "data": dict(settings.get("data", {}))}
    overlay = settings.get("presets", {}).get(preset, {})
    for key, value in overlay.get("train", {}).items():
        if isinstance(value, dict) and isinstance(out["train"].get(key), dict):
            out["train"][key] = {**out["train"][key], **value}
        else:
            out["train"][key] = copy.deepcopy(value)
    out["data"].update(overlay.get("data", {}))
    return out


def _matcher_keys_given(args: argparse.Namespace) -> set[str]:
    """The iMatcher options the command line itself set (kept for an upstream experiment)."""
    given = {"feature_dim": args.matcher_d, "k": args.matcher_k, "score_scale": getattr(args, "score_scale", None),
             "use_gt_in_training": getattr(args, "train_warp", None)}  # fmt: skip
    return {k for k, v in given.items() if v is not None}


def parse_upstream_cfg(items: list[str] | None) -> dict[str, object]:
    """``["a.b=1", "c=x"]`` -> ``{"a.b": 1, "c": "x"}`` (values as Python literals, else strings).

    Raises:
        ValueError: an item without ``=`` or with an empty key.
    """
    import ast

    out: dict[str, object] = {}
    for item in items or []:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"--upstream-cfg {item!r}: expected KEY=VALUE (e.g. backbone.init_dim=32)")
        try:
            value: object = ast.literal_eval(raw.strip())
        except (ValueError, SyntaxError):
            value = raw.strip()
        out[key.strip()] = value
    return out


def _upstream_overrides(args: argparse.Namespace) -> dict[str, object]:
    """The ``build_model`` options of ``--upstream-src/-experiment/-cfg`` (the adapter's ``upstream_overrides``)."""
    src, name = getattr(args, "upstream_src", None), getattr(args, "upstream_experiment", None)
    cfg_items = getattr(args, "upstream_cfg", None)
    if src is None and name is None:
        if cfg_items:
            raise ValueError("--upstream-cfg changes the upstream experiment's config: give --upstream-experiment "
                             "or --upstream-src too")  # fmt: skip
        return {}
    adapter = load_adapter(args.adapter)
    overrides = hook(adapter, "upstream_overrides")
    if overrides is None:
        raise ValueError(f"--upstream-src / --upstream-experiment: adapter {args.adapter!r} has no upstream model "
                         "to train (no upstream_overrides)")  # fmt: skip
    preset = args.preset or next(iter(adapter.PRESETS))
    return dict(overrides(preset, src, name, parse_upstream_cfg(cfg_items)))


def run(args: argparse.Namespace) -> int:
    """Run ``imatcher train`` with parsed arguments; returns the exit status."""
    cfg = config_from_args(args)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    cfg.out_dir = args.out or f"runs/train-{cfg.adapter}-{cfg.matcher}-{stamp}"
    cfg.resume = bool(args.resume)
    cfg.save_every_steps = args.save_every
    cfg.stop_after_epochs = args.stop_after_epochs
    try:
        result = train(cfg, overwrite=bool(getattr(args, "overwrite", False)))
        if result.history and int(os.environ.get("RANK", "0")) == 0:
            last = result.history[-1]
            print(f"done: {len(result.history)} epoch(s) logged, last loss {last['loss']:.4f}; "
                  f"outputs in {result.out_dir}")
    finally:
        cleanup_distributed()
    return 0
