"""The matching-budget one-change-at-a-time sweep on the validation split (run by hand; hours on 2 CPU cores).

Every run trains one arm of the quick preset (``imatcher compare --quick``'s settings) with one
change, on the training data minus a validation split carved from it (``--eval-split val``: the
last 20 % of each object's training frames), and evaluates it on that validation split. The test
split is never read. Each (change, seed) is a folder ``<root>/<adapter>/<change>/seed-<s>/`` with
the trainer's outputs and ``eval.json`` (the :class:`~imatcher_core.experiments.evaluate.objects.EvalResult`);
finished runs are skipped, interrupted ones resume.

    python benchmarks/matching_budgets/sweep.py run --adapter dcp --seeds 0 1 2 --changes sinkhorn default sqrt_d
    python benchmarks/matching_budgets/sweep.py report --adapter dcp --out benchmarks/matching_budgets/effects_dcp.md

``--synthetic-models ../shared/data/tudl/models`` renders the training set, and so its validation split,
from those object models instead of the procedural ones (the real TUD-L models: the regime of the
cpu preset's real-model rows); give such a sweep its own ``--root``:

    python benchmarks/matching_budgets/sweep.py run --adapter dcp --changes sinkhorn default no_gcnn \
        --synthetic-models ../shared/data/tudl/models --root runs/sweep16real

``report`` pairs every change with the default iMatcher of the same seed (and every arm with the
Sinkhorn of the same seed) on the same validation pairs, with a 95 % bootstrap interval over seeds
and pairs (:func:`imatcher_core.experiments.results.stats.seed_pair_bootstrap` when available).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

#: name -> (matcher, TrainConfig field overrides, IMatcherConfig overrides, evaluate() keyword overrides, what)
CHANGES: dict[str, tuple[str, dict[str, Any], dict[str, Any], dict[str, Any], str]] = {
    "sinkhorn": ("sinkhorn", {}, {}, {}, "the baseline's Sinkhorn (quick preset)"),
    "default": ("imatcher", {}, {}, {},
                "iMatcher, quick preset (the paper's method: S_hat = h^T h, GT warp, unassigned-mass bin)"),
    "sqrt_d": ("imatcher", {}, {"score_scale": "sqrt_d"}, {}, "S_hat / sqrt(d) (ours) instead of the paper's h^T h"),
    "predicted_warp": ("imatcher", {}, {"use_gt_in_training": False}, {},
                       "training pre-alignment from the predicted S_hat instead of the paper's GT warp"),
    "radius_half": ("imatcher", {"gap_threshold_scale": 0.5}, {}, {}, "GT-match radius of the gap loss x 0.5"),
    "radius_double": ("imatcher", {"gap_threshold_scale": 2.0}, {}, {}, "GT-match radius of the gap loss x 2"),
    "d256": ("imatcher", {}, {"feature_dim": 256}, {}, "matcher width d = 256 (quick: 64 DCP, 96 RPMNet)"),
    "d256_radius_half": ("imatcher", {"gap_threshold_scale": 0.5}, {"feature_dim": 256}, {},
                         "d256 with the GT-match radius of the gap loss x 0.5"),
    "epochs30": ("imatcher", {"epochs": 30}, {}, {}, "30 epochs instead of 6"),
    "sinkhorn_epochs30": ("sinkhorn", {"epochs": 30}, {}, {}, "Sinkhorn, 30 epochs instead of 6"),
    "dustbin_learned": ("imatcher", {"imatcher_dustbin": "learned"}, {}, {}, "gap loss with a learned bin score"),
    "dustbin_none": ("imatcher", {"imatcher_dustbin": "none"}, {}, {}, "gap loss without dustbin terms"),
    "gt_mutual": ("imatcher", {"gt_matches": "mutual"}, {}, {},
                  "gap-loss GT: mutual nearest pairs only (ours) instead of MDGAT's nearest neighbour per point"),
    "gt_mutual_radius_half": ("imatcher", {"gt_matches": "mutual", "gap_threshold_scale": 0.5}, {}, {},
                              "gt_mutual with the GT-match radius of the gap loss x 0.5"),
    "sinkhorn_gt_mutual": ("sinkhorn", {"gt_matches": "mutual"}, {}, {},
                           "Sinkhorn trained on the mutual GT pairs only (gt_mutual's labels)"),
    "k6": ("imatcher", {}, {"k": 6}, {}, "EdgeConv graph of k = 6 descriptor-space neighbours (paper: 12)"),
    "no_gcnn": ("imatcher", {}, {"use_gcnn": False}, {},
                "no GCNN (use_gcnn=False, ablation (a)'s switch; all else kept): h_hat a linear projection"),
}
#: evaluation-only variants of a trained run: name -> (the trained change, evaluate() keyword overrides, what)
EVAL_VARIANTS: dict[str, tuple[str, dict[str, Any], str]] = {
    "select_dual_softmax": ("default", {"selection": "dual_softmax"},
                            "mutual top-1 and IR@n ranking on the tau-free dual softmax instead of S"),
    "d256_native": ("d256", {"estimator": "native"},
                    "d256, pose from the soft weighted Procrustes over all of S (estimator native)"),
    "sinkhorn_native": ("sinkhorn", {"estimator": "native"},
                        "sinkhorn, pose from the soft weighted Procrustes over all of S (estimator native)"),
    "d256_balanced": ("d256", {"selection": "balanced"},
                      "d256, mutual top-1 (pose, IR) and IR@n ranking on S after one row-then-column normalisation"),
    "default_balanced": ("default", {"selection": "balanced"}, "default, selection on the balanced S"),
    "sinkhorn_balanced": ("sinkhorn", {"selection": "balanced"}, "sinkhorn, selection on the balanced S"),
    "default_native": ("default", {"estimator": "native"},
                       "default, pose from the soft weighted Procrustes over all of S (estimator native)"),
}
METRICS = (("ir", "IR (mutual top-1)", True), ("num_mutual", "mutual pairs", True), ("ir@250", "IR@250", True),
           ("ir@500", "IR@500", True), ("ir@1000", "IR@1000", True), ("rre", "RRE (deg)", False),
           ("rte", "RTE (units)", False))  # fmt: skip


#: The sweep's base matcher width per adapter: the quick preset's as it was when the sweep began. The quick
#: preset's DCP width has since moved to the paper's d = 256 (this sweep's ``d256`` row chose it); pinning
#: the base keeps every row of one sweep on one baseline, so later seeds pair with the earlier ones.
BASE_MATCHER_D = {"dcp": 64, "rpmnet": 96}


def _base_config(adapter: str, seed: int, threads: int, models: str | None = None):
    """The sweep's baseline TrainConfig: the quick preset on the validation split.

    ``models``: a folder of object models (``--synthetic-models``, e.g. the real TUD-L models) that the
    training set, and so the validation split carved from it, is rendered from. Such a sweep is a new
    baseline, so it takes the quick preset's matcher width as it is now (the paper's: DCP 256, RPMNet
    96), the width of the cpu-preset runs on those models; the synthetic sweep keeps ``BASE_MATCHER_D``.
    """
    from imatcher_core.experiments.cli import build_parser
    from imatcher_core.experiments.train.command import config_from_args

    argv = ["train", "--adapter", adapter, "--quick", "--eval-split", "val", "--seed", str(seed), "--threads",
            str(threads), "--no-progress"]  # fmt: skip
    if models is not None:
        argv += ["--synthetic-models", str(models)]
    elif adapter in BASE_MATCHER_D:
        argv += ["--matcher-d", str(BASE_MATCHER_D[adapter])]
    return config_from_args(build_parser().parse_args(argv))


def _config(adapter: str, change: str, seed: int, threads: int, out: Path, bundle, models: str | None = None):
    from imatcher_core.experiments.train.radius import default_match_radius

    matcher, fields, mcfg, _, _ = CHANGES[change]
    cfg = _base_config(adapter, seed, threads, models)
    fields = dict(fields)
    scale = fields.pop("gap_threshold_scale", None)
    if scale is not None:  # the default radius at epoch 0, as train() reads it, times the scale
        fields["gap_threshold"] = scale * default_match_radius(bundle.train, factor=cfg.gap_radius_factor)
    return replace(cfg, matcher=matcher, out_dir=str(out), resume=True,
                   matcher_config={**cfg.matcher_config, **mcfg}, **fields)  # fmt: skip


def _write_eval(folder: Path, cfg, bundle, net, name: str, seed: int, extra: dict[str, Any],
                train_time_s: float | None) -> dict[str, Any]:  # fmt: skip
    """Evaluate ``net`` on the validation pairs and write ``folder/eval.json``; returns the record."""
    from imatcher_core.experiments.evaluate.objects import evaluate
    from imatcher_core.experiments.train.config import load_adapter

    ev = evaluate(net, load_adapter(cfg.adapter), bundle.test, kind=bundle.kind, name=name, progress=False,
                  length_unit_mm=bundle.length_unit_mm or 256.0, **{"estimator": cfg.estimator, **extra})  # fmt: skip
    record = ev.to_dict()
    record.update(change=name, seed=seed, train_time_s=train_time_s, config=cfg.to_dict(),
                  val_pairs=len(bundle.test), train_pairs=len(bundle.train))  # fmt: skip
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "eval.json").write_text(json.dumps(record))
    return record


def run(args: argparse.Namespace) -> None:
    import torch

    from imatcher_core.experiments.datasets.resolve import resolve_data
    from imatcher_core.experiments.train.config import data_options_for
    from imatcher_core.experiments.train.loop import train

    torch.set_num_threads(args.threads)
    root = Path(args.root) / args.adapter
    for seed in args.seeds:
        bundle = None
        for change in args.changes:
            folder = root / change / f"seed-{seed}"
            if (folder / "eval.json").exists() and not args.reeval:
                continue
            if bundle is None:
                base = _base_config(args.adapter, seed, args.threads, args.synthetic_models)
                bundle = resolve_data(base.data, data_options_for(base), seed=seed, cache_dir=base.cache_dir)
            cfg = _config(args.adapter, change, seed, args.threads, folder, bundle, args.synthetic_models)
            t0 = time.time()
            res = train(cfg, data=bundle)
            t_train = time.time() - t0
            record = _write_eval(folder, cfg, bundle, res.model, change, seed, CHANGES[change][3], round(t_train, 1))
            for variant, (trained, extra, _) in EVAL_VARIANTS.items():
                if trained == change and variant in args.eval_variants:
                    _write_eval(root / variant / f"seed-{seed}", cfg, bundle, res.model, variant, seed, extra, None)
            s = record["summary"]
            print(f"[sweep] {args.adapter} {change} seed {seed}: trained {t_train:.0f}s; IR {s['IR']:.3f} "
                  f"mutual {s['num_mutual']:.1f} RRE {s['RRE']:.2f}", flush=True)  # fmt: skip


def reeval(args: argparse.Namespace) -> None:
    """Evaluate finished runs again from their ``model.pt``: evaluation-only variants, new metrics."""
    import torch

    from imatcher_core.experiments.datasets.resolve import resolve_data
    from imatcher_core.experiments.train.build import load_trained_model
    from imatcher_core.experiments.train.config import data_options_for

    torch.set_num_threads(args.threads)
    root = Path(args.root) / args.adapter
    for seed in args.seeds:
        bundle = None
        for name in args.names:
            trained, extra = (EVAL_VARIANTS[name][0], EVAL_VARIANTS[name][1]) if name in EVAL_VARIANTS else (name, {})
            model = root / trained / f"seed-{seed}" / "model.pt"
            if not model.exists():
                print(f"[sweep] {name} seed {seed}: {model} not trained yet", flush=True)
                continue
            net, cfg = load_trained_model(model)
            if bundle is None:
                bundle = resolve_data(cfg.data, data_options_for(cfg), seed=seed, cache_dir=cfg.cache_dir)
            out = root / name / f"seed-{seed}"
            old = json.loads((out / "eval.json").read_text()) if (out / "eval.json").exists() else {}
            rec = _write_eval(out, cfg, bundle, net, name, seed, {**CHANGES.get(name, (None, {}, {}, {}))[3], **extra},
                              old.get("train_time_s"))  # fmt: skip
            print(f"[sweep] {name} seed {seed}: IR {rec['summary']['IR']:.3f}", flush=True)


# ------------------------------------------------------------------------------------------------ report


def _load(root: Path) -> dict[str, dict[int, dict[str, Any]]]:
    out: dict[str, dict[int, dict[str, Any]]] = {}
    for f in sorted(root.glob("*/seed-*/eval.json")):
        rec = json.loads(f.read_text())
        out.setdefault(rec["change"], {})[int(rec["seed"])] = rec
    return out


def _values(rec: dict[str, Any], key: str) -> np.ndarray | None:
    v = rec["per_pair"].get(key)
    return None if v is None else np.array([np.nan if x is None else x for x in v], dtype=float)


def _bootstrap(diffs: list[np.ndarray], n_boot: int = 2000, seed: int = 0) -> tuple[float, float, float]:
    try:
        from imatcher_core.experiments.results.stats import seed_pair_bootstrap
    except ImportError:
        seed_pair_bootstrap = None
    if seed_pair_bootstrap is not None:
        r = seed_pair_bootstrap(diffs, n_boot=n_boot, seed=seed)
        return r["mean"], r["lo"], r["hi"]
    rng = np.random.default_rng(seed)  # two-level bootstrap: seeds, then pairs within each seed
    diffs = [d[np.isfinite(d)] for d in diffs]
    means = np.empty(n_boot)
    for b in range(n_boot):
        picks = rng.integers(0, len(diffs), len(diffs))
        means[b] = np.mean([diffs[i][rng.integers(0, len(diffs[i]), len(diffs[i]))].mean() for i in picks])
    return float(np.mean([d.mean() for d in diffs])), float(np.quantile(means, 0.025)), float(np.quantile(means, 0.975))


def effect_cell(diffs: list[np.ndarray], higher: bool) -> str:
    """``mean [lo, hi]`` of per-seed paired differences, then *n.s.* (the CI spans 0), ✓ (better) or ✗ (worse)."""
    m, lo, hi = _bootstrap(diffs)
    if lo <= 0 <= hi:
        return f"{m:+.3f} [{lo:+.3f}, {hi:+.3f}] *n.s.*"
    return f"{m:+.3f} [{lo:+.3f}, {hi:+.3f}]" + (" ✓" if (m > 0) == higher else " ✗")


def report(args: argparse.Namespace) -> None:
    data = _load(Path(args.root) / args.adapter)
    base_runs = data.get("default") or next(iter(data.values()))  # the baseline's width, not a change's
    first = next(iter(base_runs.values()))["config"]
    models = first["data_options"].get("synth_models_dir")
    rendered = f"training set rendered from the object models in `{models}`; " if models else ""
    lines = [f"**{args.adapter.upper()}, validation split** (the last 20 % of each object's training frames; "
             f"{rendered}quick preset, base d = {first['matcher_config']['feature_dim']}; one change at a time; "
             "paired on the same validation pairs; 95 % CI: bootstrap over seeds and pairs; *n.s.*: the interval "
             "spans zero)", ""]  # fmt: skip
    # per-arm summary: mean over seeds (min-max)
    head = "| run | what | seeds | " + " | ".join(label for _, label, _ in METRICS) + " | train s |"
    lines += ["### Summary (mean over seeds, [min, max])", "", head, "|" + "---|" * (len(METRICS) + 4)]
    what = {**{k: v[4] for k, v in CHANGES.items()}, **{k: v[2] for k, v in EVAL_VARIANTS.items()}}
    for change, by_seed in data.items():
        cells = []
        for key, _, _ in METRICS:
            vals = [np.nanmean(v) for r in by_seed.values() if (v := _values(r, key)) is not None]
            cells.append(f"{np.mean(vals):.3f} [{min(vals):.3f}, {max(vals):.3f}]" if vals else "–")
        t = [r.get("train_time_s") for r in by_seed.values() if r.get("train_time_s")]
        train_s = f"{np.mean(t):.0f}" if t else "– (evaluation only)"
        lines.append(f"| {change} | {what.get(change, '')} | {len(by_seed)} | " + " | ".join(cells) + f" | {train_s} |")
    for ref in args.refs:
        if ref not in data:
            continue
        lines += ["", f"### Paired effect against `{ref}` (same seed, same pairs): mean [95 % CI]", "",
                  "| change | seeds | " + " | ".join(label for _, label, _ in METRICS) + " |",
                  "|" + "---|" * (len(METRICS) + 2)]  # fmt: skip
        for change, by_seed in data.items():
            if change == ref or (ref == "sinkhorn" and CHANGES.get(change, ("imatcher",))[0] == "sinkhorn"):
                continue
            seeds = sorted(set(by_seed) & set(data[ref]))
            if not seeds:
                continue
            cells = []
            for key, _, higher in METRICS:
                diffs = []
                for s in seeds:
                    a, b = _values(by_seed[s], key), _values(data[ref][s], key)
                    if a is not None and b is not None and len(a) == len(b):
                        diffs.append(a - b)
                if not diffs:
                    cells.append("–")
                    continue
                cells.append(effect_cell(diffs, higher))
            lines.append(f"| {change} | {len(seeds)} | " + " | ".join(cells) + " |")
    lines += ["", "✓: significantly better than the reference, ✗: significantly worse."]
    text = "\n".join(lines) + "\n"
    if args.out:
        Path(args.out).write_text(text)
    print(text)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("--adapter", default="dcp")
    r.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    r.add_argument("--changes", nargs="+", default=["sinkhorn", "default"], choices=list(CHANGES))
    r.add_argument("--eval-variants", nargs="*", default=[], choices=list(EVAL_VARIANTS))
    r.add_argument("--root", default="runs/sweep16")
    r.add_argument("--threads", type=int, default=1)
    r.add_argument("--synthetic-models", default=None,
                   help="render the training set (and its validation split) from these object models, e.g. the "
                   "real TUD-L models; use its own --root")
    r.add_argument("--reeval", action="store_true", help="evaluate finished runs again (new metrics/options)")
    e = sub.add_parser("reeval")
    e.add_argument("--adapter", default="dcp")
    e.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    e.add_argument("--names", nargs="+", default=list(EVAL_VARIANTS), choices=[*CHANGES, *EVAL_VARIANTS])
    e.add_argument("--root", default="runs/sweep16")
    e.add_argument("--threads", type=int, default=1)
    q = sub.add_parser("report")
    q.add_argument("--adapter", default="dcp")
    q.add_argument("--root", default="runs/sweep16")
    q.add_argument("--out", default=None)
    q.add_argument("--refs", nargs="+", default=["default", "sinkhorn"],
                   help="runs to pair every other run against (same seed, same pairs)")
    args = p.parse_args(argv)
    if args.cmd == "run":
        run(args)
    elif args.cmd == "reeval":
        reeval(args)
    else:
        report(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
